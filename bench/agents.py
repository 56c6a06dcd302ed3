"""Time per grasp of each agent (CPU time of this process inside agent.act; no physics).

    python bench/agents.py [--dataset tests/fixtures/synth_dataset] [--cvae-checkpoint DIR] [--repeats 5]

Observations are the env's own (the object's cached 8192-point cloud) for mug_000 and each hand.
Retrieval indexes --dataset's train split ("all" for the fixture, which has no splits);
synthesis runs its default budget (one optimiser batch per object-hand pair, then cached: its
first call is the figure to quote, the later ones only draw from the cache). Writes
bench/results/agents.json.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mg_env.cli import Parser, int_at_least, run  # noqa: E402 - after the checkout is on the path


def obs_for(hand: str, object_id: str = "mug_000") -> dict:
    from mg_env.hands import HANDS
    from mg_env.objects import load_asset

    pc = load_asset(object_id).point_cloud()
    return {"points": pc.points, "normals": pc.normals, "scale": np.array([pc.scale], np.float32),
            "hand": list(HANDS).index(hand), "object": object_id, "instruction": "Grasp the mug by its handle."}


def main(argv: list[str] | None = None) -> int:
    import torch

    from agents.base import make_agent

    p = Parser(description=__doc__)
    p.add_argument("--dataset", default=str(ROOT / "tests" / "fixtures" / "synth_dataset"), help="retrieval's data")
    p.add_argument("--split", default="all", help="the split retrieval indexes")
    p.add_argument("--cvae-checkpoint", default=None, help="also time this cvae checkpoint")
    p.add_argument("--repeats", type=int_at_least(1), default=5, help="acts per agent and hand")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    agents = {"random": {}, "far": {}, "retrieval": {"dataset": a.dataset, "split": a.split}, "synthesis": {}}
    results = {}
    for name, kw in [*agents.items(), *([("cvae", None)] if a.cvae_checkpoint else [])]:
        agent = make_agent("cvae", checkpoint=a.cvae_checkpoint) if kw is None else make_agent(name, **kw)
        for hand in ("allegro", "shadow", "panda"):
            obs = obs_for(hand)
            times = []
            for k in range(a.repeats):
                agent.seed(k)
                t = time.process_time()
                agent.act(obs)
                times.append(time.process_time() - t)
            results[f"{name}/{hand}"] = {"first_s": times[0], "median_s": float(np.median(times)),
                                         "repeats": a.repeats, **({"stats": agent.stats()} if agent.stats() else {})}
            print(f"{name:10s} {hand:8s} first {times[0] * 1000:9.1f} ms   median {np.median(times) * 1000:9.1f} ms",
                  flush=True)
    out = ROOT / "bench" / "results" / "agents.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": "python bench/agents.py " + " ".join(argv or sys.argv[1:]),
                               "cpu": "process_time, torch 1 thread", "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
