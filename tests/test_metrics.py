"""Metrics with known answers: Chamfer distance, penetration, Q1, contact annotation and texts."""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from mg_env.grasp import Grasp
from mg_env.hands import get_hand
from mg_env.hands.fk import TorchHand
from mg_env.metrics import (ContactRecord, chamfer_cm, chamfer_points_cm, contact_text_detailed,
                            contact_text_general, grasp_metrics, penetration_cm, points_in_hand_depth_cm,
                            points_in_object_depth_cm, q1, q1_from_contacts)
from mg_env.metrics.geometry import link_poses
from mg_env.objects import Asset

PANDA = get_hand("panda")
DOWN = Rotation.from_euler("x", 180, degrees=True)  # gripper approach (+z of panda_hand) -> world -z
FROM_X = Rotation.from_euler("y", -90, degrees=True)  # approach -> world -x
PAD = 0.104  # m: fingertip pad centre along +z of panda_hand (checked in test_panda_pad_geometry)


def _mug(rotation: Rotation | None = None) -> Asset:
    """A 'mug' of two boxes: body (8 x 7 x 10 cm) at the origin, handle (2.5 x 2 x 6 cm) at x = 5.75 cm."""
    body = trimesh.creation.box(extents=(0.08, 0.07, 0.10))
    handle = trimesh.creation.box(extents=(0.025, 0.02, 0.06))
    handle.apply_translation((0.0575, 0, 0))
    mesh = trimesh.util.concatenate([body, handle])
    if rotation is not None:
        T = np.eye(4)
        T[:3, :3] = rotation.as_matrix()
        mesh.apply_transform(T)
    return Asset("test_mug", "mug", mesh, np.r_[np.zeros(12), np.ones(12)], ["body", "handle"])


def _panda(R: Rotation, pad_centre, width) -> np.ndarray:
    """Panda grasp vector whose fingertip pads are centred at `pad_centre`."""
    pos = np.asarray(pad_centre) - R.apply([0, 0, PAD])
    return np.r_[pos, R.as_rotvec(), width]


def _rotate_grasp(v, R: Rotation) -> np.ndarray:
    return np.r_[R.apply(v[:3]), (R * Rotation.from_rotvec(v[3:6])).as_rotvec(), v[6:]]


@pytest.fixture(scope="module")
def mug():
    return _mug()


def test_panda_pad_geometry():
    P = TorchHand(PANDA, device="cpu").link_pose_dict(np.r_[np.zeros(6), 0.04])
    pts = __import__("mg_env.hands.surface", fromlist=["hand_points"]).hand_points(PANDA)
    left = pts.points[pts.link_index == pts.link_names.index("panda_leftfinger")] @ P["panda_leftfinger"][:3, :3].T \
        + P["panda_leftfinger"][:3, 3]
    assert left[:, 1].min() == pytest.approx(0.02, abs=1e-4)  # inner face at y = width / 2
    assert left[:, 2].max() == pytest.approx(PAD + 0.009, abs=1e-3)  # pad: z in [0.094, 0.113]


# --- Chamfer -------------------------------------------------------------------------------------
def test_chamfer_self_and_shift():
    g = Grasp("allegro", [0.0, 0.02, 0.1], [0.3, -0.2, 1.0], get_hand("allegro").open_pose)
    assert chamfer_cm(g, g) == 0.0
    h = Grasp("allegro", g.position + [0.01, 0, 0], g.rotation, g.joints)
    # A shifted surface finds nearer neighbours on itself (faces parallel to the shift), so the CD of
    # a 1 cm shift is below 1 cm (0.56 cm for this Allegro pose), and grows with the shift.
    cd1 = chamfer_cm(g, h)
    assert 0.4 < cd1 <= 1.0 + 1e-6
    h2 = Grasp("allegro", g.position + [0.02, 0, 0], g.rotation, g.joints)
    assert cd1 < chamfer_cm(g, h2) <= 2.0 + 1e-6
    # on a sparse set (spacing 10 cm) a 1 cm shift gives exactly 1 cm
    s = np.stack(np.meshgrid(*[np.arange(4) * 0.1] * 3), -1).reshape(-1, 3)
    assert chamfer_points_cm(s, s + [0.01, 0, 0]) == pytest.approx(1.0, rel=1e-9)
    with pytest.raises(ValueError):
        chamfer_cm(g, Grasp("panda", np.zeros(3), np.zeros(3), [0.04]))


