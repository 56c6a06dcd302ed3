"""`MujocoScene`: the grasp-trial scene in MuJoCo, a second judge independent of PhysX.

It implements the engine interface (`mg_env.engines.Scene`) as the PhysX `mg_env.engines.physx.GraspScene`
does, so the engine-neutral protocols (`mg_env.protocols`) run unchanged on it:
`gymnasium.make(..., engine="mujoco", engine_config={"cone": "pyramidal"})`.

What is shared with the PhysX scene and what is not:
- Shared: the protocol, the success rules, the object (its CoACD hulls, its real mass and inertia),
  friction, the wrist and finger drive gains, the wrist parametrisation (x, y, z slides, then
  hinges about x, y, z = intrinsic XYZ Euler angles, `mg_env.engines.physx.wrist_qpos`), no gravity in the
  engine (the protocol applies every load to the object), hand self-collision off.
- Independent: the contact model and solver (MuJoCo's soft convex contacts), and the hand model,
  which MuJoCo builds itself from the installed files: Allegro and the Panda gripper through
  MuJoCo's own URDF compiler from the mani-skill URDFs, Shadow from gymnasium-robotics' MJCF
  (forearm, tendons, actuators, sensors and contact pairs removed). `mg_env.hands` parses the same
  files with its own reader; the frames test checks that both agree. A hand without an entry in
  `MODEL_SOURCES` (e.g. one registered later) is built from its `KinematicTree` instead.

Every MuJoCo parameter is in `MujocoConfig`, with its value and the reason for it.
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, fields, replace

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from ..hands import HandSpec, package_dir
from ..physics import PhysicsConfig
from .physx import WRIST_JOINTS, wrist_qpos

OBJECT_BODY = "object"
HAND = "hand/"  # prefix of every hand element in the scene (tree names: link "base_link" is body "hand/base_link")
# contype / conaffinity bits: two geoms collide when (contype1 & conaffinity2) or (contype2 & conaffinity1).
HAND_BITS = (2, 1)  # hand-hand: 2 & 1 = 0 -> self-collision off; hand-object: 2 & 2 -> on
OBJECT_BITS = (1, 2)
GROUND_BITS = (3, 3)  # the ground catches the object (and would stop the hand)


@dataclass(frozen=True)
class MujocoConfig:
    """MuJoCo's own parameters; everything shared with PhysX (friction, gains, times) is in `PhysicsConfig`.

    Set through the env as a dict of overrides, `engine_config={...}` next to `engine="mujoco"`; an
    unknown field or a value out of its range is a ValueError naming the field and what it allows.
    """

    sim_hz: float = 240.0  # engine steps per second, PhysX's rate. With the implicit drives below, 240, 480
    #                        and 960 Hz gave the same counts (accepted, both kinds of disagreement with
    #                        PhysX) on 120 perturbed reference grasps (bench/results/mujoco_agreement.json);
    #                        without them (implicitfast) the verdicts depended on the step (issue 15:
    #                        54 % at 4 ms ... 83 % at 0.5 ms), the fingers knocking the object away.
    #                        Must be a multiple of PhysicsConfig.control_hz.
    integrator: str = "euler"  # semi-implicit Euler; the drives are made implicit by `drive_armature`, not
    #                            by implicitfast: MuJoCo's constraint solver predicts motion with the plain
    #                            mass matrix, so with implicitfast's implicit damping (kv = 10 on 10 g finger
    #                            links) it saw fingers as braking on their own, gave their contacts no force,
    #                            and fingers ploughed 5 mm into the object and knocked it away (measured)
    cone: str = "elliptic"  # exact Coulomb cone; the pyramidal default lets grasps creep under load
    impratio: float = 10.0  # frictional constraints 10x harder than normal ones: less slip at the same
    #                         solver effort (MuJoCo's advice for grasping)
    noslip_iterations: int = 2  # a post-pass that removes the residual tangential drift of soft contacts
    condim: int = 4  # normal + 2 tangential + torsional friction: one-point contacts resist spinning,
    #                  as PhysX's friction patches do
    torsional_friction: float = 0.005  # m, torsional coefficient (MuJoCo's default); torque <= this x normal force
    contact_margin: float = 0.002  # m, hand-object pairs are reported this far apart (PhysX reports pairs
    #                                within 2 x contact_offset = 4 mm; the protocols count touching at 1 mm).
    #                                Reported only, no force before touching: in MuJoCo 4 a pair's `margin`
    #                                (sum of its geoms') is where contact FORCE starts and `gap` (also summed)
    #                                detects further out without force; each geom gets margin 0, gap half this
    force_margin: float = 0.0  # m, pairs closer than this already push (MuJoCo `margin`, summed over the pair)
    solref: tuple[float, float] = (0.01, 1.0)  # contact time constant (s) and damping ratio: half MuJoCo's
    #     default 0.02, still over the 2 engine steps (8.3 ms at 240 Hz) below which MuJoCo clamps it. PhysX
    #     contacts are rigid (< 0.3 mm deep); MuJoCo's default let the fingers sink 1.7 / 9.4 / 6.2 mm
    #     (Panda / Allegro / Shadow reference grasps) into the object under the loads, and the object then
    #     slid out of the palm where PhysX held it. At 0.01 they sink 0.7 / 5.2 / 5.1 mm, and MuJoCo holds 42 of
    #     the 83 Allegro v3 grasps it dropped (Shadow 7 / 16, Panda 15 / 42) while holding the same share of
    #     the grasps PhysX drops (docs/mujoco.md, "Contact stiffness")
    solimp: tuple[float, ...] = (0.9, 0.95, 0.001, 0.5, 2.0)  # MuJoCo's default impedance. Stiffer still,
    #     solimp (0.95, 0.99) on top held 47 of the 83 and agreed the same on the golden set and the reference
    #     grasps; solref (0.0085, 1) and (0.0125, 1) held fewer of the 83 (39, 34)
    multiccd: bool = True  # several contact points per convex pair (flat pad on a flat face), MuJoCo 4's default
    drive_armature: bool = True  # every driven joint gets armature h kv + h^2 kp (h = 1 / sim_hz): an explicit PD
    #                              force on (M + that) is exactly a backward-Euler (implicit) PD step, as PhysX
    #                              drives are; the contact solver then sees the same dynamics as the integrator
    iterations: int = 100  # MuJoCo's default Newton iterations
    tolerance: float = 1e-8  # MuJoCo's default
    arena_mb: int = 64  # MB of MuJoCo's arena (contacts and constraints). MuJoCo's own size for this model,
    #                     ~14 MB, ran out on a real object of many hulls held by a closed hand (its contacts
    #                     were then dropped without an error); a trial that still fills it raises

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):  # a JSON override gives lists for the tuples
                v = tuple(v)
                object.__setattr__(self, f.name, v)
            ok, allowed = _ALLOWED[f.name]
            if not ok(v):
                raise ValueError(f"MujocoConfig.{f.name} must be {allowed}, got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def make(cls, value: "MujocoConfig | dict | None") -> "MujocoConfig":
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if not isinstance(value, dict):
            raise TypeError(f"mujoco config must be a MujocoConfig or a dict, got {type(value).__name__}")
        known = {f.name for f in fields(cls)}
        bad = set(value) - known
        if bad:
            raise ValueError(f"MujocoConfig: unknown parameter(s) {sorted(bad)}; allowed: {sorted(known)}")
        return replace(cls(), **value)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _integer(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _numbers(v, n: int) -> bool:
    return isinstance(v, tuple) and len(v) == n and all(_number(x) for x in v)


def _solimp(v) -> bool:
    """MuJoCo's impedance (dmin, dmax, width m, midpoint, power): dmin, dmax and midpoint are fractions."""
    return _numbers(v, 5) and 0 < v[0] < 1 and 0 < v[1] < 1 and v[2] > 0 and 0 < v[3] < 1 and v[4] >= 1


