"""Retrieval index: first construction (embed every train instruction, load every train object's cloud)
and a construction from the on-disk cache, each in a fresh process (run by hand):

    python bench/retrieval_index.py [--dataset multigraspset_v1]

Writes bench/results/retrieval_index.json (wall and CPU seconds, the machine). Targets: the first
<= 3 min, the second <= 5 s on a 2-core machine.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from mg_env.cli import machine, run

OUT = Path(__file__).parent / "results" / "retrieval_index.json"
CODE = ("import time, warnings; warnings.simplefilter('ignore'); t, c = time.perf_counter(), time.process_time(); "
        "from agents.base import make_agent; a = make_agent('retrieval', dataset={d!r}); "
        "print(time.perf_counter() - t, time.process_time() - c, len(a.index['id']))")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/retrieval_index.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="multigraspset_v1", help="dataset name or folder")
    a = ap.parse_args(argv)
    runs = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "MG_ENV_CACHE": cache}
        for name in ("first", "cached"):
            out = subprocess.run([sys.executable, "-c", CODE.format(d=a.dataset)], env=env, capture_output=True,
                                 text=True, check=True).stdout.split()
            runs[name] = {"wall_s": round(float(out[0]), 2), "cpu_s": round(float(out[1]), 2), "rows": int(out[2])}
            print(name, runs[name], flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"dataset": a.dataset, "machine": machine(), "runs": runs,
                               "command": f"python bench/retrieval_index.py --dataset {a.dataset}"}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
