"""The SAPIEN scene of one grasp trial: a floating hand, one object, a ground plane.

Built with collision shapes only (no visuals, no materials of the renderer), so it runs on machines
without a render device. The hand is an articulation built link by link from its `KinematicTree`:
a fixed world link, six virtual wrist joints (x, y, z prismatic; x, y, z revolute, i.e. intrinsic
XYZ Euler angles), then the hand's own links. All of it goes through PhysX on the CPU.
"""
from __future__ import annotations

import numpy as np
import sapien
from sapien import physx
from scipy.spatial.transform import Rotation

from .hands import HandSpec
from .objects import Asset
from .physics import PhysicsConfig

# Hand shapes share bit 1 of collision group 2: PhysX then never collides them with each other
# (self-collision off for every hand); they still collide with the object and the ground.
HAND_COLLISION_GROUPS = [1, 1, 1 << 1, 0]
OBJECT_COLLISION_GROUPS = [1, 1, 0, 0]
_X_TO_Z = Rotation.from_euler("y", -90, degrees=True).as_matrix()  # SAPIEN capsules run along x
WRIST_JOINTS = ("wrist_x", "wrist_y", "wrist_z", "wrist_rx", "wrist_ry", "wrist_rz")


def _pose(T: np.ndarray) -> sapien.Pose:
    return sapien.Pose(np.asarray(T, dtype=np.float32))


def _axis_frame(axis: np.ndarray) -> np.ndarray:
    """4x4 rotation taking the joint x-axis (SAPIEN convention) onto `axis`."""
    T = np.eye(4)
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    if np.allclose(a, [1, 0, 0]):
        return T
    if np.allclose(a, [-1, 0, 0]):
        T[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
        return T
    T[:3, :3] = Rotation.align_vectors([a], [[1, 0, 0]])[0].as_matrix()
    return T


def wrist_qpos(T_world: np.ndarray) -> np.ndarray:
    """The six virtual wrist joint values that put the hand root at world pose `T_world`."""
    return np.concatenate([T_world[:3, 3], Rotation.from_matrix(T_world[:3, :3]).as_euler("XYZ")])


class GraspScene:
    """One CPU PhysX scene holding one hand; objects are swapped in with `set_object`."""

    def __init__(self, spec: HandSpec, physics: PhysicsConfig):
        self.spec, self.physics = spec, physics
        self.scene = sapien.Scene([physx.PhysxCpuSystem()])
        self.scene.set_timestep(1.0 / physics.sim_hz)
        self.material = physx.PhysxMaterial(physics.friction, physics.friction, physics.restitution)
        self.scene.add_ground(0.0, render=False, material=self.material)
        self.hand = self._build_hand()
        self.links = {l.name: l for l in self.hand.links}
        self.joints = self.hand.active_joints  # 6 wrist joints, then the tree's active joints
        self.object: physx.PhysxRigidDynamicComponent | None = None
        self.object_entity: sapien.Entity | None = None
        self.asset: Asset | None = None
        self.park_hand()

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
        art.set_solver_position_iterations(ph.solver_position_iterations)
        art.set_solver_velocity_iterations(ph.solver_velocity_iterations)
        for link in art.links:
            link.disable_gravity = True  # the hand is held by its wrist; only the object feels gravity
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
        """Put `asset` in the scene (replacing the previous one) with its hulls and its mass."""
        if self.object_entity is not None:
            self.scene.remove_entity(self.object_entity)
        ph = self.physics
        body = physx.PhysxRigidDynamicComponent()
        for hull in asset.collision_hulls:
            shape = physx.PhysxCollisionShapeConvexMesh(np.asarray(hull, dtype=np.float32),
                                                        np.ones(3, dtype=np.float32), self.material)
            shape.set_collision_groups(OBJECT_COLLISION_GROUPS)
            shape.contact_offset, shape.rest_offset = ph.contact_offset, ph.rest_offset
            body.attach(shape)
        mass = min(asset.mass, ph.object_max_mass)
        inertia = asset.inertia * (mass / asset.mass)
        evals, evecs = np.linalg.eigh(inertia)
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
        self.object, self.object_entity, self.asset = body, entity, asset

    # --- state ---------------------------------------------------------------------------
    @property
    def object_origin(self) -> np.ndarray:
        """World position of the object frame at the start of a trial."""
        return np.array([0.0, 0.0, self.physics.object_height])

    def place_object(self, pose: np.ndarray | None = None, gravity: bool = False) -> None:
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
        self.set_targets(q)

    def set_targets(self, q: np.ndarray) -> None:
        for joint, t in zip(self.joints, q):
            joint.set_drive_target(float(t))

    def hand_targets(self, T_world: np.ndarray, tree_q: np.ndarray) -> np.ndarray:
        return np.concatenate([wrist_qpos(T_world), tree_q])

    def object_pose(self) -> np.ndarray:
        return self.object.entity_pose.to_transformation_matrix()

    def link_pose(self, name: str) -> np.ndarray:
        return self.links[name].entity_pose.to_transformation_matrix()

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.scene.step()

    def hand_object_contacts(self, min_impulse: float = 0.0) -> list[tuple[str, float, float]]:
        """(hand link, min separation (m, negative = penetration), total impulse) per touching link."""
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
        return [(k, v[0], v[1]) for k, v in out.items() if v[1] >= min_impulse or v[0] < 0]
