"""The refiner's gate: the probability that a proposal holds as it is, so that only the proposals it
expects to fail are refined (`Refined(..., gate=FOLDER, gate_threshold=t)`).

Why: on v1 the refiner trained by PPO raises success on its train objects but lowers it on unseen
ones, mostly by moving proposals that already held (docs/refiner.md). A gate keeps those as they are.

Supervised on physics verdicts: the records of `agents.evaluate` runs of the base agent on TRAIN
objects (each record: object, hand, the proposed grasp and env.step's success). It sees what the
refiner sees (features.refiner_features of the proposal on the object's observed cloud).

    python -m agents.refiner.gate --runs outputs/v1/train_retrieval_loo --out outputs/gate_v1 \
        --select outputs/v1/val_retrieval outputs/v1/val_retrieval_refiner_v1

`--select BASE REFINED`: two evaluation runs on the same VAL samples, of the base and of the ungated
refined agent; the gated agent's verdict on a sample is REFINED's where the gate refines, BASE's where it
keeps the proposal (both agents are deterministic, so that is what a gated run would see), and the
threshold with the highest val success is stored in the gate's config (`gate_threshold`).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mg_env.cache import atomic_write_json
from mg_env.cli import UsageError, arg, float_in, int_at_least, make_folder, parser_from_dataclass, positive_float, run
from mg_env.grasp import Grasp
from mg_env.objects import load_asset

from .features import refiner_features
from .policy import WIDTH, ProposalNet


@dataclass
class GateArgs:
    runs: tuple[str, ...] = arg((), "agents.evaluate folders of the base agent on train objects", required=True)
    out: str = arg("outputs/gate", "checkpoint folder (gate.pt, config.json)")
    holdout: float = arg(0.2, "share of the train OBJECTS held out to pick the epoch (never the val/test split); "
                              "0: the fit loss picks it", type=float_in(0.0, 1.0, open_hi=True))
    epochs: int = arg(300, "full-batch epochs; the held-out loss picks the best one (a few hundred samples overfit "
                           "fast)", type=int_at_least(1))
    lr: float = arg(1e-3, "Adam, the refiner's rate", type=positive_float)
    weight_decay: float = arg(1e-4, "mild: the features are O(1)", type=float_in(0.0))
    seed: int = arg(0, "torch and the held-out objects", type=int_at_least(0))


class HoldGate(nn.Module):
    def __init__(self):
        super().__init__()
        self.features = ProposalNet()
        self.logit = nn.Linear(WIDTH, 1)

    def forward(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Logit of P(the proposal holds as it is)."""
        return self.logit(self.features(points, state)).squeeze(1)

    @torch.no_grad()
    def p_hold(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self(points, state))


def observed(object_id: str) -> dict:
    """The cloud the env observes for an object (its seed-0 sample, as env.reset gives)."""
    pc = load_asset(object_id).point_cloud()
    return {"points": pc.points, "scale": np.array([pc.scale], np.float32)}


def record_features(records: list[dict]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[str]]:
    """(points, state, held, object ids) of evaluation records (their proposed grasps and verdicts)."""
    feats, held, objs = [], [], []
    clouds: dict[str, dict] = {}
    for r in records:
        if r["object"] not in clouds:  # once per object (setdefault would build it for every record)
            clouds[r["object"]] = observed(r["object"])
        obs = clouds[r["object"]]
        feats.append(refiner_features(obs, Grasp.from_vector(r["hand"], r["grasp"])))
        held.append(float(r["success"]))
        objs.append(r["object"])
    return (torch.as_tensor(np.stack([f["points"] for f in feats])), torch.as_tensor(np.stack([f["state"] for f in feats])),
            torch.tensor(held), objs)


