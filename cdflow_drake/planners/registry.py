"""The one list of planners and solvers: what ``plan()``, the benchmark CLI, its tables and ``--help`` read.

Light on purpose (no numpy, CasADi, Drake or torch): an entry names its planner class and options dataclass
by module path, and they are imported only when used (``PlannerSpec.load``, ``PlannerSpec.options_class``).

Every planner class follows the ``Planner`` protocol: ``create(name, field, solver, oracle, options)`` builds
one (the CasADi or Drake objects are made once and reused), ``plan(start, goal, oracle)`` runs it and returns a
``PlanResult`` (with its ``PlanStatus``). A new planner is its own module plus one ``register(PlannerSpec(...))``:
below for a module in ``cdflow_drake/planners/`` (``module=".name"``, relative), or in one's own code for a module
elsewhere (``module="my_planner"`` or ``"my_package.my_planner"``, its absolute name); ``plan()``, ``benchmarks.mbm`` (``--planner``, in its
process: ``--workers 0``, or in worker processes when the registration runs on importing a module they import),
its tables, ``benchmarks.peers`` and ``benchmarks.report`` then take it, as they read this list when they run
(``tests/test_registry_toy.py`` shows it). A new solver is one module in ``planners/backends/`` plus one
``register_solver`` line in ``planners.backends.base`` (``SOLVERS``, ``QP_SOLVERS``, ``CASADI_SOLVERS`` and
``QPSOLVERS_SOLVERS`` read that list).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import importlib.util
from dataclasses import dataclass
from typing import Any, Protocol

from .backends.base import solver_names

SOLVERS: tuple[str, ...] = solver_names()
"""Every registered solver of the field planners (``planners.backends``): CasADi's IPOPT (NLP) and QP solvers,
then the qpsolvers step backends (``qp-daqp``, ...; whether or not their packages are installed here)."""
QP_SOLVERS: tuple[str, ...] = solver_names("qp")
"""The linearised-step (QP) solvers, CasADi's and qpsolvers'."""
CASADI_SOLVERS: tuple[str, ...] = solver_names(group="casadi")
"""CasADi's solvers: the paper's Table II solvers (``--solver all``), the ones trajectory optimisation takes."""
QPSOLVERS_SOLVERS: tuple[str, ...] = solver_names(group="qpsolvers")
"""The step QP through qpsolvers (``pip install -e '.[qp]'``; ``--solver qpsolvers``): reactive steps only."""

DEFAULT_PRESET = "field-robust"
"""The preset ``benchmarks.mbm`` runs without ``--preset`` (the reactive planner's ``REACTIVE_PRESETS`` entry: the
field as the only collision constraint); a planner without it runs its ``paper`` preset."""


class Planner(Protocol):
    """What every registered planner class provides."""

    planner_name: str

    @classmethod
    def create(cls, name: str, field, solver: str, oracle, options) -> Planner:
        """The planner ``name`` with ``field`` (None for the field-less ones), ``solver``, the problem's ``oracle``
        (a ``DrakeOracle``, a ``FieldOracle`` or None) and its options dataclass."""

    def plan(self, start, goal, oracle=None):
        """From (7,) ``start`` to (7,) ``goal`` (rad); the executed path judged by ``oracle``: a ``PlanResult``."""


@dataclass(frozen=True)
class PlannerSpec:
    """One registered planner.

    Attributes:
        name: the planner's name (``plan(planner=...)``, ``--planner``, the ``planner`` column).
        module: its module, as an import names it: relative to ``cdflow_drake.planners`` with a leading dot
            (``.reactive``), else absolute (``my_package.my_planner``: a planner of one's own); ``module_name`` is
            the absolute name.
        cls: the planner class in ``module`` (a ``Planner``).
        options: the options dataclass in ``module`` (one per planner; its fields are the ``--opt`` names).
        summary: one line for ``--help``.
        takes_field: the planner uses a field as its collision constraint; False: Drake's exact geometry.
        solvers: the solvers it runs with; a field-less planner has one, its ``solver`` column.
        field_column: the ``field`` column of a field-less planner's lines (``exact``); None for field planners.
        presets: the name of its presets dict in ``module`` (``paper``, ``robust``, ...), None: none.
        raisable: options that act only once a run has used up their old value (budgets): ``--retry-failed``
            may raise them and rerun only the failed lines.
        check: a function in ``module`` that raises ``ImportError`` (saying what to install) when the planner
            cannot run here, None: always available.
    """

    name: str
    module: str
    cls: str
    options: str
    summary: str
    takes_field: bool = True
    solvers: tuple[str, ...] = SOLVERS
    field_column: str | None = None
    presets: str | None = None
    raisable: tuple[str, ...] = ()
    check: str | None = None

    @property
    def module_name(self) -> str:
        """The absolute name of the planner's module."""
        return importlib.util.resolve_name(self.module, __package__)

    def _attr(self, name: str) -> Any:
        return getattr(importlib.import_module(self.module_name), name)

    def load(self) -> type:
        """The planner class (imports its module)."""
        return self._attr(self.cls)

    def options_class(self) -> type:
        """The options dataclass (imports the planner's module)."""
        return self._attr(self.options)

    def preset(self, name: str) -> dict:
        """The options of preset ``name`` ({} for a planner without presets)."""
        return dict(self._attr(self.presets)[name]) if self.presets else {}

    def preset_names(self) -> tuple[str, ...]:
        return tuple(self._attr(self.presets)) if self.presets else ()

    def option_names(self) -> tuple[str, ...]:
        """The names of its options (imports the planner's module)."""
        return option_names(self.options_class())

    def check_available(self) -> None:
        """Raise ``ImportError`` (with what to install) if the planner cannot run here."""
        self.load()
        if self.check:
            self._attr(self.check)()

    def check_option_names(self, names) -> None:
        """Refuse names that are not options of this planner (a ``ValueError`` listing the valid ones)."""
        valid = self.option_names()
        bad = sorted(set(names) - set(valid))
        if bad:
            raise ValueError(f"unknown {self.name} option(s) {bad}; valid: {', '.join(valid)}")

    def make_options(self, options: dict | None = None):
        """The options dataclass from ``options`` (name -> value); unknown names are refused
        (``check_option_names``). Values are checked by the planner when it is built."""
        self.check_option_names(options or {})
        return self.options_class()(**(options or {}))

    def describe_options(self) -> str:
        """``name=default`` of every option (for ``--help``; imports the planner's module)."""
        parts = []
        for f in dataclasses.fields(self.options_class()):
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                default = "required"
            parts.append(f"{f.name}={getattr(default, 'name', default)!s}")
        return ", ".join(parts)


_REGISTRY: dict[str, PlannerSpec] = {}


def register(spec: PlannerSpec) -> PlannerSpec:
    """Add a planner (its name must be new; ``unregister`` takes it out again)."""
    if spec.name in _REGISTRY:
        raise ValueError(f"planner {spec.name!r} is already registered")
    if not spec.takes_field and (len(spec.solvers) != 1 or spec.field_column is None):
        raise ValueError(f"field-less planner {spec.name!r} needs one solver column and a field column")
    _REGISTRY[spec.name] = spec
    return spec


def unregister(name: str) -> PlannerSpec:
    """Take the planner ``name`` out of the registry (e.g. a test's own planner); returns its entry."""
    get_planner(name)
    return _REGISTRY.pop(name)


def planner_names(takes_field: bool | None = None) -> tuple[str, ...]:
    """Registered names in registration order (the tables' order); ``takes_field`` filters."""
    return tuple(n for n, s in _REGISTRY.items() if takes_field is None or s.takes_field == takes_field)


def get_planner(name: str) -> PlannerSpec:
    """The entry of ``name``; an unknown name raises ``ValueError`` listing the valid ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r}; valid planners: {', '.join(_REGISTRY)}") from None


def resolve_options(name: str, options=None, kwargs: dict | None = None):
    """A planner constructor's options: ``options`` (its dataclass) or keyword options (``make_options``), not both."""
    if options is not None and kwargs:
        raise ValueError("pass either options or keyword options, not both")
    return options if options is not None else get_planner(name).make_options(kwargs)


def check_solver_name(name: str) -> str:
    """``name`` if it is a registered solver, else a ValueError listing the valid ones (its package may still be
    missing: ``SolverSpec.load`` says what to install)."""
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; valid solvers: {', '.join(SOLVERS)}")
    return name


def option_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")
_TYPES = {"float": (int, float), "int": (int,), "bool": (bool,), "str": (str,), "tuple": (tuple, list), "dict": (dict,)}


def coerce_option(cls: type, key: str, value):
    """``value`` checked against the annotation of ``cls.key`` (bools also from true/false/yes/no/on/off/1/0).

    Raises ``ValueError`` naming the expected type (``KEY=VALUE: expected ...``). Annotations with other types
    (e.g. ``JointLimits | str``) accept those as given.
    """
    ann = {f.name: str(f.type) for f in dataclasses.fields(cls)}[key]
    kinds = [t.strip() for t in ann.split("|")]
    if kinds == ["bool"]:
        if isinstance(value, bool):
            return value
        text = str(value).strip().lower()
        if text in _TRUE + _FALSE:
            return text in _TRUE
        raise ValueError(f"{key}={value!r}: expected a bool (True or False)")
    if value is None and "None" in kinds:
        return None
    if any(k not in _TYPES and k != "None" for k in kinds):
        return value  # a type this check does not know (e.g. JointLimits): left to the planner
    allowed = tuple(t for k in kinds if k in _TYPES for t in _TYPES[k])
    if (isinstance(value, bool) and bool not in allowed) or not isinstance(value, allowed):
        raise ValueError(f"{key}={value!r}: expected {ann}")
    return value


def coerce_options(planner: str, options: dict) -> dict:
    """``options`` (name -> value) typed for ``planner``: a string is read as a Python literal where it is one
    (``coerce_options("reactive", {"dt": "0.05"})`` gives ``{"dt": 0.05}``; ``"None"``, ``"(2, 2)"``), then every
    value is checked by ``coerce_option``. An unknown name raises ``ValueError`` listing the valid ones."""
    spec = get_planner(planner)
    spec.check_option_names(options)
    cls = spec.options_class()
    out = {}
    for key, value in options.items():
        if isinstance(value, str):
            try:
                value = ast.literal_eval(value)
            except (ValueError, SyntaxError):
                pass  # a plain string
        out[key] = coerce_option(cls, key, value)
    return out


def fieldless_columns() -> dict[str, tuple[str, str]]:
    """Field-less planner -> the (field, solver) columns of its lines."""
    return {n: (s.field_column, s.solvers[0]) for n, s in _REGISTRY.items() if not s.takes_field}


def preset_planners() -> tuple[str, ...]:
    """The planners that have presets (``--preset`` configures them), in registration order."""
    return tuple(n for n, s in _REGISTRY.items() if s.presets)


def preset_of(planner: str, preset: str | None) -> str:
    """The preset ``planner`` runs for ``--preset preset``: ``preset`` itself; without one (None),
    ``DEFAULT_PRESET`` where the planner has it, else its ``paper`` preset."""
    if preset is not None:
        return preset
    return DEFAULT_PRESET if DEFAULT_PRESET in get_planner(planner).preset_names() else "paper"


def raisable_options() -> dict[str, tuple[str, ...]]:
    """Planner -> its budgets that ``--retry-failed`` may raise (planners that have some)."""
    return {n: s.raisable for n, s in _REGISTRY.items() if s.raisable}


# ------------------------------------------------------------------------------------------- the planners
register(PlannerSpec(
    "reactive", ".reactive", "ReactivePlanner", "ReactiveOptions",
    "the reactive step planner: one QP (or IPOPT NLP) per control step, the field as its constraint",
    presets="REACTIVE_PRESETS", raisable=("max_steps", "escapes", "connect"),
))
register(PlannerSpec(
    "trajopt", ".trajopt", "TrajoptPlanner", "TrajoptOptions",
    "trajectory optimisation over knots, the field at the knots and between them",
    solvers=CASADI_SOLVERS, presets="TRAJOPT_PRESETS",
))
register(PlannerSpec(
    "field-kto", ".field_kto", "FieldKtoPlanner", "FieldKtoOptions",
    "Drake's KinematicTrajectoryOptimization with the field as its only collision constraint",
    solvers=("ipopt",),
))
register(PlannerSpec(
    "drake-kto", ".kto", "KtoPlanner", "KtoOptions",
    "Drake's KinematicTrajectoryOptimization on the exact geometry (no field)",
    takes_field=False, solvers=("ipopt",), field_column="exact",
))
for _name, _what in (
    ("ompl-rrtconnect", "RRTConnect"),
    ("ompl-bitstar", "BIT*"),
    ("ompl-aorrtc", "AORRTC (asymptotically optimal RRT-Connect)"),
):
    register(PlannerSpec(
        _name, ".ompl", "OmplPlanner", "OmplOptions",
        f"OMPL's {_what} with Drake's exact geometry as the collision checker (no field; pip install -e '.[peers]')",
        takes_field=False, solvers=("ompl",), field_column="exact", check="import_ompl",
    ))
