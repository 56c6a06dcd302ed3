"""Batched, differentiable forward kinematics in torch, built from a hand's `KinematicTree`.

`TorchHand(spec)` turns grasp vectors [x, y, z, rx, ry, rz, q_1 .. q_n] (object frame, metres,
axis-angle radians, joints in `spec.joint_names` order) into link poses, surface points and
surface normals, all differentiable with respect to the grasp vector.

- The wrist pose is the pose of the tree ROOT link in the object frame (same as `Grasp.to_matrix`).
- Grasp joints are mapped to tree joints with `spec.drive_matrix` (the Panda's one width value
  drives each finger at width / 2).
- Axis-angle -> rotation uses Rodrigues' formula with Taylor series near zero, so values and
  gradients are finite at a zero rotation.
- Surface points are the fixed set of `hand_points(spec)` (2048 points on the collision geoms).
"""
from __future__ import annotations

import numpy as np
import torch

from .spec import HandSpec
from .surface import hand_points

_SMALL = 1e-6  # squared angle below which the Taylor series is used


def default_device(device=None) -> torch.device:
    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).reshape(*v.shape[:-1], 3, 3)


def axis_angle_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation, differentiable everywhere (incl. r = 0).

    R = I + A K + B K^2 with K = skew(r), A = sin t / t, B = (1 - cos t) / t^2, t = |r|;
    A and B switch to their Taylor series for t^2 < 1e-6 (error < 1e-13).
    """
    t2 = (r * r).sum(-1)
    small = t2 < _SMALL
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2s)
    A = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(t) / t)
    B = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(t)) / t2s)
    K = skew(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand(K.shape)
    return eye + A[..., None, None] * K + B[..., None, None] * (K @ K)


class TorchHand:
    """Forward kinematics of one hand for a batch of grasp vectors."""

    def __init__(self, spec: HandSpec, device=None, dtype: torch.dtype = torch.float32):
        self.spec = spec
        self.device = default_device(device)
        self.dtype = dtype
        tree = spec.tree
        self.link_names: list[str] = list(tree.links)
        idx = {n: i for i, n in enumerate(self.link_names)}
        active = tree.active_joint_names
        kw = dict(device=self.device, dtype=dtype)
        # per joint (topological order): parent index, child index, type, axis, origin, active column
        self._parent = [idx[j.parent] for j in tree.joints]
        self._child = [idx[j.child] for j in tree.joints]
        self._type = [j.type for j in tree.joints]
        self._active = [active.index(j.name) if j.type != "fixed" else -1 for j in tree.joints]
        self._origin = torch.tensor(np.stack([j.origin for j in tree.joints]) if tree.joints else np.zeros((0, 4, 4)), **kw)
        self._axis = torch.tensor(np.stack([j.axis for j in tree.joints]) if tree.joints else np.zeros((0, 3)), **kw)
        self._root = idx[tree.root]
        self.drive_matrix = torch.tensor(spec.drive_matrix, **kw)  # (n_tree_active, n_joints)
        hp = hand_points(spec)
        self.point_link_names: list[str] = list(hp.link_names)
        self.point_link_index = torch.as_tensor(hp.link_index, dtype=torch.long, device=self.device)
        self._point_tree_index = torch.as_tensor([idx[hp.link_names[k]] for k in hp.link_index],
                                                 dtype=torch.long, device=self.device)
        self._points = torch.tensor(hp.points, **kw)
        self._normals = torch.tensor(hp.normals, **kw)

    @property
    def n_points(self) -> int:
        return int(self._points.shape[0])

    def _as_batch(self, grasp) -> torch.Tensor:
        g = torch.as_tensor(grasp, dtype=self.dtype, device=self.device)
        if g.ndim == 1:
            g = g[None]
        if g.shape[-1] != self.spec.grasp_dim:
            raise ValueError(f"grasp for {self.spec.name!r} must have {self.spec.grasp_dim} values, got {g.shape[-1]}")
        return g

    def wrist_matrix(self, grasp: torch.Tensor) -> torch.Tensor:
        """(B, 4, 4) root-link pose in the object frame."""
        g = self._as_batch(grasp)
        B = g.shape[0]
        top = torch.cat([axis_angle_to_matrix(g[:, 3:6]), g[:, :3, None]], dim=-1)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=g.dtype, device=g.device).expand(B, 1, 4)
        return torch.cat([top, bottom], dim=1)

    def tree_q(self, grasp: torch.Tensor) -> torch.Tensor:
        """(B, n_tree_active) tree joint positions."""
        g = self._as_batch(grasp)
        return g[:, 6:] @ self.drive_matrix.T

    def link_poses(self, grasp: torch.Tensor) -> torch.Tensor:
        """(B, L, 4, 4) pose of every link (order `link_names`) in the object frame."""
        g = self._as_batch(grasp)
        B = g.shape[0]
        q = self.tree_q(g)
        poses: list[torch.Tensor | None] = [None] * len(self.link_names)
        poses[self._root] = self.wrist_matrix(g)
        eye = torch.eye(4, dtype=g.dtype, device=g.device)
        for k in range(len(self._type)):
            T = poses[self._parent[k]] @ self._origin[k]
            jt = self._type[k]
            if jt == "revolute":
                qa = q[:, self._active[k]]
                R = axis_angle_to_matrix(self._axis[k] * qa[:, None])
                J = torch.cat([torch.cat([R, torch.zeros(B, 3, 1, dtype=g.dtype, device=g.device)], -1),
                               eye[3:].expand(B, 1, 4)], 1)
                T = T @ J
            elif jt == "prismatic":
                qa = q[:, self._active[k]]
                J = eye.expand(B, 4, 4).clone()
                J[:, :3, 3] = self._axis[k] * qa[:, None]
                T = T @ J
            else:
                T = T.expand(B, 4, 4)
            poses[self._child[k]] = T
        return torch.stack(poses, dim=1)

    def surface_points(self, grasp: torch.Tensor, link_poses: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 3) hand surface points in the object frame."""
        P = self.link_poses(grasp) if link_poses is None else link_poses
        T = P[:, self._point_tree_index]  # (B, N, 4, 4)
        return (T[..., :3, :3] @ self._points[None, :, :, None])[..., 0] + T[..., :3, 3]

    def surface_normals(self, grasp: torch.Tensor, link_poses: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 3) outward unit normals of the surface points in the object frame."""
        P = self.link_poses(grasp) if link_poses is None else link_poses
        R = P[:, self._point_tree_index, :3, :3]
        return (R @ self._normals[None, :, :, None])[..., 0]

    def link_pose_dict(self, grasp) -> dict[str, np.ndarray]:
        """Poses of one grasp as a {link: 4x4 float64 numpy} dict (for checks and numpy code)."""
        P = self.link_poses(grasp)[0].detach().cpu().double().numpy()
        return {n: P[i] for i, n in enumerate(self.link_names)}
