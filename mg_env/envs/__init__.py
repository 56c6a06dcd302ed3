"""Gymnasium ids: `MultiGrasp-<Hand>-v0` (objects sampled) and `MultiGrasp-<Hand>-<object_id>-v0`."""
from __future__ import annotations

import gymnasium as gym

PROTOCOLS = ("lift", "six_directions")


def __getattr__(name: str):
    # The env class pulls in SAPIEN; import it only when asked for (gym.make does it by entry point).
    if name == "MultiGraspEnv":
        from .grasp_env import MultiGraspEnv

        return MultiGraspEnv
    raise AttributeError(name)

ENTRY_POINT = "mg_env.envs.grasp_env:MultiGraspEnv"


def env_id(hand: str, object_id: str | None = None) -> str:
    title = hand[:1].upper() + hand[1:]
    return f"MultiGrasp-{title}-v0" if object_id is None else f"MultiGrasp-{title}-{object_id}-v0"


def register_envs(hands=None, objects=None) -> list[str]:
    """Register the per-hand ids and one id per hand-object pair. Cheap: no mesh work."""
    from ..hands import HANDS
    from ..objects import list_objects

    hands = list(HANDS) if hands is None else list(hands)
    objects = list_objects() if objects is None else list(objects)
    ids = []
    for hand in hands:
        for obj in [None, *objects]:
            eid = env_id(hand, obj)
            if eid in gym.registry:
                continue
            kwargs = {"hand": hand} if obj is None else {"hand": hand, "objects": [obj]}
            gym.register(id=eid, entry_point=ENTRY_POINT, kwargs=kwargs,
                         disable_env_checker=False)
            ids.append(eid)
    return ids


__all__ = ["MultiGraspEnv", "PROTOCOLS", "env_id", "register_envs"]
