"""Importing real meshes into the user library: parts, units, repair, rejection, registry."""
import numpy as np
import pytest
import trimesh

import mg_env.objects as O
from dataset_tools.import_mesh import import_mesh, main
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
    a = O.load_asset(import_mesh(path, category="bottle"))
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
    assert capsys.readouterr().out.strip() == "mug_cli"
    assert (lib / "mug_cli" / "meta.json").exists()
    assert main([str(folder), "--category", "mug", "--units", "mm", "--library", str(lib), "--id", "mug_cli"]) == 2
    assert "already exists" in capsys.readouterr().err
