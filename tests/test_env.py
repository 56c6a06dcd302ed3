"""The grasp env: gymnasium compliance, the honest physics verdicts, bad input, determinism."""
import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mg_env
from mg_env import Grasp
from mg_env.objects import PRIMITIVES
from mg_env.reference_grasps import carry_grasps, far_away, good_grasps, open_hand, panda_top_down, rotated_about_z, wrist_inside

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
def test_good_grasp_holds(hand):
    obj, g = GOOD[hand]
    env = make(hand, obj)
    obs, _ = env.reset(seed=0)
    assert obs["points"].shape == (8192, 3) and obs["object"] == obj
    _, reward, terminated, truncated, info = env.step(g)
    assert terminated and not truncated
    assert reward == 1.0, info
    assert info["protocol"] == "hold" and info["failure"] == ""
    assert info["directions_tested"] == 6 and info["drift"] < 0.02 and info["loads_tested"]
    assert info["max_penetration"] <= env.unwrapped.physics.max_initial_penetration
    assert info["n_contacts"] >= 2 and len(info["fingers_in_contact"]) >= 2
    # the vector form is the same action
    _, reward_v, *_ = env.step(g.to_vector())
    assert reward_v == 1.0


@pytest.mark.parametrize("hand", ["allegro", "shadow"])
def test_rotations_about_the_cylinder_axis_hold(hand):
    obj, g = GOOD[hand]
    env = make(hand, obj, metrics=None)
    env.reset(seed=0)
    for angle in (np.pi / 2, np.pi, 3 * np.pi / 2):
        _, reward, _, _, info = env.step(rotated_about_z(g, angle))
        assert reward == 1.0, (angle, info["failure"])


@pytest.mark.parametrize("hand", HANDS)
@pytest.mark.parametrize("spoil", [far_away, open_hand, wrist_inside])
def test_bad_grasps_fail(hand, spoil):
    obj, g = GOOD[hand]
    env = make(hand, obj)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(spoil(g))
    assert reward == 0.0 and not info["success"], info
    if spoil is far_away:
        assert info["n_contacts"] == 0
        assert info["failure"] == "no hand link touches the object after closing"
        assert not info["loads_tested"] and info["directions_tested"] == 0  # the verdict was known
    if spoil is wrist_inside:  # starts deep inside the object: penetration says so
        assert info["max_penetration"] > 0.005 and info["failure"].startswith("initial penetration")  # well past 3 mm


@pytest.mark.parametrize("hand", HANDS)
def test_palm_up_carries_fail(hand):
    """An open hand under the object, palm up, 0.5-2 cm below it: the legacy "lift" test credits
    such carries (bench/carries.py), the default test must not."""
    grasps = carry_grasps(hand, "cube_4cm")[::4]  # 5 of the 27 placements, across offsets and gaps
    env = make(hand, "cube_4cm", metrics=None)
    env.reset(seed=0)
    for g in grasps:
        _, reward, _, _, info = env.step(g)
        assert reward == 0.0, info


def test_legacy_lift_credits_a_carry_that_hold_rejects():
    """The reason "hold" is the default: the same open-palm carry passes "lift"."""
    grasps = carry_grasps("allegro", "cube_4cm")
    lift = make("allegro", "cube_4cm", metrics=None, protocol="lift")
    lift.reset(seed=0)
    credited = [g for g in grasps if lift.step(g)[1] == 1.0]
    assert credited, "expected the legacy lift to credit at least one open-palm carry"
    hold = make("allegro", "cube_4cm", metrics=None)
    hold.reset(seed=0)
    assert all(hold.step(g)[1] == 0.0 for g in credited)


@pytest.mark.parametrize("hand", ["allegro", "shadow"])
def test_starting_inside_the_hulls_fails(hand):
    """The reference grasp with its fingers closed 0.3 rad further, into the cylinder: deeper than
    the 3 mm rule, so it fails on penetration although physics could hold it."""
    obj, g = GOOD[hand]
    env = make(hand, obj, metrics=None)
    env.reset(seed=0)
    deeper = Grasp(hand, g.position, g.rotation, mg_env.get_hand(hand).closed_pose(g.joints, 0.3))
    _, reward, _, _, info = env.step(deeper)
    assert info["max_penetration"] > env.unwrapped.physics.max_initial_penetration
    assert reward == 0.0 and info["failure"].startswith("initial penetration")
    # the verdict is known after closing: no load is simulated, the closed hand is still reported
    full = env.step(g)[4]
    assert not info["loads_tested"] and info["directions_tested"] == 0 and info["direction_drifts"] == []
    assert full["loads_tested"] and info["sim_steps"] < full["sim_steps"]
    assert len(info["closed_grasp"]) == len(full["closed_grasp"]) and info["closed_contact_links"]


