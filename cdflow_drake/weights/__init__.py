"""Shipped network weights (``cdf.pt``, ``cdflow.pt``) with their model cards (``*.md``, ``*.json``).

Each weights file carries, in its ``extra`` dict, the robot geometry hash it was trained on and the package
version; loading checks both.
"""

from __future__ import annotations

from pathlib import Path

WEIGHTS_FORMAT = 1


class IncompatibleWeightsError(RuntimeError):
    """Weights trained for another robot geometry or weights format."""


def robot_geometry_hash() -> str:
    """Hash of the Panda collision geometry the fields are learned for (TorchPanda's, read from Drake)."""
    import torch

    from ..fields.learned import _torch_panda

    return _torch_panda(torch.float64).geometry_hash()


def check_compatible(extra: dict, path: Path | str) -> None:
    """Raise ``IncompatibleWeightsError`` if ``extra`` (from a weights file) does not fit this installation."""
    fmt = extra.get("weights_format")
    if fmt != WEIGHTS_FORMAT:
        raise IncompatibleWeightsError(
            f"{path}: weights format {fmt!r}, this version reads {WEIGHTS_FORMAT}; retrain with `python -m cdflow_drake.train`"
        )
    want = robot_geometry_hash()
    if extra.get("geometry_hash") != want:
        raise IncompatibleWeightsError(
            f"{path}: trained for robot geometry {extra.get('geometry_hash')!r}, but this installation's Panda is "
            f"{want!r} (different meshes or finger opening); retrain with `python -m cdflow_drake.train`"
        )