INTEGRATORS = ("euler", "implicit", "implicitfast", "rk4")
CONES = ("pyramidal", "elliptic")
# Each field's test and its allowed values in words (the ValueError names both).
_ALLOWED = {
    "sim_hz": (lambda v: _number(v) and v > 0, "a number > 0 and a multiple of PhysicsConfig.control_hz"),
    "integrator": (lambda v: v in INTEGRATORS, f"one of {INTEGRATORS}"),
    "cone": (lambda v: v in CONES, f"one of {CONES}"),
    "impratio": (lambda v: _number(v) and v >= 1, "a number >= 1"),
    "noslip_iterations": (lambda v: _integer(v) and v >= 0, "an integer >= 0"),
    "condim": (lambda v: _integer(v) and v in (1, 3, 4, 6), "one of 1, 3, 4, 6"),
    "torsional_friction": (lambda v: _number(v) and v >= 0, "a number >= 0 (m)"),
    "contact_margin": (lambda v: _number(v) and v >= 0, "a number >= 0 (m)"),
    "force_margin": (lambda v: _number(v) and v >= 0, "a number >= 0 (m)"),
    "solref": (lambda v: _numbers(v, 2) and v[0] > 0 and v[1] > 0,
               "two numbers > 0: (time constant s, damping ratio)"),
    "solimp": (_solimp, "five numbers (dmin, dmax, width, midpoint, power): dmin, dmax and midpoint in (0, 1), "
                        "width > 0 m, power >= 1"),
    "multiccd": (lambda v: isinstance(v, bool), "True or False"),
    "drive_armature": (lambda v: isinstance(v, bool), "True or False"),
    "iterations": (lambda v: _integer(v) and v >= 1, "an integer >= 1"),
    "tolerance": (lambda v: _number(v) and v >= 0, "a number >= 0"),
    "arena_mb": (lambda v: _integer(v) and 1 <= v <= 4096, "an integer in [1, 4096] (MB)"),
}
# MuJoCo's warnings that mean contacts or constraints were dropped: a verdict made so is no verdict
_FULL = (mujoco.mjtWarning.mjWARN_CONTACTFULL, mujoco.mjtWarning.mjWARN_CNSTRFULL)


