"""motionbenchmaker_data on the real MBM files: counts, parsing conventions, installation, bad input."""

from __future__ import annotations

import importlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import motionbenchmaker_data as mbm
from motionbenchmaker_data.__main__ import main as cli_main
from motionbenchmaker_data.install import swap_in

EXPECTED_SETS = {
    "bookshelf_small_panda", "bookshelf_tall_panda", "bookshelf_thin_panda", "box_panda", "box_panda_flipped",
    "cage_panda", "kitchen_panda", "table_bars_panda", "table_pick_panda", "table_under_pick_panda",
}


def test_every_set_loads_with_right_counts(mbm_sets):
    assert set(mbm_sets) == EXPECTED_SETS
    for s in mbm_sets:
        idx = mbm.list_indices(s)
        assert idx == list(range(1, 81)), s
        for p in (mbm.load_problem(s, 1), mbm.load_problem(s, 80)):
            assert p.start.shape == (7,) and p.goal.shape == (7,)
            assert p.path.ndim == 2 and p.path.shape[1] == 7
            assert np.allclose(p.path[0], p.start, atol=1e-6) or s == "box_panda_flipped"
            assert np.allclose(p.start_fingers, 0.065)
            assert len(p.obstacles) > 0


def test_obstacle_kinds_per_set():
    kinds = {s: {type(o).__name__ for o in mbm.load_problem(s, 1).obstacles} for s in EXPECTED_SETS}
    assert kinds["kitchen_panda"] == {"MeshObstacle"}
    assert kinds["table_bars_panda"] == {"MeshObstacle"}
    assert kinds["cage_panda"] == {"Box"}
    assert kinds["box_panda"] == {"Box", "Cylinder"}


def test_box_scene_parsed_exactly(box_problem):
    """Values copied by hand from box_panda/scene0001.yaml and request0001.yaml."""
    can = next(o for o in box_problem.obstacles if o.name == "Can1")
    assert isinstance(can, mbm.Cylinder)
    assert can.height == pytest.approx(0.14) and can.radius == pytest.approx(0.03)  # dimensions [height, radius]
    np.testing.assert_allclose(can.pose.position, [0.5408380884576693, 0.3580155146897772, -0.3762264457751537])
    np.testing.assert_allclose(can.pose.quaternion_xyzw, [0, 0, 0.07406844364750122, 0.9972531602635496], atol=1e-12)
    base = next(o for o in box_problem.obstacles if o.name == "base")
    np.testing.assert_allclose(base.size, [0.7, 0.7, 0.04])  # full extents
    np.testing.assert_allclose(box_problem.start, [0, -0.785, 0, -2.356, 0, 1.571, 0.785])
    assert box_problem.goal[1] == pytest.approx(1.7628)
    # quaternion (x, y, z, w) = (0, 0, sin(a/2), cos(a/2)): a rotation about z.
    R = can.pose.rotation_matrix()
    a = 2 * np.arctan2(0.07406844364750122, 0.9972531602635496)
    np.testing.assert_allclose(R, [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], atol=1e-12)


def test_inline_meshes_parsed():
    p = mbm.load_problem("kitchen_panda", 1)
    cup = next(o for o in p.obstacles if o.name == "cupboard")
    assert cup.vertices.shape == (28, 3) and cup.triangles.shape == (46, 3)
    np.testing.assert_allclose(cup.vertices[0], [0.4532237350940704, 0.546204686164856, 1.321488738059998])
    np.testing.assert_allclose(cup.world_vertices()[0], cup.vertices[0] + [0.1749302154710213, 0.3626522086668405, -0.7])


def test_box_flipped_swaps_start_and_goal():
    a, b = mbm.load_problem("box_panda", 5), mbm.load_problem("box_panda_flipped", 5)
    np.testing.assert_allclose(a.start, b.goal)
    np.testing.assert_allclose(a.goal, b.start)


