"""Parsers for MoveIt's PlanningScene, MotionPlanRequest and JointTrajectory YAML files."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import MalformedFileError
from .problem import FINGER_NAMES, JOINT_NAMES, Box, Cylinder, MeshObstacle, Obstacle, Pose, Sphere

_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_ROW = re.compile(r"^(\s*)- \[([-+0-9.eE, ]*)\]\s*$")
_MIN_BLOCK = 16


def _extract_blocks(text: str) -> tuple[str, list[np.ndarray]]:
    """Replace long runs of ``- [numbers]`` lines (inline mesh data) by placeholders parsed with numpy.

    YAML parsing of MBM's inline meshes (up to 18k rows per file) is the slow part of loading a problem.
    """
    lines = text.split("\n")
    out: list[str] = []
    blocks: list[np.ndarray] = []
    i = 0
    while i < len(lines):
        m = _ROW.match(lines[i])
        j = i
        while j < len(lines) and (mj := _ROW.match(lines[j])) and mj.group(1) == (m.group(1) if m else None):
            j += 1
        if m and j - i >= _MIN_BLOCK:
            rows = [_ROW.match(line).group(2) for line in lines[i:j]]
            try:
                arr = np.array([np.array(r.split(","), dtype=np.float64) for r in rows])
            except ValueError:
                out.extend(lines[i:j])
            else:
                out.append(f'{m.group(1)}- "__mbm_block_{len(blocks)}__"')
                blocks.append(arr)
            i = j
        else:
            out.append(lines[i])
            i += 1
    return "\n".join(out), blocks


def _restore_blocks(node: Any, blocks: list[np.ndarray]) -> Any:
    if isinstance(node, dict):
        return {k: _restore_blocks(v, blocks) for k, v in node.items()}
    if isinstance(node, list):
        if len(node) == 1 and isinstance(node[0], str) and node[0].startswith("__mbm_block_"):
            return blocks[int(node[0][12:-2])]
        return [_restore_blocks(v, blocks) for v in node]
    return node


def read_yaml(path: Path) -> Any:
    """Load a YAML file; a syntax error names the file and the line."""
    try:
        text, blocks = _extract_blocks(Path(path).read_text())
        doc = yaml.load(text, Loader=_LOADER)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise MalformedFileError(path, "<document>", f"invalid YAML{where}: {e}") from None
    return _restore_blocks(doc, blocks) if blocks else doc


def _get(node: Any, key: str, path: Path, where: str) -> Any:
    if not isinstance(node, dict) or key not in node:
        raise MalformedFileError(path, f"{where}.{key}" if where else key, "missing")
    return node[key]


def _vector(value: Any, n: int, path: Path, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise MalformedFileError(path, where, f"expected {n} numbers, got {value!r}") from None
    if arr.shape != (n,):
        raise MalformedFileError(path, where, f"expected {n} numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise MalformedFileError(path, where, f"non-finite value in {value!r}")
    return arr


def _pose(node: Any, path: Path, where: str) -> Pose:
    pos = _vector(_get(node, "position", path, where), 3, path, f"{where}.position")
    quat = _vector(_get(node, "orientation", path, where), 4, path, f"{where}.orientation")
    norm = np.linalg.norm(quat)
    if not 0.9 < norm < 1.1:
        raise MalformedFileError(path, f"{where}.orientation", f"not a unit quaternion (norm {norm:.3g})")
    return Pose(pos, quat / norm)


def _primitive(name: str, prim: Any, pose: Pose, path: Path, where: str) -> Obstacle:
    kind = _get(prim, "type", path, where)
    dims = _get(prim, "dimensions", path, where)
    if kind == "box":
        size = _vector(dims, 3, path, f"{where}.dimensions")
        if np.any(size <= 0):
            raise MalformedFileError(path, f"{where}.dimensions", "box extents must be positive")
        return Box(name, pose, size)
    if kind == "cylinder":
        h, r = _vector(dims, 2, path, f"{where}.dimensions")
        if h <= 0 or r <= 0:
            raise MalformedFileError(path, f"{where}.dimensions", "cylinder [height, radius] must be positive")
        return Cylinder(name, pose, float(h), float(r))
    if kind == "sphere":
        (r,) = _vector(dims, 1, path, f"{where}.dimensions")
        if r <= 0:
            raise MalformedFileError(path, f"{where}.dimensions", "sphere radius must be positive")
        return Sphere(name, pose, float(r))
    raise MalformedFileError(path, f"{where}.type", f"unknown primitive {kind!r}; valid: box, cylinder, sphere")


def _mesh(name: str, mesh: Any, pose: Pose, path: Path, where: str) -> MeshObstacle:
    verts = np.asarray(_get(mesh, "vertices", path, where), dtype=np.float64)
    tris = np.asarray(_get(mesh, "triangles", path, where))
    if tris.dtype.kind == "f" and np.all(tris == np.round(tris)):
        tris = tris.astype(np.int64)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 4:
        raise MalformedFileError(path, f"{where}.vertices", f"expected (V>=4, 3) array, got shape {verts.shape}")
    if not np.all(np.isfinite(verts)):
        raise MalformedFileError(path, f"{where}.vertices", "non-finite vertex coordinate")
    if tris.ndim != 2 or tris.shape[1] != 3 or not np.issubdtype(tris.dtype, np.integer):
        raise MalformedFileError(path, f"{where}.triangles", f"expected (T, 3) integer array, got shape {tris.shape}")
    if tris.min() < 0 or tris.max() >= len(verts):
        raise MalformedFileError(path, f"{where}.triangles", "vertex index out of range")
    return MeshObstacle(name, pose, verts, tris.astype(np.int64))


def parse_scene(path: Path) -> tuple[Obstacle, ...]:
    """World-frame obstacles of a MoveIt PlanningScene file (``sceneNNNN.yaml``)."""
    doc = read_yaml(path)
    objects = _get(_get(doc, "world", path, ""), "collision_objects", path, "world")
    if not isinstance(objects, list):
        raise MalformedFileError(path, "world.collision_objects", "expected a list")
    out: list[Obstacle] = []
    for i, obj in enumerate(objects):
        where = f"world.collision_objects[{i}]"
        oid = str(obj.get("id", f"object{i}")) if isinstance(obj, dict) else f"object{i}"
        prims = obj.get("primitives", []) or []
        prim_poses = obj.get("primitive_poses", []) or []
        meshes = obj.get("meshes", []) or []
        mesh_poses = obj.get("mesh_poses", []) or []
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
    return tuple(out)


def _joint_map(names: Any, positions: Any, path: Path, where: str) -> dict[str, float]:
    if not isinstance(names, list) or not isinstance(positions, list) or len(names) != len(positions):
        raise MalformedFileError(path, where, "name and position lists must have equal length")
    values = _vector(positions, len(positions), path, f"{where}.position")
    return dict(zip(map(str, names), values.tolist(), strict=True))


def parse_request(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start (7,), goal (7,) and start fingers (2,) of a MotionPlanRequest (``requestNNNN.yaml``)."""
    doc = read_yaml(path)
    js = _get(_get(doc, "start_state", path, ""), "joint_state", path, "start_state")
    start_map = _joint_map(_get(js, "name", path, "start_state.joint_state"),
                           _get(js, "position", path, "start_state.joint_state"), path, "start_state.joint_state")
    missing = [n for n in JOINT_NAMES if n not in start_map]
    if missing:
        raise MalformedFileError(path, "start_state.joint_state.name", f"missing joints {missing}")
    start = np.array([start_map[n] for n in JOINT_NAMES])
    fingers = np.array([start_map.get(n, 0.04) for n in FINGER_NAMES])
    goals = _get(doc, "goal_constraints", path, "")
    if not isinstance(goals, list) or not goals:
        raise MalformedFileError(path, "goal_constraints", "expected a non-empty list")
    jcs = _get(goals[0], "joint_constraints", path, "goal_constraints[0]")
    goal_map: dict[str, float] = {}
    for k, jc in enumerate(jcs or []):
        w = f"goal_constraints[0].joint_constraints[{k}]"
        goal_map[str(_get(jc, "joint_name", path, w))] = float(_vector([_get(jc, "position", path, w)], 1, path, f"{w}.position")[0])
    missing = [n for n in JOINT_NAMES if n not in goal_map]
    if missing:
        raise MalformedFileError(path, "goal_constraints[0].joint_constraints", f"missing joints {missing}")
    goal = np.array([goal_map[n] for n in JOINT_NAMES])
    return start, goal, fingers


def parse_path(path: Path) -> np.ndarray:
    """(K, 7) waypoints of a JointTrajectory file (``pathNNNN.yaml``), arm joints in panda order."""
    doc = read_yaml(path)
    jt = _get(doc, "joint_trajectory", path, "")
    names = [str(n) for n in _get(jt, "joint_names", path, "joint_trajectory")]
    missing = [n for n in JOINT_NAMES if n not in names]
    if missing:
        raise MalformedFileError(path, "joint_trajectory.joint_names", f"missing joints {missing}")
    cols = [names.index(n) for n in JOINT_NAMES]
    points = _get(jt, "points", path, "joint_trajectory")
    if not isinstance(points, list) or not points:
        raise MalformedFileError(path, "joint_trajectory.points", "expected a non-empty list")
    rows = [
        _vector(_get(p, "positions", path, f"joint_trajectory.points[{k}]"), len(names), path,
                f"joint_trajectory.points[{k}].positions")[cols]
        for k, p in enumerate(points)
    ]
    return np.stack(rows)
