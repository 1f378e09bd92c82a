"""Bad input across the MBM data, the weights and the benchmark CLI: each case gives its own clear message, no traceback.

Bad data is one real problem copied from the installed dataset into tmp_path and corrupted there; MBM_DATA_DIR
points at a data home in tmp_path, so the real installation is only ever read.
"""

from __future__ import annotations

import shutil
import tarfile
from pathlib import Path

import pytest

import motionbenchmaker_data as mbm
from motionbenchmaker_data.__main__ import main as data_cli

REAL_HOME = mbm.data_home()  # read before any test moves MBM_DATA_DIR


def _copy_problem(src_root: Path, set_name: str, index: int = 1, kinds=("scene", "request", "path")) -> Path:
    """Problem ``index`` of the installed ``set_name`` as problem 1 of ``src_root/problems/set_name``."""
    d = src_root / "problems" / set_name
    d.mkdir(parents=True, exist_ok=True)
    for kind in kinds:
        shutil.copy(REAL_HOME / "problems" / set_name / f"{kind}{index:04d}.yaml", d / f"{kind}0001.yaml")
    return d


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


@pytest.fixture
def home(tmp_path, monkeypatch) -> Path:
    """A data home holding a good install of cage_panda problem 1."""
    h = tmp_path / "home"
    monkeypatch.setenv("MBM_DATA_DIR", str(h))
    _copy_problem(tmp_path / "good", "cage_panda")
    assert mbm.install(tmp_path / "good", h) == {"cage_panda": 1}
    return h


