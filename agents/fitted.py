"""`fitted`: any agent's proposals fitted on the observed cloud, then ranked (GraspTTA-style test-time
adaptation; with the cvae as base this is the paper's GraspTTA row).

    agent = make_agent("fitted", base="retrieval", base_args={"dataset": "multigraspset_v1"}, n_candidates=8)

The base proposes `n_candidates` grasps where it can (`candidates`): an agent with a `propose(obs, n)`
method is asked for n (the cvae and the diffusion agent decode n samples); retrieval transfers its n
nearest distinct training grasps; any other agent gives its one `act`. Each proposal is fitted on the observation's
`points` / `normals` (agents.fitting.fit_grasps: the cloud only, never the mesh or the physics; a fit
that raises a proposal's cloud penetration is discarded). `rank="before"` (default): the proposal of lowest
`fit_cost` on the cloud is fitted and returned; `rank="after"`: every proposal is fitted and the fitted
grasp of lowest `fit_cost` is returned (the base's order breaks ties).

A base that predicts where its fingers touch (a graspllm checkpoint trained with contact tokens: its
`contact_regions(obs)` after `act`) gives the fit its targets: each finger it predicts to touch is pulled onto
the cloud points of its predicted point token, the fingers it predicts to touch nothing are not pulled
(`contacts=False`: the plain fit, every finger within reach pulled onto the nearest cloud point).
"""
from __future__ import annotations

import time

import numpy as np

from mg_env.grasp import Grasp

from .base import Agent, make_agent, register_agent
from .fitting import best_fit, fit_grasps

# "before": rank the proposals by fit_cost, fit the best one; "after": fit them all, rank the fitted ones. On
# v1's test split (retrieval base, docs/agents.md) "after" held 0.63, "before" 0.68: the fit brings every
# candidate onto the cloud, so their fit_cost no longer tells them apart; "before" also costs one fit, not N.
RANKS = ("before", "after")
N_CANDIDATES = 8  # proposals per grasp: retrieval's 8 nearest transfers span a few train objects and instructions
#                   (ranking 8 without a fit: 0.62 -> 0.77 held on v1's test split); ranking them costs ~0.1 s


def candidates(base: Agent, obs: dict, n: int) -> list[Grasp]:
    """Up to n proposals of `base` for `obs`, its preferred first (module docstring)."""
    from .retrieval import RetrievalAgent

    if hasattr(base, "propose"):  # the cvae and the diffusion agent (agents.common.DecodedSamples)
        return list(base.propose(obs, n))
    if isinstance(base, RetrievalAgent):
        return [base.transfer(i, obs) for i in base.neighbours(obs, n)]
    return [base.act(obs)]


def wrapped_base(wrapper: str, base: Agent | str, base_args: dict | None, base_checkpoint: str | None,
                 n_candidates: int) -> tuple[Agent, int]:
    """The base agent of a wrapper over its candidates (`fitted`, `ranked`), built from its name where given one,
    and n_candidates checked; errors name the wrapper and the option."""
    if isinstance(n_candidates, bool) or not isinstance(n_candidates, (int, np.integer)) or n_candidates < 1:
        raise ValueError(f"{wrapper} agent: n_candidates must be an integer >= 1, got {n_candidates!r}")
    if base_args is not None and not isinstance(base_args, dict):
        raise ValueError(f"{wrapper} agent: base_args must be a dict of the base's options, got {base_args!r}")
    if isinstance(base, str):
        base = make_agent(base, checkpoint=base_checkpoint, **(base_args or {}))
    return base, int(n_candidates)


def contact_targets(base: Agent, obs: dict, proposals: list[Grasp]) -> list[dict[str, np.ndarray]] | None:
    """The base's predicted contact regions of its one proposal ({finger: (k, 3) cloud points}, the targets
    `fit_grasps` takes), or None where it predicts no contacts (they describe its last `act` only)."""
    if len(proposals) != 1 or not hasattr(base, "contact_regions") or not getattr(base, "last_contacts", None):
        return None
    return [base.contact_regions(obs)]


@register_agent("fitted")
class Fitted(Agent):
    """A base agent's proposals ranked and fitted on the observed cloud. Options: base (agent name),
    base_args (its options, a dict), base_checkpoint (its folder), n_candidates (8, >= 1: proposals
    per grasp, where the base can give several), rank ("before": rank the proposals, fit the best;
    "after": fit every proposal, rank the fitted ones; see RANKS), contacts (True: a base that predicts its
    fingers' contacts gives the fit their regions as targets; False: the plain fit)."""

    def __init__(self, base: Agent | str = "retrieval", base_args: dict | None = None,
                 base_checkpoint: str | None = None, n_candidates: int = N_CANDIDATES, rank: str = "before",
                 contacts: bool = True):
        if rank not in RANKS:
            raise ValueError(f"fitted agent: rank must be one of {list(RANKS)}, got {rank!r}")
        if not isinstance(contacts, bool):
            raise ValueError(f"fitted agent: contacts must be true or false, got {contacts!r}")
        self.rank, self.contacts = rank, contacts
        self.base, self.n_candidates = wrapped_base("fitted", base, base_args, base_checkpoint, n_candidates)
        self.hands = self.base.hands
        self.name = f"{self.base.name}+fit"
        self.counts = {"grasps": 0, "candidates": 0, "fitted": 0, "kept_proposal": 0, "contact_targeted": 0}
        self.t_fit = 0.0
        self.seed(0)

    def seed(self, seed: int) -> None:
        super().seed(seed)
        self.base.seed(seed)

    def supports(self, hand: str) -> bool:
        return self.base.supports(hand)

    def act(self, obs: dict) -> Grasp:
        pts, nrm = np.asarray(obs["points"]), np.asarray(obs["normals"])
        proposals = candidates(self.base, obs, self.n_candidates)
        targets = contact_targets(self.base, obs, proposals) if self.contacts else None
        t0 = time.process_time()
        props = [best_fit(proposals, pts)] if self.rank == "before" else proposals
        fitted = fit_grasps(props, pts, nrm, targets)
        best = best_fit(fitted, pts)
        self.t_fit += time.process_time() - t0
        self.counts["grasps"] += 1
        self.counts["candidates"] += len(proposals)
        self.counts["fitted"] += len(props)
        self.counts["kept_proposal"] += sum(f is p for f, p in zip(fitted, props))  # fits the never-worse rule refused
        self.counts["contact_targeted"] += bool(targets and targets[0])  # at least one finger pulled onto its region
        return best

    def stats(self) -> dict:
        n = max(1, self.counts["grasps"])
        return {**self.counts, "rank_fit_cpu_s_per_grasp": self.t_fit / n, **{f"base_{k}": v for k, v in self.base.stats().items()}}

