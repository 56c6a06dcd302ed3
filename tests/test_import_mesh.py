"""Importing real meshes into the user library: parts, units, repair, rejection, registry."""
import numpy as np
import pytest
import trimesh

import mg_env.objects as O
from dataset_tools.import_mesh import import_mesh, main
from mg_env.cli import run
from mg_env.objects import parts as P


pytestmark = pytest.mark.usefixtures("isolated_library")


def _mug_parts_mm(folder):
    """A box 'body' and a loop 'handle' in millimetres, one file per part (STL + OBJ)."""
    folder.mkdir()
    body = P.box((60, 60, 80), (0, 0, 40))
    handle = P.loop_handle(28, 28, 20, 60, 25, 6)
    body.export(folder / "body.stl")
    handle.export(folder / "handle.obj")
    return folder


def test_multi_part_folder(tmp_path):
    oid = import_mesh(_mug_parts_mm(tmp_path / "my_mug"), category="mug", units="mm")
    assert oid == "mug_my_mug" and oid in O.list_objects() and oid in O.list_objects(category="mug")
    a = O.load_asset(oid)
    assert a.category == "mug" and sorted(a.part_names) == ["body", "handle"]
    assert a.mesh.is_watertight and len(a.face_parts) == len(a.mesh.faces)
    assert set(np.unique(a.face_parts)) == {0, 1}
    np.testing.assert_allclose(a.mesh.extents, [0.06 + 0.025 + 0.006 - 0.002, 0.06, 0.08], atol=2e-3)
    lo, hi = a.mesh.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)
    assert a.density == O.CATEGORIES["mug"].density and a.mass == pytest.approx(a.volume * a.density)
    assert a.hull_loader is not None  # coacd on first collision_hulls (tested in test_objects)
    pc = a.point_cloud(2048, seed=0)
    handle = a.part_names.index("handle")
    assert pc.points[pc.parts == handle][:, 0].mean() > pc.points[pc.parts != handle][:, 0].mean() + 0.03
    # --parts selects and orders parts; the written files are where they should be
    oid2 = import_mesh(tmp_path / "my_mug", category="mug", parts=["handle", "body"], units="mm", object_id="mug_b")
    assert O.load_asset(oid2).part_names == ["handle", "body"]
    d = tmp_path / "library" / oid2
    assert {p.name for p in d.iterdir()} >= {"mesh.ply", "face_parts.npy", "meta.json"}


def test_scene_with_named_submeshes(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(P.cylinder(0.03, 0.15, (0, 0, 0.075)), node_name="body", geom_name="body")
    scene.add_geometry(P.cylinder(0.012, 0.03, (0, 0, 0.16)), node_name="cap", geom_name="cap")
    path = tmp_path / "bottle.glb"
    scene.export(path)
    a = O.load_asset(import_mesh(path, category="bottle", up="z"))  # trimesh writes GLB as it is: Z up
    assert sorted(a.part_names) == ["body", "cap"] and set(np.unique(a.face_parts)) == {0, 1}
    np.testing.assert_allclose(a.mesh.extents, [0.06, 0.06, 0.175], atol=1e-3)


def test_open_box_is_repaired(tmp_path):
    box = trimesh.creation.box((6, 4, 2))
    box.update_faces(np.arange(len(box.faces)) != 0)  # remove one triangle: a hole
    assert not box.is_watertight
    path = tmp_path / "open_box.stl"
    box.export(path)
    a = O.load_asset(import_mesh(path, category="carton", units="cm"))
    assert a.mesh.is_watertight and a.part_names == ["body"]
    assert a.volume == pytest.approx(0.06 * 0.04 * 0.02, rel=1e-6)


def test_degenerate_meshes_rejected(tmp_path):
    plane = tmp_path / "plane.obj"
    trimesh.Trimesh([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]], [[0, 1, 2], [0, 2, 3]]).export(plane)
    with pytest.raises(ValueError, match=r"plane\.obj.*degenerate"):
        import_mesh(plane, category="carton")
    grid = tmp_path / "grid.ply"  # flat, more faces: passes the face count, fails on volume
    xy = np.stack(np.meshgrid(np.linspace(0, 0.1, 4), np.linspace(0, 0.1, 4)), -1).reshape(-1, 2)
    tri = trimesh.Trimesh(np.column_stack([xy, np.zeros(len(xy))]),
                          [[i * 4 + j, i * 4 + j + 1, i * 4 + j + 5] for i in range(3) for j in range(3)]
                          + [[i * 4 + j, i * 4 + j + 5, i * 4 + j + 4] for i in range(3) for j in range(3)])
    tri.export(grid)
    with pytest.raises(ValueError, match=r"grid\.ply.*(degenerate|watertight)"):
        import_mesh(grid, category="carton")
    assert O.list_objects() == sorted(O.list_objects()) and not any("plane" in i or "grid" in i for i in O.list_objects())


