"""The SAPIEN scene of one grasp trial: a floating hand, one object, a ground plane.

Built with collision shapes only (no visuals, no materials of the renderer), so it runs on machines
without a render device. The hand is an articulation built link by link from its `KinematicTree`:
a fixed world link, six virtual wrist joints (x, y, z prismatic; x, y, z revolute, i.e. intrinsic
XYZ Euler angles), then the hand's own links. All of it goes through PhysX on the CPU.
"""
from __future__ import annotations

import warnings
from functools import lru_cache

import numpy as np
import sapien
from sapien import physx
from scipy.spatial.transform import Rotation

from ..hands import HandSpec
from ..objects import Asset
from ..physics import PhysicsConfig

# Hand shapes share bit 1 of collision group 2: PhysX then never collides them with each other
# (self-collision off for every hand); they still collide with the object and the ground.
HAND_COLLISION_GROUPS = [1, 1, 1 << 1, 0]
OBJECT_COLLISION_GROUPS = [1, 1, 0, 0]
_X_TO_Z = Rotation.from_euler("y", -90, degrees=True).as_matrix()  # SAPIEN capsules run along x
WRIST_JOINTS = ("wrist_x", "wrist_y", "wrist_z", "wrist_rx", "wrist_ry", "wrist_rz")


def _pose(T: np.ndarray) -> sapien.Pose:
    return sapien.Pose(np.asarray(T, dtype=np.float32))


def _axis_frame(axis: np.ndarray) -> np.ndarray:
    """4x4 rotation taking the joint x-axis (SAPIEN convention) onto `axis` (read-only: computed once
    per axis, since every trial rebuilds the hand and scipy's align_vectors costs ~0.3 ms a call)."""
    return _axis_frame_of(tuple(float(x) for x in np.asarray(axis).reshape(3)))


