"""`Refined(base, refiner)`: any agent's grasp, corrected by a trained refiner (agents/refiner/train.py).

    agent = Refined(make_agent("retrieval", dataset=D), load_refiner("agents/checkpoints/refiner_v3"))
    grasp = agent.act(obs)

From the evaluation command: `--agent refined --agent-arg base=retrieval --agent-arg
base_args='{"dataset": "D"}' --agent-arg refiner=FOLDER` (or `base_checkpoint=FOLDER` for a
trained base such as the cvae). The refiner applies the deterministic residual tanh(mean), so the
refined agent is as deterministic as its base. With `gate=FOLDER` (agents/refiner/gate.py) a proposal
is refined only when the gate's P(it holds as it is) is below `gate_threshold`.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from mg_env.grasp import Grasp

from ..base import Agent, default_checkpoint, make_agent, register_agent
from .features import REFINER_HANDS, apply_residual, refiner_features, residual_bounds
from .gate import HoldGate, load_gate, stored_threshold
from .policy import RefinerPolicy


def load_refiner(path: str | Path) -> RefinerPolicy:
    """The policy of a refiner checkpoint folder (policy.pt from agents.refiner.train)."""
    path = Path(path)
    if not (path / "policy.pt").exists():
        raise FileNotFoundError(f"refiner checkpoint {str(path)!r} has no policy.pt "
                                "(train one: python -m agents.refiner.train --out FOLDER)")
    policy = RefinerPolicy()
    policy.load_state_dict(torch.load(path / "policy.pt", weights_only=True))
    config = json.loads((path / "config.json").read_text()) if (path / "config.json").exists() else {}
    # the residual's scale per hand, as trained (checkpoints before per-hand bounds: features.RESIDUAL)
    policy.bounds = residual_bounds(config.get("bounds_overrides"))
    return policy.eval()


@register_agent("refined")
class Refined(Agent):
    """A base agent's proposal plus the refiner's bounded residual. Options (from the command line):
    base (agent name), base_args (its options, a dict), base_checkpoint (its folder), refiner
    (a refiner checkpoint folder), gate (a gate checkpoint folder: refine only the proposals it expects
    to fail), gate_threshold (refine where P(hold) < this, in [0, 1]; default: the threshold picked on
    val and stored with the gate, else 0.5)."""

    def __init__(self, base: Agent | str = "retrieval", refiner: RefinerPolicy | str | Path | None = None,
                 base_args: dict | None = None, base_checkpoint: str | None = None,
                 gate: HoldGate | str | Path | None = None, gate_threshold: float | None = None):
        if isinstance(base, str):
            base = make_agent(base, checkpoint=base_checkpoint, **(base_args or {}))
        if refiner is None:  # the documented default (agents/checkpoints/README.md)
            refiner = default_checkpoint("refined")
        self.base = base
        self.refiner = refiner if isinstance(refiner, RefinerPolicy) else load_refiner(refiner)
        if gate_threshold is None:
            stored = stored_threshold(gate) if isinstance(gate, (str, Path)) else None
            gate_threshold = 0.5 if stored is None else stored
        if not 0.0 <= float(gate_threshold) <= 1.0:
            raise ValueError(f"refined agent: gate_threshold must be in [0, 1], got {gate_threshold}")
        self.gate = gate if gate is None or isinstance(gate, HoldGate) else load_gate(gate)
        self.gate_threshold = float(gate_threshold)
        self.n_refined = 0
        self.hands = tuple(h for h in REFINER_HANDS if base.supports(h))
        self.name = f"{base.name}+refiner"
        self.t_refine = 0.0
        self.seed(0)

    def seed(self, seed: int) -> None:
        super().seed(seed)
        self.base.seed(seed)

    def act(self, obs: dict) -> Grasp:
        return self.act_batch([obs])[0]

    def act_batch(self, observations: list[dict]) -> list[Grasp]:
        proposals = self.base.act_batch(observations)
        t = time.process_time()
        feats = [refiner_features(o, g) for o, g in zip(observations, proposals)]
        points = torch.as_tensor(np.stack([f["points"] for f in feats]))
        state = torch.as_tensor(np.stack([f["state"] for f in feats]))
        residual = self.refiner.residual(points, state).numpy()
        refine = np.ones(len(proposals), bool)
        if self.gate is not None:
            refine = self.gate.p_hold(points, state).numpy() < self.gate_threshold
        self.n_refined += int(refine.sum())
        out = [apply_residual(g, r, self.refiner.bounds[g.hand]) if k else g
               for g, r, k in zip(proposals, residual, refine)]
        self.t_refine += time.process_time() - t
        return out

    def stats(self) -> dict:
        return {**self.base.stats(), "refine_cpu_s": self.t_refine, "refined": self.n_refined}