# --- hand models, built by MuJoCo from the installed files ------------------------------------------
def _urdf_spec(package: str, relpath: str) -> mujoco.MjSpec:
    """MuJoCo's URDF compiler on an installed URDF: meshes found where they are, fixed links kept."""
    path = package_dir(package) / relpath
    compiler = (f'<mujoco><compiler meshdir="{path.parent}" strippath="false" fusestatic="false" '
                f'discardvisual="true" balanceinertia="true"/></mujoco>')
    text = re.sub(r"(<robot[^>]*>)", lambda m: m.group(1) + compiler, path.read_text(), count=1)
    return mujoco.MjSpec.from_string(text)


def _shadow_spec() -> mujoco.MjSpec:
    """gymnasium-robotics' Shadow hand MJCF, assembled as its own scene files do (compiler, includes)."""
    d = package_dir("gymnasium_robotics") / "envs" / "assets"
    xml = (f'<mujoco><compiler angle="radian" coordinate="local" meshdir="{d / "stls" / "hand"}"/>'
           f'<include file="{d / "hand" / "shared.xml"}"/>'
           f'<asset><include file="{d / "hand" / "shared_asset.xml"}"/></asset>'
           f'<worldbody><include file="{d / "hand" / "robot.xml"}"/></worldbody></mujoco>')
    return mujoco.MjSpec.from_string(xml)


def _tree_spec(tree) -> mujoco.MjSpec:
    """A hand with no MuJoCo source of its own, built from our `KinematicTree` (its parsed geometry,
    masses and joints): MuJoCo's contacts and solver stay independent, the model reading does not."""
    s = mujoco.MjSpec()
    s.compiler.degree = False
    bodies = {}

    def add_link(parent, name: str, T: np.ndarray):
        b = parent.add_body()
        b.name, b.pos, b.quat = name, T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
        link = tree.links[name]
        b.explicitinertial = True
        b.mass, b.ipos = max(link.mass, 0.01), link.com  # the PhysX scene's floors
        b.inertia = np.maximum(np.asarray(link.inertia, dtype=np.float64), 1e-7)
        for k, geom in enumerate(link.geoms):
            g = b.add_geom()
            g.pos, g.quat = geom.pose[:3, 3], Rotation.from_matrix(geom.pose[:3, :3]).as_quat()[[3, 0, 1, 2]]
            if geom.type == "mesh":
                m = s.add_mesh()
                m.name, m.file, m.scale = f"{name}_mesh_{k}", geom.mesh_path, geom.size
                g.type, g.meshname = mujoco.mjtGeom.mjGEOM_MESH, m.name
            else:
                g.type = getattr(mujoco.mjtGeom, f"mjGEOM_{geom.type.upper()}")
                g.size[: len(geom.size)] = geom.size
        bodies[name] = b
        return b

    add_link(s.worldbody, tree.root, np.eye(4))
    for j in tree.joints:
        b = add_link(bodies[j.parent], j.child, j.origin)
        if j.type != "fixed":
            jt = b.add_joint()
            jt.name, jt.axis = j.name, j.axis
            jt.type = mujoco.mjtJoint.mjJNT_HINGE if j.type == "revolute" else mujoco.mjtJoint.mjJNT_SLIDE
            jt.limited, jt.range = mujoco.mjtLimited.mjLIMITED_TRUE, [j.lower, j.upper]
    return s


