"""Score any grasp generator the same way: the paper's Table 2 (CD, Pen-d, Suc., Q1) plus intention.

    python -m agents.evaluate --agent retrieval --agent-arg dataset=DATA --dataset DATA \
        --split test --hands allegro shadow panda [--limit 50] [--seed 0] --out runs/retrieval

Samples: every conversation of the split whose final grasp request is for one of --hands, with
its ground-truth grasp (agents.samples). For each sample the env is reset to the object with the
instruction, the agent acts once on the observation, and `env.step(grasp)` judges it (default
protocol). Metrics (mg_env.metrics, computed on the grasp as placed):
- CD (cm): Chamfer distance between the predicted and the ground-truth hand point clouds;
- Pen-d (cm), Q1: from info["metrics"];  Suc.: info["success"];
- part hit (mid-level samples): the part most of the grasp's fingers touch is the named part;
- finger IoU (high-level samples): Jaccard of the touching fingers and the named fingers;
- s / grasp: CPU time of this process inside `agent.act` (time.process_time, because wall time on
  a shared machine measures the neighbours).
Output folder: records.jsonl (one line per sample, appended atomically; a rerun skips the samples
already there), run.json (the configuration; a rerun with another one is refused), summary.json /
summary.csv (means with 95% intervals: Wilson for Suc., bootstrap otherwise), table.md, bars.png.
Deterministic for a seed: the agent is re-seeded per sample from (seed, sample id).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from dataset_tools.synth.conversations import main_part
from dataset_tools.synth.dataset import load_dataset
from mg_env.grasp import Grasp
from mg_env.hands import get_hand
from mg_env.metrics import chamfer_cm

from .base import Agent, available_agents, make_agent, parse_agent_args
from .report import summarise, write_outputs
from .samples import SPLITS, Sample, make_samples, sample_seed, subset


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agent", required=True, help=f"agent name: {', '.join(available_agents())}")
    p.add_argument("--checkpoint", default=None, help="folder of a trained agent (agent.save)")
    p.add_argument("--agent-arg", action="append", default=[], metavar="K=V",
                   help="agent option (repeatable; values parsed as JSON when they parse)")
    p.add_argument("--dataset", required=True, help="dataset folder (dataset_tools.build output)")
    p.add_argument("--split", default="test", choices=SPLITS, help="object split of the samples")
    p.add_argument("--objects", nargs="*", default=None, help="only these objects (e.g. a fixture's)")
    p.add_argument("--hands", nargs="+", default=["allegro", "shadow", "panda"])
    p.add_argument("--limit", type=int, default=None, help="at most N samples per hand (seeded subset)")
    p.add_argument("--seed", type=int, default=0, help="subset and per-sample agent seeds")
    p.add_argument("--protocol", default="lift", help="env protocol (the default is the honest test)")
    p.add_argument("--name", default=None, help="row name in the tables (default: the agent name)")
    p.add_argument("--out", required=True, help="output folder (resumable)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: the machine is shared)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


# --- one sample --------------------------------------------------------------------------------------
def intention(sample: Sample, fingers: dict[str, list[str]]) -> tuple[bool | None, float | None]:
    """(part hit, finger IoU) of a grasp whose touching fingers -> parts are `fingers`."""
    on_part = None
    if sample.named_part is not None:
        on_part = main_part({"contact_fingers": fingers}) == sample.named_part
    iou = None
    if sample.named_fingers is not None:
        a, b = set(fingers), set(sample.named_fingers)
        iou = 1.0 if not a and not b else len(a & b) / len(a | b)
    return on_part, iou


def score(sample: Sample, grasp: Grasp, info: dict) -> dict:
    """The record of one judged sample (JSON-friendly)."""
    m = info["metrics"]
    on_part, iou = intention(sample, m["contacts"]["fingers"])
    return {
        "id": sample.id, "hand": sample.hand, "object": sample.object_id, "category": sample.category,
        "level": sample.level, "instruction": sample.instruction, "gt_grasp_id": sample.grasp_id,
        "grasp": [round(float(x), 6) for x in grasp.to_vector()],
        "success": bool(info["success"]), "failure": info["failure"],
        "cd_cm": chamfer_cm(grasp, Grasp.from_vector(sample.hand, sample.gt_vector)),
        "pen_cm": float(m["penetration_cm"]), "q1": None if m["q1"] is None else float(m["q1"]),
        "on_part": on_part, "finger_jaccard": iou,
        "fingers": sorted(m["contacts"]["fingers"]), "clipped_joints": info["clipped_joints"],
    }


# --- records file ------------------------------------------------------------------------------------
def read_records(path: Path) -> list[dict]:
    """Records of a (possibly interrupted) run; a torn last line is cut off so appends stay valid."""
    if not path.exists():
        return []
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
        with open(path, "r+b") as f:
            f.truncate(len(data))
    return [json.loads(line) for line in data.decode().splitlines() if line.strip()]


def append_record(path: Path, record: dict) -> None:
    """One write() of one whole line with O_APPEND, then fsync: a crash leaves whole lines only
    (or one torn last line, which read_records removes)."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (json.dumps(record, sort_keys=True) + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def check_run_config(out: Path, config: dict) -> None:
    from mg_env.cache import atomic_write_json

    p = out / "run.json"
    if p.exists():
        old = json.loads(p.read_text())
        diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
        if diff:
            raise ValueError(f"{out} holds a run with other settings ({', '.join(diff)}); use another --out")
    else:
        atomic_write_json(p, config)