def test_wrong_units_missing_parts_and_reserved_ids(tmp_path):
    folder = _mug_parts_mm(tmp_path / "m")
    with pytest.raises(ValueError, match="wrong --units"):
        import_mesh(folder, category="mug", units="m")  # 80 m tall
    with pytest.raises(ValueError, match=r"\['spout'\] not found"):
        import_mesh(folder, category="mug", parts=["body", "spout"], units="mm")
    with pytest.raises(ValueError, match="reserved"):
        import_mesh(folder, category="mug", units="mm", object_id="mug_003")
    with pytest.raises(ValueError, match="no such file"):
        import_mesh(tmp_path / "nothing.obj", category="mug")


def test_cli(tmp_path, capsys):
    folder = _mug_parts_mm(tmp_path / "cli_mug")
    lib = tmp_path / "other_lib"
    assert main([str(folder), "--category", "mug", "--parts", "handle", "body", "--units", "mm",
                 "--library", str(lib), "--id", "mug_cli"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("imported mug_cli") and "pieces    1" in out
    assert (lib / "mug_cli" / "meta.json").exists()
    assert run(main, [str(folder), "--category", "mug", "--units", "mm", "--library", str(lib), "--id", "mug_cli"]) == 2
    assert "already exists" in capsys.readouterr().err


# --- issue 9: what a user meets with real files and careless arguments --------------------------
import importlib.util  # noqa: E402
import shutil  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

from dataset_tools.import_mesh import MeshImportWarning  # noqa: E402


def _site(pkg: str, rel: str) -> Path:
    """A mesh that ships inside an installed package (read in place, copied only to tmp)."""
    path = Path(importlib.util.find_spec(pkg).submodule_search_locations[0]) / rel
    if not path.exists():
        pytest.skip(f"{pkg} has no {rel}")
    return path


BEAKER = ("mani_skill", "assets/deformable_manipulation/beaker.glb")  # 2.2 units across, no unit
BOWL = ("mani_skill", "envs/tasks/humanoid/assets/frl_apartment_bowl_07.glb")  # Y up, 32.9 x 12.9 cm
KETTLE = "envs/assets/kitchen_franka/kitchen_assets/meshes/"  # gymnasium_robotics: kettle + kettlehandle


def _kettle(tmp_path, handle=True):
    d = tmp_path / "kettle"
    d.mkdir()
    shutil.copy(_site("gymnasium_robotics", KETTLE + "kettle.stl"), d / "body.stl")
    if handle:
        shutil.copy(_site("gymnasium_robotics", KETTLE + "kettlehandle.stl"), d / "handle.stl")
    return d


def _meta(oid):
    return O.load_asset(oid).meta


def test_target_size_and_scale_on_the_real_beaker(tmp_path):
    beaker = _site(*BEAKER)
    with pytest.raises(ValueError, match="use --target-size"):
        import_mesh(beaker, category="beaker")  # 2.2 m: no --units fits
    a = O.load_asset(import_mesh(beaker, category="beaker", target_size=0.1, object_id="beaker_10cm"))
    assert a.extents.max() == pytest.approx(0.1, rel=1e-6)  # PLY stores float32
    b = O.load_asset(import_mesh(beaker, category="beaker", units="cm", scale=5, object_id="beaker_x5"))
    assert b.extents.max() == pytest.approx(0.05 * 2.1863, rel=1e-3)
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="--scale"):
            import_mesh(beaker, category="beaker", scale=bad, object_id="beaker_bad")
    with pytest.raises(ValueError, match="--target-size"):
        import_mesh(beaker, category="beaker", target_size=-0.1, object_id="beaker_bad")


def test_up_axis_real_y_up_bowl_stands_upright(tmp_path):
    bowl = _site(*BOWL)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # trimesh's Scene.dump warning is gone
        a = O.load_asset(import_mesh(bowl, category="bowl", object_id="bowl_auto"))
    np.testing.assert_allclose(a.extents, [0.3293, 0.3292, 0.1286], atol=1e-3)  # glTF: +y up -> +z
    assert a.meta["up"] == "y"
    side = O.load_asset(import_mesh(bowl, category="bowl", up="z", object_id="bowl_side"))
    np.testing.assert_allclose(side.extents, [0.3293, 0.1286, 0.3292], atol=1e-3)  # on its side
    box = tmp_path / "box.stl"
    trimesh.creation.box((0.02, 0.03, 0.05)).export(box)
    for up, ext in [("x", [0.05, 0.03, 0.02]), ("-y", [0.02, 0.05, 0.03]), ("-z", [0.02, 0.03, 0.05])]:
        np.testing.assert_allclose(O.load_asset(import_mesh(box, category="block", up=up, object_id=f"b{up[-1]}"
                                                            + ("n" if up[0] == "-" else ""))).extents, ext, atol=1e-9)


def test_cli_prints_size_volume_mass_pieces_and_warns_on_size(tmp_path, capsys):
    big = tmp_path / "crate.stl"
    trimesh.creation.box((50, 30, 30)).export(big)  # 50 cm
    assert main([str(big), "--category", "carton", "--units", "cm", "--density", "250"]) == 0
    cap = capsys.readouterr()
    assert "50.0 x 30.0 x 30.0 cm" in cap.out and "4.5e+04 cm^3" in cap.out
    assert "250 kg/m^3 (--density)" in cap.out and "1.125e+04 g" in cap.out and "pieces    1" in cap.out
    assert "warning:" in cap.err and "50.0 cm across, outside the 2-40 cm" in cap.err
    small = tmp_path / "dice.stl"
    trimesh.creation.box((15, 10, 10)).export(small)
    with pytest.warns(MeshImportWarning, match="1.5 cm across, outside the 2-40 cm"):
        import_mesh(small, category="carton", units="mm")


def test_kettle_handle_floating_above_body_is_refused_or_allowed(tmp_path):
    d = _kettle(tmp_path)
    with pytest.raises(ValueError, match=r"2 disconnected pieces: piece 2 \(part handle.*7\.\d cm from the rest.*--allow-pieces"):
        import_mesh(d, category="kettle")
    assert "kettle_kettle" not in O.list_objects()
    with pytest.warns(MeshImportWarning, match="disconnected"):
        oid = import_mesh(d, category="kettle", allow_pieces=True)
    meta = _meta(oid)
    assert len(meta["pieces"]) == 2 and meta["pieces"][1]["parts"] == ["handle"]
    assert O.load_asset(oid).mesh.is_watertight


def test_kettle_body_hole_is_filled_and_shells_unioned(tmp_path):
    d = _kettle(tmp_path, handle=False)  # 4 shells; the lid has a 16-edge hole trimesh does not fill
    with pytest.warns(MeshImportWarning, match="4 shells overlap"):
        a = O.load_asset(import_mesh(d, category="kettle"))
    assert a.mesh.is_watertight and len(a.meta["pieces"]) == 1
    assert any("filled a hole of 16 edges" in n for n in a.meta["repairs"])


def test_unrepairable_hole_says_where_and_what_to_do(tmp_path):
    box = trimesh.creation.box((0.04, 0.04, 0.04))
    n = box.face_normals
    box.update_faces(~((n[:, 0] > 0.5) | (n[:, 1] > 0.5)))  # two adjacent sides gone: a bent, non-planar hole
    path = tmp_path / "bent_hole.stl"
    box.export(path)
    with pytest.raises(ValueError, match=r"bent_hole\.stl \(part 'body'\).*6 open edges.*1 hole\(s\).*cm across at "
                                         r"\(.*\) m.*Blender.*--parts"):
        import_mesh(path, category="carton")


@pytest.mark.parametrize("density", [-1000, 0, float("nan"), float("inf"), 5, 1e6])
def test_bad_density_rejected(tmp_path, density):
    path = tmp_path / "cube.stl"
    trimesh.creation.box((0.05, 0.05, 0.05)).export(path)
    with pytest.raises(ValueError, match="--density must be a finite number within 10-23000 kg/m"):
        import_mesh(path, category="carton", density=density)


def test_density_source_default_and_mass(tmp_path, capsys):
    path = tmp_path / "cube.stl"
    trimesh.creation.box((0.05, 0.05, 0.05)).export(path)
    with pytest.warns(MeshImportWarning, match="500 kg/m\\^3 \\(the default: 'gizmo' is not a built-in"):
        oid = import_mesh(path, category="gizmo")
    assert _meta(oid)["density_source"].startswith("default")
    a = O.load_asset(import_mesh(path, category="gizmo", mass=0.25, object_id="gizmo_mass"))
    assert a.mass == pytest.approx(0.25) and a.density == pytest.approx(0.25 / 0.05 ** 3)
    for bad, what in [(0, "--mass must be"), (float("nan"), "--mass must be"), (500.0, "outside the plausible")]:
        with pytest.raises(ValueError, match=what):
            import_mesh(path, category="gizmo", mass=bad, object_id="gizmo_bad")
    with pytest.raises(ValueError, match="not both"):
        import_mesh(path, category="gizmo", mass=1.0, density=1000, object_id="gizmo_bad")
    assert main([str(path), "--category", "mug", "--id", "mug_cube"]) == 0
    assert "2000 kg/m^3 (category 'mug')" in capsys.readouterr().out


def test_nan_vertex_rejected_and_overlapping_cubes_not_double_counted(tmp_path):
    cube = trimesh.creation.box((0.04, 0.04, 0.04))
    v = cube.vertices.copy()
    v[3] = np.nan
    nan_path = tmp_path / "nan_cube.obj"
    nan_path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in v)
                        + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in cube.faces))
    with pytest.raises(ValueError, match=r"nan_cube\.obj.*1 vertices are NaN or infinite \(first: vertex 3\)"):
        import_mesh(nan_path, category="carton")
    other = trimesh.creation.box((0.04, 0.04, 0.04))
    other.apply_translation((0.02, 0, 0))
    two = tmp_path / "two_cubes.stl"
    trimesh.util.concatenate([cube, other]).export(two)
    with pytest.warns(MeshImportWarning, match="2 shells overlap.*33% would have been counted twice"):
        a = O.load_asset(import_mesh(two, category="carton"))
    assert a.volume == pytest.approx(0.06 * 0.04 * 0.04, rel=1e-6)