MODEL_SOURCES = {
    "allegro": lambda: _urdf_spec("mani_skill", "assets/robots/allegro/allegro_hand_right.urdf"),
    "panda": lambda: _urdf_spec("mani_skill", "assets/robots/panda/panda_v2_gripper.urdf"),
    "shadow": _shadow_spec,
}


def _clean_hand(src: mujoco.MjSpec, keep_joints: set[str]) -> None:
    """Strip what the trial does not use: actuators, tendons (Shadow's J0-J1 coupling), sensors,
    contact pairs / excludes, equalities (mimic), joints other than the tree's (wrist, virtual root
    joints: the scene adds its own wrist), visual-only geoms and the meshes nobody uses any more."""
    for group in ("actuators", "tendons", "sensors", "pairs", "excludes", "equalities"):
        for el in list(getattr(src, group)):
            src.delete(el)
    for j in list(src.joints):
        if j.name not in keep_joints:
            src.delete(j)
    for g in list(src.geoms):
        if g.contype == 0 and g.conaffinity == 0:
            src.delete(g)
    used = {g.meshname for g in src.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH}
    for m in list(src.meshes):
        if m.name not in used:
            src.delete(m)
    # The hand files' global sizes (njmax ...) would clash with the scene's on attach: use the scene's.
    src.njmax = src.nconmax = -1
    for attr in ("nuser_jnt", "nuser_site", "nuser_tendon", "nuser_actuator", "nuser_sensor",
                 "nuser_body", "nuser_geom", "nuser_cam"):
        setattr(src, attr, -1)