def _install_fails(source: Path, capsys) -> str:
    """Run ``python -m motionbenchmaker_data install --source`` in-process; it must exit 2 without a traceback."""
    capsys.readouterr()
    assert data_cli(["install", "--source", str(source), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("error: ")
    return err


SCENE_OBJECT_MESH = "  collision_objects:\n    - id: extra\n      meshes:\n        - resource: {res}\n      mesh_poses:\n" \
    "        - position: [0.5, 0, 0.5]\n          orientation: [0, 0, 0, 1]\n"

# (set, file kind, old text, new text, words the message must hold)
BAD_FILES = {
    "broken YAML": ("box_panda", "scene", "world:", "world: [", ["field '<document>'", "invalid YAML at line"]),
    "missing key": ("box_panda", "request", "goal_constraints:", "goal_constraint:",
                    ["field 'goal_constraints': required key is missing"]),
    "wrong joint name": ("box_panda", "path", "panda_joint3,", "panda_jiont3,",
                         ["field 'joint_trajectory.joint_names[2]'", "unknown joint 'panda_jiont3'",
                          "valid Panda joints: panda_joint1..panda_joint7, panda_finger_joint1, panda_finger_joint2"]),
    "NaN in path": ("box_panda", "path", "positions: [0, -0.785", "positions: [.nan, -0.785",
                    ["field 'joint_trajectory.points[0].positions'", "non-finite value (NaN or inf)"]),
    "short path row": ("box_panda", "path", "[0, -0.785, 0, -2.356, 0, 1.571, 0.785]", "[0, -0.785, 0, -2.356, 0, 1.571]",
                       ["expected 7 numbers (one per joint name, rad), got 6"]),
    "start state length": ("box_panda", "request", "0.785, 0.065, 0.065]", "0.785, 0.065]",
                           ["field 'start_state.joint_state.position': 8 positions for 9 joint names"]),
    "fingers in mm": ("box_panda", "request", "0.065, 0.065]", "65, 65]",
                      ["finger positions [65.0, 65.0] outside [0.0, 0.08] m (MBM stores 0.065 m per finger)"]),
    "goal in degrees": ("box_panda", "request", "position: 1.7628", "position: 101.0",
                        ["panda_joint2 = 101 rad is outside its limits [-1.7628, 1.7628] rad", "MBM stores radians"]),
    "negative box size": ("box_panda", "scene", "dimensions: [0.7, 0.7, 0.04]", "dimensions: [0.7, -0.7, 0.04]",
                          ["primitives[0].dimensions'", "box [x, y, z] extents must be positive, got [0.7, -0.7, 0.04]"]),
    "unknown primitive": ("box_panda", "scene", "type: cylinder", "type: cone",
                          ["unknown primitive 'cone'; valid: box, cylinder, sphere"]),
    "mesh index out of range": ("kitchen_panda", "scene", "- [0, 1, 2]", "- [0, 1, 99999]",
                                ["meshes[0].triangles'", "vertex index 99999 out of range (the mesh has"]),
    "missing mesh file": ("box_panda", "scene", "  collision_objects:\n", SCENE_OBJECT_MESH.format(res="meshes/gone.stl"),
                          ["field 'world.collision_objects[0].meshes[0].resource'", "mesh file 'meshes/gone.stl' not found"]),
    "mesh file that does not load": ("box_panda", "scene", "  collision_objects:\n", SCENE_OBJECT_MESH.format(res="junk.stl"),
                                     ["junk.stl does not load"]),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_install_names_the_bad_file_and_installs_nothing(case, home, tmp_path, capsys):
    set_name, kind, old, new, words = BAD_FILES[case]
    d = _copy_problem(tmp_path / "src", set_name)
    _copy_problem(tmp_path / "src", "table_pick_panda")  # a good set beside the bad one is not installed either
    (d / "junk.stl").write_bytes(b"solid junk\nfacet what\n")
    bad_file = d / f"{kind}0001.yaml"
    _edit(bad_file, old, new)
    before = sorted(p.relative_to(home) for p in home.rglob("*"))
    err = _install_fails(tmp_path / "src", capsys)
    assert "1 bad file(s), nothing was installed (a previous installation is unchanged)" in err
    assert f"{set_name} problem 1: {bad_file}: field '" in err
    for w in words:
        assert w in err, f"{w!r} not in {err}"
    assert sorted(p.relative_to(home) for p in home.rglob("*")) == before  # no staging folder left, nothing added
    assert mbm.list_sets() == ["cage_panda"] and mbm.load_problem("cage_panda", 1).start.shape == (7,)


def test_every_bad_file_is_listed(home, tmp_path, capsys):
    d = _copy_problem(tmp_path / "src", "box_panda")
    _copy_problem(tmp_path / "src" / "x", "box_panda", 2)
    shutil.copy(tmp_path / "src" / "x" / "problems" / "box_panda" / "scene0001.yaml", d / "scene0002.yaml")
    _edit(d / "scene0001.yaml", "world:", "world: [")
    _edit(d / "path0001.yaml", "positions: [0, -0.785", "positions: [.inf, -0.785")
    err = _install_fails(tmp_path / "src", capsys)
    assert "2 bad file(s)" in err
    assert f"box_panda problem 1: {d / 'scene0001.yaml'}: field '<document>': invalid YAML" in err
    assert f"box_panda problem 2: {d / 'request0002.yaml'} is missing (every problem needs a sceneNNNN.yaml" in err


def test_other_robots_sets_are_skipped_but_not_their_scenes_in_panda_sets(home, tmp_path, capsys):
    src = tmp_path / "src"
    fetch = _copy_problem(src, "box_panda")
    _edit(fetch / "scene0001.yaml", "robot_model_name: panda", "robot_model_name: fetch")
    fetch.rename(fetch.with_name("box_fetch"))  # an upstream MBM checkout has *_fetch sets beside the *_panda ones
    d = _copy_problem(src, "cage_panda")
    capsys.readouterr()
    assert data_cli(["install", "--source", str(src)]) == 0
    assert "skipped box_fetch: a 'fetch' set (this package reads Franka Panda problems only)" in capsys.readouterr().err
    assert mbm.list_sets() == ["cage_panda"]
    _copy_problem(src / "x", "cage_panda", 2)
    for kind in ("scene", "request"):
        shutil.copy(src / "x" / "problems" / "cage_panda" / f"{kind}0001.yaml", d / f"{kind}0002.yaml")
    _edit(d / "scene0002.yaml", "robot_model_name: panda", "robot_model_name: fetch")
    err = _install_fails(src, capsys)
    assert f"cage_panda problem 2: {d / 'scene0002.yaml'}: field 'robot_model_name': robot 'fetch': this package reads " \
        "Franka Panda problems only" in err


def test_bad_file_in_archive_is_named_inside_it(home, tmp_path, capsys):
    d = _copy_problem(tmp_path / "src", "box_panda")
    _edit(d / "request0001.yaml", "joint_name: panda_joint7", "joint_name: panda_joint8")
    archive = tmp_path / "mbm.tar.gz"
    with tarfile.open(archive, "w:gz") as t:
        t.add(tmp_path / "src" / "problems", arcname="problems")
    err = _install_fails(archive, capsys)
    assert f"box_panda problem 1: {archive}!problems/box_panda/request0001.yaml: field " in err
    assert "unknown joint 'panda_joint8'" in err


@pytest.mark.parametrize(
    ("make_source", "words"),
    [
        (lambda t: t.mkdir() or t, "holds no MotionBenchMaker problems: expected problems/<set>/sceneNNNN.yaml"),
        (lambda t: t, "does not exist (give a folder, a .zip/.tar.gz archive or an http(s) URL)"),
        (lambda t: t.with_suffix(".tar.gz").write_bytes(b"\x1f\x8b\x08\x00 truncated") and t.with_suffix(".tar.gz"),
         "the archive is damaged or truncated"),
        (lambda t: t.with_suffix(".txt").write_text("hello") and t.with_suffix(".txt"), "not a zip or tar archive"),
    ],
    ids=["empty source dir", "missing source", "damaged archive", "not an archive"],
)
def test_bad_source(make_source, words, home, tmp_path, capsys):
    err = _install_fails(make_source(tmp_path / "source"), capsys)
    assert words in err
    assert mbm.list_sets() == ["cage_panda"]


def test_corrupted_installed_file_names_file_and_reinstall_command(home, tmp_path):
    scene = home / "problems" / "cage_panda" / "scene0001.yaml"
    _edit(scene, "world:", "world: {")
    mbm.store._load_cached.cache_clear()
    for call in (lambda: mbm.load_problem("cage_panda", 1), lambda: next(mbm.iter_problems("cage_panda"))):
        with pytest.raises(mbm.CorruptedFileError) as info:
            call()
        msg = str(info.value)
        assert msg.startswith(f"{scene}: field '<document>': invalid YAML at line")
        assert f"re-run `python -m motionbenchmaker_data install --source {tmp_path / 'good'}`" in msg
        assert isinstance(info.value, mbm.DataNotFoundError)  # what benchmarks.mbm turns into exit code 2


def test_unknown_set_and_bad_indices(home):
    with pytest.raises(mbm.DataNotFoundError, match=r"unknown set 'boxes'; installed sets: cage_panda"):
        mbm.load_problem("boxes", 1)
    with pytest.raises(mbm.DataNotFoundError, match=r"indices start at 1 \(scene0001.yaml\); installed problems of "
                                                    r"cage_panda: 1$"):
        mbm.load_problem("cage_panda", 0)
    with pytest.raises(mbm.DataNotFoundError, match=r"scene0099.yaml is missing: .*installed problems of cage_panda: 1$"):
        mbm.load_problem("cage_panda", 99)
    with pytest.raises(mbm.DataNotFoundError, match=r"problem index must be a whole number >= 1 .*got 'x'"):
        mbm.load_problem("cage_panda", "x")


# ------------------------------------------------------------------------------------------------------ weights
@pytest.fixture(scope="module")
def scene():
    from cdflow_drake.fields import Scene

    return Scene.from_problem(mbm.load_problem("cage_panda", 1, root=REAL_HOME), density=20, seed=0)


def test_missing_and_wrong_weights_via_make_field(scene, tmp_path):
    from cdflow_drake.fields import make_field
    from cdflow_drake.fields.learned import WEIGHTS_DIR

    with pytest.raises(FileNotFoundError, match=r"no weights for field 'cdflow' at .*none\.pt; train them with "):
        make_field("cdflow", scene, weights=str(tmp_path / "none.pt"))
    with pytest.raises(ValueError, match=r"cdf\.pt holds a 'LinkCDFNet' network; field 'cdflow' needs one of"):
        make_field("cdflow", scene, weights=str(WEIGHTS_DIR / "cdf.pt"))


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (b"not a torch file", "not a readable weights file (UnpicklingError"),
        ("truncated", "not a readable weights file (RuntimeError: PytorchStreamReader failed reading zip archive"),
        ("foreign", "a torch file, but not a cdflow_drake.models model file"),
    ],
)
def test_corrupt_weights_file(content, words, tmp_path):
    import torch

    from cdflow_drake.fields.learned import WEIGHTS_DIR
    from cdflow_drake.weights import WeightsFileError, read_weights

    path = tmp_path / "w.pt"
    if content == "truncated":
        path.write_bytes((WEIGHTS_DIR / "cdflow.pt").read_bytes()[:4000])
    elif content == "foreign":
        torch.save({"state_dict": {"w": torch.zeros(2)}}, path)
    else:
        path.write_bytes(content)
    with pytest.raises(WeightsFileError) as info:
        read_weights(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and words in msg and "weights_only=False" not in msg
    assert "restore the shipped file" in msg and "python -m cdflow_drake.train" in msg


def test_corrupt_weights_via_make_field(scene, tmp_path):
    from cdflow_drake.fields import make_field
    from cdflow_drake.weights import WeightsFileError

    path = tmp_path / "w.pt"
    path.write_bytes(b"not a torch file")
    with pytest.raises(WeightsFileError, match="not a readable weights file"):
        make_field("cdflow", scene, weights=str(path))


# -------------------------------------------------------------------------------------------- benchmarks.mbm
@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--field", "cdflo"], "error: unknown field 'cdflo'; valid fields: sdf, sdf-ee, cdf, cdflow, cdflow-mc, none"),
        (["--solver", "gurobi"], "error: unknown solver 'gurobi'; valid solvers: ipopt, qrqp, osqp, qpoases"),
        (["--problems", "3-x"], "error: cage_panda: bad --problems '3-x': use e.g. 1-20 or 1,5,7"),
        (["--problems", "2"], "error: cage_panda: problems [2] are not installed (available 1-1)"),
        (["--sets", "boxes"], "error: unknown set 'boxes'; valid sets: cage_panda"),
    ],
)
def test_benchmark_cli_bad_arguments(args, words, home, tmp_path, capsys):
    from benchmarks import mbm as bench

    capsys.readouterr()
    assert bench.main([*args, "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_benchmark_cli_on_corrupted_install(home, tmp_path, capsys):
    from benchmarks import mbm as bench

    request = home / "problems" / "cage_panda" / "request0001.yaml"
    _edit(request, "joint_name: panda_joint1", "joint_name: 7")
    mbm.store._load_cached.cache_clear()
    capsys.readouterr()
    assert bench.main(["--field", "none", "--solver", "osqp", "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"error: {request}: field 'goal_constraints[0].joint_constraints[0].joint_name': unknown joint 7" in err
    assert "The installed data is damaged: re-run `python -m motionbenchmaker_data install --source" in err