@pytest.mark.parametrize("hand", HANDS)
def test_a_settled_load_ends_early_with_the_full_loads_verdict(hand):
    """The loads end once the object has settled in the hand (PhysicsConfig.load_settle_*): fewer steps,
    the verdict and the drifts of the full loads (load_settle_speed=0 runs every load for its full time)."""
    obj, g = GOOD[hand]
    early = make(hand, obj, metrics=None)
    full = make(hand, obj, metrics=None, physics={"load_settle_speed": 0.0})
    early.reset(seed=0)
    full.reset(seed=0)
    a, b = early.step(g)[4], full.step(g)[4]
    ph = full.unwrapped.physics
    assert a["success"] and b["success"] and a["directions_tested"] == b["directions_tested"] == 6
    assert b["sim_steps"] == 1 + (ph.steps(0.15) + ph.steps(ph.close_time) + ph.steps(ph.squeeze_time)
                                  + 6 * ph.steps(ph.load_time)) * ph.substeps  # the probe's step, then every period
    assert a["sim_steps"] < b["sim_steps"]
    # settled: what the rest of each load adds is far below the 2 cm / 20 deg bounds
    np.testing.assert_allclose(a["direction_drifts"], b["direction_drifts"], atol=1e-3)
    np.testing.assert_allclose(a["direction_rotations"], b["direction_rotations"], atol=np.radians(3))


def test_heavy_object_is_not_held():
    """Real mass, no clamp: the Panda's fingers (force limit) cannot hold a 4 cm cube of 20 kg."""
    obj, g = GOOD["panda"]
    from mg_env.objects import load_asset

    light = make("panda", obj, metrics=None)
    light.reset(seed=0)
    assert light.step(g)[1] == 1.0
    env = make("panda", obj, metrics=None)
    env.reset(seed=0)
    asset = load_asset(obj)
    heavy = dataclasses.replace(asset, density=20.0 / asset.volume, hulls=asset.collision_hulls)
    env.unwrapped.sim.set_object(heavy)
    env.unwrapped.asset = heavy
    _, reward, _, _, info = env.step(g)
    assert info["object_mass"] == pytest.approx(20.0)
    assert reward == 0.0 and "under the load" in info["failure"], info


def test_touching_means_within_a_millimetre():
    """A gripper closing to 5 mm short of the cube's faces on each side touches nothing."""
    env = make("panda", "cube_4cm", metrics=None, physics={"squeeze_amount": 0.0})
    env.reset(seed=0)
    _, reward, _, _, info = env.step(panda_top_down(0.05))  # pads 5 mm from each face, no squeeze
    assert reward == 0.0 and info["n_contacts"] == 0
    assert info["failure"] == "no hand link touches the object after closing"


def test_six_directions_protocol():
    obj, g = GOOD["panda"]
    env = make("panda", obj, protocol="six_directions")
    env.reset(seed=0)
    _, r_good, _, _, info = env.step(g)
    assert r_good == 1.0 and len(info["direction_drifts"]) == 6
    _, r_far, _, _, info = env.step(far_away(g))
    assert r_far == 0.0


@pytest.mark.parametrize("hand", HANDS)
def test_determinism_within_one_env(hand):
    """Equal seed + equal grasp -> equal info in one env, across resets and other grasps between."""
    obj, g = GOOD[hand]
    rng = np.random.default_rng(1)
    grasps = [Grasp(hand, g.position + rng.normal(0, 0.004, 3), g.rotation, g.joints) for _ in range(3)]
    env = make(hand, obj, metrics=None)
    first = []
    for gi in grasps:
        env.reset(seed=0)
        first.append(env.step(gi)[4])
    for gi, ref in zip(reversed(grasps), reversed(first)):
        env.reset(seed=0)
        assert env.step(gi)[4] == ref
    fresh = make(hand, obj, metrics=None)
    fresh.reset(seed=0)
    assert fresh.step(grasps[0])[4] == first[0]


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