def _copy_set(tmp_path: Path, set_name: str = "cage_panda", n: int = 3) -> Path:
    src = mbm.data_home() / "problems" / set_name
    dst = tmp_path / "src" / "problems" / set_name
    dst.mkdir(parents=True)
    for i in range(1, n + 1):
        for kind in ("scene", "request", "path"):
            shutil.copy(src / f"{kind}{i:04d}.yaml", dst)
    return tmp_path / "src"


def test_install_and_list_cli(tmp_path, capsys, monkeypatch):
    src = _copy_set(tmp_path)
    home = tmp_path / "home"
    monkeypatch.setenv("MBM_DATA_DIR", str(home))
    assert cli_main(["install", "--source", str(src)]) == 0
    assert mbm.list_sets() == ["cage_panda"]
    assert mbm.list_indices("cage_panda") == [1, 2, 3]
    capsys.readouterr()
    assert cli_main(["list"]) == 0
    assert "cage_panda" in capsys.readouterr().out


def test_install_from_archive(tmp_path):
    src = _copy_set(tmp_path, n=2)
    archive = shutil.make_archive(str(tmp_path / "mbm"), "gztar", root_dir=src)
    counts = mbm.install(archive, dest=tmp_path / "home")
    assert counts == {"cage_panda": 2}


def test_missing_data_names_install_command(tmp_path, monkeypatch):
    monkeypatch.setenv("MBM_DATA_DIR", str(tmp_path / "nothing"))
    with pytest.raises(mbm.DataNotFoundError, match="python -m motionbenchmaker_data install"):
        mbm.list_sets()


def test_unknown_set_lists_valid_ones():
    with pytest.raises(mbm.DataNotFoundError, match="box_panda"):
        mbm.load_problem("boxes", 1)


def test_missing_problem(tmp_path):
    src = _copy_set(tmp_path, n=1)
    with pytest.raises(mbm.DataNotFoundError, match="scene0002"):
        mbm.load_problem("cage_panda", 2, root=src)


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda t: t.replace("dimensions: [0.14, 0.03]", "dimensions: [0.14]"), "world.collision_objects[0].primitives[0].dimensions"),
        (lambda t: t.replace("type: cylinder", "type: cone"), "world.collision_objects[0].primitives[0].type"),
        (lambda t: t.replace("orientation: [0, 0, 0.07406844364750122, 0.9972531602635496]", "orientation: [0, 0, 0]", 1), "world.collision_objects[0].primitive_poses[0].orientation"),
        (lambda t: t.replace("position: [0.5408380884576693", "position: [.nan", 1), "world.collision_objects[0].primitive_poses[0].position"),
        (lambda t: t.replace("world:", "world: [", 1), "<document>"),
    ],
)
def test_malformed_scene_names_file_and_field(tmp_path, edit, field):
    d = tmp_path / "problems" / "box_panda"
    d.mkdir(parents=True)
    src = mbm.data_home() / "problems" / "box_panda"
    for kind in ("request", "path"):
        shutil.copy(src / f"{kind}0001.yaml", d)
    (d / "scene0001.yaml").write_text(edit((src / "scene0001.yaml").read_text()))
    mbm.store._load_cached.cache_clear()
    with pytest.raises(mbm.MalformedFileError) as info:
        mbm.load_problem("box_panda", 1, root=tmp_path)
    assert info.value.field == field
    assert str(d / "scene0001.yaml") in str(info.value)


def test_malformed_request_missing_joint(tmp_path):
    d = tmp_path / "problems" / "box_panda"
    d.mkdir(parents=True)
    src = mbm.data_home() / "problems" / "box_panda"
    shutil.copy(src / "scene0001.yaml", d)
    text = (src / "request0001.yaml").read_text().replace("joint_name: panda_joint7", "joint_name: panda_finger_joint1")
    (d / "request0001.yaml").write_text(text)
    with pytest.raises(mbm.MalformedFileError, match=r"missing joints \['panda_joint7'\]"):
        mbm.load_problem("box_panda", 1, root=tmp_path)


