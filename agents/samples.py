"""Evaluation (and training) samples: each conversation's final grasp request with its ground truth.

A sample is one conversation of the dataset, reduced to what an agent is asked at its last grasp
turn: the hand of that turn, the object, the instruction (the human turns up to it, joined; the
`<point>` placeholder dropped, since the agent receives the point cloud itself) and the
ground-truth grasp that the dataset's answer holds. The same function makes the retrieval index
and the CVAE's training set from the train split, and the test set from the test split.

Intention targets come from the ground-truth grasp's contact annotation, the way the dataset's
questions were generated (mg_env.datasets.conversations):
- mid level: `named_part` = the part most fingers touch (`main_part`), the part the question names;
- high level: `named_fingers` = the fingers of the contact text (`contact_fingers`).
A cross-hand conversation's final request ("What about the Panda gripper?") names no part of its
own, so its level is "low".
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mg_env.datasets.conversations import POINT_TOKEN, main_part
from mg_env.datasets import GraspDataset, load_dataset

SPLITS = ("train", "val", "test", "all")


@dataclass(frozen=True)
class Sample:
    id: str  # conversation id
    hand: str
    object_id: str
    category: str
    split: str
    level: str  # "low" | "mid" | "high"
    instruction: str
    grasp_id: str
    gt: tuple[float, ...]  # ground-truth grasp vector
    named_part: str | None  # mid level only
    named_fingers: tuple[str, ...] | None  # high level only

    @property
    def gt_vector(self) -> np.ndarray:
        return np.asarray(self.gt, dtype=np.float64)


def instruction_of(turns: list[dict]) -> str:
    """The human turns up to (and including) the last one, joined by spaces, without `<point>`."""
    human = [t["value"].replace(POINT_TOKEN, "").strip() for t in turns if t["from"] == "human"]
    return " ".join(h for h in human if h)


def make_samples(ds: GraspDataset, split: str = "test", hands: list[str] | None = None,
                 objects: list[str] | None = None) -> list[Sample]:
    """All final-grasp-request samples of `split` ("all" = every split), sorted by (hand, object, id)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    out = []
    for c in ds.conversations:
        g = ds.grasp(c.grasp_ids[-1])
        if split != "all" and g.split != split:
            continue
        if hands is not None and g.hand not in hands:
            continue
        if objects is not None and g.object_id not in objects:
            continue
        level = c.level if len(c.grasp_ids) == 1 else "low"
        out.append(Sample(
            id=c.id, hand=g.hand, object_id=g.object_id, category=g.category, split=g.split, level=level,
            instruction=instruction_of(c.conversations), grasp_id=g.grasp_id,
            gt=tuple(float(x) for x in g.vector),
            named_part=main_part({"contact_fingers": g.contact_fingers}) if level == "mid" else None,
            named_fingers=tuple(sorted(g.contact_fingers)) if level == "high" else None,
        ))
    return sorted(out, key=lambda s: (s.hand, s.object_id, s.id))


def training_samples(ds: GraspDataset, dataset: str) -> tuple[list[Sample], list[Sample], str, tuple[str, ...]]:
    """(train samples, val samples, how val was chosen, hands: the built-in ones first) for a trainer;
    a dataset without val objects (the tiny fixture) validates on train and says so."""
    from mg_env.cli import UsageError

    train_s, val_s = make_samples(ds, "train"), make_samples(ds, "val")
    if not train_s:
        raise UsageError(f"--dataset {dataset} has no train samples")
    val_note = "val split"
    if not val_s:
        val_s, val_note = train_s, "no val split in this dataset: train samples used for validation"
    hands = tuple(h for h in ("allegro", "shadow", "panda") if any(s.hand == h for s in train_s))
    hands += tuple(sorted({s.hand for s in train_s} - set(hands)))
    return train_s, val_s, val_note, hands


def subset(samples: list[Sample], limit: int | None, seed: int) -> list[Sample]:
    """At most `limit` samples per hand, drawn with `seed` (the same for every agent), kept sorted."""
    if limit is None:
        return samples
    rng = np.random.default_rng(seed)
    out = []
    for hand in sorted({s.hand for s in samples}):
        mine = [s for s in samples if s.hand == hand]
        keep = sorted(rng.choice(len(mine), size=min(limit, len(mine)), replace=False).tolist())
        out += [mine[i] for i in keep]
    return sorted(out, key=lambda s: (s.hand, s.object_id, s.id))


def sample_seed(seed: int, sample_id: str) -> int:
    """A per-sample seed that depends only on the run seed and the sample (order-free, resumable)."""
    return int.from_bytes(hashlib.sha256(f"{seed}:{sample_id}".encode()).digest()[:4], "little")


def load_samples(dataset: str | Path, split: str = "test", hands: list[str] | None = None) -> list[Sample]:
    return make_samples(load_dataset(dataset), split, hands)
