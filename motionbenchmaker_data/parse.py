"""Parsers for MoveIt's PlanningScene, MotionPlanRequest and JointTrajectory YAML files, with MBM's conventions checked.

Every malformed input raises ``MalformedFileError`` naming the file, the field and what is wrong; no parser
exception escapes.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import MalformedFileError
from .problem import (
    ARM_LOWER,
    ARM_TOLERANCE,
    ARM_UPPER,
    FINGER_NAMES,
    FINGER_RANGE,
    JOINT_NAMES,
    MBM_FINGER_OPENING,
    Box,
    Cylinder,
    MeshObstacle,
    Obstacle,
    Pose,
    Sphere,
)

DOC = "<document>"
"""The ``field`` of an error about a file as a whole."""
PANDA_JOINTS = (*JOINT_NAMES, *FINGER_NAMES)
_VALID_JOINTS = "panda_joint1..panda_joint7, panda_finger_joint1, panda_finger_joint2"
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_MIN_BLOCK = 16
_ROW = r"- \[[-+0-9.eE, ]*\][ \t]*\n"
_BLOCK = re.compile(rf"^([ \t]*){_ROW}(?:\1{_ROW}){{{_MIN_BLOCK - 1},}}", re.M)
"""A run of at least ``_MIN_BLOCK`` same-indented ``- [numbers]`` lines."""
_PRIMITIVE_DIMS = {"box": (3, "[x, y, z] extents"), "cylinder": (2, "[height, radius]"), "sphere": (1, "[radius]")}


def _block_array(block: str) -> np.ndarray | None:
    """(rows, k) float64 array of a run of ``- [n1, ..., nk]`` lines, or None if it is anything else."""
    lines = block.rstrip("\n").split("\n")
    commas = {line.count(",") for line in lines}
    if len(commas) != 1 or "]\n" not in block[-2:]:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy warns (and stops) at a token that is not a number
        try:
            flat = np.fromstring(block.replace("- [", "").replace("]\n", ","), sep=",")
        except (ValueError, DeprecationWarning):
            return None
    k = commas.pop() + 1
    return flat.reshape(len(lines), k) if flat.size == len(lines) * k else None


def _extract_blocks(text: str) -> tuple[str, list[np.ndarray]]:
    """Replace long runs of ``- [numbers]`` lines (inline mesh data) by placeholders parsed with numpy.

    YAML parsing of MBM's inline meshes (up to 18k rows per file) is the slow part of loading a problem.
    """
    if not text.endswith("\n"):
        text += "\n"
    out: list[str] = []
    blocks: list[np.ndarray] = []
    pos = 0
    for m in _BLOCK.finditer(text):
        arr = _block_array(m.group(0))
        if arr is not None:
            out.append(text[pos : m.start()])
            out.append(f'{m.group(1)}- "__mbm_block_{len(blocks)}__"\n')
            blocks.append(arr)
            pos = m.end()
    out.append(text[pos:])
    return "".join(out), blocks


def _restore_blocks(node: Any, blocks: list[np.ndarray]) -> Any:
    if isinstance(node, dict):
        return {k: _restore_blocks(v, blocks) for k, v in node.items()}
    if isinstance(node, list):
        if len(node) == 1 and isinstance(node[0], str) and node[0].startswith("__mbm_block_"):
            return blocks[int(node[0][12:-2])]
        return [_restore_blocks(v, blocks) for v in node]
    return node


def _yaml_error(path: Path, raw: str, exc: yaml.YAMLError) -> MalformedFileError:
    """The error for invalid YAML, its line and column read from the file as written (not the block-replaced text)."""
    try:
        yaml.load(raw, Loader=_LOADER)
    except yaml.YAMLError as e:
        exc = e
    mark = getattr(exc, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    what = " ".join(str(x) for x in (getattr(exc, "context", None), getattr(exc, "problem", None)) if x) or str(exc)
    return MalformedFileError(path, DOC, f"invalid YAML{where}: {what}")


def read_yaml(path: Path) -> dict:
    """The top-level mapping of a YAML file; unreadable files, syntax errors and non-mappings raise ``MalformedFileError``."""
    path = Path(path)
    try:
        raw = path.read_text()
    except UnicodeDecodeError:
        raise MalformedFileError(path, DOC, "not a text (UTF-8) file") from None
    except OSError as e:
        raise MalformedFileError(path, DOC, f"cannot be read ({e.strerror or e})") from None
    text, blocks = _extract_blocks(raw)
    try:
        doc = yaml.load(text, Loader=_LOADER)
    except yaml.YAMLError as e:
        raise _yaml_error(path, raw, e) from None
    if not isinstance(doc, dict):
        raise MalformedFileError(path, DOC, "empty file" if doc is None else f"expected a YAML mapping, got {_describe(doc)}")
    return _restore_blocks(doc, blocks) if blocks else doc


def _describe(value: Any) -> str:
    kind = {dict: "a mapping", list: "a list", str: "a string", bool: "a boolean", type(None): "nothing"}.get(type(value))
    if kind is None:
        kind = "an array" if isinstance(value, np.ndarray) else "a number" if isinstance(value, (int, float)) else "a value"
    text = repr(value[:8].tolist() if isinstance(value, np.ndarray) else value)
    return f"{kind} {text[:60] + '...' if len(text) > 60 else text}" if value is not None else kind


def _get(node: Any, key: str, path: Path, where: str) -> Any:
    if not isinstance(node, dict):
        raise MalformedFileError(path, where or DOC, f"expected a mapping with key '{key}', got {_describe(node)}")
    if key not in node:
        raise MalformedFileError(path, f"{where}.{key}" if where else key, "required key is missing")
    return node[key]


def _list(value: Any, path: Path, where: str, nonempty: bool = False) -> list:
    if isinstance(value, np.ndarray):
        value = list(value)
    if not isinstance(value, list):
        raise MalformedFileError(path, where, f"expected a list, got {_describe(value)}")
    if nonempty and not value:
        raise MalformedFileError(path, where, "expected a non-empty list")
    return value


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _vector(value: Any, n: int, path: Path, where: str, what: str = "") -> np.ndarray:
    """(n,) finite float64 vector from a list of numbers."""
    label = f"{n} numbers" + (f" {what}" if what else "")
    if isinstance(value, np.ndarray):
        arr = value.astype(np.float64)
    elif isinstance(value, list) and all(_is_number(v) for v in value):
        arr = np.array(value, dtype=np.float64)
    else:
        raise MalformedFileError(path, where, f"expected {label}, got {_describe(value)}")
    if arr.shape != (n,):
        raise MalformedFileError(path, where, f"expected {label}, got {len(arr)}: {_describe(value)}")
    if not np.all(np.isfinite(arr)):
        raise MalformedFileError(path, where, f"non-finite value (NaN or inf) in {_describe(value)}")
    return arr


def _pose(node: Any, path: Path, where: str) -> Pose:
    pos = _vector(_get(node, "position", path, where), 3, path, f"{where}.position", "[x, y, z] in metres")
    quat = _vector(_get(node, "orientation", path, where), 4, path, f"{where}.orientation", "[x, y, z, w]")
    norm = np.linalg.norm(quat)
    if not 0.9 < norm < 1.1:
        raise MalformedFileError(path, f"{where}.orientation", f"not a unit quaternion (norm {norm:.3g})")
    return Pose(pos, quat / norm)


def _primitive(name: str, prim: Any, pose: Pose, path: Path, where: str) -> Obstacle:
    kind = _get(prim, "type", path, where)
    if kind not in _PRIMITIVE_DIMS:
        raise MalformedFileError(path, f"{where}.type", f"unknown primitive {kind!r}; valid: {', '.join(_PRIMITIVE_DIMS)}")
    n, what = _PRIMITIVE_DIMS[kind]
    dims = _vector(_get(prim, "dimensions", path, where), n, path, f"{where}.dimensions", f"{what} of a {kind}")
    if np.any(dims <= 0):
        raise MalformedFileError(path, f"{where}.dimensions", f"{kind} {what} must be positive, got {dims.tolist()}")
    if kind == "box":
        return Box(name, pose, dims)
    if kind == "cylinder":
        return Cylinder(name, pose, float(dims[0]), float(dims[1]))
    return Sphere(name, pose, float(dims[0]))


def _array(value: Any, path: Path, where: str, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except ValueError:  # ragged rows
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 3 or arr.dtype.kind not in "iuf":
        shape = "ragged rows" if arr is None else f"shape {arr.shape}" if arr.dtype.kind in "iuf" else "non-numbers"
        raise MalformedFileError(path, where, f"expected a ({what}, 3) array of numbers, got {shape}")
    return arr


def _checked_mesh(verts: np.ndarray, tris: np.ndarray, path: Path, vfield: str, tfield: str):
    """(V, 3) float64 vertices and (T, 3) int64 triangles of a usable mesh (finite, indices in range, some area)."""
    verts = verts.astype(np.float64)
    if len(verts) < 4:
        raise MalformedFileError(path, vfield, f"expected (V>=4, 3) array, got shape {verts.shape}")
    if not np.all(np.isfinite(verts)):
        raise MalformedFileError(path, vfield, "non-finite vertex coordinate (NaN or inf)")
    if len(tris) == 0 or not np.all(tris == np.round(tris)):
        raise MalformedFileError(path, tfield, "expected (T>=1, 3) integer vertex indices")
    tris = tris.astype(np.int64)
    if tris.min() < 0 or tris.max() >= len(verts):
        bad = int(tris.max() if tris.max() >= len(verts) else tris.min())
        raise MalformedFileError(path, tfield, f"vertex index {bad} out of range (the mesh has {len(verts)} vertices)")
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    if not np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() > 0:
        raise MalformedFileError(path, tfield, "every triangle is degenerate: the mesh has no area")
    return verts, tris


def _resource_mesh(mesh: dict, path: Path, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (scaled by ``dimensions``) and triangles of a mesh file named by ``resource`` (robowflex's YAML)."""
    res = mesh["resource"]
    field = f"{where}.resource"
    if not isinstance(res, str) or not res.strip():
        raise MalformedFileError(path, field, f"expected a mesh file path, got {_describe(res)}")
    if res.startswith("package://"):
        raise MalformedFileError(
            path, field, f"{res!r}: package:// paths need ROS; write the mesh path relative to the scene file (or absolute)"
        )
    file = Path(res.removeprefix("file://")).expanduser()
    file = file if file.is_absolute() else path.parent / file
    if not file.is_file():
        raise MalformedFileError(path, field, f"mesh file {res!r} not found (looked for {file})")
    scale = _vector(mesh.get("dimensions", [1.0, 1.0, 1.0]), 3, path, f"{where}.dimensions", "[sx, sy, sz] scale")
    if np.any(scale <= 0):
        raise MalformedFileError(path, f"{where}.dimensions", f"mesh scale must be positive, got {scale.tolist()}")
    try:
        import trimesh

        loaded = trimesh.load(file, force="mesh")
        verts, tris = np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces)
    except Exception as e:  # trimesh raises many types for a bad file
        raise MalformedFileError(path, field, f"mesh file {file} does not load ({type(e).__name__}: {e})") from None
    if verts.size == 0 or tris.size == 0:
        raise MalformedFileError(path, field, f"mesh file {file} does not load as a triangle mesh (trimesh found no triangles)")
    return _checked_mesh(verts.reshape(-1, 3) * scale, tris.reshape(-1, 3), path, field, field)


