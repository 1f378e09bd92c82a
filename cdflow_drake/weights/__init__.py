"""Shipped network weights (``cdf.pt``, ``cdflow.pt``) with their model cards (``*.md``, ``*.json``).

Each weights file carries, in its ``extra`` dict, the robot geometry hash it was trained on and the package
version; loading checks both.
"""

from __future__ import annotations

import os
from pathlib import Path

WEIGHTS_FORMAT = 1
_FIX = (
    "restore the shipped file (`git checkout cdflow_drake/weights` or reinstall the package), pass weights=PATH "
    "of a training run's <out>/<net>.pt, or retrain with `python -m cdflow_drake.train`"
)


class IncompatibleWeightsError(RuntimeError):
    """Weights trained for another robot geometry or weights format."""


class WeightsFileError(ValueError):
    """A weights file that is damaged, truncated or not a ``cdflow_drake`` model file at all."""


def read_weights(path: Path | str) -> dict:
    """The dict a weights file holds (``torch.load(weights_only=True)``), checked to be a ``cdflow_drake`` model file.

    A missing file raises ``FileNotFoundError``; an unreadable or foreign one ``WeightsFileError`` naming the file
    and the fix (never torch's advice to load it with ``weights_only=False``).
    """
    import torch

    from ..models.serialization import FILE_FORMAT

    if not Path(path).is_file():
        raise FileNotFoundError(f"no weights file at {path}; {_FIX}")
    try:
        blob = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for a bad file
        first = (str(e).strip().splitlines() or [""])[0].split(". ")[0][:120]
        what = type(e).__name__ + ("" if "weights_only" in first or not first else f": {first}")
        raise WeightsFileError(
            f"{path}: not a readable weights file ({what}); it is damaged, truncated or not "
            f"a cdflow_drake model file: {_FIX}"
        ) from None
    if not isinstance(blob, dict) or blob.get("format") != FILE_FORMAT or not isinstance(blob.get("class"), str):
        raise WeightsFileError(f"{path}: a torch file, but not a {FILE_FORMAT} model file (no format/class entries): {_FIX}")
    return blob


def robot_geometry_hash() -> str:
    """Hash of the Panda collision geometry the fields are learned for (TorchPanda's, read from Drake)."""
    import torch

    from ..torch_robot import default_panda

    return default_panda(torch.float64).geometry_hash()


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
