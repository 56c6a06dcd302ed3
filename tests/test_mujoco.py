"""MuJoCo, the second judge: the same trial (mg_env.protocols) on `MujocoScene` must give the same verdicts."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mg_env import Grasp
from mg_env.engines.mujoco import HAND, MujocoConfig, MujocoScene
from mg_env.envs.grasp_env import MultiGraspEnv
from mg_env.hands import HANDS
from mg_env.objects import load_asset
from mg_env.reference_grasps import SPOILERS, good_grasps

ALL_HANDS = list(HANDS)


@pytest.fixture(scope="module")
def scenes():
    out = {}
    for hand, (obj, _) in good_grasps().items():
        s = MujocoScene(HANDS[hand])
        s.set_object(load_asset(obj))
        out[hand] = s
    return out


def _random_pose(rng, k: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=k).as_matrix()
    T[:3, 3] = rng.normal(0, 0.3, 3)
    return T


@pytest.mark.parametrize("hand", ALL_HANDS)
def test_frames_match_handspec(scenes, hand):
    """MuJoCo compiled the hand from the installed file itself; its link frames must be ours exactly."""
    spec, s, rng = HANDS[hand], scenes[hand], np.random.default_rng(1)
    lim = spec.joint_limits
    for k in range(4):
        T, q = _random_pose(rng, k), rng.uniform(lim[:, 0], lim[:, 1])
        s.set_hand(T, spec.tree_qpos(q))
        for link, P in spec.link_poses(T, q).items():
            np.testing.assert_allclose(s.link_pose(link), P, atol=1e-9, err_msg=f"{hand} {link}")


@pytest.mark.parametrize("hand", ALL_HANDS)
def test_collision_primitives_match_tree(scenes, hand):
    """Every box / sphere / capsule / cylinder of our tree is a MuJoCo geom of the same link, pose and size."""
    spec, s = HANDS[hand], scenes[hand]
    m = s.model
    s.set_hand(np.eye(4), np.zeros(len(s.tree_joints)))
    types = {"box": 6, "sphere": 2, "capsule": 3, "cylinder": 5}
    poses = spec.tree.link_poses()
    n = 0
    for name, link in spec.tree.links.items():
        body = s._body_ids[name]
        cands = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body]
        for geom in link.geoms:
            if geom.type == "mesh":
                continue
            want = poses[name] @ geom.pose
            ok = False
            for g in cands:
                if m.geom_type[g] != types[geom.type]:
                    continue
                pos, R = s.data.geom_xpos[g], s.data.geom_xmat[g].reshape(3, 3)
                size = m.geom_size[g][: len(geom.size)]
                if geom.type == "box":  # same axes up to signs (a box is symmetric)
                    same_axis = np.allclose(np.abs(R.T @ want[:3, :3]), np.eye(3), atol=1e-6)
                else:  # same z axis up to sign
                    same_axis = abs(abs(R[:, 2] @ want[:3, 2]) - 1) < 1e-6
                if np.allclose(pos, want[:3, 3], atol=1e-6) and np.allclose(size, geom.size, atol=1e-6) and same_axis:
                    ok = True
            assert ok, f"{hand}: {geom.type} of {name} at {want[:3, 3]} has no MuJoCo twin"
            n += 1
    assert n > 0


def test_hand_has_no_self_collision_and_no_stray_elements(scenes):
    for hand, s in scenes.items():
        m = s.model
        assert m.ntendon == 0 and m.neq == 0 and m.npair == 0 and m.nexclude == 0, hand
        assert m.nu == 6 + len(s.tree_joints), hand
        hand_geoms = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith(HAND)]
        for a in hand_geoms:
            for b in hand_geoms:
                assert not (m.geom_contype[a] & m.geom_conaffinity[b]), f"{hand}: hand geoms {a}, {b} collide"
        assert np.all(m.opt.gravity == 0)


@pytest.mark.parametrize("hand", ALL_HANDS)
def test_targets_drive_the_hand_there(scenes, hand):
    spec, s = HANDS[hand], scenes[hand]
    s.reset()
    T0 = np.eye(4)
    T0[:3, 3] = [0.3, 0.3, 1.0]  # away from the object
    q0 = spec.tree_qpos(spec.open_pose)
    s.set_hand(T0, q0)
    np.testing.assert_allclose(s.link_pose(spec.tree.root), T0, atol=1e-12)
    T1 = T0.copy()
    T1[:3, 3] += [0.02, -0.01, 0.03]
    T1[:3, :3] = Rotation.from_euler("xyz", [0.1, -0.2, 0.15]).as_matrix()
    lim = spec.joint_limits
    q1 = spec.tree_qpos(0.3 * lim[:, 0] + 0.7 * lim[:, 1])
    n0 = s.n_steps
    for _ in range(30):  # 0.5 s
        s.set_targets(T1, q1)
        s.control_step()
    assert s.n_steps - n0 == 30 * s.substeps
    T = s.link_pose(spec.tree.root)
    assert np.linalg.norm(T[:3, 3] - T1[:3, 3]) < 1e-3
    assert np.arccos(np.clip((np.trace(T[:3, :3].T @ T1[:3, :3]) - 1) / 2, -1, 1)) < 1e-2
    np.testing.assert_allclose(s.tree_q(), q1, atol=0.02)


def test_object_force_and_mass(scenes):
    s = scenes["panda"]
    s.reset()
    asset = load_asset("cube_4cm")
    assert s.object_mass() == pytest.approx(asset.mass)  # the real mass, no clamp
    z0 = s.object_pose()[2, 3]
    s.control_step()  # no gravity in the engine: a free object stays put
    assert abs(s.object_pose()[2, 3] - z0) < 1e-9
    f = np.array([0.0, 0.0, -9.81 * s.object_mass()])
    for _ in range(6):  # 0.1 s of 1 g: falls g t^2 / 2 = 4.9 cm
        s.control_step(f)
    assert s.object_pose()[2, 3] - z0 == pytest.approx(-0.5 * 9.81 * 0.1 ** 2, rel=0.05)


def test_contacts_report_touching_links_and_penetration(scenes):
    spec, s = HANDS["panda"], scenes["panda"]
    _, g = good_grasps()["panda"]
    s.reset()
    s.place_object()
    T_obj = np.eye(4)
    T_obj[:3, 3] = s.object_origin
    T = T_obj @ g.to_matrix()
    s.set_hand(T, spec.tree_qpos([0.036]))  # 2 mm inside each face of the 4 cm cube
    contacts = {l: sep for l, sep, _ in s.probe_contacts()}
    assert set(contacts) == {"panda_leftfinger", "panda_rightfinger"}
    assert all(-0.0025 < sep < -0.0015 for sep in contacts.values())
    s.set_hand(T, spec.tree_qpos([0.08]))  # open: 2 cm clear of each face
    assert s.probe_contacts() == []


@pytest.mark.parametrize("hand", ALL_HANDS)
def test_state_restores_exactly(scenes, hand):
    spec, s = HANDS[hand], scenes[hand]
    obj, g = good_grasps()[hand]
    s.reset()
    T_obj = np.eye(4)
    T_obj[:3, 3] = s.object_origin
    T = T_obj @ g.to_matrix()
    s.set_hand(T, spec.tree_qpos(spec.opened_pose(g.joints)))
    for _ in range(5):
        s.set_targets(T, spec.tree_qpos(g.joints))
        s.control_step()
    state = s.get_state()
    f = np.array([0.0, 3.0, -2.0])

    def run():
        for _ in range(10):
            s.control_step(f)
        return s.object_pose(), {l: s.link_pose(l) for l in spec.tree.links}

    a = run()
    s.set_state(state)
    b = run()
    np.testing.assert_array_equal(a[0], b[0])
    for link in spec.tree.links:
        np.testing.assert_array_equal(a[1][link], b[1][link])


@pytest.fixture(scope="module")
def envs():
    return {hand: MultiGraspEnv(hand=hand, objects=[obj], engine="mujoco", metrics=None)
            for hand, (obj, _) in good_grasps().items()}


@pytest.mark.parametrize("hand", ALL_HANDS)
def test_reference_grasp_holds_and_spoiled_ones_fail(envs, hand):
    obj, g = good_grasps()[hand]
    env = envs[hand]
    env.reset(seed=0, options={"object": obj})
    _, reward, _, _, info = env.step(g)
    assert reward == 1.0, info["failure"]
    for name, spoil in SPOILERS.items():
        _, reward, _, _, info = env.step(spoil(g))
        assert reward == 0.0, f"{hand} {name} was accepted by MuJoCo"
        assert info["failure"]


@pytest.mark.parametrize("hand", ["allegro", "shadow"])
def test_reference_grasp_holds_when_turned_about_the_cylinder(envs, hand):
    obj, g = good_grasps()[hand]
    env = envs[hand]
    env.reset(seed=0, options={"object": obj})
    for deg in (90, 200):
        R = Rotation.from_euler("z", deg, degrees=True)
        turned = Grasp(hand, R.apply(g.position), (R * Rotation.from_rotvec(g.rotation)).as_rotvec(), g.joints)
        _, reward, _, _, info = env.step(turned)
        assert reward == 1.0, f"{hand} turned {deg} deg: {info['failure']}"


@pytest.mark.parametrize("hand", ALL_HANDS)
def test_penetrating_grasp_is_rejected_by_both_judges(envs, hand):
    """Palm pushed 1 cm further along the approach (gripper: closed 4 mm into each face of the cube):
    PhysX rejects it for penetration, so must MuJoCo."""
    obj, g = good_grasps()[hand]
    spec = HANDS[hand]
    R = Rotation.from_rotvec(g.rotation).as_matrix()
    if hand == "panda":
        deep = Grasp(hand, g.position, g.rotation, [0.032])
    else:
        deep = Grasp(hand, g.position + 0.01 * (R @ np.asarray(spec.approach)), g.rotation, g.joints)
    physx = MultiGraspEnv(hand=hand, objects=[obj], metrics=None)
    verdicts = {}
    for name, env in (("physx", physx), ("mujoco", envs[hand])):
        env.reset(seed=0, options={"object": obj})
        _, reward, _, _, info = env.step(deep)
        verdicts[name] = (reward, info["failure"], info["max_penetration"])
    physx.close()
    assert verdicts["physx"][0] == 0.0 and "penetration" in verdicts["physx"][1], verdicts
    assert verdicts["mujoco"][0] == 0.0 and "penetration" in verdicts["mujoco"][1], verdicts
    # both engines measure the same depth on the same hulls (different collision code)
    assert verdicts["mujoco"][2] == pytest.approx(verdicts["physx"][2], abs=1.5e-3), verdicts


def test_equal_grasps_equal_infos_in_one_env(envs):
    obj, g = good_grasps()["allegro"]
    env = envs["allegro"]
    infos = []
    for _ in range(2):
        env.reset(seed=0, options={"object": obj})
        infos.append(env.step(g)[4])
    assert infos[0] == infos[1]


def test_a_hand_without_a_model_source_is_built_from_its_tree():
    """A registered hand MuJoCo has no file recipe for: built from the KinematicTree, same frames, same verdicts."""
    import dataclasses

    from mg_env.hands import register_hand

    spec = register_hand(dataclasses.replace(HANDS["allegro"], name="allegro_from_tree"))
    try:
        obj, ref = good_grasps()["allegro"]
        s = MujocoScene(spec)
        s.set_object(load_asset(obj))
        assert s.model.nbody == MujocoScene(HANDS["allegro"]).model.nbody
        T, q = _random_pose(np.random.default_rng(2), 7), spec.joint_limits.mean(1)
        s.set_hand(T, spec.tree_qpos(q))
        for link, P in spec.link_poses(T, q).items():
            np.testing.assert_allclose(s.link_pose(link), P, atol=1e-9)
        from mg_env.protocols import run_trial

        g = Grasp(spec.name, ref.position, ref.rotation, ref.joints)
        s.reset()
        assert run_trial(s, g)["success"]
        s.reset()
        assert not run_trial(s, Grasp(spec.name, ref.position + [0.3, 0, 0], ref.rotation, ref.joints))["success"]
    finally:
        HANDS.pop(spec.name)


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="condim"):
        MujocoConfig(condim=2)
    with pytest.raises(ValueError, match="unknown parameter"):
        MujocoConfig.make({"timestep": 0.001})
    with pytest.raises(ValueError, match="multiple of"):
        MujocoScene(HANDS["panda"], config={"sim_hz": 250})
    with pytest.raises(ValueError, match="tree_q"):
        s = MujocoScene(HANDS["panda"])
        s.set_hand(np.eye(4), np.zeros(5))


# --- the dataset's second verdict (dataset_tools/synth/cross_check.py) ----------------------------
FIXTURE = __import__("pathlib").Path(__file__).parent / "fixtures" / "synth_dataset"


def test_require_agreement_needs_a_cross_checked_dataset():
    from mg_env.datasets import load_dataset

    assert load_dataset(FIXTURE).grasps[0].cross_check is None
    with pytest.raises(ValueError, match="--cross-check mujoco"):
        load_dataset(FIXTURE, require_agreement=True)


def test_agreement_counts_and_card():
    from dataset_tools.synth.cross_check import agreement, card_lines

    rows = [{"hand": "allegro", "cross_check": "mujoco", "cross_check_success": ok, "cross_check_failure": why}
            for ok, why in [(True, ""), (True, ""), (False, "object slipped 2.3 cm under the load wrist +y"),
                            (False, "object turned 30 deg under the load out of the palm (wrist +x)")]]
    rows.append({"hand": "panda", "cross_check": None})  # not cross-checked: not counted
    a = agreement(rows)
    assert list(a) == ["allegro"]
    assert (a["allegro"]["checked"], a["allegro"]["agree"], a["allegro"]["agreement"]) == (4, 2, 0.5)
    assert a["allegro"]["failures"] == {"object slipped under the load wrist +y": 1,
                                        "object turned under the load out of the palm (wrist +x)": 1}
    text = "\n".join(card_lines(a))
    assert "| allegro | 4 | 2 | 0.50 |" in text
    assert card_lines({}) == []


def test_cross_check_verdicts_match_the_mujoco_env():
    """The stored second verdict is the MuJoCo env's verdict: the reference grasp and a spoiled one."""
    from dataset_tools.synth.cross_check import cross_check_rows

    obj, g = good_grasps()["panda"]
    rows = [{"hand": "panda", "object_id": obj, "grasp": list(x.to_vector())} for x in (g, SPOILERS["open hand"](g))]
    cross_check_rows(rows)
    assert [r["cross_check_success"] for r in rows] == [True, False]
    assert rows[0]["cross_check"] == "mujoco" and rows[0]["cross_check_failure"] == ""
    assert rows[1]["cross_check_failure"]


@pytest.mark.slow
def test_build_with_cross_check(tmp_path):
    """`--cross-check mujoco`: a column per grasp, a card section, and the robust subset on load."""
    from dataset_tools.build import main
    from mg_env.datasets import load_dataset

    out = tmp_path / "ds"
    assert main(["--hands", "panda", "--object-ids", "cube_4cm", "--grasps-per-object", "1", "--out", str(out),
                 "--cross-check", "mujoco"]) == 0
    ds = load_dataset(out)
    assert ds.grasps and all(g.cross_check == "mujoco" and g.cross_check_success is not None for g in ds.grasps)
    assert "## Second judge: mujoco" in (out / "README.md").read_text()
    assert ds.stats["cross_check"]["panda"]["checked"] == len(ds.grasps)
    robust = load_dataset(out, require_agreement=True)
    assert [g.grasp_id for g in robust.grasps] == [g.grasp_id for g in ds.grasps if g.cross_check_success]