# --- env hygiene -------------------------------------------------------------------------------
def test_close_releases_the_scene():
    env = make("panda", "cube_4cm", metrics=None)
    env.reset(seed=0)
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.step(GOOD["panda"][1])
    with pytest.raises(RuntimeError, match="closed"):
        env.reset(seed=0)
    env.close()  # twice is fine


@pytest.mark.parametrize("value", [1e30, 3.2, -4.0])
def test_rotation_out_of_range(panda_env, value):
    v = GOOD["panda"][1].to_vector().astype(np.float64)
    v[4] = value
    with pytest.raises(ValueError, match=r"rotation.*\[-pi, pi\]"):
        panda_env.step(v)


@pytest.mark.parametrize("bad", ["a grasp", [1j] * 7, [None] * 7, {"x": 1}])
def test_non_numeric_actions_raise_type_error(panda_env, bad):
    with pytest.raises(TypeError, match="grasp"):
        panda_env.step(bad)


def test_reset_options_checked(panda_env):
    with pytest.raises(TypeError, match="options must be a dict"):
        panda_env.reset(options=["cube_4cm"])
    with pytest.raises(ValueError, match="not an object of this env.*cube_4cm"):
        panda_env.reset(options={"object": "sphere_6cm"})  # a real object, but not this env's
    with pytest.raises(ValueError, match="at most 2048"):
        panda_env.reset(options={"instruction": "x" * 2049})


@pytest.mark.parametrize("physics, match", [
    ({"sim_hz": 0}, "sim_hz must be > 0"),
    ({"friction": -0.5}, "friction must be >= 0"),
    ({"friction": float("nan")}, "friction must be a finite number"),
    ({"load_time": "long"}, "load_time must be a finite number"),
    ({"control_hz": 500.0}, "control_hz"),
])
def test_physics_values_range_checked(physics, match):
    with pytest.raises(ValueError, match=match):
        make("panda", "cube_4cm", physics=physics)


def test_physics_must_be_a_dict_or_config():
    with pytest.raises(TypeError, match="PhysicsConfig or a dict"):
        make("panda", "cube_4cm", physics=[("friction", 1.0)])


def test_hand_observation_is_stable():
    """The `hand` index and its space do not change when another hand is registered later."""
    env = make("shadow", "cube_4cm", metrics=None)
    assert env.observation_space["hand"].n == mg_env.hands.MAX_HANDS
    assert env.reset(seed=0)[0]["hand"] == list(mg_env.HANDS).index("shadow") == 1


def test_record_keeps_the_trial_poses():
    obj, g = GOOD["panda"]
    env = make("panda", obj, metrics=None, record=True)
    env.reset(seed=0)
    info = env.step(g)[4]
    frames = env.unwrapped.last_trajectory
    phases = [f["phase"] for f in frames]
    assert phases[0] == "pre-grasp" and "close" in phases and phases[-1].startswith("load")
    assert len(frames) == info["sim_time"] * env.unwrapped.physics.control_hz + 1
    assert set(frames[0]["links"]) == set(mg_env.get_hand("panda").tree.links)
    assert frames[0]["object"].shape == (4, 4)


def test_a_float32_and_a_float64_copy_of_one_grasp_are_judged_the_same():
    """The judge sees the float32 vector rounded to DECIMALS: copies 1e-8 apart get one verdict."""
    from mg_env.grasp import DECIMALS

    obj, g = good_grasps()["allegro"]
    g64 = Grasp("allegro", g.position + 3.3e-9, g.rotation - 2.7e-9, g.joints + 1.1e-9)  # not float32-exact
    g32 = Grasp.from_vector("allegro", g64.to_vector())
    assert not np.array_equal(g64.position, g32.position)
    v64, v32 = g64.validated()[0], g32.validated()[0]
    assert v64 == v32 and np.array_equal(v64.position, np.round(v64.position, DECIMALS))
    env = gym.make("MultiGrasp-Allegro-v0", objects=[obj], split=None, metrics=None)
    try:
        infos = []
        for grasp in (g64, g32):
            env.reset(seed=0, options={"object": obj})
            infos.append(env.step(grasp)[4])
        assert infos[0]["success"] == infos[1]["success"] and infos[0]["drift"] == infos[1]["drift"]
    finally:
        env.close()