def _entries(lib: Path) -> list[str]:
    """What the library folder holds besides the entries' locks (.locks/<id>.lock, kept: see exclusive_lock)."""
    return sorted(p.name for p in lib.iterdir() if p.name != ".locks")


def test_overwrite_is_atomic_and_cleans_up(tmp_path, monkeypatch):
    import mg_env.objects.library as L

    small, large = tmp_path / "small" / "thing.stl", tmp_path / "large" / "thing.stl"
    for p, s in ((small, 0.03), (large, 0.06)):
        p.parent.mkdir()
        trimesh.creation.icosphere(subdivisions=2 if s < 0.05 else 3, radius=s / 2).export(p)
    oid = import_mesh(small, category="ball")
    n_small = len(O.load_asset(oid).mesh.faces)
    real = L.atomic_write_bytes

    def killed_at_meta(path, data):  # the process dies after the new mesh and labels are on disk
        if Path(path).name == "meta.json":
            raise KeyboardInterrupt("killed")
        real(path, data)

    monkeypatch.setattr(L, "atomic_write_bytes", killed_at_meta)
    with pytest.raises(KeyboardInterrupt):
        import_mesh(large, category="ball", overwrite=True)
    monkeypatch.setattr(L, "atomic_write_bytes", real)
    O.load_asset.cache_clear()
    lib = tmp_path / "library"
    assert len(O.load_asset(oid).mesh.faces) == n_small  # the old entry, whole
    assert _entries(lib) == [oid]  # no temp folder left
    # a kill -9 leaves a hidden folder: never listed, removed by the next import of that id
    shutil.copytree(lib / oid, lib / f".{oid}.abc123.tmp")
    assert O.list_objects().count(oid) == 1
    import_mesh(large, category="ball", overwrite=True)
    O.load_asset.cache_clear()
    assert len(O.load_asset(oid).mesh.faces) > n_small
    assert _entries(lib) == [oid]


