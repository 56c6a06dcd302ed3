"""Demo: a few hand-written grasps per hand on the primitive objects, judged by SAPIEN physics.

    python examples/demo.py [--out outputs/demo]

Prints a table (hand, object, grasp, success, worst drift under the loads, contacts), saves one PNG per hand
(three shaded views of the hand at its reference grasp on the object mesh, contacts marked by
finger) and two GIFs of recorded trials: the Allegro reference grasp held, and the same wrist
pose with the hand open, where the load pulls the object away.
"""
from __future__ import annotations

from pathlib import Path

import gymnasium as gym

import mg_env
from mg_env.cli import Parser, make_folder, run
from mg_env.reference_grasps import SPOILERS, good_grasps, open_hand, panda_top_down
from mg_env.vis.animation import save_trial_gif
from mg_env.vis.plots import save_grasp_png


def trials():
    """(hand, object, label, grasp): each reference grasp, its spoiled versions, Panda on all primitives."""
    for hand, (obj, g) in good_grasps().items():
        yield hand, obj, "reference", g
        for label, spoil in SPOILERS.items():
            yield hand, obj, label, spoil(g)
    for obj, width in [("cube_6cm", 0.06), ("sphere_6cm", 0.06), ("cylinder_6x12cm", 0.06)]:
        yield "panda", obj, "top-down", panda_top_down(width)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("outputs/demo"), help="folder of the PNGs and GIFs")
    args = ap.parse_args(argv)
    make_folder(args.out)

    envs, rows = {}, []
    for hand, obj, label, grasp in trials():
        env = envs.setdefault((hand, obj), gym.make(mg_env.env_id(hand, obj)))
        obs, _ = env.reset(seed=0)
        _, reward, _, _, info = env.step(grasp)
        rows.append((hand, obj, label, "yes" if reward else "no", f"{info['drift'] * 100:6.1f}" if info["loads_tested"] else "-",
                     f"{info['max_penetration'] * 100:5.2f}", str(info["n_contacts"]),
                     ",".join(info["fingers_in_contact"]) or "-", info["failure"] or "-"))
    header = ("hand", "object", "grasp", "success", "drift (cm)", "pen (cm)", "contacts", "fingers", "why not")
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths))  # noqa: E731
    print(line(header))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print(line(r))

    for hand, (obj, g) in good_grasps().items():
        env = envs[(hand, obj)]
        obs, _ = env.reset(seed=0)
        path = save_grasp_png(mg_env.get_hand(hand), g, obs["points"], args.out / f"{hand}.png",
                              title=f"{mg_env.get_hand(hand).title} on {obj}", asset=env.unwrapped.asset)
        print(f"saved {path}")

    obj, g = good_grasps()["allegro"]
    env = gym.make(mg_env.env_id("allegro", obj), record=True)
    for label, grasp in (("held", g), ("open_hand", open_hand(g))):
        env.reset(seed=0)
        _, reward, _, _, info = env.step(grasp)
        u = env.unwrapped
        path = save_trial_gif(u.spec_hand, u.asset, u.last_trajectory, args.out / f"allegro_trial_{label}.gif",
                              result="success" if reward else f"failed: {info['failure']}")
        print(f"saved {path} ({len(u.last_trajectory)} recorded frames)")
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