def _hull_quat(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments and the (w, x, y, z) rotation of the principal axes of a 3x3 inertia."""
    evals, evecs = np.linalg.eigh(np.asarray(inertia, dtype=np.float64))
    if np.linalg.det(evecs) < 0:
        evecs[:, 0] *= -1
    return np.maximum(evals, 1e-9), Rotation.from_matrix(evecs).as_quat()[[3, 0, 1, 2]]


class MujocoScene:
    """One MuJoCo model holding one hand; objects are swapped in with `set_object` (recompiles)."""

    def __init__(self, spec: HandSpec, physics: PhysicsConfig | None = None,
                 config: MujocoConfig | dict | None = None):
        self.spec, self.physics, self.config = spec, PhysicsConfig.make(physics), MujocoConfig.make(config)
        self.asset = None
        ratio = self.config.sim_hz / self.physics.control_hz
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"MujocoConfig.sim_hz={self.config.sim_hz} must be a multiple of "
                             f"PhysicsConfig.control_hz={self.physics.control_hz}")
        self.substeps = int(round(ratio))
        self.n_steps = 0
        self.tree_joints = list(spec.tree.active_joint_names)
        self._mjspec = self._build_spec()
        self._object_meshes: list[str] = []
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.asset = None
        self._compile()
        self.park_hand()

    # --- building ------------------------------------------------------------------------------
    def _build_spec(self) -> mujoco.MjSpec:
        cfg, ph, spec = self.config, self.physics, self.spec
        s = mujoco.MjSpec()
        s.option.timestep = 1.0 / cfg.sim_hz
        s.option.gravity = [0.0, 0.0, 0.0]  # the protocol applies every load to the object
        s.option.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{cfg.integrator.upper()}")
        s.option.cone = getattr(mujoco.mjtCone, f"mjCONE_{cfg.cone.upper()}")
        s.option.impratio = cfg.impratio
        s.option.noslip_iterations = cfg.noslip_iterations
        s.option.iterations = cfg.iterations
        s.option.tolerance = cfg.tolerance
        s.memory = int(cfg.arena_mb) << 20
        # MuJoCo silently resets a simulation that blows up; a judge must not: the poses stay
        # non-finite and the trial's drift checks fail the grasp.
        s.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
        if not cfg.multiccd:
            s.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_MULTICCD
        s.compiler.degree = False
        s.compiler.balanceinertia = True  # some Allegro URDF inertias break A + B >= C; MuJoCo refuses them

        src = MODEL_SOURCES[spec.name]() if spec.name in MODEL_SOURCES else _tree_spec(spec.tree)
        _clean_hand(src, set(self.tree_joints))
        root = src.body(spec.tree.root)
        if root is None:
            raise ValueError(f"hand {spec.name}: the MuJoCo model has no body {spec.tree.root!r}")
        s.worldbody.add_frame().attach_body(root, HAND, "")
        hand = s.body(HAND + spec.tree.root)
        hand.pos, hand.quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]  # the wrist joints place it
        axes = np.eye(3)
        for i, name in enumerate(WRIST_JOINTS):  # x, y, z slides then x, y, z hinges, in this order:
            j = hand.add_joint()  # MuJoCo composes a body's joints in order = intrinsic XYZ Euler
            j.name, j.axis = HAND + name, axes[i % 3]
            j.type = mujoco.mjtJoint.mjJNT_SLIDE if i < 3 else mujoco.mjtJoint.mjJNT_HINGE
            j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        # Every joint the scene drives: wrist first, then the tree's, as in the PhysX articulation.
        d = spec.drive
        self._gains = []
        for name in (*WRIST_JOINTS, *self.tree_joints):
            wrist = name in WRIST_JOINTS
            kp, kv, fmax = ((ph.wrist_stiffness, ph.wrist_damping, ph.wrist_force_limit) if wrist
                            else (d.stiffness, d.damping, d.force_limit))
            j = s.joint(HAND + name)
            j.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
            if cfg.drive_armature:
                h = 1.0 / cfg.sim_hz
                j.armature = j.armature + h * kv + h * h * kp
            a = s.add_actuator()
            a.name, a.target, a.trntype = HAND + name, HAND + name, mujoco.mjtTrn.mjTRN_JOINT
            a.gaintype, a.biastype = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_NONE
            a.gainprm[0] = 1.0  # a motor: control_step computes the PD force itself
            a.ctrllimited = a.forcelimited = mujoco.mjtLimited.mjLIMITED_FALSE
            self._gains.append((kp, kv, fmax))
        for g in s.geoms:
            self._contact_params(g, HAND_BITS)
        ground = s.worldbody.add_geom()
        ground.name, ground.type, ground.size = "ground", mujoco.mjtGeom.mjGEOM_PLANE, [0, 0, 1]
        self._contact_params(ground, GROUND_BITS)
        body = s.worldbody.add_body()
        body.name = OBJECT_BODY
        body.add_freejoint().name = "object_free"
        body.explicitinertial, body.mass, body.inertia = True, 0.1, [1e-4] * 3  # until set_object
        return s

    def _contact_params(self, g, bits: tuple[int, int]) -> None:
        cfg = self.config
        g.contype, g.conaffinity = bits
        g.condim = cfg.condim
        g.friction = [self.physics.friction, cfg.torsional_friction, 0.0001]
        g.margin, g.gap = cfg.force_margin / 2, max(cfg.contact_margin - cfg.force_margin, 0.0) / 2
        g.solref, g.solimp = list(cfg.solref), list(cfg.solimp)

    def _compile(self) -> None:
        self.model = self._mjspec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        self._obj_body = bid(OBJECT_BODY)
        self._obj_qadr = m.jnt_qposadr[jid("object_free")]
        self._obj_vadr = m.jnt_dofadr[jid("object_free")]
        names = (*WRIST_JOINTS, *self.tree_joints)
        self._qadr = np.array([m.jnt_qposadr[jid(HAND + n)] for n in names])
        self._vadr = np.array([m.jnt_dofadr[jid(HAND + n)] for n in names])
        self._kp, self._kv, self._fmax = (np.array(x) for x in zip(*self._gains))
        # tree link name -> body id (the hand's bodies are the tree's links, prefixed)
        self._body_ids = {m.body(i).name[len(HAND):]: i for i in range(m.nbody) if m.body(i).name.startswith(HAND)}
        self._link_of_body = {i: n for n, i in self._body_ids.items()}
        self._hand_geom = np.array([b in self._link_of_body for b in m.geom_bodyid])
        self._obj_geom = m.geom_bodyid == self._obj_body
        self._targets = self.data.qpos[self._qadr].copy()
        mujoco.mj_forward(m, self.data)

    # --- the Scene interface -----------------------------------------------------------------
    @property
    def object_origin(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.physics.object_height])

    def set_object(self, asset) -> None:
        """Put `asset` in the scene (replacing the previous one): its hulls, its real mass and inertia."""
        self.asset = asset
        s = self._mjspec
        body = s.body(OBJECT_BODY)
        for g in list(body.geoms):
            s.delete(g)
        for name in self._object_meshes:
            s.delete(s.mesh(name))
        self._object_meshes = []
        for k, hull in enumerate(asset.collision_hulls):
            mesh = s.add_mesh()
            mesh.name = f"object_hull_{k}"
            mesh.uservert = np.asarray(hull, dtype=np.float64).ravel()  # MuJoCo takes their convex hull
            self._object_meshes.append(mesh.name)
            g = body.add_geom()
            g.type, g.meshname = mujoco.mjtGeom.mjGEOM_MESH, mesh.name
            self._contact_params(g, OBJECT_BITS)
        moments, quat = _hull_quat(asset.inertia)
        body.explicitinertial = True
        body.mass = float(asset.mass)
        body.ipos = np.asarray(asset.center_mass, dtype=np.float64)
        body.iquat, body.inertia = quat, moments
        state = self.get_state()
        self._compile()
        self.set_state(state)
        self.asset = asset
        self.place_object()

    def object_mass(self) -> float:
        return float(self.model.body_mass[self._obj_body])

    def place_object(self, pose: np.ndarray | None = None) -> None:
        """Teleport the object (default: upright at `object_origin`), at rest."""
        T = np.eye(4)
        T[:3, 3] = self.object_origin
        T = T if pose is None else np.asarray(pose, dtype=np.float64)
        a, v, d = self._obj_qadr, self._obj_vadr, self.data
        d.qpos[a:a + 3] = T[:3, 3]
        d.qpos[a + 3:a + 7] = Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
        d.qvel[v:v + 6] = 0.0
        self._teleported()

    def park_hand(self) -> None:
        """The hand 1.5 m above the object, out of the way between trials."""
        T = np.eye(4)
        T[:3, 3] = self.object_origin + np.array([0.0, 0.0, 1.5])
        self.set_hand(T, np.zeros(len(self.tree_joints)))

    def set_hand(self, T_world: np.ndarray, tree_q: np.ndarray) -> None:
        """Teleport the wrist to `T_world` and the tree joints to `tree_q`, at rest, drives holding there."""
        q = self._joint_targets(T_world, tree_q, unwrap=False)
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._vadr] = 0.0
        self._targets = q
        self._teleported()

    def set_targets(self, T_world: np.ndarray, tree_q: np.ndarray) -> None:
        self._targets = self._joint_targets(T_world, tree_q, unwrap=True)

    def _joint_targets(self, T_world: np.ndarray, tree_q: np.ndarray, unwrap: bool) -> np.ndarray:
        tree_q = np.asarray(tree_q, dtype=np.float64)
        if tree_q.shape != (len(self.tree_joints),):
            raise ValueError(f"tree_q has shape {tree_q.shape}; {self.spec.name} has {len(self.tree_joints)} tree joints")
        q = np.concatenate([wrist_qpos(np.asarray(T_world, dtype=np.float64)), tree_q])
        if unwrap:  # the same rotation with each Euler angle within pi of the current target: no 2 pi spin
            prev = self._targets[3:6]
            q[3:6] = prev + (q[3:6] - prev + np.pi) % (2 * np.pi) - np.pi
        return q

    def _teleported(self) -> None:
        """After a teleport: forget the solver's warm start (history) and update positions."""
        self.data.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def control_step(self, object_force: np.ndarray | None = None) -> None:
        """Advance one control period with the drive targets held and a constant world force on the
        object's centre of mass.

        Drives are PhysX's force-limited PD drives, force = clip(kp (target - q) - kv qd, +-limit),
        computed each engine step and applied by motors; `MujocoConfig.drive_armature` makes the step
        implicit (stable for the stiff wrist and the light fingers)."""
        m, d = self.model, self.data
        f = np.zeros(3) if object_force is None else np.asarray(object_force, dtype=np.float64)
        d.xfrc_applied[self._obj_body, :3] = f
        kp, kv, fmax = self._kp, self._kv, self._fmax
        for _ in range(self.substeps):
            q, v = d.qpos[self._qadr], d.qvel[self._vadr]
            d.ctrl[:] = np.clip(kp * (self._targets - q) - kv * v, -fmax, fmax)
            mujoco.mj_step(m, d)
        if any(d.warning[w].number for w in _FULL):
            raise RuntimeError(f"MuJoCo ran out of its arena on {self.asset.object_id if self.asset else 'the object'} "
                               f"(contacts dropped): raise engine_config={{'arena_mb': ...}} above "
                               f"{self.config.arena_mb}")
        self.n_steps += self.substeps
        d.xfrc_applied[self._obj_body, :3] = 0.0

    def object_pose(self) -> np.ndarray:
        return self._pose(self._obj_body)

    def link_pose(self, name: str) -> np.ndarray:
        if name not in self._body_ids:
            raise KeyError(f"{name!r} is not a body of the {self.spec.name} MuJoCo model")
        return self._pose(self._body_ids[name])

    def _pose(self, b: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T

    def tree_q(self) -> np.ndarray:
        """Current tree joint positions (`HandSpec.tree.active_joint_names` order)."""
        return self.data.qpos[self._qadr[6:]].copy()

    def probe_contacts(self) -> list[tuple[str, float, float]]:
        """Contacts of the hand and the object as placed, nothing moved (MuJoCo's collision detection
        runs in `mj_forward`, no step needed)."""
        mujoco.mj_forward(self.model, self.data)
        return self.hand_object_contacts()

    def hand_object_contacts(self) -> list[tuple[str, float, float]]:
        """(hand link, min separation (m, negative = penetration), total normal force (N)) per link with
        a contact within `MujocoConfig.contact_margin` of the object."""
        m, d = self.model, self.data
        out: dict[str, list[float]] = {}
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = c.geom
            if self._obj_geom[g1] and self._hand_geom[g2]:
                hand_geom = g2
            elif self._obj_geom[g2] and self._hand_geom[g1]:
                hand_geom = g1
            else:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            rec = out.setdefault(self._link_of_body[m.geom_bodyid[hand_geom]], [np.inf, 0.0])
            rec[0] = min(rec[0], float(c.dist))
            rec[1] += abs(float(f6[0])) if c.exclude == 0 else 0.0
        return [(k, v[0], v[1]) for k, v in out.items()]

    _STATE = mujoco.mjtState.mjSTATE_INTEGRATION

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The complete dynamic state (positions, velocities, warm start, controls, applied forces) and the drive targets."""
        buf = np.empty(mujoco.mj_stateSize(self.model, self._STATE))
        mujoco.mj_getState(self.model, self.data, buf, self._STATE)
        return buf, self._targets.copy()

    def set_state(self, state: tuple[np.ndarray, np.ndarray]) -> None:
        buf, targets = state
        if len(buf) != mujoco.mj_stateSize(self.model, self._STATE):
            raise ValueError("set_state: the state was taken from a different model")
        mujoco.mj_setState(self.model, self.data, np.asarray(buf), self._STATE)
        self._targets = np.asarray(targets, dtype=np.float64).copy()
        mujoco.mj_forward(self.model, self.data)

    def reset(self) -> None:
        """Fresh dynamic state (same hand, same object): no solver history survives earlier trials."""
        mujoco.mj_resetData(self.model, self.data)
        self._targets = self.data.qpos[self._qadr].copy()
        self.place_object()
        self.park_hand()

    def close(self) -> None:
        self.model = self.data = None
        self._mjspec = None
