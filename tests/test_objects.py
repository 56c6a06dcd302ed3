"""Object library: procedural categories, point clouds, coacd cache, splits, registry speed."""

import numpy as np
import pytest
import trimesh

import mg_env.objects as O
from mg_env.objects.categories import CATEGORIES, sample_params
from mg_env.objects.procedural import generate


pytestmark = pytest.mark.usefixtures("isolated_library")


def test_at_least_12_categories_and_300_objects():
    assert len(CATEGORIES) >= 12
    proc = [i for i in O.list_objects() if i not in O.PRIMITIVES]
    assert len(proc) >= 300
    for name, cat in CATEGORIES.items():
        assert cat.count >= 25 and cat.density > 0 and len(cat.parts) >= 2
        assert f"{name}_003" in proc


@pytest.mark.parametrize("name", sorted(CATEGORIES))
def test_category_instances_watertight_and_labelled(name):
    cat = CATEGORIES[name]
    for index in (0, 13):
        mesh, labels, _ = generate(name, index)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
        assert len(labels) == len(mesh.faces)
        assert labels.min() >= 0 and labels.max() < len(cat.parts)
        assert set(np.unique(labels)) == set(range(len(cat.parts))), "every part has faces"
        assert 0.03 <= mesh.extents.max() <= 0.30, mesh.extents
        lo, hi = mesh.bounds
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
        assert 100 <= len(mesh.faces) <= 6000 or name == "carton"


def test_parameters_reproducible_and_varied():
    cat = CATEGORIES["mug"]
    assert sample_params(cat, 3) == sample_params(cat, 3)
    assert sample_params(cat, 3) != sample_params(cat, 4)
    for k, (lo, hi) in cat.params.items():
        assert lo <= sample_params(cat, 7)[k] <= hi


def test_load_asset_procedural_properties():
    a = O.load_asset("mug_003")
    assert a.object_id == "mug_003" and a.category == "mug" and a.part_names == ["body", "handle"]
    assert a.density == CATEGORIES["mug"].density
    assert a.mass == pytest.approx(a.volume * a.density)
    assert 0.05 < a.mass < 1.0
    assert a.inertia.shape == (3, 3) and a.meta["split"] == O.split_of("mug_003")
    assert a.hulls is None and a.hull_loader is not None  # coacd runs lazily, not at load
    # second load in a fresh process-level cache reads the generated mesh from disk
    O.load_asset.cache_clear()
    b = O.load_asset("mug_003")
    np.testing.assert_array_equal(b.face_parts, a.face_parts)
    np.testing.assert_allclose(b.mesh.vertices, a.mesh.vertices)


def test_primitives_unchanged():
    a = O.load_asset("cube_4cm")
    assert a.part_names == ["body"] and len(a.collision_hulls) == 1
    np.testing.assert_allclose(a.extents, 0.04)
    assert O.split_of("sphere_6cm") == "train"


