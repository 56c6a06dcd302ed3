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
                 threads: int | None = None, model: GraspLLM | None = None):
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

    def seed(self, seed: int) -> None:
        super().seed(seed)
        self.gen = torch.Generator().manual_seed(int(seed) % (2**63))

    def question(self, obs: dict, hand: str) -> str:
        text = str(obs.get("instruction") or "").strip()
        return text or f"How do you grasp the {object_name(obs.get('object', 'object'))} using the {get_hand(hand).title}?"

    def act(self, obs: dict, contacts: dict | None = None) -> Grasp:
        """One grasp; `contacts` steers a contact-token model ({finger: index | "none" | (x, y, z)})."""
        hand = self.check_hand(hand_of(obs))
        c0 = time.process_time()
        v, self.last_contacts = self.model.grasp_with_contacts(
            obs["points"], obs.get("scale"), self.question(obs, hand), hand, self.decode, contacts=contacts,
            temperature=self.temperature, generator=self.gen)
        self._cpu += time.process_time() - c0
        self._n += 1
        return Grasp.from_vector(hand, np.asarray(v))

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
