"""Contact annotation (paper eq. 1): which links touch which object parts, and the two texts.

A hand link is in contact when some of its surface points have a signed distance to the object
below CONTACT_EPS (5 mm; penetrating points count). The part a contact point touches is the part
label (Asset.face_parts) of the object face nearest to it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..hands import FINGERS
from .geometry import PosedHand, as_spec_and_vector, object_query, posed_hand

CONTACT_EPS = 0.005  # m

_ORDER = {f: i for i, f in enumerate((*FINGERS, "left", "right"))}
_NUMBERS = {1: "One", 2: "Two", 3: "Three", 4: "Four", 5: "Five"}


@dataclass
class LinkContact:
    link: str
    finger: str  # a finger name, "palm" or "other"
    part: str  # part at the link's closest point
    parts: list[str]  # all parts its contact points touch
    min_distance_cm: float  # signed: negative = penetrating
    n_points: int  # contact points of this link


@dataclass
class ContactRecord:
    object_name: str  # category with spaces: "wine glass"
    gripper: bool  # two-finger gripper (fingers "left" / "right")
    links: list[LinkContact] = field(default_factory=list)
    fingers: dict[str, list[str]] = field(default_factory=dict)  # finger -> parts (contacting fingers only)
    palm: list[str] = field(default_factory=list)  # parts the palm links touch

    def to_dict(self) -> dict:
        return asdict(self)


def _pretty(s: str) -> str:
    return s.replace("_", " ")


def annotate_contacts(ph: PosedHand, asset, hand_sd: np.ndarray | None = None,
                      eps: float = CONTACT_EPS) -> ContactRecord:
    q = object_query(asset)
    spec = ph.spec
    sd = q.signed_distance(ph.points) if hand_sd is None else hand_sd
    hit = np.flatnonzero(sd < eps)
    _, _, fid = q.closest(ph.points[hit])
    part_of = np.asarray([_pretty(q.part_names[p]) for p in q.face_parts[fid]], dtype=object)
    rec = ContactRecord(_pretty(q.category), set(spec.fingers) <= {"left", "right"})
    fingers: dict[str, set] = {}
    palm: set = set()
    for k, name in enumerate(ph.link_names):
        m = ph.link_index[hit] == k
        if not m.any():
            continue
        idx, parts = hit[m], part_of[m]
        j = int(np.argmin(sd[idx]))
        # parts in order of first appearance along the link's points
        uniq = list(dict.fromkeys(parts.tolist()))
        finger = spec.finger_of_link(name)
        rec.links.append(LinkContact(name, finger, str(parts[j]), uniq, float(sd[idx[j]] * 100), int(m.sum())))
        if finger == "palm":
            palm.update(uniq)
        elif finger != "other":
            fingers.setdefault(finger, set()).update(uniq)
    rec.fingers = {f: sorted(fingers[f]) for f in sorted(fingers, key=lambda f: _ORDER.get(f, 99))}
    rec.palm = sorted(palm)
    return rec


def contact_record(spec, grasp, asset, eps: float = CONTACT_EPS) -> ContactRecord:
    s, v = as_spec_and_vector(grasp, spec)
    return annotate_contacts(posed_hand(s, v), asset, eps=eps)


# --- text --------------------------------------------------------------------------------------
def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _finger_subject(fingers: list[str]) -> tuple[str, bool]:
    """("The thumb, index and middle fingers", plural?)."""
    if len(fingers) == 1:
        f = fingers[0]
        return ("The thumb", False) if f == "thumb" else (f"The {f} finger", False)
    if set(fingers) == {"left", "right"}:
        return "Both fingers", True
    return f"The {_and(fingers)} fingers", True


def _part_groups(fingers: dict[str, list[str]]) -> list[tuple[str, list[str]]]:
    groups: dict[str, list[str]] = {}
    for f, parts in fingers.items():
        for p in parts:
            groups.setdefault(p, []).append(f)
    return list(groups.items())


def contact_text_detailed(rec: ContactRecord) -> str:
    """E.g. "The thumb, index and middle fingers touch the mug's handle; the palm touches the body."
    Gripper with both fingers on one part: "Both fingers pinch the rim of the glass."."""
    obj = rec.object_name
    groups = _part_groups(rec.fingers)
    if rec.gripper and len(groups) == 1 and len(groups[0][1]) == 2:
        text = f"Both fingers pinch the {groups[0][0]} of the {obj}"
        if rec.palm:
            text += f"; the palm touches the {_and(rec.palm)}"
        return text + "."
    clauses, first = [], True
    for part, fs in groups:
        subj, plural = _finger_subject(fs)
        where = f"the {obj}'s {part}" if first else f"the {part}"
        clauses.append(f"{subj} {'touch' if plural else 'touches'} {where}")
        first = False
    if rec.palm:
        where = f"the {obj}'s {_and(rec.palm)}" if first else f"the {_and(rec.palm)}"
        clauses.append(("The" if first else "the") + f" palm touches {where}")
    if not clauses:
        return f"The {'gripper' if rec.gripper else 'hand'} does not touch the {obj}."
    clauses = [clauses[0]] + [c[0].lower() + c[1:] for c in clauses[1:]]
    return "; ".join(clauses) + "."


def contact_text_general(rec: ContactRecord) -> str | None:
    """When every contacting finger touches the same single part: "Four fingers grasp the handle of
    the hammer." / gripper "Both fingers pinch the rim of the glass."; otherwise None."""
    groups = _part_groups(rec.fingers)
    all_parts = {p for ps in rec.fingers.values() for p in ps}
    if len(all_parts) != 1:
        return None
    part, obj, n = groups[0][0], rec.object_name, len(rec.fingers)
    if rec.gripper:
        head = "Both fingers pinch" if n == 2 else "One finger touches"
    elif n == 1:
        head = "One finger touches"
    else:
        head = f"{_NUMBERS.get(n, str(n))} fingers grasp"
    text = f"{head} the {part} of the {obj}"
    if rec.palm == [part]:
        text = text.replace(" touches", " and the palm touch", 1) if n == 1 else \
            text.replace(" fingers", " fingers and the palm", 1)
    elif rec.palm:
        text += f"; the palm touches the {_and(rec.palm)}"
    return text + "."