# --- penetration ---------------------------------------------------------------------------------
def test_penetration_point_set(mug):
    # body top face at z = 0.05: a point 5 mm below it is 0.5 cm deep; points outside count 0
    assert points_in_object_depth_cm([[0.0, 0.0, 0.045], [0, 0, 0.2]], mug) == pytest.approx(0.5, abs=1e-4)
    assert points_in_object_depth_cm([[0, 0, 0.2]], mug) == 0.0
    # an object point 3 mm inside the palm-side face of a fingertip pad box
    P = link_poses(PANDA, np.r_[np.zeros(6), 0.08])
    T = P["panda_leftfinger"]
    inner = T[:3, :3] @ [0, 0.0 + 0.003, 0.04525] + T[:3, 3]  # pad box y in [-0.00002, 0.01518]
    assert points_in_hand_depth_cm(PANDA, P, [inner, [1, 1, 1]]) == pytest.approx(0.3, abs=0.01)


def test_penetration_grasp(mug):
    free = _panda(DOWN, [0, 0, 0.02], 0.075)  # fingers 2.5 mm outside the body faces y = +-0.035
    assert penetration_cm(PANDA, free, mug) == 0.0
    squeezed = _panda(DOWN, [0, 0, 0.02], 0.064)  # each finger 3 mm into the body
    assert penetration_cm(PANDA, squeezed, mug) == pytest.approx(0.3, abs=0.03)


# --- Q1 ------------------------------------------------------------------------------------------
def test_q1_core_known_cases():
    c = np.zeros(3)
    assert q1_from_contacts([[0, 0, 0.03]], [[0, 0, 1.0]], c) == 0.0  # one contact
    assert q1_from_contacts(np.zeros((0, 3)), np.zeros((0, 3)), c) == 0.0
    # 4 contacts at the vertices of a tetrahedron on a 3 cm sphere, normals outward
    d = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / np.sqrt(3)
    q4 = q1_from_contacts(0.03 * d, d, c)
    assert q4 > 0.05
    # 3 contacts around the equator (120 deg apart): positive with mu = 1
    a = np.deg2rad([0, 120, 240])
    e = np.c_[np.cos(a), np.sin(a), np.zeros(3)]
    assert q1_from_contacts(0.03 * e, e, c) > 0.0
    # all contacts on one side: the origin is outside the wrench hull
    assert q1_from_contacts(0.03 * np.array([d[0], d[0] * 0.9 + 0.1 * d[1]]), [d[0], d[0]], c) == 0.0


def test_q1_rotation_invariant_core():
    d = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) / np.sqrt(3)
    refs = np.stack([np.eye(3)[:2]] * 4)
    q = q1_from_contacts(0.03 * d, d, np.zeros(3), tangent_ref=refs)
    R = Rotation.from_euler("xyz", [0.4, -1.1, 2.3]).as_matrix()
    qr = q1_from_contacts(0.03 * d @ R.T, d @ R.T, np.zeros(3), tangent_ref=refs @ R.T)
    assert qr == pytest.approx(q, rel=1e-6)


def test_q1_grasp_and_scene_rotation(mug):
    pinch = _panda(DOWN, [0, 0, 0.02], 0.075)  # two antipodal finger contacts + palm 8 mm above the top
    q = q1(PANDA, pinch, mug)
    assert q > 0.0
    R = Rotation.from_euler("xyz", [0.7, 0.2, -1.3])
    qr = q1(PANDA, _rotate_grasp(pinch, R), _mug(R))
    # float32 distances can move a point in or out of a tie set (TIE_TOL): equal to ~1 %
    assert qr == pytest.approx(q, rel=0.02)
    # deep penetration -> 0
    assert q1(PANDA, _panda(DOWN, [0, 0, 0.02], 0.05), mug) == 0.0