def test_reinstall_replaces_sets_keeps_others_and_force_drops_them(tmp_path):
    home = tmp_path / "home"
    assert mbm.install(_copy_set(tmp_path / "a", "cage_panda", 3), home) == {"cage_panda": 3}
    assert mbm.install(_copy_set(tmp_path / "b", "box_panda", 1), home) == {"box_panda": 1, "cage_panda": 3}
    assert mbm.install(_copy_set(tmp_path / "c", "cage_panda", 2), home) == {"box_panda": 1, "cage_panda": 2}
    assert mbm.list_indices("cage_panda", home) == [1, 2]  # the set was replaced, not merged
    manifest = json.loads((home / mbm.store.MANIFEST).read_text())
    assert manifest["source"] == str((tmp_path / "c" / "src").resolve())
    assert manifest["sets"] == {"box_panda": 1, "cage_panda": 2}
    assert mbm.install(_copy_set(tmp_path / "d", "cage_panda", 1), home, force=True) == {"cage_panda": 1}
    assert mbm.list_sets(home) == ["cage_panda"]
    assert sorted(p.name for p in home.iterdir()) == ["INSTALL.json", "problems"]  # no staging folder left


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two renames"])
def test_swap_in_exchanges_folders(tmp_path, monkeypatch, exchange):
    if not exchange:  # a system without renameat2(RENAME_EXCHANGE)
        monkeypatch.setattr(importlib.import_module("motionbenchmaker_data.install"), "_exchange", lambda a, b: False)
    new, target = tmp_path / "new", tmp_path / "target"
    new.mkdir()
    (new / "a").write_text("new")
    swap_in(new, target)  # nothing there yet: a plain rename
    assert (target / "a").read_text() == "new" and not new.exists()
    new.mkdir()
    (new / "a").write_text("newer")
    swap_in(new, target)
    assert (target / "a").read_text() == "newer" and (new / "a").read_text() == "new"


def test_mesh_file_resource_is_loaded_and_scaled(tmp_path):
    """robowflex's ``resource`` meshes: a path relative to the scene file, scaled by ``dimensions``; files beside the
    sets under problems/ are installed with them."""
    import trimesh

    src = _copy_set(tmp_path, "box_panda", 1)
    d = src / "problems" / "box_panda"
    (d.parent / "meshes").mkdir()
    trimesh.creation.box(extents=[1.0, 1.0, 1.0]).export(d.parent / "meshes" / "cube.stl")
    obj = ("  collision_objects:\n    - id: cube\n      meshes:\n        - resource: ../meshes/cube.stl\n"
           "          dimensions: [0.1, 0.2, 0.3]\n      mesh_poses:\n        - position: [0.5, 0, 0.5]\n"
           "          orientation: [0, 0, 0, 1]\n")
    scene = d / "scene0001.yaml"
    scene.write_text(scene.read_text().replace("  collision_objects:\n", obj, 1))
    assert mbm.install(src, dest=tmp_path / "home") == {"box_panda": 1}
    shutil.rmtree(src)  # the installed scene reads the installed mesh
    cube = next(o for o in mbm.load_problem("box_panda", 1, root=tmp_path / "home").obstacles if o.name == "cube")
    assert isinstance(cube, mbm.MeshObstacle) and cube.triangles.shape == (12, 3)
    np.testing.assert_allclose(cube.vertices.max(axis=0) - cube.vertices.min(axis=0), [0.1, 0.2, 0.3])


def test_check_cli_reads_every_installed_file(tmp_path, capsys):
    mbm.install(_copy_set(tmp_path, "cage_panda", 2), dest=tmp_path / "home")
    assert cli_main(["check", "--root", str(tmp_path / "home")]) == 0
    assert "all 2 problems of 1 sets read without error" in capsys.readouterr().out
    scene = tmp_path / "home" / "problems" / "cage_panda" / "scene0002.yaml"
    scene.write_text(scene.read_text().replace("type: box", "type: boxx", 1))
    assert cli_main(["check", "--root", str(tmp_path / "home")]) == 2
    assert f"cage_panda problem 2: {scene}: field 'world.collision_objects[0].primitives[0].type': unknown primitive 'boxx'" \
        in capsys.readouterr().err
