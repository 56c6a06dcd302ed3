"""Retrieved context for Multi-GraspLLM (issue 25 item 3, beyond the paper).

A model trained with `context_k = k > 0` reads, after the question, the k nearest train grasps of the
requested hand (the `retrieval` agent's neighbours by object shape and instruction, each carried to the
observed object and backed off its cloud: `RetrievalAgent.transfer`), written as grasp-bin tokens. Its
answer's bins are then a *correction* of the first of them, not an absolute grasp: correction token
r = b - b_ref + n_bins // 2 where |b - b_ref| <= `context_window`, else n_bins // 2 (keep), and the decoder
only writes tokens within the window. So the model corrects a transfer instead of inventing a grasp, and one
that has learned nothing proposes the transfer itself.

Why the window: on v3's train requests the ground truth lies a median 50-90 bins (of 384) from the nearest
transfer in every dimension, i.e. it is another grasp, not a correction of this one. Unbounded corrections
(clipped to the bins) trained a model that wrote only the extreme tokens 0 and 383 (the clipped mass, 5-9 %
of the dimensions, was the mode of a near-uniform target): its grasps were 150-180 bins off.

The index is the TRAIN split of `context_data` and never holds the query's object (`leave_out_query`):
a train conversation's context comes from other objects, as a test object's does.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from mg_env.cache import atomic_write_json


def residual(bins, ref, n_bins: int, window: int) -> np.ndarray:
    """Absolute bins -> the correction tokens relative to `ref` (n_bins // 2 = no change): a dimension within
    `window` bins of the reference is corrected exactly, one farther away keeps the reference's bin (there the
    ground truth is another grasp, not a correction of this one: module docstring)."""
    d = np.asarray(bins, np.int64) - np.asarray(ref, np.int64)
    return np.where(np.abs(d) <= window, d, 0) + n_bins // 2


def absolute(res, ref, n_bins: int) -> np.ndarray:
    """Correction tokens relative to `ref` -> absolute bins (always within [0, n_bins))."""
    return np.clip(np.asarray(ref, np.int64) + np.asarray(res, np.int64) - n_bins // 2, 0, n_bins - 1)


def clean_question(question: str) -> str:
    return str(question).replace("<point>", "").strip()


class Context:
    """The retrieved grasps a context model reads: `vectors(obs, n)` -> the n nearest train grasps of the
    obs' hand carried to its object (grasp vectors, nearest first), never from the obs' own object."""

    def __init__(self, dataset: str, k: int):
        from mg_env.datasets import resolve_dataset

        if int(k) < 1:
            raise ValueError(f"context_k must be >= 1 for a retrieved context, got {k}")
        if not dataset:
            raise ValueError("a retrieved context needs context_data: the dataset whose train split is the index")
        resolve_dataset(dataset)  # a missing dataset is an error now, not at the first grasp
        self.dataset, self.k = str(dataset), int(k)
        self._retrieval = None

    @property
    def retrieval(self):
        """The retrieval agent over the index, built at first use (the index takes minutes the first time on a
        machine, then it is read from the on-disk cache: agents.retrieval)."""
        if self._retrieval is None:
            from ..retrieval import RetrievalAgent

            self._retrieval = RetrievalAgent(dataset=self.dataset, split="train", leave_out_query=True)
        return self._retrieval

    def vectors(self, obs: dict, n: int | None = None) -> list[np.ndarray]:
        rows = self.retrieval.neighbours(obs, n or self.k)
        if not rows:
            raise ValueError(f"retrieved context: no train grasp of the {obs.get('hand')} in {self.dataset} "
                             f"other than object {obs.get('object')!r}")
        out = [self.retrieval.transfer(i, obs).to_vector() for i in rows]
        return out + [out[-1]] * ((n or self.k) - len(out))  # an index with fewer other grasps repeats its last

    def for_request(self, object_id: str, question: str, hand: str, clouds: dict) -> list[np.ndarray]:
        """The context of a train / val request on a library object (its env cloud, as the index reads it)."""
        if object_id not in clouds:
            from mg_env.objects import load_asset

            clouds[object_id] = load_asset(object_id).point_cloud().points
        obs = {"points": clouds[object_id], "instruction": clean_question(question), "object": object_id, "hand": hand}
        return self.vectors(obs)


def request_key(object_id: str, question: str, hand: str) -> str:
    return hashlib.sha1(json.dumps([object_id, clean_question(question), hand]).encode()).hexdigest()[:16]


def conversation_requests(conv) -> list[tuple[str, str, str]]:
    """(object id, question, hand) of every grasp a conversation's answers carry (the turn's question)."""
    from .data import GRASP_RE

    out, turns = [], conv.conversations
    for t in range(0, len(turns) - 1, 2):
        for m in GRASP_RE.finditer(turns[t + 1]["value"]):
            out.append((conv.object_id, turns[t]["value"], m.group(1)))
    return out


def build_contexts(context: Context, convs: list, path: Path) -> dict[str, list[np.ndarray]]:
    """request key -> its context vectors for every grasp request of `convs`, cached in `path` (JSON, written
    every 200 new requests and at the end, so an interrupted build resumes where it stopped)."""
    from tqdm import tqdm

    done = json.loads(path.read_text()) if path.exists() else {}
    todo = {request_key(*r): r for c in convs for r in conversation_requests(c)}
    todo = {k: r for k, r in todo.items() if k not in done}
    clouds: dict = {}
    for n, (key, r) in enumerate(tqdm(todo.items(), desc="retrieved context", leave=False), 1):
        done[key] = [v.tolist() for v in context.for_request(*r, clouds)]
        if n % 200 == 0:
            atomic_write_json(path, done)
    if todo:
        atomic_write_json(path, done)
    return {k: [np.asarray(v) for v in vs] for k, vs in done.items()}


__all__ = ["Context", "residual", "absolute", "request_key", "conversation_requests", "build_contexts"]
