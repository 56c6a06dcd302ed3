"""The env with the object library: registered ids, splits, coacd collision models in physics."""
import gymnasium as gym
import numpy as np
import pytest

import mg_env
from mg_env.objects import list_objects, load_asset

LIBRARY_OBJECTS = ["carton_001", "mug_000"]  # a few only: each one costs a coacd run on a cold cache


def test_pair_ids_resolve_without_mesh_work():
    ids = [k for k in gym.registry if k.startswith("MultiGrasp-")]
    assert "MultiGrasp-Allegro-mug_003-v0" in ids and "MultiGrasp-Panda-v0" in ids
    assert len(ids) == 3 * (len(list_objects()) + 1)
    env = gym.make("MultiGrasp-Shadow-mug_003-v0")
    assert env.unwrapped.objects == ["mug_003"] and env.unwrapped.asset is None


def test_env_samples_from_split_and_category():
    env = gym.make("MultiGrasp-Panda-v0", split="test", category="mug").unwrapped
    assert env.objects == list_objects(split="test", category="mug") and len(env.objects) >= 2
    assert not set(env.objects) & set(list_objects(split="train"))
    with pytest.raises(ValueError, match="no objects"):
        gym.make("MultiGrasp-Panda-v0", category="spaceship")


@pytest.mark.parametrize("object_id", LIBRARY_OBJECTS + ["cylinder_6x12cm"])
def test_object_rests_on_ground(object_id):
    """The collision model is sane: dropped 1 mm onto the ground, the object stays put."""
    env = gym.make(mg_env.env_id("panda", object_id)).unwrapped
    env.reset(seed=0)
    asset = load_asset(object_id)
    body = env.sim.object
    assert len(body.collision_shapes) == len(asset.collision_hulls)
    assert body.mass == pytest.approx(asset.mass, rel=1e-4)  # the real mass, no clamp
    T0 = env.sim.rest_on_ground()
    env.sim.step(int(env.physics.sim_hz))  # 1 s
    T1 = env.sim.object_pose()
    assert np.linalg.norm(T1[:3, 3] - T0[:3, 3]) < 0.005
    assert np.degrees(np.arccos(np.clip((np.trace(T0[:3, :3].T @ T1[:3, :3]) - 1) / 2, -1, 1))) < 3


def test_library_object_grasped_through_env():
    """A library carton goes through the same env.step as the primitives: good and bad grasps."""
    from mg_env.reference_grasps import far_away, panda_top_down

    width = float(load_asset("carton_001").extents[1])  # the gripper closes along the object's y
    assert width < 0.07
    grasp = panda_top_down(width + 0.005)
    env = gym.make(mg_env.env_id("panda", "carton_001"))
    env.reset(seed=0)
    _, reward, _, _, info = env.step(grasp)
    assert reward == 1.0, info
    assert info["metrics"]["contacts"]["object_name"] == "carton"
    _, reward, _, _, info = env.step(far_away(grasp))
    assert reward == 0.0


def test_imported_mesh_works_in_env(tmp_path, monkeypatch):
    """A user's multi-part mesh, imported with the command line tool, is grasped like a built-in."""
    import trimesh

    from dataset_tools.import_mesh import main as import_mesh
    from mg_env.reference_grasps import far_away, panda_top_down

    monkeypatch.setenv("MG_ENV_LIBRARY", str(tmp_path / "library"))
    parts = tmp_path / "block"
    parts.mkdir()
    # a 5 x 4 x 5 cm block (part "body") with a 2 cm cap on top (part "cap"), in millimetres
    trimesh.creation.box(extents=(50, 40, 50)).export(parts / "body.stl")
    cap = trimesh.creation.box(extents=(30, 30, 20))
    cap.apply_translation((0, 0, 35))
    cap.export(parts / "cap.stl")
    assert import_mesh([str(parts), "--category", "block", "--units", "mm", "--id", "myblock_000"]) == 0

    assert "myblock_000" in list_objects(category="block")
    assert "MultiGrasp-Panda-myblock_000-v0" in mg_env.register_envs(objects=["myblock_000"])
    asset = load_asset("myblock_000")
    assert set(asset.part_names) == {"body", "cap"} and asset.extents[2] == pytest.approx(0.07, abs=1e-3)
    env = gym.make("MultiGrasp-Panda-myblock_000-v0")
    env.reset(seed=0)
    grasp = panda_top_down(0.05)  # from above: the palm rests on the cap, the fingers close on the body
    _, reward, _, _, info = env.step(grasp)
    assert reward == 1.0, info
    assert "body" in info["metrics"]["contact_text_detailed"]
    _, reward, _, _, _ = env.step(far_away(grasp))
    assert reward == 0.0
