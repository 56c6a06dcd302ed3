"""`ranked`: a base agent's candidates ranked by a learned hold classifier on the observed cloud.

    agent = make_agent("ranked", base="retrieval", base_args={"dataset": "multigraspset_v2"})

Retrieval's nearest transfer often fails where one of its next few would hold: on v2's val split (below,
`agents.train_ranker`) one of the 8 nearest transfers holds far more often than the first. The `fitted`
wrapper ranks them by a hand-made cost (finger gaps + penetration); this ranks them by a classifier of
"does this grasp hold", trained on the physics verdicts (`env.step`) of retrieval's transfers on the
TRAIN objects (each from other train objects, `leave_out_query`), and chosen on val. It reads the
observation only (the cloud and its normals), never the mesh or the physics.

Features of a grasp on a cloud (`grasp_features`, one fixed-length vector per hand): per hand link, over
its surface points (`mg_env.hands.surface.hand_points`, posed by the grasp) the signed distance to the
nearest cloud point (negative behind the cloud's surface, by that point's normal), summarised as its
minimum, the share of points touching and the share inside; the cloud's centroid and extents in the wrist
frame; the joints as a fraction of their ranges; the `fitted` wrapper's hand-made cost (`fit_cost`: finger gaps
plus excess penetration), so that the classifier starts from what that ranking knows. A small MLP per hand (`HoldScorer`) maps them to the
log-odds of holding; the candidate of highest score is returned (the base's order breaks ties). With
`order_weight` w > 0 the j-th of the base's candidates (0 = its first) is scored log-odds - w * j: the classifier
does not read the instruction, the base's order does (retrieval's nearest transfers are nearest in shape and
instruction), and w says how much of that order the ranking keeps (ORDER_WEIGHT, chosen on val by
`agents.tune_ranked`; w = 0 is the ranking of the rows measured before it).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from mg_env.grasp import Grasp
from mg_env.hands import get_hand
from mg_env.hands.surface import hand_points

from .base import Agent, hand_of, register_agent
from .fitted import N_CANDIDATES, candidates, wrapped_base
from .fitting import fit_cost

CLIP_CM = 3.0  # cm: a link farther than 3 cm from the cloud is off the object; nearer, how near matters
TOUCH_CM = 0.5  # cm: a surface point this near the cloud counts as touching (the observed cloud's spacing
#                 is a few mm, and the env counts contact at 1 mm of the real surface)
COST_CAP = 20.0  # the hand-made cost (cm-like) beyond which a grasp is simply bad: 2 cm of excess penetration
ORDER_WEIGHT = 0.5  # log-odds one place down the base's order costs (`ranked`'s default), chosen on v2's val split
#                    by `agents.tune_ranked` for ranker_v4 over retrieval's 8 transfers: against the classifier alone
#                    (0) Suc. 0.889 -> 0.909, part hit 0.807 -> 0.870, finger IoU 0.724 -> 0.673, CD 4.56 -> 4.36 cm
#                    (1,727 samples; retrieval's first: 0.793 / 0.845 / 0.656 / 4.46); another ranker: choose again
HIDDEN = 64  # MLP width: the features are ~50-80 numbers per hand and the labels a few thousand per hand


def grasp_features(grasp: Grasp, points: np.ndarray, normals: np.ndarray, tree: cKDTree | None = None,
                   with_fit_cost: bool = True) -> np.ndarray:
    """The fixed-length feature vector of `grasp` on an observed cloud (module docstring); `with_fit_cost`
    appends the `fitted` wrapper's hand-made cost (checkpoints from before it have `fit_cost: false`)."""
    spec = grasp.spec
    points, normals = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    tree = tree or cKDTree(points)
    T = grasp.to_matrix()
    hp = hand_points(spec)
    surface = hp.posed(spec.link_poses(T, grasp.joints))
    d, j = tree.query(surface)
    outside = np.einsum("ij,ij->i", surface - points[j], normals[j]) >= 0
    sd = np.clip(100.0 * d * np.where(outside, 1.0, -1.0), -CLIP_CM, CLIP_CM)
    per_link = []
    for k in range(len(hp.link_names)):
        mine = sd[hp.link_index == k]
        if len(mine) == 0:
            continue
        per_link += [mine.min() / CLIP_CM, np.mean(np.abs(mine) <= TOUCH_CM), np.mean(mine < 0)]
    local = (points - T[:3, 3]) @ T[:3, :3]  # the cloud in the wrist frame (m)
    lo, hi = spec.joint_limits[:, 0], spec.joint_limits[:, 1]
    q = (np.asarray(grasp.joints) - lo) / np.maximum(hi - lo, 1e-6)
    cost = fit_cost(grasp, points, tree) if with_fit_cost else None
    extra = [] if cost is None else [min(cost, COST_CAP)]
    return np.concatenate([per_link, 10.0 * local.mean(0), 10.0 * (local.max(0) - local.min(0)), q, extra]).astype(np.float32)