def auc(p: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve (rank form); nan with one class only."""
    pos, neg = p[y > 0.5], p[y <= 0.5]
    if not len(pos) or not len(neg):
        return float("nan")
    return float((pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean())


def train_gate(args: GateArgs) -> dict:
    from ..evaluate import read_records

    torch.manual_seed(args.seed)
    records = [r for run in args.runs for r in read_records(Path(run) / "records.jsonl")]
    if not records:
        raise ValueError(f"gate: no records in {list(args.runs)} (agents.evaluate run folders)")
    t0 = time.process_time()
    points, state, held, objs = record_features(records)
    rng = np.random.default_rng(args.seed)
    names = sorted(set(objs))
    n_out = int(round(args.holdout * len(names)))
    out_objs = set(rng.choice(names, n_out, replace=False).tolist()) if n_out else set()
    ho = torch.tensor([o in out_objs for o in objs])
    pick = ho if ho.any() else ~ho  # no held-out objects: the fit loss picks the epoch
    gate = HoldGate()
    opt = torch.optim.Adam(gate.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    bce = nn.BCEWithLogitsLoss()
    best = (float("inf"), None, 0)
    for epoch in range(args.epochs):
        gate.train()
        loss = bce(gate(points[~ho], state[~ho]), held[~ho])
        opt.zero_grad()
        loss.backward()
        opt.step()
        gate.eval()
        with torch.no_grad():
            h = bce(gate(points[pick], state[pick]), held[pick]).item()
        if h < best[0]:
            best = (h, {k: v.clone() for k, v in gate.state_dict().items()}, epoch + 1)
    gate.load_state_dict(best[1])
    p = gate.p_hold(points, state).numpy()
    y = held.numpy()
    summary = {**asdict(args), "runs": list(args.runs), "samples": len(records), "objects": len(names),
               "holdout_objects": len(out_objs), "held_rate": float(y.mean()), "best_epoch": best[2],
               "selection_bce": best[0], "holdout_auc": auc(p[ho.numpy()], y[ho.numpy()]),
               "fit_auc": auc(p[~ho.numpy()], y[~ho.numpy()]), "cpu_s": time.process_time() - t0}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(gate.state_dict(), out / "gate.pt")
    atomic_write_json(out / "config.json", summary)
    return summary


THRESHOLDS = np.round(np.arange(0.05, 1.0, 0.05), 2)  # the grid --select scans


def select_threshold(gate: HoldGate, base_run: str, refined_run: str) -> dict:
    """Val success of the gated agent for each threshold (module docstring), and the best threshold."""
    from ..evaluate import read_records

    base = {r["id"]: r for r in read_records(Path(base_run) / "records.jsonl")}
    refined = {r["id"]: r for r in read_records(Path(refined_run) / "records.jsonl")}
    ids = sorted(set(base) & set(refined))
    if not ids:
        raise ValueError(f"gate: runs {base_run} and {refined_run} share no samples")
    points, state, held, _ = record_features([base[i] for i in ids])
    p = gate.p_hold(points, state).numpy()
    b = np.array([base[i]["success"] for i in ids], float)
    r = np.array([refined[i]["success"] for i in ids], float)
    curve = {float(t): float(np.where(p < t, r, b).mean()) for t in THRESHOLDS}
    best = max(curve, key=lambda t: (curve[t], -abs(t - 0.5)))  # ties: the threshold nearest 0.5
    return {"samples": len(ids), "base_success": float(b.mean()), "refined_success": float(r.mean()),
            "oracle_success": float(np.maximum(b, r).mean()), "auc": auc(p, b), "success_by_threshold": curve,
            "gate_threshold": best, "gated_success": curve[best]}


def load_gate(path: str | Path) -> HoldGate:
    path = Path(path)
    if not (path / "gate.pt").exists():
        raise FileNotFoundError(f"gate checkpoint {str(path)!r} has no gate.pt (train one: python -m agents.refiner.gate)")
    gate = HoldGate()
    gate.load_state_dict(torch.load(path / "gate.pt", weights_only=True))
    return gate.eval()


def stored_threshold(path: str | Path) -> float | None:
    """The threshold --select picked on val for the gate at `path`, if any."""
    cfg = Path(path) / "config.json"
    return json.loads(cfg.read_text()).get("gate_threshold") if cfg.exists() else None


def check_runs(flag: str, runs: list[str]) -> None:
    for run in runs:
        if not (Path(run) / "records.jsonl").is_file():
            raise UsageError(f"{flag}: {run} has no records.jsonl (not an agents.evaluate output folder)")


def main(argv: list[str] | None = None) -> int:
    ap = parser_from_dataclass(GateArgs, description=__doc__)
    ap.add_argument("--select", nargs=2, metavar=("BASE_RUN", "REFINED_RUN"), help="val runs to pick the threshold on")
    a = vars(ap.parse_args(argv))
    select = a.pop("select")
    check_runs("--runs", a["runs"])
    check_runs("--select", select or [])
    make_folder(a["out"])
    summary = train_gate(GateArgs(**{**a, "runs": tuple(a["runs"])}))
    if select:
        summary["selection"] = select_threshold(load_gate(a["out"]), *select)
        summary["gate_threshold"] = summary["selection"]["gate_threshold"]
        atomic_write_json(Path(a["out"]) / "config.json", summary)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main))