# --- contacts and text ---------------------------------------------------------------------------
def test_contact_text_handle_vs_body(mug):
    on_handle = _panda(FROM_X, [0.0575, 0, 0], 0.021)  # handle is 2 cm thick along y
    m = grasp_metrics(PANDA, on_handle, mug)
    assert m["contacts"]["fingers"] == {"left": ["handle"], "right": ["handle"]}
    assert m["contact_text_detailed"] == "Both fingers pinch the handle of the mug."
    assert m["contact_text_general"] == "Both fingers pinch the handle of the mug."
    on_body = _panda(DOWN, [0, 0, 0.02], 0.075)
    m = grasp_metrics(PANDA, on_body, mug)
    assert m["contacts"]["fingers"] == {"left": ["body"], "right": ["body"]}
    assert "handle" not in m["contact_text_detailed"]
    assert m["contact_text_general"] == "Both fingers pinch the body of the mug."
    # width 7.8 cm shifted 2 mm along +y: gaps 2 mm (left finger, at world -y after DOWN) and 6 mm
    one = _panda(DOWN, [0, 0.002, 0.02], 0.078)
    m = grasp_metrics(PANDA, one, mug)
    assert list(m["contacts"]["fingers"]) == ["left"]
    assert m["contact_text_general"] == "One finger touches the body of the mug."
    assert m["contact_text_detailed"] == "The left finger touches the mug's body."
    import json

    json.dumps(m)


def test_contact_texts_hand_forms():
    rec = ContactRecord("mug", False, fingers={"thumb": ["handle"], "index": ["handle"], "middle": ["handle"]},
                        palm=["body"])
    assert contact_text_detailed(rec) == "The thumb, index and middle fingers touch the mug's handle; the palm touches the body."
    assert contact_text_general(rec) == "Three fingers grasp the handle of the mug; the palm touches the body."
    rec = ContactRecord("hammer", False, fingers={f: ["handle"] for f in ("index", "middle", "ring", "little")})
    assert contact_text_general(rec) == "Four fingers grasp the handle of the hammer."
    rec = ContactRecord("wine glass", True, fingers={"left": ["rim"], "right": ["rim"]})
    assert contact_text_general(rec) == contact_text_detailed(rec) == "Both fingers pinch the rim of the wine glass."
    rec = ContactRecord("mug", False, fingers={"thumb": ["body"], "index": ["handle"]})
    assert contact_text_general(rec) is None
    assert contact_text_detailed(rec) == "The thumb touches the mug's body; the index finger touches the handle."
    assert contact_text_detailed(ContactRecord("mug", False)) == "The hand does not touch the mug."
    rec = ContactRecord("mug", True, fingers={"left": ["body", "handle"], "right": ["body"]}, palm=["body"])
    assert contact_text_detailed(rec) == "Both fingers touch the mug's body; the left finger touches the handle; the palm touches the body."
    assert contact_text_general(rec) is None


def test_signed_distance_sign_is_robust_where_one_ray_fails():
    """open3d's one-ray parity called this point, 4.9 cm below a frying pan, 4.9 cm inside."""
    from mg_env.metrics import object_query
    from mg_env.objects import load_asset

    asset = load_asset("frying_pan_024")
    q = object_query(asset)
    assert q.signed_distance(np.array([[-0.05326499, -0.06676325, -0.06775502]]))[0] > 0.04
    lo, hi = asset.mesh.bounds
    grid = np.stack(np.meshgrid(*[np.linspace(lo[i] - 0.01, hi[i] + 0.01, 24) for i in range(3)],
                                indexing="ij"), -1).reshape(-1, 3)
    sd = q.signed_distance(grid)
    clear = np.abs(sd) > 1e-3  # away from the surface, where float noise may flip either test
    inside = sd < 0
    # independent reference: the winding number (sum of signed solid angles; +-1 inside, 0 outside)
    tri = asset.mesh.triangles[None] - grid[clear][:, None, None]  # (P, F, 3, 3)
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la \
        + np.einsum("pfi,pfi->pf", c, a) * lb
    winding = np.arctan2(num, den).sum(axis=1) / (2 * np.pi)
    assert inside[clear].any() and (inside[clear] == (np.abs(winding) > 0.5)).all()


@pytest.mark.parametrize("hand", ["allegro", "shadow"])
def test_q1_of_a_grasp_turned_about_a_symmetric_objects_axis(hand):
    """Q1 is a property of the contacts: the reference grasp on the cylinder, turned about the
    cylinder's axis, sees the same surface and must read the same Q1 (within 10 %; it read 0.0142 vs
    0.0097 for Shadow when the cylinder's collision model was a per-machine hull set)."""
    from mg_env.hands import HANDS
    from mg_env.objects import load_asset
    from mg_env.reference_grasps import good_grasps, rotated_about_z

    obj, g = good_grasps()[hand]
    asset = load_asset(obj)
    q = q1(HANDS[hand], g, asset)
    assert q > 0.0
    for deg in (45, 90, 200):
        assert q1(HANDS[hand], rotated_about_z(g, np.radians(deg)), asset) == pytest.approx(q, rel=0.10), deg
