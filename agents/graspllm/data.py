"""Conversations -> token sequences for the LLM, and the cache of frozen point-encoder outputs.

A sequence is SmolLM2's chat format without a system prompt (short prompts on CPU):

    <|im_start|>user\\n [P x G] <scale> {question}<|im_end|>\\n<|im_start|>assistant\\n {answer}<|im_end|>\\n ...

[P x G] are the adaptor's outputs of the G point tokens (id POINT_SLOT in `ids`), <scale> carries the
cloud's scale. In answers, each `<hand:h> <grasp>v1 ... vN</grasp>` of the dataset becomes the hand
token + N bin tokens of the grasp's exact stored vector (looked up by `grasp_ids`). Labels (next-token
targets) cover the answers and their <|im_end|>; everything else is -100.

With contact tokens (config `contact_tokens`), the hand token is followed by one entry per finger of the
hand (HandSpec order): `<finger:f>` (forced at decoding, so never a target) and `<point:i>` (the point
token whose FPS centre is nearest where the finger touches) or `<point:none>`; then the bins. The targets
(`contact_targets`) are the dataset's per-finger contacts of the closed hand: a finger listed in the row's
`contact_fingers` touches at its surface point nearest the observed cloud, with the hand posed as the
simulation closed it (`closed_grasp`). In text form the entries are a block before the grasp:
`<hand:h> <contacts>thumb:12 index:none ...</contacts> <grasp>...</grasp>`.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable

import numpy as np
import torch

from .tokens import GraspBinner, Vocab, hand_fingers

POINT_SLOT = -1  # placeholder id of a point token in `ids`
IGNORE = -100
NO_CONTACT = -1  # a finger's contact entry when it touches nothing (<point:none>)
GRASP_RE = re.compile(r"<hand:(\w+)>\s*(?:<contacts>([^<]*)</contacts>\s*)?<grasp>([^<]*)</grasp>")


@dataclass
class ObjectCloud:
    """What the point tokens are made of, in the object frame: the encoder's input points and, in token
    order, the FPS centre of each token's group (a contact entry <point:i> names centres[i])."""

    points: np.ndarray  # (n_points, 3) m: the first n_points of the observation, as the encoder reads them
    centres: np.ndarray  # (G, 3) m

    @cached_property
    def tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.points)

    def nearest_centre(self, xyz) -> int:
        """The point token whose centre is nearest an object-frame point."""
        return int(np.argmin(((self.centres - np.asarray(xyz, np.float64).reshape(1, 3)) ** 2).sum(-1)))

    def region(self, c: int, k: int) -> np.ndarray:
        """The k cloud points nearest token c's centre (its kNN group when k is the encoder's group size)."""
        return self.points[self.tree.query(self.centres[c], k=min(k, len(self.points)))[1]].reshape(-1, 3)


@torch.no_grad()
def object_cloud(encoder, points, scale) -> ObjectCloud:
    """The ObjectCloud of an observation's points (object frame, m) as `encoder` tokenises them."""
    pts = torch.as_tensor(np.asarray(points), dtype=torch.float32).reshape(1, -1, 3)
    s = None if scale is None else torch.as_tensor([float(np.asarray(scale).reshape(-1)[0])], dtype=torch.float32)
    idx = encoder.centre_index(encoder.prepare(pts, s))[0].numpy()
    cloud = np.asarray(points, np.float64).reshape(-1, 3)[: encoder.cfg.n_points]
    return ObjectCloud(cloud, cloud[idx])


def contact_targets(hand: str, vector, cloud: ObjectCloud, touching=None) -> list[int]:
    """Per finger of the hand (HandSpec order): the point token it touches, or NO_CONTACT. `touching`:
    the fingers that touch (a dataset row's `contact_fingers` of the closed hand); None decides from the
    geometry instead: a finger touches when its surface comes within CONTACT_EPS of the cloud. A touching
    finger's entry is the token whose centre is nearest the cloud point nearest the finger's surface."""
    from mg_env.grasp import Grasp
    from mg_env.metrics import CONTACT_EPS

    from ..fitting import finger_gaps

    g = Grasp.from_vector(hand, np.asarray(vector, np.float64))
    spec = g.spec
    gaps = finger_gaps(spec, spec.link_poses(g.to_matrix(), g.joints), cloud.tree)
    out = []
    for f, gap in zip(spec.fingers, gaps):
        touches = gap is not None and (gap[2] < CONTACT_EPS if touching is None else f in touching)
        out.append(cloud.nearest_centre(cloud.points[gap[1]]) if touches else NO_CONTACT)
    return out


