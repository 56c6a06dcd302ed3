"""Pinned geometry: library objects load the shipped mesh and collision model (no CoACD on this
machine), datasets record the geometry their labels were made with and warn when it differs here,
CoACD failure is an error rather than a silent convex hull, and the observed cloud is a fixed
function of the pinned mesh (the same input for every agent on every machine)."""
import hashlib
import json
import shutil
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

import mg_env.objects as O
from mg_env.datasets import GeometryWarning, load_dataset, object_geometry, write_manifest
from mg_env.objects.pinned import pinned_index, pinned_path

FIXTURE = Path(__file__).parent / "fixtures" / "synth_dataset"
# sha256 (first 16 hex) of the float32 points of load_asset(id).point_cloud() (8192 points, seed 0),
# measured once on the pinned meshes: a different value means the observation moved with the machine
OBSERVED_CLOUD = {"mug_000": "97012b706975e2c2", "cube_4cm": "9519743e1f178932"}


def test_every_library_object_is_pinned_and_loads_without_generating(monkeypatch):
    index = pinned_index()
    library = [o for o in O.list_objects() if o in O.PRIMITIVES or O._procedural_index(o)]
    assert sorted(index) == sorted(library)
    monkeypatch.setattr(O, "generated_asset", lambda oid: pytest.fail(f"{oid} generated although pinned"))
    O.load_asset.cache_clear()
    try:
        for oid in ("mug_000", "cube_4cm", "kettle_015"):
            a = O.load_asset(oid)
            assert a.meta["collision"]["pinned"] and a.geometry == index[oid]["geometry"], oid
            assert len(a.collision_hulls) == index[oid]["hulls"] and len(a.mesh.faces) == index[oid]["faces"]
    finally:
        O.load_asset.cache_clear()


def test_the_observed_cloud_is_a_function_of_the_pinned_mesh():
    for oid, want in OBSERVED_CLOUD.items():
        pts = O.load_asset(oid).point_cloud().points
        got = hashlib.sha256(np.ascontiguousarray(pts, dtype=np.float32).tobytes()).hexdigest()[:16]
        assert got == want, (oid, got)


def _fixture_with_geometry(tmp_path, edit=None) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(FIXTURE, root)
    manifest = json.loads((root / "manifest.json").read_text())
    geometry = object_geometry(manifest["build"]["objects"])
    if edit:
        geometry.update(edit)
    write_manifest(root, manifest["build"], manifest["counts"], geometry=geometry)
    return root


def test_a_dataset_warns_naming_the_objects_whose_geometry_differs(tmp_path):
    same = _fixture_with_geometry(tmp_path / "a")
    with warnings.catch_warnings():
        warnings.simplefilter("error", GeometryWarning)
        load_dataset(same)  # the geometry it records is this machine's: no warning
    other = _fixture_with_geometry(tmp_path / "b", edit={"mug_000": "0" * 16})
    with pytest.warns(GeometryWarning, match=r"1 of 2 objects have other geometry.*\(mug_000\)"):
        load_dataset(other)
    with pytest.warns(GeometryWarning, match="built before object geometry was recorded"):
        load_dataset(FIXTURE)


def test_coacd_failure_is_an_error_not_a_silent_convex_hull(monkeypatch):
    from mg_env.objects import collision

    def aborts(*a, **k):
        return subprocess.CompletedProcess(a, -6, "", "Assertion `t.size() > 0' failed.")

    monkeypatch.setattr(subprocess, "run", aborts)  # run_coacd starts its CoACD worker through subprocess.run
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    with pytest.raises(collision.CoacdError, match="CoACD failed.*exit -6.*not used silently"):
        collision.run_coacd(box)
    hull, = collision.run_coacd(box, convex_fallback=True)  # only where asked for
    assert len(hull) == 8


def test_pinned_files_are_small_data():
    total = sum(v["bytes"] for v in pinned_index().values())
    assert total < 40 * 2**20, total  # shipped with the package: say so in docs/objects.md if it grows
    assert pinned_path("mug_000").stat().st_size == pinned_index()["mug_000"]["bytes"]
