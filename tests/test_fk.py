"""TorchHand forward kinematics: agrees with SAPIEN and with the numpy reference; gradients flow."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mg_env.hands import get_hand
from mg_env.hands.fk import TorchHand, axis_angle_to_matrix
from mg_env.hands.surface import hand_points

HANDS = ["allegro", "shadow", "panda"]


def _random_grasps(spec, n, seed):
    rng = np.random.default_rng(seed)
    lim = spec.joint_limits
    out = []
    for _ in range(n):
        pos = rng.uniform(-0.2, 0.2, 3) + np.array([0, 0, 0.3])
        rot = Rotation.random(random_state=rng.integers(1 << 30)).as_rotvec()
        q = rng.uniform(lim[:, 0], lim[:, 1])
        out.append(np.concatenate([pos, rot, q]))
    return np.stack(out)


def _rot_err(Ra, Rb):
    return np.linalg.norm(Rotation.from_matrix(Ra.T @ Rb).as_rotvec())


@pytest.mark.parametrize("hand", HANDS)
def test_matches_sapien(hand):
    from mg_env.physics import PhysicsConfig
    from mg_env.engines.physx import GraspScene

    spec = get_hand(hand)
    scene = GraspScene(spec, PhysicsConfig())
    th = TorchHand(spec, device="cpu", dtype=torch.float64)
    G = _random_grasps(spec, 4, seed=1)
    P = th.link_poses(torch.as_tensor(G)).numpy()
    for b, g in enumerate(G):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(g[3:6]).as_matrix()
        T[:3, 3] = g[:3]
        scene.set_hand(T, spec.tree_qpos(g[6:]))
        for i, name in enumerate(th.link_names):
            S = scene.link_pose(name)
            assert np.linalg.norm(S[:3, 3] - P[b, i, :3, 3]) < 1e-3, (hand, name)
            assert _rot_err(S[:3, :3], P[b, i, :3, :3]) < 1e-2, (hand, name)


@pytest.mark.parametrize("hand", HANDS)
def test_matches_numpy_reference(hand):
    spec = get_hand(hand)
    th = TorchHand(spec, device="cpu", dtype=torch.float64)
    G = _random_grasps(spec, 3, seed=2)
    P = th.link_poses(torch.as_tensor(G)).numpy()
    names = spec.tree.active_joint_names
    hp = hand_points(spec)
    pts = th.surface_points(torch.as_tensor(G)).numpy()
    nrm = th.surface_normals(torch.as_tensor(G)).numpy()
    for b, g in enumerate(G):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(g[3:6]).as_matrix()
        T[:3, 3] = g[:3]
        ref = spec.tree.link_poses(dict(zip(names, spec.tree_qpos(g[6:]))), T)
        for i, name in enumerate(th.link_names):
            np.testing.assert_allclose(P[b, i], ref[name], atol=1e-9)
        np.testing.assert_allclose(pts[b], hp.posed(ref), atol=1e-9)
        R = np.stack([ref[hp.link_names[k]][:3, :3] for k in hp.link_index])
        np.testing.assert_allclose(nrm[b], np.einsum("nij,nj->ni", R, hp.normals), atol=1e-9)
    assert pts.shape == (3, th.n_points, 3)
    assert th.point_link_index.max().item() < len(th.point_link_names)


def test_panda_fingers_follow_width():
    spec = get_hand("panda")
    th = TorchHand(spec, device="cpu", dtype=torch.float64)
    P = th.link_pose_dict(torch.tensor([0, 0, 0, 0, 0, 0, 0.08], dtype=torch.float64))
    d = np.linalg.norm(P["panda_leftfinger"][:3, 3] - P["panda_rightfinger"][:3, 3])
    assert d == pytest.approx(0.08, abs=1e-9)


def test_rodrigues_safe_at_zero():
    r = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    R = axis_angle_to_matrix(r)
    R.sum().backward()
    assert torch.allclose(R, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    assert torch.isfinite(r.grad).all()
    v = torch.tensor([[1e-5, -2e-5, 3e-4], [0.3, -1.2, 2.0]], dtype=torch.float64)
    np.testing.assert_allclose(axis_angle_to_matrix(v).numpy(), Rotation.from_rotvec(v.numpy()).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("hand", ["allegro", "panda"])
def test_gradients_finite_difference(hand):
    spec = get_hand(hand)
    th = TorchHand(spec, device="cpu", dtype=torch.float64)
    g0 = torch.as_tensor(_random_grasps(spec, 1, seed=3)[0])
    w = torch.randn(th.n_points, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def f(g):
        return (th.surface_points(g[None])[0] * w).sum()

    g = g0.clone().requires_grad_(True)
    f(g).backward()
    eps = 1e-6
    for k in [0, 4, 6, spec.grasp_dim - 1]:
        e = torch.zeros_like(g0)
        e[k] = eps
        fd = (f(g0 + e) - f(g0 - e)) / (2 * eps)
        assert g.grad[k].item() == pytest.approx(fd.item(), rel=1e-5, abs=1e-7), k


def test_default_device():
    th = TorchHand(get_hand("panda"))
    assert th.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
