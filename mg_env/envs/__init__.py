"""Gymnasium ids: `MultiGrasp-<Hand>-v0` (objects sampled) and `MultiGrasp-<Hand>-<object_id>-v0`."""
from __future__ import annotations

import gymnasium as gym

from ..protocols import PROTOCOLS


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


def make_vec(id: str, num_envs: int, vectorization_mode: str = "async", **kwargs) -> gym.vector.VectorEnv:
    """`num_envs` copies of an mg_env env, one CPU PhysX scene per process (async) or in-process (sync).

    Settings that one-step grasp episodes need: the reset after a grasp happens in the same step
    (SAME_STEP autoreset, so every `step` evaluates the grasps it is given), and observations are
    sent by pickling (gymnasium's shared memory cannot carry the text fields).
    """
    vector_kwargs = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
    if vectorization_mode == "async":
        vector_kwargs["shared_memory"] = False
    return gym.make_vec(id, num_envs=num_envs, vectorization_mode=vectorization_mode,
                        vector_kwargs=vector_kwargs, **kwargs)


__all__ = ["make_vec", "MultiGraspEnv", "PROTOCOLS", "env_id", "register_envs"]