class HoldScorer(torch.nn.Module):
    """Log-odds that a grasp holds, from its standardised features (one per hand)."""

    def __init__(self, n_features: int, hidden: int = HIDDEN, dropout: float = 0.1):
        super().__init__()
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("std", torch.ones(n_features))
        self.net = torch.nn.Sequential(torch.nn.Linear(n_features, hidden), torch.nn.ReLU(), torch.nn.Dropout(dropout),
                                       torch.nn.Linear(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std).squeeze(-1)


def load_scorers(folder: str | Path) -> dict[str, HoldScorer]:
    """{hand: scorer} of a ranker checkpoint folder (model.pt + config.json, agents.train_ranker)."""
    folder = Path(folder)
    cfg = json.loads((folder / "config.json").read_text())
    state = torch.load(folder / "model.pt", map_location="cpu", weights_only=True)
    out = {}
    for hand, n in cfg["n_features"].items():
        m = HoldScorer(n, cfg["hidden"], cfg["dropout"])
        m.with_fit_cost = bool(cfg.get("fit_cost", False))
        m.load_state_dict(state[hand])
        out[hand] = m.eval()
    return out


def scores(scorer: HoldScorer, grasps: list[Grasp], points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The scorer's log-odds of holding for each grasp on one observed cloud."""
    tree = cKDTree(np.asarray(points, np.float64))
    wc = getattr(scorer, "with_fit_cost", True)
    x = torch.from_numpy(np.stack([grasp_features(g, points, normals, tree, wc) for g in grasps]))
    with torch.no_grad():
        return scorer(x).numpy()


def pick(log_odds: np.ndarray, order_weight: float = 0.0) -> int:
    """The candidate of highest log-odds - order_weight * (its place in the base's order); argmax takes the
    first of equals, so the base's order breaks ties."""
    return int(np.argmax(np.asarray(log_odds, np.float64) - order_weight * np.arange(len(log_odds))))


@register_agent("ranked")
class Ranked(Agent):
    """A base agent's candidates, the one the learned hold classifier scores highest. Options: base
    (agent name, "retrieval"), base_args (its options, a dict), base_checkpoint (its folder), n_candidates
    (8: proposals per grasp, as the `fitted` wrapper's), order_weight (ORDER_WEIGHT, >= 0: log-odds of holding
    that one place down the base's order costs; 0 = the classifier alone, module docstring); the checkpoint is the
    ranker's folder (agents.train_ranker's output, default `agents/checkpoints/ranker_v4`)."""

    checkpoint_only = True

    def __init__(self, model: dict[str, HoldScorer], base: Agent | str = "retrieval", base_args: dict | None = None,
                 base_checkpoint: str | None = None, n_candidates: int = N_CANDIDATES, order_weight: float = ORDER_WEIGHT):
        if isinstance(order_weight, bool) or not isinstance(order_weight, (int, float)) or not 0 <= order_weight < float("inf"):
            raise ValueError(f"ranked agent: order_weight must be a finite number >= 0, got {order_weight!r}")
        self.order_weight = float(order_weight)
        self.base, self.n_candidates = wrapped_base("ranked", base, base_args, base_checkpoint, n_candidates)
        self.scorers = model
        self.hands = tuple(h for h in self.base.hands if h in model)
        self.name = f"{self.base.name}+ranker"
        self.counts = {"grasps": 0, "first_kept": 0}
        self.seed(0)

    @classmethod
    def load(cls, path: str | Path, **kwargs) -> "Ranked":
        return cls(load_scorers(path), **kwargs)

    def seed(self, seed: int) -> None:
        super().seed(seed)
        self.base.seed(seed)

    def supports(self, hand: str) -> bool:
        return hand in self.scorers and self.base.supports(hand)

    def act(self, obs: dict) -> Grasp:
        hand = self.check_hand(hand_of(obs))
        proposals = candidates(self.base, obs, self.n_candidates)
        s = scores(self.scorers[get_hand(hand).name], proposals, obs["points"], obs["normals"])
        best = pick(s, self.order_weight)
        self.counts["grasps"] += 1
        self.counts["first_kept"] += best == 0
        return proposals[best]

    def stats(self) -> dict:
        return {**self.counts, **{f"base_{k}": v for k, v in self.base.stats().items()}}