@lru_cache(maxsize=None)
def _axis_frame_of(axis: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    if np.allclose(a, [-1, 0, 0]):
        T[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    elif not np.allclose(a, [1, 0, 0]):
        T[:3, :3] = Rotation.align_vectors([a], [[1, 0, 0]])[0].as_matrix()
    T.flags.writeable = False
    return T


def wrist_qpos(T_world: np.ndarray) -> np.ndarray:
    """The six virtual wrist joint values that put the hand root at world pose `T_world`."""
    R = np.ascontiguousarray(T_world[:3, :3], dtype=np.float64)
    return np.concatenate([T_world[:3, 3], _euler_xyz(R.tobytes())])


@lru_cache(maxsize=64)
def _euler_xyz(R_bytes: bytes) -> np.ndarray:
    """Intrinsic XYZ Euler angles of a rotation matrix (its bytes: a trial drives the wrist through
    hundreds of control periods at a handful of orientations, so each is converted once)."""
    R = np.frombuffer(R_bytes, dtype=np.float64).reshape(3, 3)
    with warnings.catch_warnings():  # at gimbal lock scipy picks an equivalent triple: still exact
        warnings.simplefilter("ignore", UserWarning)
        euler = Rotation.from_matrix(R).as_euler("XYZ")
    euler.flags.writeable = False
    return euler


class GraspScene:
    """One CPU PhysX scene holding one hand and one object: the default engine of the trial protocols.

    It implements the engine interface `mg_env.engines.Scene`: teleports, drive targets,
    `control_step(object_force)`, poses, contacts, state. The scene has no gravity: the protocols
    apply every load, gravity included, as a force on the object. `reset()` rebuilds the PhysX scene,
    so that a trial depends only on the grasp, the object and the parameters (PhysX keeps contact and
    solver caches across teleports: equal grasps gave different drifts in one scene).

    Every PhysX parameter (rate, solver iterations, contact offsets, material) is in `PhysicsConfig`,
    so `config` (the env's `engine_config`) must be empty.
    """

    def __init__(self, spec: HandSpec, physics: PhysicsConfig | dict | None = None, config: dict | None = None):
        if config:
            raise ValueError(f"engine 'physx' takes no engine_config, got {config!r}: its parameters "
                             "(sim_hz, solver iterations, contact offsets, friction) are in physics=")
        self.spec, self.physics = spec, PhysicsConfig.make(physics)
        self.asset: Asset | None = None
        self.n_steps = 0
        self._build()

    def _build(self) -> None:
        ph = self.physics
        self.scene = sapien.Scene([physx.PhysxCpuSystem()])
        self.scene.set_timestep(1.0 / ph.sim_hz)
        self.material = physx.PhysxMaterial(ph.friction, ph.friction, ph.restitution)
        ground = self.scene.add_ground(0.0, render=False, material=self.material)
        self._set_offsets(ground.find_component_by_type(physx.PhysxRigidStaticComponent).collision_shapes)
        self.hand = self._build_hand()
        self.links = {l.name: l for l in self.hand.links}
        self.joints = self.hand.active_joints  # 6 wrist joints, then the tree's active joints
        self.object: physx.PhysxRigidDynamicComponent | None = None
        self.object_entity: sapien.Entity | None = None
        if self.asset is not None:
            self.set_object(self.asset)
        self.park_hand()

    def reset(self) -> None:
        """A freshly built scene (same hand, same object): no state survives from earlier trials."""
        self._build()

    def close(self) -> None:
        self.scene = self.hand = self.object = self.object_entity = None
        self.links = {}

    def _set_offsets(self, shapes) -> None:
        for shape in shapes:
            shape.contact_offset, shape.rest_offset = self.physics.contact_offset, self.physics.rest_offset

    # --- building ------------------------------------------------------------------------
    def _build_hand(self) -> physx.PhysxArticulation:
        spec, ph = self.spec, self.physics
        tree = spec.tree
        b = self.scene.create_articulation_builder()
        world = b.create_link_builder()
        world.set_name("world")
        parent = world
        axes = np.eye(3)
        for i, name in enumerate(WRIST_JOINTS):
            lb = b.create_link_builder(parent)
            last = i == len(WRIST_JOINTS) - 1
            lb.set_name(tree.root if last else f"{name}_link")
            F = _axis_frame(axes[i % 3])
            jtype = "prismatic" if i < 3 else "revolute"
            limit = [-1e3, 1e3] if i < 3 else [-np.inf, np.inf]
            lb.set_joint_properties(jtype, [limit], _pose(F), _pose(F))
            lb.set_joint_name(name)
            if not last:
                lb.set_mass_and_inertia(0.05, sapien.Pose(), np.full(3, 1e-5))
            parent = lb
        builders = {tree.root: parent}
        for j in tree.joints:
            lb = b.create_link_builder(builders[j.parent])
            lb.set_name(j.child)
            F = _axis_frame(j.axis)
            if j.type == "fixed":
                lb.set_joint_properties("fixed", [], _pose(j.origin), sapien.Pose())
            else:
                lb.set_joint_properties(j.type, [[j.lower, j.upper]], _pose(j.origin @ F), _pose(F))
            lb.set_joint_name(j.name)
            builders[j.child] = lb
        for name, lb in builders.items():
            link = tree.links[name]
            for g in link.geoms:
                self._add_geom(lb, g)
            lb.collision_groups = HAND_COLLISION_GROUPS
            mass = link.mass if link.mass > 0 else 0.01
            lb.set_mass_and_inertia(mass, sapien.Pose(link.com.astype(np.float32)),
                                    np.maximum(np.asarray(link.inertia, dtype=np.float32), 1e-7))
        art = b.build(fix_root_link=True)
        for link in art.links:
            self._set_offsets(link.collision_shapes)
        art.set_solver_position_iterations(ph.solver_position_iterations)
        art.set_solver_velocity_iterations(ph.solver_velocity_iterations)
        for link in art.links:
            link.disable_gravity = True  # the hand is held by its wrist; loads act on the object only
        for k, joint in enumerate(art.active_joints):
            if k < 6:
                joint.set_drive_properties(ph.wrist_stiffness, ph.wrist_damping, ph.wrist_force_limit, "force")
            else:
                d = spec.drive
                joint.set_drive_properties(d.stiffness, d.damping, d.force_limit, "force")
        return art

    def _add_geom(self, lb, g) -> None:
        m, pose = self.material, g.pose
        if g.type == "box":
            lb.add_box_collision(_pose(pose), g.size.astype(np.float32), material=m)
        elif g.type == "sphere":
            lb.add_sphere_collision(_pose(pose), float(g.size[0]), material=m)
        elif g.type in ("capsule", "cylinder"):
            T = pose.copy()
            T[:3, :3] = pose[:3, :3] @ _X_TO_Z
            add = lb.add_capsule_collision if g.type == "capsule" else lb.add_cylinder_collision
            add(_pose(T), float(g.size[0]), float(g.size[1]), material=m)
        elif g.type == "mesh":
            lb.add_convex_collision_from_file(g.mesh_path, _pose(pose), tuple(float(s) for s in g.size), material=m)

    def set_object(self, asset: Asset) -> None:
        """Put `asset` in the scene (replacing the previous one) with its hulls and its real mass."""
        if self.object_entity is not None:
            self.scene.remove_entity(self.object_entity)
        body = physx.PhysxRigidDynamicComponent()
        for hull in asset.collision_hulls:
            shape = physx.PhysxCollisionShapeConvexMesh(np.asarray(hull, dtype=np.float32),
                                                        np.ones(3, dtype=np.float32), self.material)
            shape.set_collision_groups(OBJECT_COLLISION_GROUPS)
            body.attach(shape)
        self._set_offsets(body.collision_shapes)
        mass = float(asset.mass)
        evals, evecs = np.linalg.eigh(asset.inertia)
        if np.linalg.det(evecs) < 0:
            evecs[:, 0] *= -1
        body.mass = mass
        body.cmass_local_pose = sapien.Pose(asset.center_mass.astype(np.float32),
                                            Rotation.from_matrix(evecs).as_quat()[[3, 0, 1, 2]].astype(np.float32))
        body.inertia = np.maximum(evals, 1e-9).astype(np.float32)
        entity = sapien.Entity()
        entity.name = asset.object_id
        entity.add_component(body)
        self.scene.add_entity(entity)
        body.disable_gravity = True  # the protocols apply the object's weight as a force
        self.object, self.object_entity, self.asset = body, entity, asset

    def object_mass(self) -> float:
        return float(self.object.mass)

    # --- state ---------------------------------------------------------------------------
    @property
    def object_origin(self) -> np.ndarray:
        """World position of the object frame at the start of a trial."""
        return np.array([0.0, 0.0, self.physics.object_height])

    def place_object(self, pose: np.ndarray | None = None, gravity: bool = False) -> None:
        """Teleport the object (default: upright at `object_origin`) at rest. `gravity` is for scenes
        outside the protocols (objects resting on the ground); the protocols apply loads as forces."""
        T = np.eye(4)
        T[:3, 3] = self.object_origin
        self.object.entity_pose = _pose(T if pose is None else pose)
        self.object.linear_velocity = np.zeros(3)
        self.object.angular_velocity = np.zeros(3)
        self.object.disable_gravity = not gravity
        self.object.wake_up()

    def rest_on_ground(self, clearance: float = 0.001) -> np.ndarray:
        """Put the object upright just above the ground, gravity on; returns its pose."""
        low = min(float(np.asarray(h)[:, 2].min()) for h in self.asset.collision_hulls)
        T = np.eye(4)
        T[2, 3] = -low + clearance
        self.place_object(T, gravity=True)
        return T

    def park_hand(self) -> None:
        """Move the hand 1.5 m above the object, out of the way between trials."""
        T = np.eye(4)
        T[:3, 3] = self.object_origin + np.array([0.0, 0.0, 1.5])
        self.set_hand(T, np.zeros(len(self.joints) - 6))

    def set_hand(self, T_world: np.ndarray, tree_q: np.ndarray) -> None:
        """Teleport the hand: wrist at `T_world`, tree joints at `tree_q`, drives holding there."""
        q = np.concatenate([wrist_qpos(T_world), tree_q]).astype(np.float32)
        self.hand.set_qpos(q)
        self.hand.set_qvel(np.zeros_like(q))
        self._drive_to(q)

    def set_targets(self, T_world: np.ndarray, tree_q: np.ndarray) -> None:
        """Drive targets: the wrist towards world pose `T_world`, tree joints towards `tree_q`."""
        self._drive_to(np.concatenate([wrist_qpos(T_world), tree_q]))

    def _drive_to(self, q: np.ndarray) -> None:
        for joint, t in zip(self.joints, q):
            joint.set_drive_target(float(t))

    def object_pose(self) -> np.ndarray:
        return self.object.entity_pose.to_transformation_matrix()

    def link_pose(self, name: str) -> np.ndarray:
        return self.links[name].entity_pose.to_transformation_matrix()

    def step(self, n: int = 1, object_force: np.ndarray | None = None) -> None:
        """`n` PhysX steps; `object_force` (N, world) acts on the object's centre of mass in each."""
        f = None if object_force is None else np.asarray(object_force, dtype=np.float32)
        for _ in range(n):
            if f is not None:
                self.object.add_force_torque(f, np.zeros(3, dtype=np.float32))
            self.scene.step()
        self.n_steps += n

    def control_step(self, object_force: np.ndarray | None = None) -> None:
        """One control period (1 / control_hz) with the current drive targets."""
        self.step(self.physics.substeps, object_force)

    def probe_contacts(self) -> list[tuple[str, float, float]]:
        """Contacts of the hand and the object as they are placed now, nothing moved: the object is
        kinematic for one PhysX step (PhysX reports contacts only after a step)."""
        self.object.kinematic = True
        self.object.kinematic_target = self.object.entity_pose
        self.scene.step()
        self.n_steps += 1
        contacts = self.hand_object_contacts()
        self.object.kinematic = False
        return contacts

    def tree_q(self) -> np.ndarray:
        return np.asarray(self.hand.get_qpos()[6:], dtype=np.float64)

    def get_state(self) -> tuple:
        o = self.object
        return (self.hand.get_qpos(), self.hand.get_qvel(), [j.get_drive_target() for j in self.joints],
                o.entity_pose, o.linear_velocity, o.angular_velocity)

    def set_state(self, state: tuple) -> None:
        qpos, qvel, targets, pose, v, w = state
        self.hand.set_qpos(qpos)
        self.hand.set_qvel(qvel)
        for joint, t in zip(self.joints, targets):
            joint.set_drive_target(t)
        self.object.entity_pose = pose
        self.object.linear_velocity, self.object.angular_velocity = v, w
        self.object.wake_up()

    def hand_object_contacts(self) -> list[tuple[str, float, float]]:
        """(hand link, min separation (m, negative = penetration), total impulse) per link that PhysX
        reports near the object (closer than the two contact offsets); `mg_env.protocols` decides
        which of them touch."""
        out: dict[str, list[float]] = {}
        obj = self.object
        for c in self.scene.get_contacts():
            b0, b1 = c.bodies
            if b0 is obj:
                other = b1
            elif b1 is obj:
                other = b0
            else:
                continue
            if not isinstance(other, physx.PhysxArticulationLinkComponent):
                continue
            if not c.points:
                continue
            sep = min(p.separation for p in c.points)
            imp = float(sum(np.linalg.norm(p.impulse) for p in c.points))
            rec = out.setdefault(other.name, [np.inf, 0.0])
            rec[0] = min(rec[0], sep)
            rec[1] += imp
        return [(k, v[0], v[1]) for k, v in out.items()]
