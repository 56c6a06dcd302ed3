"""Shaded renders (mg_env.vis.render), the matplotlib fallback, env.render() and trial animations."""
import inspect
import warnings

import numpy as np
import pytest
from PIL import Image

import mg_env
from mg_env.metrics import contact_record
from mg_env.objects import load_asset
from mg_env.reference_grasps import far_away, good_grasps
from mg_env.vis import plots
from mg_env.vis import render as R
from mg_env.vis.animation import pick_frames, render_trial, save_trial_gif

needs_gl = pytest.mark.skipif(not R.available(), reason="no OpenGL context (moderngl + Mesa EGL): "
                              "run scripts/setup.sh (apt libegl1 libgl1-mesa-dri, pip moderngl)")


def colour_pixels(img: np.ndarray, hex_colour: str, tol: int = 40) -> int:
    """Pixels whose colour is within `tol` (per channel) of `hex_colour` (shading changes it a little)."""
    c = (R.rgb(hex_colour) * 255).astype(int)
    return int((np.abs(img.astype(int) - c).max(axis=2) < tol).sum())


def reference(hand):
    obj, g = good_grasps()[hand]
    return mg_env.get_hand(hand), g, load_asset(obj)


@needs_gl
def test_render_shows_object_hand_and_the_fingers_in_contact():
    spec, g, asset = reference("allegro")
    scene = R.grasp_scene(spec, g, asset)
    img = R.render_views(scene, R.views_for(spec, g.to_matrix()), size=(320, 320))
    assert img.shape == (320, 960, 3) and img.dtype == np.uint8
    background = (np.abs(img.astype(int) - np.array(R.BACKGROUND) * 255).max(axis=2) < 3).mean()
    assert 0.3 < background < 0.95  # something is drawn, and it fits the frame
    assert colour_pixels(img, R.PART_RGB[0]) > 500  # the object's part colour is visible
    rec = contact_record(spec, g, asset)
    touching = set(rec.fingers) | ({"palm"} if rec.palm else set())
    assert {"thumb", "index", "middle", "ring"} <= touching
    for finger in touching:  # each touching finger's marker colour shows, and is in the legend
        assert f"{finger} contact" in scene.legend
        assert colour_pixels(img, R.FINGER_RGB[finger], tol=30) > 5, finger


@needs_gl
def test_far_grasp_has_no_contact_markers():
    spec, g, asset = reference("allegro")
    scene = R.grasp_scene(spec, far_away(g), asset)
    assert not scene.markers and not any(k.endswith("contact") for k in scene.legend)
    assert R.contact_points(spec, spec.link_poses(far_away(g).to_matrix(), g.joints), asset)[0].shape == (0, 3)


@needs_gl
def test_views_are_different_pictures_and_poses_match_the_sim_frame():
    spec, g, asset = reference("panda")
    scene = R.grasp_scene(spec, g, asset)
    views = R.views_for(spec, g.to_matrix())
    assert views[2][0] == "side"  # the gripper comes from above: no top view of the back of the hand
    a, b = (R.render_view(scene, e, az, (200, 200)) for _, e, az in views[:2])
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5
    meshes = R.hand_link_meshes(spec, spec.link_poses(g.to_matrix(), g.joints))
    assert len(meshes) == sum(len(link.geoms) for link in spec.tree.links.values())


def test_render_poses_are_the_simulation_poses():
    """The links the pictures draw sit where SAPIEN puts the articulation's links."""
    from mg_env.envs.grasp_env import MultiGraspEnv

    obj, g = good_grasps()["allegro"]
    env = MultiGraspEnv(hand="allegro", objects=[obj], metrics=None)
    env.reset(seed=0, options={"object": obj})
    spec, sim = env.spec_hand, env.sim
    T = np.eye(4)
    T[:3, 3] = sim.object_origin
    sim.set_hand(T @ g.to_matrix(), spec.tree_qpos(g.joints))
    drawn = spec.link_poses(T @ g.to_matrix(), g.joints)
    for name in spec.tree.links:
        assert np.allclose(sim.link_pose(name), drawn[name], atol=1e-4), name


@needs_gl
def test_save_grasp_png_writes_three_shaded_views(tmp_path):
    spec, g, asset = reference("shadow")
    p = plots.save_grasp_png(spec, g, None, tmp_path / "g.png", title="Shadow", asset=asset)
    im = np.asarray(Image.open(p))
    assert im.shape[1] == 3 * im.shape[0]
    assert colour_pixels(im, R.PART_RGB[0]) > 500


def test_matplotlib_fallback_warns_once(monkeypatch, tmp_path):
    monkeypatch.setenv("MG_ENV_RENDERER", "matplotlib")
    monkeypatch.setattr(plots, "_warned", False)
    spec, g, asset = reference("panda")
    with pytest.warns(RuntimeWarning, match="no shaded renderer"):
        img = plots.render_grasp_rgb(spec, g, asset.point_cloud(2048).points, asset=asset)
    assert img.ndim == 3 and img.shape[2] == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second picture does not warn again
        p = plots.save_grasp_png(spec, g, asset.point_cloud(2048).points, tmp_path / "m.png", asset=asset)
    assert p.exists()


@needs_gl
def test_env_render_rgb_array_is_the_shaded_picture():
    from mg_env.envs.grasp_env import MultiGraspEnv

    obj, g = good_grasps()["panda"]
    env = MultiGraspEnv(hand="panda", objects=[obj], render_mode="rgb_array", metrics=None)
    env.reset(seed=0, options={"object": obj})
    env.step(g)
    img = env.render()
    assert img.shape == (480, 480, 3)
    assert colour_pixels(img, R.PART_RGB[0]) > 300  # the object mesh, not a point scatter


