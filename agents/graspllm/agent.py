"""Multi-GraspLLM as an `Agent`: `make_agent("graspllm", checkpoint=DIR, decode="ar"|"parallel")`.

Without a checkpoint it loads the committed CPU-recipe model (`agents.base.DEFAULT_CHECKPOINTS`). The question is
the env's instruction, or "How do you grasp the {object} using the {hand}?" when it is empty (the
object's category name comes from its id, as a user would name it). `temperature` > 0 samples bins
(seeded per sample through `Agent.seed`), 0 is greedy.

A checkpoint trained with contact tokens first writes, per finger, the point token it touches (or none);
`agent.act(obs, contacts={"thumb": 12, "index": "none"})` fixes some of them (a point-token index, "none",
or an (x, y, z) object-frame point, mapped to the nearest token) and the model fills the rest. After each
`act`, `agent.last_contacts` holds {finger: point-token index or None}; `agent.contact_regions(obs)` gives the
cloud points of those tokens ({finger: (k, 3)}, the targets `agents.fitting.fit_grasps` takes).

A checkpoint trained with a retrieved context (`context_k` > 0, agents.graspllm.context) first looks up the
k nearest train grasps of the hand in its index (`context_data`, the train split of the dataset it names;
`context_data=DIR` points it at another one, e.g. one that holds the real train objects) and corrects the
first. `propose(obs, n)` gives n candidates (`agents.fitted` ranks them): candidate i reads the neighbours
i .. i + k - 1, so each corrects a different transfer.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from mg_env.grasp import Grasp
from mg_env.hands import get_hand

from ..base import Agent, default_checkpoint, hand_of, register_agent
from .model import GraspLLM


def object_name(object_id: str) -> str:
    """'spray_bottle_003' -> 'spray bottle', 'cube_6cm' -> 'cube'."""
    stem, _, tail = str(object_id).rpartition("_")
    name = stem if tail.isdigit() else str(object_id).split("_")[0]
    return (name or str(object_id)).replace("_", " ")


@register_agent("graspllm")
class GraspLLMAgent(Agent):
    def __init__(self, checkpoint: str | Path | None = None, decode: str = "ar", temperature: float = 0.0,
                 threads: int | None = None, model: GraspLLM | None = None, context_data: str | None = None):
        if decode not in ("ar", "parallel"):
            raise ValueError(f"decode must be 'ar' or 'parallel', got {decode!r}")
        if threads:
            torch.set_num_threads(int(threads))
        self.model = model if model is not None else GraspLLM.load(checkpoint or default_checkpoint("graspllm"))
        self.decode, self.temperature = decode, float(temperature)
        self.hands = tuple(self.model.binner.hands)
        self.gen = torch.Generator().manual_seed(0)
        self._cpu, self._n = 0.0, 0
        self.last_contacts: dict[str, int | None] = {}
        self.context = None
        if self.model.cfg.context_k:
            from .context import Context

            self.context = Context(context_data or self.model.cfg.context_data, self.model.cfg.context_k)
        elif context_data:
            raise ValueError("context_data: this checkpoint was trained without a retrieved context (context_k = 0)")

    def seed(self, seed: int) -> None:
        super().seed(seed)
        self.gen = torch.Generator().manual_seed(int(seed) % (2**63))

    def question(self, obs: dict, hand: str) -> str:
        text = str(obs.get("instruction") or "").strip()
        return text or f"How do you grasp the {object_name(obs.get('object', 'object'))} using the {get_hand(hand).title}?"

    def act(self, obs: dict, contacts: dict | None = None) -> Grasp:
        """One grasp; `contacts` steers a contact-token model ({finger: index | "none" | (x, y, z)})."""
        return self.propose(obs, 1, contacts)[0]

    def propose(self, obs: dict, n: int, contacts: dict | None = None) -> list[Grasp]:
        """n grasps for `obs`; only a retrieved-context model gives more than one (module docstring): for the
        others every call reads the same prompt, so `agents.fitted` gets their one `act`."""
        hand = self.check_hand(hand_of(obs))
        c0 = time.process_time()
        k = self.model.cfg.context_k
        windows = [None]
        if self.context is not None:
            near = self.context.vectors({**obs, "hand": hand}, max(int(n), 1) + k - 1)
            windows = [near[i:i + k] for i in range(len(near) - k + 1)][:max(int(n), 1)]
        if len(windows) > 1 and not contacts:  # candidates decoded as one batch
            tokens, s = self.model.point_tokens(obs["points"], obs.get("scale"))
            bins = self.model.decode_candidates(tokens, s, self.question(obs, hand), hand, windows, self.decode,
                                                self.temperature, self.gen)
            out = [Grasp.from_vector(hand, self.model.grasp_of(hand, b, w)) for b, w in zip(bins, windows)]
            self.last_contacts = {}  # (a contact model's entries are per grasp: it decodes one by one)
        else:
            out = []
            for ctx in windows:
                v, self.last_contacts = self.model.grasp_with_contacts(
                    obs["points"], obs.get("scale"), self.question(obs, hand), hand, self.decode, contacts=contacts,
                    temperature=self.temperature, generator=self.gen, context=ctx)
                out.append(Grasp.from_vector(hand, np.asarray(v)))
        self._cpu += time.process_time() - c0
        self._n += 1
        return out

    def log_likelihood(self, obs: dict, grasps: list[Grasp]) -> np.ndarray:
        """The model's mean per-dimension log-probability of each of `grasps` for `obs` and its instruction
        (`GraspLLM.log_likelihood`): the LLM scoring candidates it did not write."""
        hand = self.check_hand(hand_of(obs))
        if any(g.hand != hand for g in grasps):
            raise ValueError(f"log_likelihood: every grasp must be for the observed hand {hand!r}")
        return self.model.log_likelihood(obs["points"], obs.get("scale"), self.question(obs, hand), hand,
                                         [g.to_vector() for g in grasps])

    def contact_regions(self, obs: dict) -> dict[str, np.ndarray]:
        """{finger: (k, 3) object-frame cloud points} of the point tokens the last `act` on `obs` touched."""
        return self.model.contact_regions(self.model.object_cloud(obs["points"], obs.get("scale")), self.last_contacts)

    def stats(self) -> dict:
        return {"decode": self.decode, "grasps": self._n, "cpu_s_per_grasp": self._cpu / max(self._n, 1)}

    def save(self, path: str | Path) -> Path:
        return self.model.save(path)

    @classmethod
    def load(cls, path: str | Path, **kwargs) -> "GraspLLMAgent":
        return cls(checkpoint=path, **kwargs)
