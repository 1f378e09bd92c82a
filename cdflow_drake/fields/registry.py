"""Fields by name: the built-in ones (``FIELD_NAMES``, from their factories) and weights files registered under a
label. ``LEARNED_WEIGHTS`` says which network's weights each learned field loads (``weights_of``: also a label's).

A label (``register_weights("cdflow-old", "OLD/cdflow.pt")``) is a learned field of the network kind the file
holds, with those weights: ``make_field("cdflow-old", scene)``. Labels live in the environment variable
``LABELLED_WEIGHTS_ENV`` (JSON), so worker processes started later see them too; this is how the benchmarks' ``--weights
LABEL=PATH`` put two weights files side by side in one run.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from .base import Scene, SceneField

REFERENCE_FIELDS: tuple[str, ...] = ("cdf-first-order",)
"""Built-in references beside ``FIELD_NAMES``: ``cdf-first-order`` (``fields.first_order``: the CDF to first order
from Drake's exact geometry, what a learned field without error near contact gives a planner). Its gradient is
the first-order one, not the derivative of its value, so the fields' contract tests do not cover it."""
LEARNED_WEIGHTS: dict[str, str] = {"cdf": "cdf", "cdflow": "cdflow", "cdflow-mc": "cdflow"}
"""The learned fields -> the network whose weights each loads (``cdflow_drake/weights/<net>.pt``, or the file
``$CDFLOW_DRAKE_<NET>_WEIGHTS`` / ``--weights NET=PATH`` names); a registered label loads its own file."""


def _sdf(scene: Scene, **kw) -> SceneField:
    from .sdf import SdfField

    return SdfField(scene, **kw)


def _sdf_ee(scene: Scene, **kw) -> SceneField:
    from .sdf import SdfEEField

    return SdfEEField(scene, **kw)


def _sdf_points(scene: Scene, **kw) -> SceneField:
    from .sdf_points import SdfPointsField

    return SdfPointsField(scene, **kw)


def _first_order(scene: Scene, **kw) -> SceneField:
    from .first_order import FirstOrderCdfField

    return FirstOrderCdfField(scene, **kw)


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
    **{name: _learned(name) for name in LEARNED_WEIGHTS},
    "none": _none,
    "sdf-points": _sdf_points,
    "cdf-first-order": _first_order,
}
"""Every built-in field's factory ``(scene, **kwargs) -> SceneField``: the one list of field names."""
FIELD_NAMES: tuple[str, ...] = tuple(n for n in _FACTORIES if n not in REFERENCE_FIELDS)
"""The built-in fields (``sdf``, ``sdf-ee``, ``cdf``, ``cdflow``, ``cdflow-mc``, ``none``, ``sdf-points``): the
factories less the references."""


LABELLED_WEIGHTS_ENV = "CDFLOW_DRAKE_LABELLED_WEIGHTS"
"""Environment variable holding the registered labels: JSON ``{label: [net, path]}``."""


def labelled_weights() -> dict[str, tuple[str, str]]:
    """The registered labels: ``{label: (net, path)}``, net ``cdf`` or ``cdflow``."""
    raw = os.environ.get(LABELLED_WEIGHTS_ENV)
    if not raw:
        return {}
    try:
        return {str(k): (str(v[0]), str(v[1])) for k, v in json.loads(raw).items()}
    except (ValueError, TypeError, IndexError, AttributeError):
        raise ValueError(
            f"${LABELLED_WEIGHTS_ENV} is not JSON {{label: [net, path]}}: {raw[:80]!r}; unset it or use register_weights"
        ) from None


def register_weights(label: str, path: str | os.PathLike) -> str:
    """Register the weights file ``path`` as the field ``label``; returns its network kind (``cdf`` / ``cdflow``).

    The kind is read from the file. ``label`` must not be a built-in field name (those take other weights through
    ``--weights cdflow=PATH``, i.e. ``$CDFLOW_DRAKE_CDFLOW_WEIGHTS``).
    """
    from .learned import weights_kind

    if not label or "=" in label or label in _FACTORIES:
        raise ValueError(
            f"bad weights label {label!r}: use a new name such as 'cdflow-old' (not one of {', '.join(FIELD_NAMES)})"
        )
    p = Path(path).resolve()
    net = weights_kind(p)
    table = {k: list(v) for k, v in labelled_weights().items()}
    table[label] = [net, str(p)]
    os.environ[LABELLED_WEIGHTS_ENV] = json.dumps(table)
    return net


def weights_of(name: str, labels: dict | None = None) -> str | None:
    """The weights a field loads: its network (``LEARNED_WEIGHTS``), its own label for a registered label (in
    ``labels``, default the registered ones), None for a field without weights."""
    if name in LEARNED_WEIGHTS:
        return LEARNED_WEIGHTS[name]
    return name if name in (labelled_weights() if labels is None else labels) else None


def field_names() -> tuple[str, ...]:
    """``FIELD_NAMES``, ``REFERENCE_FIELDS`` and the registered labels."""
    return FIELD_NAMES + REFERENCE_FIELDS + tuple(k for k in labelled_weights() if k not in _FACTORIES)


def check_field_name(name: str) -> str:
    """``name`` if it is a known field (or a registered label), else a ValueError listing the valid names."""
    if name not in _FACTORIES and name not in labelled_weights():
        raise ValueError(f"unknown field {name!r}; valid fields: {', '.join(field_names())}")
    return name


def make_field(name: str, scene: Scene, **kwargs) -> SceneField:
    """The field ``name`` bound to ``scene`` (see ``FIELD_NAMES``; a registered label: its weights)."""
    if name in _FACTORIES:
        return _FACTORIES[name](scene, **kwargs)
    labels = labelled_weights()
    if name not in labels:
        check_field_name(name)  # raises, listing the valid names
    from .learned import make_learned_field

    net, path = labels[name]
    field = make_learned_field(net, scene, weights=path, **kwargs)
    field.name = name
    return field


def use_weights(items) -> dict[str, str]:
    """Point the learned fields (this process and its workers) at other weights.

    ``NET=PATH`` (NET ``cdf`` or ``cdflow``) replaces the shipped weights of that field; ``LABEL=PATH`` with any
    other name adds a field ``LABEL`` with those weights (``cdflow_drake.fields.register_weights``), so that old
    and new weights run side by side: ``--field cdflow cdflow-old --weights cdflow-old=OLD/cdflow.pt``.
    Returns {name: resolved path}.
    """
    from .learned import WEIGHTS_ENV

    chosen = {}
    for item in items or ():
        net, sep, path = str(item).partition("=")
        if not sep or not net or not path:
            raise ValueError(f"bad --weights {item!r}: use cdf=PATH, cdflow=PATH or LABEL=PATH (a new field name)")
        if net in FIELD_NAMES and net not in WEIGHTS_ENV:
            raise ValueError(f"bad --weights {item!r}: {net!r} is a built-in field; use cdf=, cdflow= or a new label")
        if not Path(path).is_file():
            raise ValueError(f"--weights {item}: no such file (a training run writes OUT/cdflow.pt or OUT/cdf.pt)")
        chosen[net] = str(Path(path).resolve())
    for net, path in chosen.items():
        if net in WEIGHTS_ENV:
            os.environ[WEIGHTS_ENV[net]] = path
        else:
            try:
                register_weights(net, path)
            except (ValueError, OSError) as e:
                raise ValueError(f"--weights {net}={path}: {e}") from None
    return chosen
