"""Open-palm carries under each protocol: how many does each one (wrongly) credit?

    python bench/carries.py          # writes bench/results/carries.json

For each hand, an OPEN hand with its palm facing up is placed under `cube_4cm` and `sphere_6cm`,
0.5, 1 and 2 cm below touching (touching: found by lowering the hand until the PhysX probe reports
<= 1 mm of penetration), at a 3 x 3 grid of wrist offsets (+-1.5 cm): 54 placements per hand.
None of these is a grasp: a rising palm would only carry the object. The default test must reject
all of them. `--old PATH` also runs them through the env of another checkout (e.g. a worktree of
an older commit) to compare.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from mg_env.cli import Parser, run
from mg_env.envs.grasp_env import MultiGraspEnv
from mg_env.protocols import PROTOCOLS
from mg_env.reference_grasps import carry_grasps

OBJECTS = ("cube_4cm", "sphere_6cm")


OLD_SNIPPET = """
import json, sys
import numpy as np
from mg_env.envs.grasp_env import MultiGraspEnv
data = json.load(open(sys.argv[1]))
out = {}
for hand, objs in data.items():
    wins = []
    for obj, vectors in objs.items():
        env = MultiGraspEnv(hand=hand, objects=[obj], metrics=None, protocol="lift")
        env.reset(seed=0)
        wins += [bool(env.step(np.array(v, dtype=np.float32))[4]["success"]) for v in vectors]
    out[hand] = {"credited": int(sum(wins)), "of": len(wins)}
print(json.dumps(out))
"""


def run_old(checkout: str, grasps: dict) -> dict:
    """The same carries through the "lift" env of another checkout (its own mg_env on PYTHONPATH)."""
    import os
    import subprocess
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(grasps, f)
    env = {**os.environ, "PYTHONPATH": str(Path(checkout).resolve())}
    res = subprocess.run([sys.executable, "-c", OLD_SNIPPET, f.name], env=env, capture_output=True, text=True,
                         check=True, cwd=checkout)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--old", default=None, help="another checkout whose legacy 'lift' env judges the same carries")
    args = ap.parse_args(argv)
    out, vectors = {}, {}
    for hand in ("allegro", "shadow", "panda"):
        for obj in OBJECTS:
            grasps = carry_grasps(hand, obj)
            vectors.setdefault(hand, {})[obj] = [g.to_vector().tolist() for g in grasps]
            for protocol in PROTOCOLS:
                env = MultiGraspEnv(hand=hand, objects=[obj], metrics=None, protocol=protocol)
                env.reset(seed=0)
                wins = [bool(env.step(g)[4]["success"]) for g in grasps]
                out.setdefault(hand, {}).setdefault(protocol, []).extend(wins)
        print(hand, {p: f"{sum(v)}/{len(v)} credited" for p, v in out[hand].items()}, file=sys.stderr)
    res = {h: {p: {"credited": int(sum(v)), "of": len(v)} for p, v in d.items()} for h, d in out.items()}
    if args.old:
        old = run_old(args.old, vectors)
        for h in res:
            res[h]["old_lift"] = old[h]
        res["old_checkout"] = subprocess_describe(args.old)
    path = Path(__file__).parent / "results" / "carries.json"
    path.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res, indent=1))
    return 0


def subprocess_describe(checkout: str) -> str:
    import subprocess

    try:
        return subprocess.run(["git", "-C", checkout, "log", "-1", "--format=%h %s"], capture_output=True,
                              text=True).stdout.strip()
    except OSError:
        return checkout


if __name__ == "__main__":
    raise SystemExit(run(main))
