"""The Panda model files: example-robot-data's URDF/SRDF, meshes converted to OBJ in a cache.

Drake cannot read the STL collision meshes, so they are converted once with trimesh. The finger joints are
replaced by fixed joints at MotionBenchMaker's opening (0.065 m each, beyond the URDF's 0.04 limit), and the
fingers get ``finger.stl`` as collision geometry (the classic franka_description model MBM used) instead of
example-robot-data 6's boxes. Visual elements are dropped (Drake cannot read .dae); Meshcat shows the
collision geometry.
"""

from __future__ import annotations

import hashlib
import os
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

import numpy as np

ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
MBM_FINGER_OPENING = 0.065  # metres, each finger, as in every MBM start state


class AssetError(RuntimeError):
    """The Panda model files cannot be found or converted."""


def panda_description_dir() -> Path:
    """Folder of example-robot-data's ``panda_description``."""
    import sys

    candidates = [Path(p) / "cmeel.prefix" / "share" / "example-robot-data" / "robots" / "panda_description"
                  for p in sys.path if p]
    for c in candidates:
        if (c / "urdf" / "panda.urdf").is_file():
            return c
    raise AssetError(
        "example-robot-data's Panda model was not found; install it with `pip install example-robot-data`."
    )


def cache_dir() -> Path:
    """``$CDFLOW_CACHE`` or ``~/.cache/cdflow_drake``."""
    d = Path(os.environ.get("CDFLOW_CACHE", Path.home() / ".cache" / "cdflow_drake"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _convert_mesh(stl: Path, out_dir: Path) -> Path:
    import trimesh

    obj = out_dir / (stl.stem + ".obj")
    if not obj.is_file():
        mesh = trimesh.load(stl, force="mesh")
        tmp = obj.with_suffix(".tmp.obj")
        mesh.export(tmp, file_type="obj", include_normals=False, include_texture=False)
        tmp.replace(obj)
    return obj


def _parse_xyz(text: str | None) -> np.ndarray:
    return np.array([float(v) for v in (text or "0 0 0").split()])


@lru_cache(maxsize=4)
def panda_urdf(finger_opening: float = MBM_FINGER_OPENING) -> Path:
    """Path of the cached Drake-ready URDF (arm joints only movable, fingers welded at ``finger_opening``)."""
    src_dir = panda_description_dir()
    src = src_dir / "urdf" / "panda.urdf"
    key = hashlib.sha256(src.read_bytes() + f"{finger_opening:.6f}v3".encode()).hexdigest()[:12]
    out_dir = cache_dir() / f"panda_{key}"
    urdf = out_dir / "panda_drake.urdf"
    if urdf.is_file():
        return urdf
    out_dir.mkdir(parents=True, exist_ok=True)
    tree = ET.parse(src)
    root = tree.getroot()
    for link in root.findall("link"):
        for vis in link.findall("visual"):
            link.remove(vis)
        if link.get("name") in ("panda_leftfinger", "panda_rightfinger"):
            for col in link.findall("collision"):
                link.remove(col)
            col = ET.SubElement(link, "collision")
            yaw = "0" if link.get("name") == "panda_leftfinger" else str(np.pi)
            ET.SubElement(col, "origin", rpy=f"0 0 {yaw}", xyz="0 0 0")
            geo = ET.SubElement(col, "geometry")
            ET.SubElement(geo, "mesh", filename=str(src_dir / "meshes" / "collision" / "finger.stl"))
        for mesh in link.iter("mesh"):
            name = mesh.get("filename", "").split("/")[-1]
            stl = src_dir / "meshes" / "collision" / name
            if not stl.is_file():
                raise AssetError(f"collision mesh {stl} is missing from example-robot-data")
            mesh.set("filename", str(_convert_mesh(stl, out_dir)))
    for joint in root.findall("joint"):
        for el in joint.findall("safety_controller"):
            joint.remove(el)
        if joint.get("name") in ("panda_finger_joint1", "panda_finger_joint2"):
            axis = _parse_xyz(joint.find("axis").get("xyz"))
            origin = joint.find("origin")
            xyz = _parse_xyz(origin.get("xyz")) + finger_opening * axis
            origin.set("xyz", " ".join(f"{v:.9g}" for v in xyz))
            joint.set("type", "fixed")
            for tag in ("axis", "limit", "mimic", "dynamics"):
                for el in joint.findall(tag):
                    joint.remove(el)
    tmp = urdf.with_suffix(".tmp")
    tree.write(tmp)
    tmp.replace(urdf)
    return urdf


def panda_srdf() -> Path:
    """example-robot-data's Panda SRDF (its disabled collision pairs are the self-collision filters)."""
    return panda_description_dir() / "srdf" / "panda.srdf"


def disabled_collision_pairs() -> list[tuple[str, str]]:
    """``(link1, link2)`` pairs the SRDF disables."""
    root = ET.parse(panda_srdf()).getroot()
    return [(e.get("link1"), e.get("link2")) for e in root.findall("disable_collisions")]