def _mesh(name: str, mesh: Any, pose: Pose, path: Path, where: str) -> MeshObstacle:
    if isinstance(mesh, dict) and "resource" in mesh:
        verts, tris = _resource_mesh(mesh, path, where)
    else:
        vf, tf = f"{where}.vertices", f"{where}.triangles"
        verts = _array(_get(mesh, "vertices", path, where), path, vf, "V>=4")
        tris = _array(_get(mesh, "triangles", path, where), path, tf, "T>=1")
        verts, tris = _checked_mesh(verts, tris, path, vf, tf)
    return MeshObstacle(name, pose, verts, tris)


def _optional_list(obj: dict, key: str, path: Path, where: str) -> list:
    value = obj.get(key)
    return [] if value is None else _list(value, path, f"{where}.{key}")


def parse_scene(path: Path) -> tuple[Obstacle, ...]:
    """World-frame obstacles of a MoveIt PlanningScene file (``sceneNNNN.yaml``)."""
    doc = read_yaml(path)
    model = doc.get("robot_model_name", "panda")
    if model not in ("panda", "", None):
        raise MalformedFileError(
            path, "robot_model_name", f"robot {model!r}: this package reads Franka Panda problems only (MBM's *_panda sets)"
        )
    world = _get(doc, "world", path, "")
    objects = _list(_get(world, "collision_objects", path, "world"), path, "world.collision_objects", nonempty=True)
    out: list[Obstacle] = []
    for i, obj in enumerate(objects):
        where = f"world.collision_objects[{i}]"
        if not isinstance(obj, dict):
            raise MalformedFileError(path, where, f"expected a mapping (a collision object), got {_describe(obj)}")
        oid = obj.get("id", f"object{i}")
        if not isinstance(oid, (str, int)) or isinstance(oid, bool) or oid == "":
            raise MalformedFileError(path, f"{where}.id", f"expected a name, got {_describe(oid)}")
        oid = str(oid)
        prims, prim_poses = (_optional_list(obj, k, path, where) for k in ("primitives", "primitive_poses"))
        meshes, mesh_poses = (_optional_list(obj, k, path, where) for k in ("meshes", "mesh_poses"))
        if len(prims) != len(prim_poses):
            raise MalformedFileError(path, f"{where}.primitive_poses", f"{len(prim_poses)} poses for {len(prims)} primitives")
        if len(meshes) != len(mesh_poses):
            raise MalformedFileError(path, f"{where}.mesh_poses", f"{len(mesh_poses)} poses for {len(meshes)} meshes")
        if not prims and not meshes:
            raise MalformedFileError(path, where, "object has neither primitives nor meshes")
        for j, (prim, pose) in enumerate(zip(prims, prim_poses, strict=True)):
            name = oid if len(prims) == 1 else f"{oid}_{j}"
            out.append(_primitive(name, prim, _pose(pose, path, f"{where}.primitive_poses[{j}]"), path, f"{where}.primitives[{j}]"))
        for j, (mesh, pose) in enumerate(zip(meshes, mesh_poses, strict=True)):
            name = oid if len(meshes) == 1 else f"{oid}_mesh{j}"
            out.append(_mesh(name, mesh, _pose(pose, path, f"{where}.mesh_poses[{j}]"), path, f"{where}.meshes[{j}]"))
    names = [o.name for o in out]
    dups = sorted({n for n in names if names.count(n) > 1})
    if dups:
        raise MalformedFileError(path, "world.collision_objects", f"duplicate object names {dups}: each id must be unique")
    return tuple(out)