# --- animation ---------------------------------------------------------------------------------
def kinematic_frames(spec, g, origin=(0.0, 0.0, 0.5), n=12, lift=0.1):
    """Frames in the env's recording format made from forward kinematics alone (approach, close,
    lift): the object rides with the hand in the lift."""
    T_obj = np.eye(4)
    T_obj[:3, 3] = origin
    W = T_obj @ g.to_matrix()
    a = W[:3, :3] @ np.asarray(spec.approach)
    q_open = spec.opened_pose(g.joints)
    frames = []
    for k in range(n):
        u = k / (n - 1)
        T, q, obj, phase = W.copy(), g.joints, T_obj.copy(), "lift"
        if u < 1 / 3:
            T[:3, 3] -= a * 0.05 * (1 - 3 * u)
            q, phase = q_open, "approach"
        elif u < 2 / 3:
            q, phase = q_open + (g.joints - q_open) * (3 * u - 1), "close"
        else:
            dz = lift * (3 * u - 2)
            T[2, 3] += dz
            obj[2, 3] += dz
        frames.append({"t": k / 60, "phase": phase, "object": obj, "links": spec.link_poses(T, q)})
    return frames


def test_pick_frames_keeps_first_and_last():
    frames = [{"t": k} for k in range(200)]
    picked = pick_frames(frames, 60)
    assert len(picked) == 60 and picked[0]["t"] == 0 and picked[-1]["t"] == 199


def test_bad_frames_are_a_clear_error():
    spec, g, asset = reference("panda")
    with pytest.raises(ValueError, match="non-empty list"):
        render_trial(spec, asset, [])
    with pytest.raises(ValueError, match="'links'"):
        render_trial(spec, asset, [{"t": 0, "phase": "x", "object": np.eye(4)}])


@needs_gl
def test_animation_of_kinematic_frames_follows_the_object(tmp_path):
    spec, g, asset = reference("panda")
    frames = kinematic_frames(spec, g)
    pics = render_trial(spec, asset, frames, size=(200, 200), result="success")
    assert len(pics) == len(frames)

    def object_row(img):
        ys, _ = np.nonzero(np.abs(img.astype(int) - (R.rgb(R.PART_RGB[0]) * 255).astype(int)).max(axis=2) < 40)
        return ys.mean()

    assert object_row(pics[-1]) < object_row(pics[0]) - 5  # lifted: higher in the (fixed-camera) picture
    p = save_trial_gif(spec, asset, frames, tmp_path / "t.gif", size=(160, 160))
    with Image.open(p) as im:
        assert im.n_frames == len(frames)


@needs_gl
@pytest.mark.slow
def test_animation_of_a_recorded_trial(tmp_path):
    from mg_env.envs.grasp_env import MultiGraspEnv

    if "record" not in inspect.signature(MultiGraspEnv).parameters:
        pytest.skip("MultiGraspEnv has no record= option yet")
    obj, g = good_grasps()["panda"]
    env = MultiGraspEnv(hand="panda", objects=[obj], record=True, metrics=None)
    env.reset(seed=0, options={"object": obj})
    _, reward, _, _, info = env.step(far_away(g))  # fails: the object is never touched
    assert reward == 0.0
    frames = env.last_trajectory
    assert frames and set(frames[0]) >= {"t", "phase", "object", "links"}
    p = save_trial_gif(env.spec_hand, env.asset, frames, tmp_path / "fail.gif", size=(160, 160),
                       result=f"failed: {info['failure']}", max_frames=20)
    with Image.open(p) as im:
        assert im.n_frames == min(20, len(frames))


def test_pictures_take_what_env_step_returns(tmp_path):
    """info["closed_grasp"] is a plain list: the picture functions take it (and vectors) as they take a Grasp."""
    from mg_env.envs.grasp_env import MultiGraspEnv

    obj, g = good_grasps()["panda"]
    env = MultiGraspEnv(hand="panda", objects=[obj], metrics=None)
    env.reset(seed=0, options={"object": obj})
    info = env.step(g)[4]
    closed = info["closed_grasp"]
    assert isinstance(closed, list)
    spec, asset = env.spec_hand, env.asset
    assert plots.save_grasp_png(spec, closed, None, tmp_path / "closed.png", asset=asset).exists()
    img = plots.render_grasp_rgb(spec, np.asarray(closed), asset.point_cloud(512).points, asset=asset, size=(96, 96))
    assert img.ndim == 3 and img.shape[2] == 3
    assert plots.to_grasp(spec, closed) == plots.to_grasp(spec, np.asarray(closed, dtype=np.float64))
    with pytest.raises(ValueError, match="must have length 7"):
        plots.save_grasp_png(spec, closed[:-1], None, tmp_path / "short.png", asset=asset)
    with pytest.raises(ValueError, match="this env's hand is 'panda'"):
        R.grasp_scene(spec, good_grasps()["allegro"][1], asset)


def test_view_labels_stay_on_one_line():
    """A title too long for the picture is cut short; the view's name stays on the title's line."""
    from PIL import ImageDraw

    blank = np.full((480, 480, 3), 255, np.uint8)
    title = "Shadow Hand on a very long object name " * 4
    img = R.annotate(blank, title=title, caption="front")
    f = R.font(max(10, 480 // 36))
    bottom = ImageDraw.Draw(Image.fromarray(blank)).textbbox((8, 6), title + "front", font=f)[3]
    ink = (img < 250).any(axis=2)
    assert ink[:bottom + 1].any() and ink[:bottom + 1, -60:].any()  # title and caption on the first line
    assert not ink[bottom + 1:].any()  # nothing on a second line
