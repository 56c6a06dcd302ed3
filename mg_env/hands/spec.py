"""`HandSpec`: everything the project knows about one hand, declared in one small object.

A new hand is a new `HandSpec` (see `allegro.py`, `shadow.py`, `panda.py`); the env, the metrics
and the synthesis tools read only this. The model file is never copied: `load_tree` reads it from
the installed package that ships it.
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np

from .kinematics import KinematicTree

FINGERS = ("thumb", "index", "middle", "ring", "little")


def package_dir(package: str) -> Path:
    """Folder of an installed package, found without importing it (some have heavy imports)."""
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(f"package {package!r} is not installed; it ships a hand model mg_env needs")
    return Path(list(spec.submodule_search_locations)[0])


@dataclass(frozen=True)
class DriveGains:
    """PD drive of the finger joints (SAPIEN force-mode drives)."""

    stiffness: float
    damping: float
    force_limit: float


@dataclass(frozen=True)
class SynthesisHints:
    """How the dataset tools synthesise grasps for a hand: declared here, so a new hand needs no
    synthesis code (`dataset_tools.synth.generate` reads only this).

    generator: "dexopt" (DexGraspNet-style energy optimisation, any multi-finger hand) or
    "antipodal" (parallel-jaw sampling: a hand with one width joint and two fingers); "" picks
    "antipodal" for two-finger hands and "dexopt" otherwise.
    init_joints: grasp joint -> (low, high) rad sampled uniformly at initialisation, overriding the
    open pose + squeeze (e.g. a thumb turned into opposition, which `squeeze` does not do).
    init_close: rad along `squeeze` from the open pose at initialisation (uniform range).
    """

    generator: str = ""
    init_joints: dict[str, tuple[float, float]] = field(default_factory=dict)
    init_close: tuple[float, float] = (0.2, 0.6)


@dataclass(frozen=True, eq=False)
class HandSpec:
    name: str  # short id used in env ids and grasp vectors: "allegro"
    title: str  # for text: "Allegro Hand"
    model: str  # where the model file comes from, for humans ("mani-skill: assets/robots/...")
    load_tree: Callable[[], KinematicTree]  # parses the installed model; floating base = tree root
    joint_names: tuple[str, ...]  # canonical order of the joint values in a grasp vector
    open_pose: tuple[float, ...]  # pre-grasp joint values (fingers open)
    squeeze: tuple[float, ...]  # per grasp joint: closing direction x scale (+1/-1 rad per rad of squeeze), 0 = none
    fingers: dict[str, tuple[str, ...]]  # finger name -> its links (tip last)
    palm_links: tuple[str, ...]
    approach: tuple[float, float, float]  # unit vector in the wrist frame, from the palm towards the object
    drive: DriveGains
    # Tree joints driven from the grasp joints: tree joint -> (grasp joint, gain). Default: identity.
    coupling: dict[str, tuple[str, float]] = field(default_factory=dict)
    # Limits of grasp joints that are not tree joints (e.g. the Panda gripper's width).
    extra_limits: dict[str, tuple[float, float]] = field(default_factory=dict)
    joint_labels: tuple[str, ...] = ()  # optional human names for joint_names
    synthesis: SynthesisHints = field(default_factory=SynthesisHints)
    notes: str = ""

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        for fname in ("open_pose", "squeeze"):
            if len(getattr(self, fname)) != n:
                raise ValueError(f"HandSpec {self.name}: {fname} has {len(getattr(self, fname))} values, expected {n}")
        bad = set(self.synthesis.init_joints) - set(self.joint_names)
        if bad:
            raise ValueError(f"HandSpec {self.name}: synthesis.init_joints names unknown joints {sorted(bad)}")
        if self.synthesis.generator not in ("", "dexopt", "antipodal"):
            raise ValueError(f"HandSpec {self.name}: synthesis.generator {self.synthesis.generator!r}; "
                             "allowed: '', 'dexopt', 'antipodal'")
        unknown = set(self.fingers) - set(FINGERS) - {"left", "right"}
        if unknown:
            raise ValueError(f"HandSpec {self.name}: unknown finger names {sorted(unknown)}")

    # --- derived -----------------------------------------------------------------------------
    @cached_property
    def tree(self) -> KinematicTree:
        return self.load_tree()

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def grasp_dim(self) -> int:
        return 6 + self.n_joints

    @cached_property
    def drive_matrix(self) -> np.ndarray:
        """(n_tree_active, n_joints) map from grasp joint values to tree joint positions."""
        tree_joints = self.tree.active_joint_names
        M = np.zeros((len(tree_joints), self.n_joints))
        for i, tj in enumerate(tree_joints):
            src, gain = self.coupling.get(tj, (tj, 1.0))
            if src not in self.joint_names:
                raise ValueError(f"HandSpec {self.name}: tree joint {tj!r} is driven by unknown grasp joint {src!r}")
            M[i, self.joint_names.index(src)] = gain
        return M

    @cached_property
    def joint_limits(self) -> np.ndarray:
        """(n_joints, 2) lower/upper of each grasp joint."""
        lim = []
        for jn in self.joint_names:
            if jn in self.extra_limits:
                lim.append(self.extra_limits[jn])
            else:
                j = self.tree.joint(jn)
                lim.append((j.lower, j.upper))
        return np.asarray(lim, dtype=np.float64)

    def tree_qpos(self, joints: np.ndarray) -> np.ndarray:
        """Tree (articulation) joint positions for grasp joint values."""
        return self.drive_matrix @ np.asarray(joints, dtype=np.float64)

    def link_poses(self, wrist: np.ndarray, joints: np.ndarray) -> dict[str, np.ndarray]:
        """4x4 pose of every link, in the frame of the 4x4 `wrist` pose, for grasp joint values."""
        q = dict(zip(self.tree.active_joint_names, self.tree_qpos(joints)))
        return self.tree.link_poses(q, root_pose=wrist)

    def grasp_joints(self, tree_q: np.ndarray) -> np.ndarray:
        """Grasp joint values from tree joint positions (least squares through the coupling)."""
        return np.linalg.lstsq(self.drive_matrix, np.asarray(tree_q, dtype=np.float64), rcond=None)[0]

    @property
    def generator(self) -> str:
        """The grasp generator the dataset tools use for this hand (see `SynthesisHints`)."""
        if self.synthesis.generator:
            return self.synthesis.generator
        return "antipodal" if len(self.fingers) == 2 and self.n_joints == 1 else "dexopt"

    def finger_of_link(self, link: str) -> str:
        for finger, links in self.fingers.items():
            if link in links:
                return finger
        return "palm" if link in self.palm_links else "other"

    def closed_pose(self, joints: np.ndarray, amount: float) -> np.ndarray:
        """Joint values moved by `amount` (rad or m) in the closing direction, clipped to limits."""
        q = np.asarray(joints, dtype=np.float64) + amount * np.asarray(self.squeeze)
        return np.clip(q, self.joint_limits[:, 0], self.joint_limits[:, 1])

    def opened_pose(self, joints: np.ndarray) -> np.ndarray:
        """The open pre-grasp pose, never more closed than `joints`; joints that do not close keep their value."""
        s = np.asarray(self.squeeze)
        q, o = np.asarray(joints, dtype=np.float64), np.asarray(self.open_pose)
        return np.where(s > 0, np.minimum(q, o), np.where(s < 0, np.maximum(q, o), q))