def _joint_name(value: Any, path: Path, where: str) -> str:
    if value not in PANDA_JOINTS:
        raise MalformedFileError(path, where, f"unknown joint {value!r}; valid Panda joints: {_VALID_JOINTS}")
    return value


def _joint_names(value: Any, path: Path, where: str) -> list[str]:
    """Joint names of a list, each one of the Panda's, none twice."""
    names = _list(value, path, where, nonempty=True)
    for k, n in enumerate(names):
        _joint_name(n, path, f"{where}[{k}]")
        if n in names[:k]:
            raise MalformedFileError(path, f"{where}[{k}]", f"joint {n!r} is listed twice")
    return names


def _missing_arm(names: list[str], path: Path, where: str) -> None:
    missing = [n for n in JOINT_NAMES if n not in names]
    if missing:
        raise MalformedFileError(path, where, f"missing joints {missing} (every Panda arm joint needs a value)")


def _check_arm(q: np.ndarray, path: Path, where: str) -> None:
    """``q`` (7,) or (K, 7), rad, inside the Panda's limits up to ``ARM_TOLERANCE``; ``where`` may hold ``{k}`` (the row)."""
    q = np.atleast_2d(q)
    bad = (q < ARM_LOWER - ARM_TOLERANCE) | (q > ARM_UPPER + ARM_TOLERANCE)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        raise MalformedFileError(
            path, where.format(k=k), f"{JOINT_NAMES[j]} = {q[k, j]:.6g} rad is outside its limits "
            f"[{ARM_LOWER[j]}, {ARM_UPPER[j]}] rad (by more than {ARM_TOLERANCE} rad); MBM stores radians"
        )