@dataclass
class Sequence:
    ids: list[int]
    labels: list[int]
    object_id: str
    grasps: list[tuple[int, str, np.ndarray]] = field(default_factory=list)  # (query position, hand, bins)


def object_clouds(encoder, object_ids, n_points_obs: int = 8192) -> dict[str, ObjectCloud]:
    """object id -> its ObjectCloud from the env's cloud (seed 0, as `env.reset` and `encode_objects` give)."""
    from mg_env.objects import load_asset

    out = {}
    for oid in sorted(set(object_ids)):
        pc = load_asset(oid).point_cloud(n_points_obs)
        out[oid] = object_cloud(encoder, pc.points, pc.scale)
    return out


def dataset_contacts(encoder, ds, grasp_ids) -> dict[str, list[int]]:
    """grasp id -> its contact entries (`contact_targets`): the row's touching fingers (`contact_fingers`,
    of the closed hand) located with the hand posed at `closed_grasp` (the stored grasp where a row
    predates it) on the cloud the encoder tokenises."""
    from tqdm import tqdm

    rows = [ds.grasp(g) for g in sorted(set(grasp_ids))]
    clouds = object_clouds(encoder, {r.object_id for r in rows})
    return {r.grasp_id: contact_targets(r.hand, r.vector if r.closed_grasp is None else r.closed_grasp,
                                        clouds[r.object_id], set(r.contact_fingers))
            for r in tqdm(rows, desc="contact targets", leave=False)}


