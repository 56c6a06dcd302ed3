"""The grasp-and-lift env: gymnasium compliance, physics verdicts, bad input, determinism."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mg_env
from mg_env import Grasp
from mg_env.objects import PRIMITIVES
from mg_env.reference_grasps import far_away, good_grasps, open_hand, wrist_inside

HANDS = ["allegro", "shadow", "panda"]
GOOD = good_grasps()


def make(hand, obj=None, **kw):
    objects = [obj] if obj else sorted(PRIMITIVES)
    return gym.make(mg_env.env_id(hand), objects=objects, **kw)


@pytest.mark.parametrize("hand", HANDS)
def test_check_env(hand):
    env = make(hand)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space.shape == (get_dim(hand),)


def get_dim(hand):
    return {"allegro": 22, "shadow": 28, "panda": 7}[hand]


@pytest.mark.parametrize("hand", HANDS)
def test_good_grasp_lifts(hand):
    obj, g = GOOD[hand]
    env = make(hand, obj)
    obs, _ = env.reset(seed=0)
    assert obs["points"].shape == (8192, 3) and obs["object"] == obj
    _, reward, terminated, truncated, info = env.step(g)
    assert terminated and not truncated
    assert reward == 1.0, info
    assert info["failure"] == ""
    assert info["lift_height"] > 0.15 and info["drift"] < 0.02
    assert info["n_contacts"] >= 2 and len(info["fingers_in_contact"]) >= 2
    # the vector form is the same action
    _, reward_v, *_ = env.step(g.to_vector())
    assert reward_v == 1.0


@pytest.mark.parametrize("hand", HANDS)
@pytest.mark.parametrize("spoil", [far_away, open_hand, wrist_inside])
def test_bad_grasps_fail(hand, spoil):
    obj, g = GOOD[hand]
    env = make(hand, obj)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(spoil(g))
    assert reward == 0.0 and not info["success"], info
    if spoil is far_away:
        assert info["n_contacts"] == 0 and info["lift_height"] < 0.01
        assert info["failure"] == "no hand contact at the end"
    if spoil is wrist_inside:  # starts deep inside the object: penetration says so
        assert info["max_penetration"] > 0.01 and info["failure"].startswith("initial penetration")


def test_six_directions_protocol():
    obj, g = GOOD["panda"]
    env = make("panda", obj, protocol="six_directions")
    env.reset(seed=0)
    _, r_good, _, _, info = env.step(g)
    assert r_good == 1.0 and len(info["direction_drifts"]) == 6
    _, r_far, _, _, info = env.step(far_away(g))
    assert r_far == 0.0 and max(info["direction_drifts"]) > 0.1


def test_determinism():
    obj, g = GOOD["allegro"]
    results = []
    for _ in range(2):
        env = make("allegro", obj)
        env.reset(seed=3)
        results.append(env.step(g)[4])
        results.append(env.step(g)[4])  # and again in the same env
    keys = ["success", "lift_height", "drift", "max_penetration", "contact_links"]
    for r in results[1:]:
        assert [r[k] for k in keys] == [results[0][k] for k in keys]


def test_reset_samples_objects_and_instruction():
    env = make("panda")
    seen = {env.reset(seed=s)[0]["object"] for s in range(12)}
    assert len(seen) > 1
    obs, _ = env.reset(seed=0, options={"object": "sphere_6cm", "instruction": "Grasp the ball."})
    assert obs["object"] == "sphere_6cm" and obs["instruction"] == "Grasp the ball."
    assert obs["scale"][0] == pytest.approx(np.linalg.norm(obs["points"], axis=1).max())
    assert env.reset(seed=0)[0]["instruction"] == ""


# --- bad input -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def panda_env():
    env = make("panda", "cube_4cm")
    env.reset(seed=0)
    return env


def test_wrong_length_names_field(panda_env):
    with pytest.raises(ValueError, match="length 7"):
        panda_env.step(np.zeros(22))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_rejected(panda_env, bad):
    v = GOOD["panda"][1].to_vector()
    v[2] = bad
    with pytest.raises(ValueError, match="position.*finite"):
        panda_env.step(v)
    v = GOOD["panda"][1].to_vector()
    v[6] = bad
    with pytest.raises(ValueError, match="joints.*finite"):
        panda_env.step(v)


def test_position_out_of_range(panda_env):
    v = GOOD["panda"][1].to_vector()
    v[0] = 2.0
    with pytest.raises(ValueError, match=r"position.*\[-0.5, 0.5\]"):
        panda_env.step(v)


def test_unknown_names():
    with pytest.raises(ValueError, match="unknown hand 'leap'.*allegro"):
        Grasp("leap", np.zeros(3), np.zeros(3), np.zeros(16))
    with pytest.raises(ValueError, match="unknown object"):
        gym.make("MultiGrasp-Panda-v0", objects=["no_such_thing"])
    env = make("panda")
    with pytest.raises(ValueError, match="object"):
        env.reset(options={"object": "no_such_thing"})
    with pytest.raises(ValueError, match="unknown key"):
        env.reset(options={"colour": "red"})
    with pytest.raises(ValueError, match="grasp.hand"):
        env.reset(seed=0)
        env.step(GOOD["allegro"][1])


def test_joint_limits_clipped_or_strict():
    obj, g = GOOD["panda"]
    env = make("panda", obj)
    env.reset(seed=0)
    wide = Grasp("panda", g.position, g.rotation, [0.2])
    _, _, _, _, info = env.step(wide)
    assert info["clipped_joints"] == ["width"]
    strict = make("panda", obj, strict=True)
    strict.reset(seed=0)
    with pytest.raises(ValueError, match=r"joints\[0\] \(width\).*\[0.0000, 0.0800\]"):
        strict.step(wide)


def test_physics_overrides_checked():
    with pytest.raises(ValueError, match="unknown parameter"):
        make("panda", physics={"sim_rate": 10})
    env = make("panda", "cube_4cm", physics={"friction": 0.0})
    env.reset(seed=0)
    _, reward, *_ = env.step(GOOD["panda"][1])
    assert reward == 0.0  # no friction: the gripper cannot hold the cube


def test_render_rgb_array():
    obj, g = GOOD["panda"]
    env = make("panda", obj, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(g)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and img.std() > 0


def test_grasp_vector_and_matrix_roundtrip():
    rng = np.random.default_rng(0)
    for hand in HANDS:
        spec = mg_env.get_hand(hand)
        v = rng.uniform(-1, 1, spec.grasp_dim)
        g = Grasp.from_vector(hand, v)
        np.testing.assert_allclose(g.to_vector(), v.astype(np.float32))
        g2 = Grasp.from_matrix(hand, g.to_matrix(), g.joints)
        np.testing.assert_allclose(g2.to_matrix(), g.to_matrix(), atol=1e-9)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_env_evaluates_every_step(mode):
    """Several CPU scenes side by side: each step evaluates the batch of grasps it is given."""
    obj, g = GOOD["panda"]
    venv = mg_env.make_vec(mg_env.env_id("panda", obj), num_envs=2, vectorization_mode=mode)
    try:
        obs, _ = venv.reset(seed=0)
        assert obs["points"].shape == (2, 8192, 3) and tuple(obs["object"]) == (obj, obj)
        batch = np.stack([g.to_vector(), far_away(g).to_vector()])
        for _ in range(2):
            _, reward, terminated, _, _ = venv.step(batch)
            assert reward.tolist() == [1.0, 0.0] and terminated.all()
    finally:
        venv.close()