def test_id_that_sanitises_to_something_else_is_rejected(tmp_path, capsys):
    path = tmp_path / "cube.stl"
    trimesh.creation.box((0.05, 0.05, 0.05)).export(path)
    for bad in ("...", "My Mug", "mug-2", "Mug_2"):
        with pytest.raises(ValueError, match="is not a valid id"):
            import_mesh(path, category="mug", object_id=bad)
    assert run(main, [str(path), "--category", "mug", "--id", "..."]) == 2
    assert capsys.readouterr().err.count("\n") == 1


# --- issue 28: nothing lost under races, every repair said, sanity of up axis, size and mass ------
import os  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import types  # noqa: E402

from dataset_tools.import_mesh import (MAX_ID_CHARS, MAX_PLAUSIBLE_MASS_KG, STAND_TIP_DEG, entry_lock,  # noqa: E402
                                       tip_angle)


def test_every_filled_hole_is_reported_and_an_open_tube_is_closed(tmp_path):
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    box.update_faces(box.face_normals[:, 2] < 0.5)  # no top face: a 4-edge hole trimesh's fill_holes closes
    box.export(tmp_path / "open_top.stl")
    a = O.load_asset(import_mesh(tmp_path / "open_top.stl", category="carton"))
    assert a.mesh.is_watertight and a.volume == pytest.approx(0.05 ** 3, rel=1e-6)
    assert [n.split(",")[0] for n in a.meta["repairs"]] == ["filled a hole of 4 edges"]
    tube = trimesh.creation.cylinder(radius=0.02, height=0.08, sections=24)
    tube.update_faces(np.abs(tube.face_normals[:, 2]) < 0.5)  # both caps gone: two planar 24-edge holes
    tube.export(tmp_path / "tube.stl")
    t = O.load_asset(import_mesh(tmp_path / "tube.stl", category="can"))
    assert t.mesh.is_watertight
    assert t.volume == pytest.approx(0.5 * 24 * 0.02 ** 2 * np.sin(2 * np.pi / 24) * 0.08, rel=1e-6)
    assert sum(n.startswith("filled a hole of 24 edges") for n in t.meta["repairs"]) == 2


