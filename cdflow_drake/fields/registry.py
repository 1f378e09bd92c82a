"""Fields by name."""

from __future__ import annotations

from collections.abc import Callable

from .base import Scene, SceneField

FIELD_NAMES: tuple[str, ...] = ("sdf", "sdf-ee", "cdf", "cdflow", "cdflow-mc", "none")


def _sdf(scene: Scene, **kw) -> SceneField:
    from .sdf import SdfField

    return SdfField(scene, **kw)


def _sdf_ee(scene: Scene, **kw) -> SceneField:
    from .sdf import SdfEEField

    return SdfEEField(scene, **kw)


def _none(scene: Scene, **kw) -> SceneField:
    from .null import NullField

    return NullField(scene, **kw)


def _learned(name: str) -> Callable[..., SceneField]:
    def make(scene: Scene, **kw) -> SceneField:
        from .learned import make_learned_field

        return make_learned_field(name, scene, **kw)

    return make


_FACTORIES: dict[str, Callable[..., SceneField]] = {
    "sdf": _sdf,
    "sdf-ee": _sdf_ee,
    "cdf": _learned("cdf"),
    "cdflow": _learned("cdflow"),
    "cdflow-mc": _learned("cdflow-mc"),
    "none": _none,
}


def check_field_name(name: str) -> str:
    """``name`` if it is a known field, else a ValueError listing the valid names."""
    if name not in _FACTORIES:
        raise ValueError(f"unknown field {name!r}; valid fields: {', '.join(FIELD_NAMES)}")
    return name


def make_field(name: str, scene: Scene, **kwargs) -> SceneField:
    """The field ``name`` bound to ``scene`` (see ``FIELD_NAMES``)."""
    return _FACTORIES[check_field_name(name)](scene, **kwargs)
