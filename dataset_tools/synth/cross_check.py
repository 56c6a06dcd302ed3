"""A second verdict per grasp from another physics engine, and how often the two judges agree.

A grasp that holds in PhysX and drops in MuJoCo depends on one contact model's details: it is
fragile and will not transfer. The build (`--cross-check mujoco`) re-judges every kept grasp with
the same trial (`mg_env.protocols`, default protocol, same parameters) in `engine="mujoco"` and stores
the verdict in the columns `cross_check` (the engine), `cross_check_success` and
`cross_check_failure`; the card reports the agreement per hand, and
`load_dataset(..., require_agreement=True)` keeps the grasps both judges accept.

Only kept grasps are re-judged (the dataset holds no rejected ones), so the agreement here is the
share of PhysX-accepted grasps that MuJoCo accepts too. `bench/agreement.py` measures both
directions on perturbed reference grasps.
"""
from __future__ import annotations

from pathlib import Path

from mg_env.cli import Parser, about, make_folder, run
from mg_env.envs.grasp_env import MultiGraspEnv
from mg_env.grasp import Grasp
from mg_env.protocols import failure_kind

CROSS_CHECK_ENGINES = ("mujoco",)
COLUMNS = ("cross_check", "cross_check_success", "cross_check_failure")


class CrossChecker:
    """One env of the second engine for one (hand, object): `verdict(grasp)` -> the three columns."""

    def __init__(self, hand: str, object_id: str, engine: str = "mujoco"):
        if engine not in CROSS_CHECK_ENGINES:
            raise ValueError(f"cross-check engine {engine!r} is not one of {CROSS_CHECK_ENGINES}")
        self.engine, self.object_id = engine, object_id
        self.env = MultiGraspEnv(hand=hand, objects=[object_id], engine=engine, metrics=None)

    def verdict(self, grasp: Grasp) -> dict:
        # a reset before every trial: the verdict depends on the grasp only, not on the trials before
        self.env.reset(seed=0, options={"object": self.object_id})
        _, reward, _, _, info = self.env.step(grasp)
        return {"cross_check": self.engine, "cross_check_success": bool(reward > 0),
                "cross_check_failure": str(info["failure"])}

    def close(self) -> None:
        self.env.close()


def cross_check_rows(rows: list[dict], engine: str = "mujoco") -> list[dict]:
    """Add the cross-check columns to dataset rows in place (rows of any hands and objects)."""
    checkers: dict[tuple[str, str], CrossChecker] = {}
    try:
        for r in rows:
            key = (r["hand"], r["object_id"])
            if key not in checkers:
                checkers[key] = CrossChecker(*key, engine=engine)
            r.update(checkers[key].verdict(Grasp.from_vector(r["hand"], r["grasp"])))
    finally:
        for c in checkers.values():
            c.close()
    return rows


def agreement(rows: list[dict]) -> dict:
    """Per hand: grasps cross-checked, how many the second engine accepts too, and that share."""
    out: dict[str, dict] = {}
    for r in rows:
        if r.get("cross_check") is None:
            continue
        d = out.setdefault(r["hand"], {"engine": r["cross_check"], "checked": 0, "agree": 0, "failures": {}})
        d["checked"] += 1
        if r["cross_check_success"]:
            d["agree"] += 1
        else:
            why = failure_kind(r["cross_check_failure"])
            d["failures"][why] = d["failures"].get(why, 0) + 1
    for d in out.values():
        d["agreement"] = d["agree"] / d["checked"] if d["checked"] else 0.0
    return out


def card_lines(per_hand: dict) -> list[str]:
    """The dataset card's cross-check section (empty when the build did not cross-check)."""
    if not per_hand:
        return []
    engine = next(iter(per_hand.values()))["engine"]
    lines = [f"## Second judge: {engine}", "",
             f"Every kept grasp (accepted by PhysX) re-judged by the same trial in {engine} "
             "(`--cross-check`); `load_dataset(..., require_agreement=True)` keeps the grasps both accept.", "",
             f"| Hand | Checked | {engine} accepts too | Agreement | {engine}'s reasons to reject |", "|---|---|---|---|---|"]
    for h, d in per_hand.items():
        why = ", ".join(f"{k} ({n})" for k, n in sorted(d["failures"].items(), key=lambda kv: -kv[1])) or "-"
        lines.append(f"| {h} | {d['checked']} | {d['agree']} | {d['agreement']:.2f} | {why} |")
    return lines + [""]


def main(argv: list[str] | None = None) -> int:
    """Re-judge a finished dataset's grasps in the second engine and print the agreement per hand
    (the same verdicts a `--cross-check` build stores: same grasps, a fresh state per trial)."""
    import json

    from tqdm import tqdm

    from mg_env.datasets import load_dataset

    ap = Parser(description=main.__doc__.split("\n")[0])
    ap.add_argument("dataset", help="a finished dataset folder")
    ap.add_argument("--engine", choices=CROSS_CHECK_ENGINES, default="mujoco", help="the second judge")
    ap.add_argument("--out", default=None, help="write the per-grasp verdicts and the agreement here (JSON)")
    a = ap.parse_args(argv)
    with about("dataset"):
        ds = load_dataset(a.dataset)
    if a.out:
        make_folder(Path(a.out).parent)
    rows = [{"grasp_id": g.grasp_id, "hand": g.hand, "object_id": g.object_id, "grasp": g.vector.tolist()}
            for g in ds.grasps]
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["hand"], r["object_id"]), []).append(r)
    for group in tqdm(list(groups.values()), desc=f"{a.engine} verdicts (hand, object)"):
        cross_check_rows(group, a.engine)
    from mg_env.engines.mujoco import MujocoConfig

    result = {"dataset": str(a.dataset), "engine": a.engine, "engine_config": MujocoConfig().to_dict(),
              "per_hand": agreement(rows),
              "grasps": [{k: r[k] for k in ("grasp_id", *COLUMNS)} for r in rows]}
    if a.out:
        from mg_env.cache import atomic_write_json

        atomic_write_json(a.out, result)
    print(json.dumps(result["per_hand"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
