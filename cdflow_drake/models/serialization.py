"""Save/load of model classes: a JSON config, a state dict, a class name and a format version in one file."""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from typing import Any, ClassVar, TypeVar

import torch
from torch import nn

FILE_FORMAT = "cdflow_drake.models"

T = TypeVar("T", bound="Savable")


def config_to_dict(config: Any) -> dict[str, Any]:
    """A dataclass config as a JSON-compatible dict (tuples become lists)."""
    d = dataclasses.asdict(config)
    json.dumps(d)  # fail early on anything that is not JSON
    return d


def config_from_dict(cls: type, d: dict[str, Any]) -> Any:
    """Inverse of :func:`config_to_dict` for flat configs: lists back to tuples, unknown keys rejected."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields in file: {sorted(unknown)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for k, v in d.items():
        if isinstance(v, list):
            v = tuple(v)
        if dataclasses.is_dataclass(hints.get(k)) and isinstance(v, dict):
            v = config_from_dict(hints[k], v)
        kwargs[k] = v
    return cls(**kwargs)


class Savable(nn.Module):
    """Mixin for modules built from one dataclass ``config``.

    Subclasses set ``config_class`` and ``format_version`` and take the config as the first ``__init__`` argument.
    Files hold: format name, class name, format version, the config (JSON), the state dict, its dtype and
    ``extra`` (anything ``torch.load(weights_only=True)`` accepts: numbers, strings, lists, dicts, tensors).
    """

    config_class: ClassVar[type]
    format_version: ClassVar[int] = 1
    config: Any

    def saveable(self) -> bool:
        """Whether ``config`` alone rebuilds this module (False after injecting custom parts)."""
        return True

    def save(self, path: str | os.PathLike, extra: dict | None = None) -> None:
        """Write the model to ``path`` (``torch.save``)."""
        if not self.saveable():
            raise ValueError(f"this {type(self).__name__} has custom parts its config cannot rebuild; not saving")
        params = list(self.parameters())
        torch.save(
            {
                "format": FILE_FORMAT,
                "class": type(self).__name__,
                "format_version": self.format_version,
                "config": json.dumps(config_to_dict(self.config)),
                "dtype": str(params[0].dtype).removeprefix("torch.") if params else "float32",
                "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
                "extra": extra or {},
            },
            os.fspath(path),
        )

    @classmethod
    def load_with_extra(cls: type[T], path: str | os.PathLike, map_location: str = "cpu") -> tuple[T, dict]:
        """(model, extra) from a file written by ``save``; a clear error for another class or version."""
        blob = torch.load(os.fspath(path), map_location=map_location, weights_only=True)
        if not isinstance(blob, dict) or blob.get("format") != FILE_FORMAT:
            raise ValueError(f"{path} is not a {FILE_FORMAT} model file")
        if blob["class"] != cls.__name__:
            raise ValueError(f"{path} holds a {blob['class']}, not a {cls.__name__}; load it with {blob['class']}.load")
        if blob["format_version"] != cls.format_version:
            raise ValueError(
                f"{path} has {cls.__name__} format version {blob['format_version']}, this code reads version "
                f"{cls.format_version}; retrain or convert the file"
            )
        config = config_from_dict(cls.config_class, json.loads(blob["config"]))
        model = cls(config)
        model.to(getattr(torch, blob["dtype"]))
        model.load_state_dict(blob["state_dict"])
        model.eval()
        return model, blob["extra"]

    @classmethod
    def load(cls: type[T], path: str | os.PathLike, map_location: str = "cpu") -> T:
        """The model from a file written by ``save`` (in eval mode, in the dtype it was saved in)."""
        return cls.load_with_extra(path, map_location)[0]

    def n_parameters(self) -> int:
        """Number of trainable scalars."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)