class Formatter:
    """Builds training sequences and inference prompts with one tokenizer, vocab, binner and flags."""

    def __init__(self, tok, vocab: Vocab, binner: GraspBinner, n_point_tokens: int,
                 hand_token: bool = True, scale_token: bool = True, bin_tokens: bool = True, context_k: int = 0,
                 context_window: int = 16):
        self.tok, self.vocab, self.binner, self.G = tok, vocab, binner, n_point_tokens
        self.hand_token, self.scale_token, self.bin_tokens = hand_token, scale_token, bin_tokens
        self.contact_tokens = vocab.n_points > 0
        self.context_k, self.context_window = int(context_k), int(context_window)
        if self.context_k and not (bin_tokens and hand_token):
            raise ValueError("context_k > 0 writes the retrieved grasps as hand + bin tokens: it needs "
                             "bin_tokens=true and hand_token=true")

    def text(self, s: str) -> list[int]:
        return list(self.tok.encode(s, add_special_tokens=False)) if s else []

    def user_turn(self, question: str, first: bool, context: list[tuple[str, list]] | None = None) -> list[int]:
        """`context` (a retrieved-context model): [(hand, [vector, ...])] written after the question as
        `Nearest train grasps: <hand:h> bins ...` (agents.graspllm.context)."""
        ids = self.text("<|im_start|>user\n")
        if first:
            ids += [POINT_SLOT] * self.G + ([self.vocab.scale] if self.scale_token else [])
        ids += self.text(question.replace("<point>", "").strip())
        if context:
            ids += self.text(" Nearest train grasps:")
            for hand, vectors in context:
                for v in vectors:
                    ids += [self.vocab.hand(hand)] + [self.vocab.bin(b) for b in self.binner.encode(hand, v)]
        return ids + self.text("<|im_end|>\n<|im_start|>assistant\n")

    def context_ref(self, hand: str, vectors) -> np.ndarray:
        """The bins an answer's correction is relative to: the first retrieved grasp's."""
        if not vectors or len(vectors) != self.context_k:
            raise ValueError(f"a model with context_k={self.context_k} needs {self.context_k} retrieved {hand} "
                             f"grasps, got {0 if not vectors else len(vectors)}")
        return self.binner.encode(hand, vectors[0])

    def contact_ids(self, hand: str, contacts) -> list[int]:
        """The contact block: <finger:f> <point:c> per finger of the hand (c = NO_CONTACT -> <point:none>)."""
        fingers = hand_fingers(hand)
        if len(contacts) != len(fingers):
            raise ValueError(f"{hand} grasp: {len(contacts)} contact entries for its {len(fingers)} fingers {fingers}")
        return [t for f, c in zip(fingers, contacts) for t in (self.vocab.finger(f), self.vocab.contact(int(c)))]

    def grasp_prefix(self, hand: str, contacts=None) -> list[int]:
        """What precedes a grasp's bins: [hand token] + [contact block] (with contact tokens, `contacts` is required)."""
        ids = [self.vocab.hand(hand)] if self.hand_token else []
        if self.contact_tokens:
            if contacts is None:
                raise ValueError(f"a model with contact tokens needs the {hand} grasp's contacts")
            ids += self.contact_ids(hand, contacts)
        return ids

    def grasp_ids(self, hand: str, vector, contacts=None, ref=None) -> tuple[list[int], list[int]]:
        """(ids of an answer's grasp: prefix + bins, the bins); bins as bin tokens or as decimal text; with
        `ref` (a retrieved-context model) the bins are the correction of `ref` (context.residual)."""
        bins = self.binner.encode(hand, vector)
        if ref is not None:
            from .context import residual

            bins = residual(bins, ref, self.binner.n_bins, self.context_window)
        body = [self.vocab.bin(b) for b in bins] if self.bin_tokens else self.text(" ".join(map(str, bins)))
        return self.grasp_prefix(hand, contacts) + body, bins

    def conversation(self, conv, vectors: dict, max_len: int, contacts: dict | None = None,
                     contexts: dict | None = None) -> Sequence:
        """`conv`: a dataset Conversation; `vectors`: grasp_id -> (hand, vector); `contacts` (a model with
        contact tokens): grasp_id -> its contact entries (`contact_targets`); `contexts` (a model with
        context_k > 0): request key -> its retrieved vectors (`context.build_contexts`)."""
        from .context import request_key

        ids, labels, grasps = [], [], []
        queue = list(conv.grasp_ids)
        turns = conv.conversations
        for t in range(0, len(turns) - 1, 2):
            q, a = turns[t]["value"], turns[t + 1]["value"]
            ctx = {}
            if self.context_k:
                for hand in dict.fromkeys(m.group(1) for m in GRASP_RE.finditer(a)):
                    key = request_key(conv.object_id, q, hand)
                    if contexts is None or key not in contexts:
                        raise ValueError(f"conversation {conv.id}: no retrieved context for its {hand} request")
                    ctx[hand] = contexts[key]
            u = self.user_turn(q, first=(t == 0), context=list(ctx.items()))
            ans, pos = [], 0
            turn_grasps = []
            for m in GRASP_RE.finditer(a):
                ans += self.text(a[pos:m.start()])
                gid = queue.pop(0)
                hand, vec = vectors[gid]
                if hand != m.group(1):
                    raise ValueError(f"conversation {conv.id}: grasp_ids and <hand:{m.group(1)}> disagree")
                if self.contact_tokens and (contacts is None or gid not in contacts):
                    raise ValueError(f"conversation {conv.id}: no contact entries for grasp {gid}")
                c = contacts[gid] if self.contact_tokens else None
                g, bins = self.grasp_ids(hand, vec, c, self.context_ref(hand, ctx[hand]) if ctx else None)
                # the one-pass decoder reads the hidden state at the last token before the bins (the hand
                # token, or the last contact entry; without either, the token before the grasp)
                turn_grasps.append((len(u) + len(ans) + len(self.grasp_prefix(hand, c)) - 1, hand, bins))
                ans += g
                pos = m.end()
            ans += self.text(a[pos:] + "<|im_end|>\n")
            if t > 0 and len(ids) + len(u) + len(ans) > max_len:
                break  # cut at a turn boundary
            base = len(ids)
            grasps += [(base + p, h, b) for p, h, b in turn_grasps]
            ids += u + ans
            # finger tokens are forced by the decoder: not next-token targets
            labels += [IGNORE] * len(u) + [IGNORE if self.vocab.is_finger(x) else x for x in ans]
        return Sequence(ids, labels, conv.object_id, grasps)

    def parse_contacts(self, hand: str, block: str) -> list[int]:
        """`thumb:12 index:none ...` (every finger of the hand once) -> contact entries in HandSpec order."""
        fingers, given = hand_fingers(hand), {}
        for item in block.split():
            f, _, c = item.partition(":")
            if f not in fingers or f in given or not (c == "none" or c.isdigit()):
                raise ValueError(f"<contacts> of a {hand} grasp: bad entry {item!r}; expected finger:index or "
                                 f"finger:none once for each of {fingers}")
            given[f] = NO_CONTACT if c == "none" else int(c)
        if set(given) != set(fingers):
            raise ValueError(f"<contacts> of a {hand} grasp names {sorted(given)}; it needs each of {fingers}")
        return [given[f] for f in fingers]

    def contacts_text(self, hand: str, contacts) -> str:
        return " ".join(f"{f}:{'none' if c == NO_CONTACT else int(c)}" for f, c in zip(hand_fingers(hand), contacts))

    def answer_ids(self, answer: str, contacts_of: Callable | None = None) -> list[int]:
        """An assistant turn in the dataset's text form -> ids (grasps from their printed numbers). With
        contact tokens, a grasp's `<contacts>` block gives its entries; without one, `contacts_of(hand,
        vector)` derives them (`chat`: from the geometry on the observed cloud)."""
        ids, pos = [], 0
        for m in GRASP_RE.finditer(answer):
            hand = m.group(1)
            nums = [float(x) for x in m.group(3).split()]
            c = None
            if self.contact_tokens:
                if m.group(2) is not None:
                    c = self.parse_contacts(hand, m.group(2))
                elif contacts_of is not None:
                    c = contacts_of(hand, nums)
            ids += self.text(answer[pos:m.start()]) + self.grasp_ids(hand, nums, c)[0]
            pos = m.end()
        return ids + self.text(answer[pos:] + "<|im_end|>\n")

    def render(self, pieces: list[tuple]) -> str:
        """Generated pieces [("tok", id) | ("grasp", hand, vector[, contacts])] -> text in the dataset's form
        (a grasp's contacts as a `<contacts>` block before it)."""
        text, buf = "", []
        for p in pieces:
            if p[0] == "tok":
                buf.append(p[1])
                continue
            text += self.tok.decode(buf) if buf else ""
            buf = []
            block = f"<contacts>{self.contacts_text(p[1], p[3])}</contacts> " if len(p) > 3 and p[3] is not None else ""
            text += f"<hand:{p[1]}> {block}<grasp>" + " ".join(f"{x:.5f}" for x in p[2]) + "</grasp>"
        return (text + (self.tok.decode(buf) if buf else "")).strip()

    def grasp_prompt(self, question: str, hand: str, context: list | None = None) -> list[int]:
        """Inference prompt: the question (+ the retrieved `context` vectors of the hand), then the answer
        forced to start with the hand token."""
        if bool(self.context_k) != bool(context):
            raise ValueError(f"this model reads {self.context_k} retrieved grasps per request, given "
                             f"{len(context or [])}" if self.context_k else "this model was trained without a retrieved context")
        u = self.user_turn(question, first=True, context=[(hand, context)] if context else None)
        return u + ([self.vocab.hand(hand)] if self.hand_token else [])