def _fingers(joints: dict[str, float], path: Path, where: str) -> np.ndarray:
    """(2,) finger positions (m) of a start state; ``MBM_FINGER_OPENING`` if it has none."""
    present = [n for n in FINGER_NAMES if n in joints]
    if not present:
        return np.full(2, MBM_FINGER_OPENING)
    if len(present) == 1:
        other = next(n for n in FINGER_NAMES if n not in joints)
        raise MalformedFileError(path, where, f"has {present[0]} but not {other}: MBM stores both fingers (or neither)")
    f = np.array([joints[n] for n in FINGER_NAMES])
    lo, hi = FINGER_RANGE
    if np.any(f < lo) or np.any(f > hi):
        raise MalformedFileError(
            path, where, f"finger positions {f.tolist()} outside [{lo}, {hi}] m (MBM stores {MBM_FINGER_OPENING} m per finger)"
        )
    if abs(f[0] - f[1]) > 1e-6:
        raise MalformedFileError(
            path, where, f"finger positions {f.tolist()} differ: the Panda's fingers move together (MBM: both {MBM_FINGER_OPENING} m)"
        )
    return f


def parse_request(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start (7,), goal (7,) (rad) and start fingers (2,) (m) of a MotionPlanRequest (``requestNNNN.yaml``)."""
    doc = read_yaml(path)
    w = "start_state.joint_state"
    js = _get(_get(doc, "start_state", path, ""), "joint_state", path, "start_state")
    names = _joint_names(_get(js, "name", path, w), path, f"{w}.name")
    positions = _list(_get(js, "position", path, w), path, f"{w}.position")
    if len(positions) != len(names):
        raise MalformedFileError(path, f"{w}.position", f"{len(positions)} positions for {len(names)} joint names")
    start_map = dict(zip(names, _vector(positions, len(names), path, f"{w}.position").tolist(), strict=True))
    _missing_arm(names, path, f"{w}.name")
    start = np.array([start_map[n] for n in JOINT_NAMES])
    _check_arm(start, path, f"{w}.position")
    fingers = _fingers(start_map, path, f"{w}.position")
    goals = _list(_get(doc, "goal_constraints", path, ""), path, "goal_constraints", nonempty=True)
    jcs = _list(_get(goals[0], "joint_constraints", path, "goal_constraints[0]"), path,
                "goal_constraints[0].joint_constraints", nonempty=True)
    goal_map: dict[str, float] = {}
    for k, jc in enumerate(jcs):
        wk = f"goal_constraints[0].joint_constraints[{k}]"
        name = _joint_name(_get(jc, "joint_name", path, wk), path, f"{wk}.joint_name")
        if name in goal_map:
            raise MalformedFileError(path, f"{wk}.joint_name", f"joint {name!r} is constrained twice")
        goal_map[name] = float(_vector([_get(jc, "position", path, wk)], 1, path, f"{wk}.position", "(rad)")[0])
    _missing_arm(list(goal_map), path, "goal_constraints[0].joint_constraints")
    goal = np.array([goal_map[n] for n in JOINT_NAMES])
    _check_arm(goal, path, "goal_constraints[0].joint_constraints")
    return start, goal, fingers


def parse_path(path: Path) -> np.ndarray:
    """(K, 7) waypoints (rad) of a JointTrajectory file (``pathNNNN.yaml``), arm joints in panda order."""
    doc = read_yaml(path)
    jt = _get(doc, "joint_trajectory", path, "")
    names = _joint_names(_get(jt, "joint_names", path, "joint_trajectory"), path, "joint_trajectory.joint_names")
    _missing_arm(names, path, "joint_trajectory.joint_names")
    cols = [names.index(n) for n in JOINT_NAMES]
    points = _list(_get(jt, "points", path, "joint_trajectory"), path, "joint_trajectory.points", nonempty=True)
    rows = [
        _vector(_get(p, "positions", path, f"joint_trajectory.points[{k}]"), len(names), path,
                f"joint_trajectory.points[{k}].positions", "(one per joint name, rad)")[cols]
        for k, p in enumerate(points)
    ]
    q = np.stack(rows)
    _check_arm(q, path, "joint_trajectory.points[{k}].positions")
    return q
