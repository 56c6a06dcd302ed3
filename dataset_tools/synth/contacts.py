"""Per-hand contact candidates: points on the palm side of finger links and on the palm.

Derived by code from the hand's collision geometry (`mg_env.hands.surface.hand_points`), never
hand-picked: a surface point of a finger link is "palm side" when its outward normal points the
way the point moves when the fingers close (the hand's `squeeze` direction), i.e. the surface
that meets the object. Palm points are those whose normal is within 45 deg of the approach axis.
Candidates are thinned per link with farthest-point sampling. The result is stored as JSON: the
built-in hands' files ship as package data in `assets/contact_candidates/<hand>.json`
(regenerate with `python -m dataset_tools.synth.contacts`); a hand without one (a newly added hand)
is derived once and cached in `cache_dir("contact_candidates")`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mg_env.cache import cache_dir
from mg_env.paths import asset_path
from mg_env.hands import HandSpec, get_hand
from mg_env.hands.surface import hand_points

ASSET_DIR = asset_path("contact_candidates")  # shipped data (mg_env.paths)
PER_FINGER_LINK = 8  # candidates kept per finger link (DexGraspNet uses ~140 per hand)
PER_PALM_LINK = 12
MIN_ALIGN = 0.5  # cos(60 deg) between outward normal and closing motion
PALM_ALIGN = 0.7  # cos(45 deg) between outward normal and approach axis
EPS = 0.05  # rad of squeeze for the finite-difference motion


@dataclass(frozen=True)
class ContactCandidates:
    hand: str
    link_names: tuple[str, ...]  # link of each candidate
    points: np.ndarray  # (C, 3) link frame
    normals: np.ndarray  # (C, 3) outward, link frame

    def __len__(self) -> int:
        return len(self.link_names)


def _fps(x: np.ndarray, k: int) -> np.ndarray:
    if len(x) <= k:
        return np.arange(len(x))
    sel = [int(np.argmin(np.linalg.norm(x - x.mean(0), axis=1)))]
    d = np.linalg.norm(x - x[sel[0]], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        sel.append(i)
        d = np.minimum(d, np.linalg.norm(x - x[i], axis=1))
    return np.asarray(sorted(sel))


def derive(spec: HandSpec) -> ContactCandidates:
    hp = hand_points(spec)
    tree = spec.tree
    q0 = np.asarray(spec.open_pose, dtype=np.float64)
    # a half-closed reference pose so that motion directions are those of a grasping hand
    q_ref = spec.closed_pose(q0, 0.3)
    q_more = spec.closed_pose(q_ref, EPS)
    P0 = tree.link_poses(dict(zip(tree.active_joint_names, spec.tree_qpos(q_ref))))
    P1 = tree.link_poses(dict(zip(tree.active_joint_names, spec.tree_qpos(q_more))))
    approach = np.asarray(spec.approach, dtype=np.float64)
    keep_l, keep_p, keep_n = [], [], []
    for k, link in enumerate(hp.link_names):
        sel = hp.link_index == k
        pts, nrm = hp.points[sel], hp.normals[sel]
        finger = spec.finger_of_link(link)
        T0, T1 = P0[link], P1[link]
        x0 = pts @ T0[:3, :3].T + T0[:3, 3]
        x1 = pts @ T1[:3, :3].T + T1[:3, 3]
        n0 = nrm @ T0[:3, :3].T
        if finger in ("palm", "other"):
            if link not in spec.palm_links:
                continue
            mask = n0 @ approach > PALM_ALIGN
            per = PER_PALM_LINK
        else:
            v = x1 - x0
            speed = np.linalg.norm(v, axis=1)
            if speed.max() < 1e-5:  # a link that does not move when closing (e.g. a knuckle)
                continue
            mask = (np.sum(n0 * v, axis=1) > MIN_ALIGN * speed) & (speed > 0.2 * speed.max())
            per = PER_FINGER_LINK
        if mask.sum() == 0:
            continue
        idx = np.flatnonzero(mask)[_fps(pts[mask], per)]
        keep_l += [link] * len(idx)
        keep_p.append(pts[idx])
        keep_n.append(nrm[idx])
    return ContactCandidates(spec.name, tuple(keep_l), np.concatenate(keep_p), np.concatenate(keep_n))


def save(c: ContactCandidates, path: Path | None = None) -> Path:
    path = Path(path) if path else Path(str(ASSET_DIR.joinpath(f"{c.hand}.json")))
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "hand": c.hand,
        "method": __doc__.strip().splitlines()[0] + " See dataset_tools/synth/contacts.py.",
        "params": {"per_finger_link": PER_FINGER_LINK, "per_palm_link": PER_PALM_LINK,
                   "min_align": MIN_ALIGN, "palm_align": PALM_ALIGN},
        "candidates": [{"link": l, "p": np.round(p, 6).tolist(), "n": np.round(n, 6).tolist()}
                       for l, p, n in zip(c.link_names, c.points, c.normals)],
    }
    path.write_text(json.dumps(doc, indent=0))
    return path


def load_candidates(hand: str | HandSpec) -> ContactCandidates:
    spec = get_hand(hand)
    shipped = ASSET_DIR.joinpath(f"{spec.name}.json")
    if shipped.is_file():
        doc = json.loads(shipped.read_text())
    else:
        path = cache_dir("contact_candidates") / f"{spec.name}.json"
        if not path.exists():
            save(derive(spec), path)
        doc = json.loads(path.read_text())
    cs = doc["candidates"]
    return ContactCandidates(spec.name, tuple(c["link"] for c in cs),
                             np.asarray([c["p"] for c in cs], dtype=np.float64),
                             np.asarray([c["n"] for c in cs], dtype=np.float64))


if __name__ == "__main__":
    for h in ("allegro", "shadow", "panda"):
        c = derive(get_hand(h))
        print(h, len(c), "candidates on", len(set(c.link_names)), "links ->", save(c))
