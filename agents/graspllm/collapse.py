"""Collapse check of an evaluation's grasps (issue 25): per hand, how many of its samples got distinct grasps
and the mean per-dimension entropy of their bins, so that a model that writes one fist for every object
cannot hide behind an average CD.

    python -m agents.graspllm.collapse outputs/v2/graspllm_contacts --checkpoint CKPT
    python -m agents.graspllm.collapse outputs/v2/graspllm_context --checkpoint CKPT --against outputs/v2/retrieval

Bins are the checkpoint's (`GraspBinner` from its config.json: bounds of its train split, its n_bins), so a
fitted grasp is counted in the same bins as the model's. Entropy in bits over the samples of a hand: 0 = every
sample the same bin in that dimension; at most log2(samples) (50 samples: 5.64).
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from mg_env.cli import Parser, about, run

from ..base import default_checkpoint
from ..evaluate import read_records
from .tokens import GraspBinner


def binner_of(checkpoint: str | Path) -> GraspBinner:
    """The checkpoint's binner, read from its config.json (no model is loaded)."""
    path = Path(checkpoint) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"no Multi-GraspLLM checkpoint at {str(checkpoint)!r} (needs config.json)")
    b = json.loads(path.read_text())["binner"]
    return GraspBinner(b["bounds"], b["n_bins"])


def entropy_bits(values: np.ndarray) -> float:
    """Entropy (bits) of the empirical distribution of `values`."""
    p = np.array(list(Counter(values.tolist()).values()), np.float64) / len(values)
    return float(-(p * np.log2(p)).sum())


def collapse_stats(records: list[dict], binner: GraspBinner) -> dict[str, dict]:
    """{hand: {samples, distinct (grasps with distinct bins), bin_entropy_bits (mean over dimensions),
    top_bin_share (the most frequent bin's share of all bins written)}} over the records' grasps."""
    out = {}
    for hand in sorted({r["hand"] for r in records}):
        if hand not in binner.hands:
            continue
        bins = np.stack([binner.encode(hand, r["grasp"]) for r in records if r["hand"] == hand])
        top = Counter(bins.ravel().tolist()).most_common(1)[0][1] / bins.size
        out[hand] = {"samples": len(bins), "distinct": len({tuple(b) for b in bins}),
                     "bin_entropy_bits": float(np.mean([entropy_bits(bins[:, d]) for d in range(bins.shape[1])])),
                     "top_bin_share": float(top)}
    return out


def changed_share(records: list[dict], against: list[dict], binner: GraspBinner) -> dict[str, dict]:
    """{hand: {samples, changed_dims (share of dimensions whose bin differs from `against`'s grasp on the same
    sample), unchanged_grasps (share of grasps identical in every bin)}}: e.g. how much a retrieved-context
    model changes the retrieval agent's transfer (the first grasp it reads)."""
    other = {r["id"]: r for r in against}
    out = {}
    for hand in sorted({r["hand"] for r in records if r["id"] in other}):
        pairs = [(binner.encode(hand, r["grasp"]), binner.encode(hand, other[r["id"]]["grasp"]))
                 for r in records if r["hand"] == hand and r["id"] in other]
        diff = np.stack([a != b for a, b in pairs])
        out[hand] = {"samples": len(pairs), "changed_dims": float(diff.mean()), "unchanged_grasps": float((~diff.any(1)).mean())}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("runs", nargs="+", help="evaluation folders (agents.evaluate --out), each with records.jsonl")
    ap.add_argument("--checkpoint", default=None, help="the Multi-GraspLLM checkpoint whose bins count (default: the agent's default)")
    ap.add_argument("--against", default=None, help="another evaluation folder of the same samples: also report the share "
                    "of dimensions whose bin differs from its grasps (e.g. a context model against retrieval)")
    args = ap.parse_args(argv)
    against = read_records(Path(args.against) / "records.jsonl") if args.against else None
    with about("--checkpoint"):
        binner = binner_of(args.checkpoint or default_checkpoint("graspllm"))
    for run_dir in args.runs:
        recs = read_records(Path(run_dir) / "records.jsonl")
        if not recs:
            raise FileNotFoundError(f"runs: {run_dir} has no records.jsonl records")
        stats = collapse_stats(recs, binner)
        if against is not None:
            for hand, st in changed_share(recs, against, binner).items():
                stats.setdefault(hand, {}).update({f"vs_against_{k}": v for k, v in st.items() if k != "samples"})
        print(json.dumps({"run": str(run_dir), **stats}))
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