def test_an_over_long_id_and_wrong_units_say_what_is_allowed(tmp_path, capsys):
    apple = tmp_path / "apple.stl"
    trimesh.creation.icosphere(subdivisions=3, radius=0.025).export(apple)  # 5 cm, in metres
    assert run(main, [str(apple), "--category", "fruit", "--id", "a" * 300]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--id is 300 characters long; an id has at most {MAX_ID_CHARS}" in err
    with pytest.raises(ValueError, match=r"5e-05 m across after --units mm.*did you mean --units m, which makes it 5 cm"):
        import_mesh(apple, category="fruit", units="mm")
    a = O.load_asset(import_mesh(apple, category="fruit", units="mm", target_size=0.08))  # --target-size rescues it
    assert a.extents.max() == pytest.approx(0.08, rel=1e-6) and a.mesh.is_watertight


def _up_warnings(rec) -> list[str]:
    return [str(w.message) for w in rec if "lie on its side" in str(w.message)]


def test_an_object_lying_on_its_side_warns_naming_the_up_axis(tmp_path):
    can = trimesh.creation.cylinder(radius=0.03, height=0.12, sections=48)
    can.export(tmp_path / "standing.stl")
    can.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))  # its axis along x
    can.export(tmp_path / "lying.stl")
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        import_mesh(tmp_path / "standing.stl", category="can")
        assert not _up_warnings(rec)
        oid = import_mesh(tmp_path / "lying.stl", category="can")
    (msg,) = _up_warnings(rec)
    assert re.search(r"with --up z the object seems to lie on its side.*with --up -?x it would stand", msg)
    assert _meta(oid)["warnings"] == [msg]
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        a = O.load_asset(import_mesh(tmp_path / "lying.stl", category="can", up="x", object_id="can_up_x"))
    assert not _up_warnings(rec) and a.extents[2] == pytest.approx(0.12, rel=1e-6)


