"""The physics engines a grasp trial runs on, behind one interface (`Scene`), and their registry.

    scene = get_engine("mujoco")(spec, physics, config)   # what MultiGraspEnv(engine=...) does

`ENGINES` names each engine's scene class as "module:Class"; `get_engine` imports it on first use,
so that PhysX-only users never import MuJoCo. Every engine class is called as
`cls(spec, physics, config=None)`: `physics` is the shared `PhysicsConfig` (or a dict of overrides),
`config` the engine's own parameters (a dict of overrides, or the engine's config object), which the
class validates itself. Engine modules: `mg_env.engines.physx` (SAPIEN's CPU PhysX, the default
judge; its parameters are all in `PhysicsConfig`, so it takes no `config`) and `mg_env.engines.mujoco`
(MuJoCo, the second judge; its own parameters are `MujocoConfig`).
"""
from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from ..hands import HandSpec
from ..physics import PhysicsConfig

if TYPE_CHECKING:  # the interface alone does not load the object library (trimesh)
    from ..objects import Asset

ENGINES = {
    "physx": "mg_env.engines.physx:GraspScene",
    "mujoco": "mg_env.engines.mujoco:MujocoScene",
}
DEFAULT_ENGINE = "physx"


@runtime_checkable
class Scene(Protocol):
    """One hand and one object in one engine: what a trial (`mg_env.protocols`) and the env drive.

    The engine has no gravity: the protocols apply every load, gravity included, as a force on the
    object's centre of mass. Poses are 4x4 world transforms; `tree_q` is in
    `HandSpec.tree.active_joint_names` order; the wrist is the hand root's world pose.
    """

    spec: HandSpec
    physics: PhysicsConfig
    n_steps: int  # engine steps so far: the trial reports how many it took
    asset: Asset | None  # the object `set_object` put in the scene (the geometric checks read its hulls)

    @property
    def object_origin(self) -> np.ndarray:
        """World position of the object frame at the start of a trial (grasps are relative to it)."""

    # --- the env's lifecycle ---
    def set_object(self, asset: Asset) -> None:
        """Put `asset` in the scene (replacing the previous one) with its hulls and its real mass."""

    def reset(self) -> None:
        """Forget every earlier trial (same hand, same object): equal grasps then give equal infos."""

    def close(self) -> None:
        """Release the engine's resources."""

    # --- teleports and drives ---
    def place_object(self, pose: np.ndarray | None = None) -> None:
        """Teleport the object at rest (default: upright at `object_origin`)."""

    def set_hand(self, T_world: np.ndarray, tree_q: np.ndarray) -> None:
        """Teleport the hand at rest, drives holding it there."""

    def set_targets(self, T_world: np.ndarray, tree_q: np.ndarray) -> None:
        """Drive targets for the following control periods."""

    def control_step(self, object_force: np.ndarray | None = None) -> None:
        """One control period (1 / `physics.control_hz`) with a constant world force (N) on the object."""

    # --- measurements ---
    def object_mass(self) -> float:
        """The object's mass (kg) as the engine simulates it: the loads are its weight."""

    def object_pose(self) -> np.ndarray:
        """The object frame's world pose."""

    def link_pose(self, name: str) -> np.ndarray:
        """A hand link's world pose."""

    def tree_q(self) -> np.ndarray:
        """The tree joints' current positions."""

    def hand_object_contacts(self) -> list[tuple[str, float, float]]:
        """(hand link, min separation m (negative: penetration), force or impulse) per hand link the
        engine reports near the object; the protocols decide which of them touch."""

    def probe_contacts(self) -> list[tuple[str, float, float]]:
        """`hand_object_contacts()` of the hand and object as placed now, nothing moved."""

    def get_state(self) -> object:
        """The whole dynamic state, drive targets included: every load starts from the same one."""

    def set_state(self, state: object) -> None:
        """Restore a state from `get_state()` of this scene."""


def get_engine(name: str) -> type[Scene]:
    """The scene class of engine `name` (imported now); a ValueError names the allowed engines."""
    if name not in ENGINES:
        raise ValueError(f"engine {name!r} is not one of {tuple(ENGINES)}")
    module, cls = ENGINES[name].split(":")
    return getattr(import_module(module), cls)
