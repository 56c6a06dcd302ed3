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


def make_vec(id: str | list[str], num_envs: int, vectorization_mode: str = "async",
             wrappers: list | None = None, **kwargs) -> gym.vector.VectorEnv:
    """`num_envs` copies of an mg_env env, one CPU PhysX scene per process (async) or in-process (sync).

    Settings that one-step grasp episodes need: the reset after a grasp happens in the same step
    (SAME_STEP autoreset, so every `step` evaluates the grasps it is given), and observations are
    sent by pickling (gymnasium's shared memory cannot carry the text fields). `id` may be a list
    of ids (env i is `id[i % len(id)]`, e.g. one per hand) when `wrappers` (applied to each env in
    order) give them equal spaces, as `agents.refiner.RefineEnv` does.
    """
    vector_kwargs = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
    if vectorization_mode == "async":
        vector_kwargs["shared_memory"] = False
    if isinstance(id, str):
        return gym.make_vec(id, num_envs=num_envs, vectorization_mode=vectorization_mode,
                            vector_kwargs=vector_kwargs, wrappers=wrappers, **kwargs)
    ids = list(id)
    if not ids or num_envs < 1:
        raise ValueError(f"make_vec: need at least one id and num_envs >= 1, got {ids} and {num_envs}")

    def env_fn(eid: str):
        def make():
            env = gym.make(eid, **kwargs)
            for w in wrappers or []:
                env = w(env)
            return env

        return make

    fns = [env_fn(ids[i % len(ids)]) for i in range(num_envs)]
    if vectorization_mode == "async":
        return gym.vector.AsyncVectorEnv(fns, **vector_kwargs)
    if vectorization_mode == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=vector_kwargs["autoreset_mode"])
    raise ValueError(f"make_vec: vectorization_mode {vectorization_mode!r} is not 'async' or 'sync'")


__all__ = ["make_vec", "MultiGraspEnv", "PROTOCOLS", "env_id", "register_envs"]