@pytest.mark.parametrize("oid", ["mug_000", "spray_bottle_001"])
def test_point_cloud_on_surface_with_matching_labels(oid):
    import open3d as o3d

    a = O.load_asset(oid)
    pc = a.point_cloud(8192, seed=0)
    assert pc.points.shape == (8192, 3) and pc.normals.shape == (8192, 3) and pc.parts.shape == (8192,)
    np.testing.assert_allclose(np.linalg.norm(pc.normals, axis=1), 1.0, atol=1e-4)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(a.mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(a.mesh.faces.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(pc.points)).numpy()
    assert d.max() < 1e-4 and np.median(d) < 1e-6  # on the surface up to float32 rounding
    assert set(np.unique(pc.parts)) == set(range(len(a.part_names)))
    # independent check of the labels with trimesh's nearest-face query on a subset
    sub = np.arange(0, 8192, 16)
    _, _, tri = trimesh.proximity.closest_point(a.mesh, pc.points[sub])
    agree = np.mean(a.face_parts[tri] == pc.parts[sub])
    assert agree > 0.99  # points exactly on a seam between two parts may go either way
    # deterministic per seed
    O.load_asset.cache_clear()
    again = O.load_asset(oid).point_cloud(8192, seed=0)
    np.testing.assert_array_equal(again.points, pc.points)
    other = O.load_asset(oid).point_cloud(8192, seed=1)
    assert not np.allclose(other.points, pc.points)


def test_coacd_cache_hit_on_second_load(tmp_path):
    """One coacd run on a small non-convex object (an L of two boxes), then a cached load."""
    from dataset_tools.import_mesh import import_mesh
    from mg_env.objects.collision import hull_cache_path

    src = tmp_path / "ell"
    src.mkdir()
    trimesh.creation.box((0.08, 0.02, 0.02), trimesh.transformations.translation_matrix((0.03, 0, 0.01))).export(src / "base.stl")
    trimesh.creation.box((0.02, 0.02, 0.08), trimesh.transformations.translation_matrix((-0.0, 0, 0.04))).export(src / "post.stl")
    oid = import_mesh(src, category="bracket")
    a = O.load_asset(oid)
    assert a.hulls is None
    path = hull_cache_path(a.mesh)
    assert not path.exists()
    hulls = a.collision_hulls
    assert path.exists() and len(hulls) >= 2, "L shape needs at least two convex pieces"
    assert all(h.dtype == np.float32 and h.shape[1] == 3 for h in hulls)
    O.load_asset.cache_clear()
    b = O.load_asset(oid)
    assert b.hulls is not None  # filled from the disk cache by load_asset, not recomputed (timing: bench/imports.py)
    hulls2 = b.collision_hulls
    assert len(hulls2) == len(hulls)
    for h1, h2 in zip(hulls, hulls2):
        np.testing.assert_array_equal(h1, h2)
    # the hull pieces cover the object
    vol = sum(trimesh.convex.convex_hull(h).volume for h in hulls2)
    assert vol >= 0.95 * b.volume


# hard-coded so that a change of the split rule (or a platform-dependent hash) is caught
KNOWN_SPLITS = {"mug_000": "train", "mug_004": "test", "kettle_017": "val", "bowl_020": "train"}


def test_splits_deterministic_disjoint_80_10_10():
    for oid, s in KNOWN_SPLITS.items():
        assert O.split_of(oid) == s
    sets = {s: set(O.list_objects(split=s)) for s in O.SPLITS}
    assert not (sets["train"] & sets["val"]) and not (sets["train"] & sets["test"]) and not (sets["val"] & sets["test"])
    everything = set(O.list_objects())
    assert sets["train"] | sets["val"] | sets["test"] == everything
    proc = everything - set(O.PRIMITIVES)
    frac = {s: len(sets[s] & proc) / len(proc) for s in O.SPLITS}
    assert abs(frac["train"] - 0.8) < 0.03 and abs(frac["val"] - 0.1) < 0.03 and abs(frac["test"] - 0.1) < 0.03
    for name in CATEGORIES:
        mugs = O.list_objects(split="test", category=name)
        assert mugs and all(i.startswith(name + "_") for i in mugs)
        assert O.list_objects(category=name) == sorted(f"{name}_{i:03d}" for i in range(CATEGORIES[name].count))
    with pytest.raises(ValueError):
        O.list_objects(split="training")


def test_list_objects_and_categories():
    O._procedural.cache_clear()
    ids = O.list_objects()  # its speed (target 50 ms) is measured by bench/imports.py
    assert len(ids) == len(set(ids)) >= 304 and "cube_4cm" in ids
    assert set(CATEGORIES) <= set(O.list_categories())


def test_import_and_listing_generate_nothing():
    """Importing the library and listing it build no mesh (its import time: bench/imports.py)."""
    import subprocess
    import sys

    code = ("import mg_env.objects as O; O.list_objects(); import mg_env.objects.procedural as P;"
            "print(P.generator_key.cache_info().currsize)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[-1] == "0"


def test_plot_asset(tmp_path):
    from mg_env.vis.objects import plot_asset

    p = plot_asset(O.load_asset("kettle_000"), tmp_path / "kettle.png")
    assert p.exists() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