@pytest.mark.parametrize("name", ["beaker", "bottle"])
def test_maniskills_z_up_glbs_warn_under_up_auto(name):
    path = _site("mani_skill", f"assets/deformable_manipulation/{name}.glb")
    with pytest.warns(MeshImportWarning, match=r"with --up y the object seems to lie on its side.*--up z"):
        import_mesh(path, category=name, target_size=0.1)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        a = O.load_asset(import_mesh(path, category=name, target_size=0.1, up="z", object_id=f"{name}_z"))
    assert not _up_warnings(rec) and tip_angle(a.mesh, np.array([0.0, 0.0, 1.0])) >= STAND_TIP_DEG  # it stands


def test_an_implausible_mass_warns_with_the_bound(tmp_path):
    with pytest.warns(MeshImportWarning, match=rf"mass 4.31 kg .* more than the {MAX_PLAUSIBLE_MASS_KG:g} kg"):
        import_mesh(_site(*BOWL), category="bowl")
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        import_mesh(_site(*BOWL), category="bowl", mass=0.9, object_id="bowl_light")  # its real mass: no warning
    assert not [w for w in rec if "kg an object held" in str(w.message)]


def test_one_import_of_an_id_at_a_time(tmp_path, capsys):
    mesh = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=4, radius=0.03).export(mesh)
    lib = tmp_path / "library"
    with entry_lock(lib, "ball_x"):  # another import of ball_x is under way
        assert run(main, [str(mesh), "--category", "ball", "--id", "ball_x"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "ball_x is being imported by another process (pid" in err
    assert not (lib / "ball_x").exists()
    # two real processes: one imports, the other is told why not, in one line; one entry, no temp folder
    cmd = [sys.executable, "-m", "dataset_tools.import_mesh", str(mesh), "--category", "ball", "--id", "ball_y",
           "--density", "500"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = sorted((p.wait(timeout=300), p.stderr.read()) for p in procs)
    assert [rc for rc, _ in results] == [0, 2], results
    lost = results[1][1].strip().splitlines()[-1]
    assert "being imported by another process" in lost or "already exists" in lost, lost
    assert _entries(lib) == ["ball_y"] and O.load_asset("ball_y").mesh.is_watertight


def test_stale_temp_cleanup_spares_a_live_importers_folder(tmp_path):
    mesh = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=0.03).export(mesh)
    lib = tmp_path / "library"
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (lib / f".ball_z.{live.pid}.abc.tmp").mkdir(parents=True)  # a live process's half-written entry
        (lib / ".ball_z.999999999.def.tmp").mkdir()  # a killed one's (no such pid)
        import_mesh(mesh, category="ball", object_id="ball_z")
        assert _entries(lib) == [f".ball_z.{live.pid}.abc.tmp", "ball_z"]
    finally:
        live.kill()
        live.wait()


def test_a_mujoco_xml_goes_to_import_mjcf(tmp_path, monkeypatch, capsys):
    xml = str(tmp_path / "obj.xml")
    seen = []
    fake = types.ModuleType("dataset_tools.import_mjcf")
    fake.main = lambda argv: seen.append(argv) or 0
    monkeypatch.setitem(sys.modules, "dataset_tools.import_mjcf", fake)
    assert main([xml, "--id", "thing"]) == 0 and seen == [[xml, "--id", "thing"]]
    monkeypatch.setitem(sys.modules, "dataset_tools.import_mjcf", None)  # not installed
    assert run(main, [xml]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "MuJoCo XML import is not available" in err