# --- the loop ----------------------------------------------------------------------------------------
def evaluate(agent: Agent, samples: list[Sample], out: str | Path, seed: int = 0, protocol: str = "lift",
             name: str | None = None, config: dict | None = None, progress: bool = True) -> dict:
    """Judge `agent` on `samples` through env.step, append records to out/records.jsonl, write the
    summary files and return the summary."""
    from tqdm import tqdm

    from mg_env.envs.grasp_env import MultiGraspEnv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = name or agent.name
    for hand in sorted({s.hand for s in samples}):
        agent.check_hand(hand)
    check_run_config(out, {"agent": name, "seed": seed, "protocol": protocol, **(config or {})})
    path = out / "records.jsonl"
    done = {r["id"] for r in read_records(path)}
    todo = [s for s in samples if s.id not in done]
    envs: dict[str, MultiGraspEnv] = {}
    try:
        for s in tqdm(todo, desc=f"evaluate {name}", disable=not progress, unit="grasp"):
            if s.hand not in envs:
                objects = sorted({t.object_id for t in samples if t.hand == s.hand})
                envs[s.hand] = MultiGraspEnv(hand=s.hand, objects=objects, protocol=protocol)
            env = envs[s.hand]
            k = sample_seed(seed, s.id)
            obs, _ = env.reset(seed=k, options={"object": s.object_id, "instruction": s.instruction})
            if agent.needs_ground_truth:
                obs["ground_truth"] = s.gt_vector
            agent.seed(k)
            t0, w0 = time.process_time(), time.perf_counter()
            grasp = agent.act(obs)
            t_cpu, t_wall = time.process_time() - t0, time.perf_counter() - w0
            if not isinstance(grasp, Grasp) or grasp.hand != s.hand:
                raise TypeError(f"agent {name!r} must return a Grasp for hand {s.hand!r}, got {grasp!r}")
            grasp, _ = grasp.validated()  # what the env judges (joints clipped); bad input raises here, clearly
            _, _, _, _, info = env.step(grasp)
            rec = score(s, grasp, info)
            rec.update(time_s=t_cpu, wall_s=t_wall, sim_wall_s=env.last_wall_time, seed=k)
            append_record(path, rec)
    finally:
        for env in envs.values():
            env.close()
    ids = {s.id for s in samples}
    records = [r for r in read_records(path) if r["id"] in ids]
    meta = {"seed": seed, "protocol": protocol, **(config or {}),
            "agent_stats": agent.stats(),  # of this invocation only (a resumed run counts its own part)
            "n_invalid_clipped": sum(bool(r["clipped_joints"]) for r in records)}
    summary = summarise(records, name, meta=meta)
    write_outputs(summary, out)
    return summary


def main(argv=None) -> int:
    a = parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    for h in a.hands:
        get_hand(h)  # unknown hand names: a clear ValueError before anything loads
    kwargs = parse_agent_args(a.agent_arg)
    agent = make_agent(a.agent, checkpoint=a.checkpoint, **kwargs)
    for h in a.hands:
        agent.check_hand(h)
    ds = load_dataset(a.dataset)
    samples = make_samples(ds, a.split, a.hands, a.objects)
    missing = [h for h in a.hands if not any(s.hand == h for s in samples)]
    if missing:
        raise ValueError(f"dataset {a.dataset} has no {a.split!r} samples for hand(s) {missing}")
    samples = subset(samples, a.limit, a.seed)
    config = {"dataset": str(Path(a.dataset).resolve()), "split": a.split, "hands": a.hands, "limit": a.limit,
              "objects": a.objects, "checkpoint": a.checkpoint, "agent_args": kwargs, "agent_name": a.agent}
    summary = evaluate(agent, samples, a.out, a.seed, a.protocol, a.name, config, progress=not a.no_progress)
    print((Path(a.out) / "table.md").read_text())
    print(f"{summary['n']} samples; files in {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
