"""Benchmark: do PhysX and MuJoCo agree on the same grasps? Both directions, per hand, per MuJoCo step.

    python bench/agreement.py [--grasps 40] [--rates 240 480 960] [--out bench/results/mujoco_agreement.json]

The reference grasp of each hand, perturbed (wrist 3 mm and 0.04 rad, joints 0.08 rad, gripper
3 mm, seeded), judged by the default trial in PhysX (`GraspScene`) and in MuJoCo (`MujocoScene`) at
several engine rates. Reported: how many each accepts, agreement, and the two kinds of
disagreement (accepted by PhysX only / by MuJoCo only), with the CPU time per MuJoCo trial.
The dataset build's `--cross-check` sees only PhysX-accepted grasps; this sees both kinds.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mg_env import Grasp
from mg_env.cli import Parser, int_at_least, positive_float, run
from mg_env.engines.mujoco import MujocoConfig, MujocoScene
from mg_env.engines.physx import GraspScene
from mg_env.hands import HANDS
from mg_env.objects import load_asset
from mg_env.physics import PhysicsConfig
from mg_env.protocols import run_trial
from mg_env.reference_grasps import good_grasps


def perturbed(g: Grasp, n: int, rng: np.random.Generator) -> list[Grasp]:
    spec = HANDS[g.hand]
    lo, hi = spec.joint_limits[:, 0], spec.joint_limits[:, 1]
    sigma_q = 0.003 if g.hand == "panda" else 0.08
    out = []
    for _ in range(n):
        R = Rotation.from_rotvec(rng.normal(0, 0.04, 3)) * Rotation.from_rotvec(g.rotation)
        q = np.clip(g.joints + rng.normal(0, sigma_q, len(g.joints)), lo, hi)
        out.append(Grasp(g.hand, g.position + rng.normal(0, 0.003, 3), R.as_rotvec(), q))
    return out


def verdicts(scene, grasps: list[Grasp]) -> tuple[np.ndarray, float]:
    ok, t = [], time.process_time()
    for g in grasps:
        scene.reset()
        ok.append(bool(run_trial(scene, g)["success"]))
    return np.array(ok), (time.process_time() - t) / len(grasps)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--grasps", type=int_at_least(1), default=40, help="perturbed grasps per hand")
    ap.add_argument("--rates", type=positive_float, nargs="+", default=[240.0, 480.0, 960.0],
                    help="MuJoCo sim_hz values")
    ap.add_argument("--out", type=Path, default=Path("bench/results/mujoco_agreement.json"), help="figures file (JSON)")
    ap.add_argument("--mujoco", type=json.loads, default={}, help='MujocoConfig overrides, JSON: \'{"cone": "pyramidal"}\'')
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    results = {"physics": PhysicsConfig().to_dict(), "mujoco": MujocoConfig.make(args.mujoco).to_dict(), "hands": {}}
    for hand, (obj, g) in good_grasps().items():
        spec, asset = HANDS[hand], load_asset(obj)
        grasps = perturbed(g, args.grasps, rng)
        px = GraspScene(spec, PhysicsConfig())
        px.set_object(asset)
        ref, px_cpu = verdicts(px, grasps)
        px.close()
        row = {"object": obj, "grasps": len(grasps), "physx_accepts": int(ref.sum()), "physx_cpu_ms": px_cpu * 1000,
               "mujoco": {}}
        for hz in args.rates:
            mj = MujocoScene(spec, config={**args.mujoco, "sim_hz": hz})
            mj.set_object(asset)
            got, cpu = verdicts(mj, grasps)
            mj.close()
            row["mujoco"][f"{hz:g}"] = {"accepts": int(got.sum()), "agreement": float(np.mean(got == ref)),
                                        "physx_only": int(np.sum(ref & ~got)), "mujoco_only": int(np.sum(got & ~ref)),
                                        "cpu_ms": cpu * 1000}
        results["hands"][hand] = row
        print(hand, json.dumps(row), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
