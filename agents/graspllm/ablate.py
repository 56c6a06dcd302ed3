"""Ablations of Multi-GraspLLM (paper section 5.4, Table 3): each flag trained with the same budget, then scored.

    python -m agents.graspllm.ablate --data datasets/multigraspset_v1 --out outputs/v1/ablate

Every variant is the `cpu` recipe with one flag changed and the SAME step budget (default: a quarter
of the cpu recipe's 150 + 258 steps, because one full-recipe run costs ~1 core-hour on this machine),
the `full` variant included, so that the rows differ by the flag alone. Each variant trains
(`agents.graspllm.train`), then is scored by the evaluation command (`agents.evaluate`) on a seeded
subset of the test split. Variants run `--jobs` at a time, one torch thread each; a finished step
(checkpoint, scored run) is not redone on a rerun. Writes `ablations.json` and `ablations.md` (the val
scores of training next to each variant's test summary).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from mg_env.cache import atomic_write_json
from mg_env.cli import Parser, about, int_at_least, make_folder, run

# variant name -> config overrides (the paper's Table 3 rows and its bin-length study)
VARIANTS: dict[str, dict] = {
    "full": {},
    "no_hand_token": {"hand_token": False},
    "no_scale_token": {"scale_token": False},
    "no_bin_tokens": {"bin_tokens": False},  # bins as decimal text in the base vocabulary
    "no_stage1": {"stage1": False},
    "bins_256": {"n_bins": 256},
    "bins_512": {"n_bins": 512},
}
STAGE1_STEPS = 38  # a quarter of the cpu recipe's 150 (one full-recipe run: ~1 core-hour here)
STAGE2_STEPS = 64  # a quarter of its 258
LIMIT = 20  # test samples per hand for each variant (60 in all; AR decoding ~2-6 s per grasp here)


def flag(v) -> str:
    return json.dumps(v) if isinstance(v, bool) else str(v)


def run_variant(name: str, a: argparse.Namespace) -> dict:
    """Train then score one variant; its logs go next to its checkpoint."""
    ckpt, run = Path(a.out) / name, Path(a.out) / f"{name}_test"
    ckpt.mkdir(parents=True, exist_ok=True)
    sets = {**VARIANTS[name], "stage1_max_steps": a.stage1_steps, "stage2_max_steps": a.stage2_steps}
    py = [sys.executable, "-m"]
    t0 = time.time()
    if not (ckpt / "summary.json").exists():
        cmd = py + ["agents.graspllm.train", "--config", a.config, "--data", a.data, "--out", str(ckpt),
                    "--set", *[f"{k}={flag(v)}" for k, v in sets.items()]]
        with open(ckpt / "train.log", "a") as log:
            subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True)
    if not (run / "summary.json").exists():
        cmd = py + ["agents.evaluate", "--agent", "graspllm", "--checkpoint", str(ckpt), "--dataset", a.data,
                    "--split", a.split, "--limit", str(a.limit), "--name", f"graspllm {name}", "--out", str(run),
                    "--no-progress"]
        with open(ckpt / "eval.log", "a") as log:
            subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True)
    train = json.loads((ckpt / "summary.json").read_text())
    test = json.loads((run / "summary.json").read_text())
    print(f"{name}: done ({(time.time() - t0) / 60:.1f} min this call)", flush=True)
    return {"name": name, "overrides": VARIANTS[name], "train": train, "test": test, "run": str(run)}


def stage_val(train: dict) -> dict:
    """The val scores after the last stage that ran."""
    return train.get("stage2", train.get("stage1", {}))


def table(rows: list[dict]) -> str:
    head = ("| variant | flags | train CPU min | tokens seen | val CE | val bin acc. | test CD | Pen-d | Suc. | "
            "part hit | median s / grasp |\n|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        t, v = r["train"], stage_val(r["train"])
        cpu = sum(t.get(s, {}).get("cpu", 0.0) for s in ("stage1", "stage2")) / 60
        tok = sum(t.get(s, {}).get("tokens", 0) for s in ("stage1", "stage2"))
        avg = r["test"]["average"]
        get = lambda k: avg.get(k, {}).get("mean")
        bin_acc = "n/a (text)" if r["overrides"].get("bin_tokens") is False else f"{v.get('val_bin_acc', 0):.3f}"
        fmt = lambda x, p=2: "-" if x is None else f"{x:.{p}f}"
        flags = ", ".join(f"{k}={flag(x)}" for k, x in r["overrides"].items()) or "(cpu recipe)"
        lines.append(f"| {r['name']} | {flags} | {cpu:.1f} | {tok:,} | {v.get('val_ce', float('nan')):.2f} | {bin_acc} | "
                     f"{fmt(get('cd_cm'))} | {fmt(get('pen_cm'))} | {fmt(get('success'))} | {fmt(get('on_part'))} | "
                     f"{fmt(avg['time_s'].get('median'), 3)} |")
    return head + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from mg_env.datasets import load_dataset

    from ..samples import SPLITS
    from .config import CONFIGS

    ap = Parser(description=__doc__)
    ap.add_argument("--data", required=True, help="dataset folder")
    ap.add_argument("--out", required=True, help="folder for the variants' checkpoints and scored runs")
    ap.add_argument("--config", default="cpu", choices=sorted(CONFIGS),
                    help="the recipe every variant starts from (tiny: tests)")
    ap.add_argument("--split", default="test", choices=SPLITS, help="split the variants are scored on")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS), help="variants to run")
    ap.add_argument("--stage1-steps", type=int_at_least(1), default=STAGE1_STEPS, help="stage 1 steps per variant")
    ap.add_argument("--stage2-steps", type=int_at_least(1), default=STAGE2_STEPS, help="stage 2 steps per variant")
    ap.add_argument("--limit", type=int_at_least(1), default=LIMIT, help="test samples per hand")
    ap.add_argument("--jobs", type=int_at_least(1), default=2, help="variants at a time (one core each)")
    a = ap.parse_args(argv)
    with about("--data"):
        load_dataset(a.data)
    out = make_folder(a.out)
    with ThreadPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(lambda n: run_variant(n, a), a.variants))
    atomic_write_json(out / "ablations.json", rows)
    md = (f"Budget per variant: stage 1 {a.stage1_steps} steps, stage 2 {a.stage2_steps} steps (batch 8); "
          f"scored on {a.limit} {a.split}-split samples per hand of `{a.data}`.\n\n" + table(rows))
    (out / "ablations.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