def collate(seqs: list[Sequence], point_cache: dict) -> dict:
    """Right-padded batch: ids, labels, attention mask, point tokens (B, G, C), scales (B,), grasp queries."""
    T = max(len(s.ids) for s in seqs)
    ids = torch.zeros(len(seqs), T, dtype=torch.long)
    labels = torch.full((len(seqs), T), IGNORE, dtype=torch.long)
    mask = torch.zeros(len(seqs), T, dtype=torch.long)
    for i, s in enumerate(seqs):
        n = len(s.ids)
        ids[i, :n], mask[i, :n] = torch.tensor(s.ids), 1
        # shift: position j predicts token j+1
        labels[i, : n - 1] = torch.tensor(s.labels[1:])
    points = torch.stack([point_cache[s.object_id][0] for s in seqs])
    scales = torch.tensor([point_cache[s.object_id][1] for s in seqs], dtype=torch.float32)
    queries = [(i, p, h, torch.as_tensor(b)) for i, s in enumerate(seqs) for p, h, b in s.grasps]
    return {"ids": ids, "labels": labels, "mask": mask, "points": points, "scales": scales, "queries": queries}


@torch.no_grad()
def encode_objects(encoder, object_ids, n_points_obs: int = 8192) -> dict:
    """object id -> (frozen encoder tokens (G, C), scale) from the env's cloud (seed 0, as `env.reset` gives)."""
    from tqdm import tqdm

    from mg_env.objects import load_asset

    out = {}
    for oid in tqdm(sorted(set(object_ids)), desc="encode objects", leave=False):
        pc = load_asset(oid).point_cloud(n_points_obs)
        pts = torch.tensor(pc.points, dtype=torch.float32)[None]
        scale = torch.tensor([pc.scale])
        out[oid] = (encoder(encoder.prepare(pts, scale))[0].clone(), float(pc.scale))
    return out
