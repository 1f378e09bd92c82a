"""The step-solver interface and the one list of solver names (light: no numpy or CasADi at import time).

A **step** minimises ``(q + u dt - target)^T Q (q + u dt - target) + u^T R u`` over the velocity ``u`` (7,)
rad/s inside the box ``lb <= u <= ub``, subject to the field row and linear rows ``A u >= b``
(``StepProblem``). A QP backend linearises the field row (``dt grad . u >= need``); the NLP backend (IPOPT)
keeps it nonlinear (``C(q + u dt) >= c + need``). Every backend builds a ``StepSolver`` once per planner
(``Backend.make_step``); the CasADi ones (``group="casadi"``) also build the solvers of trajectory optimisation
(``Backend.make_nlpsol``). The ``qpsolvers`` group is the QP step through ``qpsolvers.solve_problem`` with one
of the solvers that install from PyPI (``qp-daqp``, ``qp-proxqp``, ...): steps only, each optional (its
package is imported when the solver is named; a missing one raises ``ImportError`` saying what to install).
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

FAMILIES: tuple[str, ...] = ("nlp", "qp")
"""``nlp``: the true field constraint (CasADi ``nlpsol``); ``qp``: the linearised one (a QP)."""
GROUPS: tuple[str, ...] = ("casadi", "qpsolvers")
"""Where a solver comes from. ``casadi``: a CasADi plugin (``nlpsol``/``conic``), the paper's Table II solvers,
steps and trajectory optimisation; ``qpsolvers``: the QP step through ``qpsolvers.solve_problem``, steps only."""
QP_EXTRA = "pip install -e '.[qp]'"
"""The extra that installs every qpsolvers backend's solver."""

StepAnswer = tuple["np.ndarray", bool, str, int]
"""(u (7,) rad/s, ok, solver status, iterations)."""


@dataclass(frozen=True)
class FieldRowValue:
    """The field row of one step: value ``c`` (field units), gradient ``grad`` (7,) per rad, and the required
    increase ``need`` (``-inf``: no field row). Linearised: ``dt grad . u >= need``; true: ``C(q + u dt) >= c + need``."""

    c: float
    need: float
    grad: np.ndarray


@dataclass
class StepProblem:
    """One step's data (shapes: (7,) unless said).

    Attributes:
        q: the configuration, rad. target: where the objective pulls, rad.
        lb, ub: the velocity box (velocity bounds and joint limits), rad/s. u0: the primal guess, rad/s.
        field: the field row (None: none).
        A, b: the other rows ``A u >= b``, (k, 7) and (k,) (k = 0: none).
        margin: the field margin (field units); the NLP step accepts an unconverged answer within 1 % of it.
    """

    q: np.ndarray
    target: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    u0: np.ndarray
    field: FieldRowValue | None
    A: np.ndarray
    b: np.ndarray
    margin: float = 0.0


class StepSolver(Protocol):
    """What a backend's step object provides (built once per planner, new data every call)."""

    n_fallback: int  # NLP steps that fell back to the linearised one
    n_shortcut: int  # NLP steps whose nonlinear solve was skipped

    def reset(self) -> None:
        """Forget any warm start (a new run)."""

    def solve(self, problem: StepProblem) -> StepAnswer:
        """The step's velocity, whether it is a valid answer, the solver's status and its iterations."""


class Backend(Protocol):
    """One solver: its options, its step and its ``nlpsol`` (IPOPT, or ``sqpmethod`` with a QP solver)."""

    name: str
    family: str

    def make_step(self, *, Q, R, dt: float, n_rows: int, options: dict, evaluator, should_stop, hessian: str,
                  shortcut: bool) -> StepSolver:
        """The step solver for ``n_rows`` linear rows besides the field row."""

    def make_nlpsol(self, nlp: dict, hessian: str, extra: dict) -> Any:
        """A CasADi ``nlpsol`` for ``nlp`` (``extra``: CasADi options, the abort callback included)."""


@dataclass(frozen=True)
class SolverSpec:
    """One registered solver.

    Attributes:
        name: ``solver=...``, ``--solver``, the ``solver`` column.
        module: its module in this package: holding ``BACKEND``, or ``backend(variant)`` where ``variant`` is set.
        family: ``FAMILIES``. summary: one line for ``--help`` and the docs.
        group: ``GROUPS`` (``casadi``: also builds trajectory optimisation's ``nlpsol``).
        variant: the solver inside a module serving several (qpsolvers' solver name), None: ``BACKEND``.
        requires: the package it needs beyond the core dependencies (its pip and import name), None: none.
    """

    name: str
    module: str
    family: str
    summary: str
    group: str = "casadi"
    variant: str | None = None
    requires: str | None = None

    def installed(self) -> bool:
        """Its package is importable here (looked up, not imported)."""
        return self.requires is None or importlib.util.find_spec(self.requires) is not None

    def load(self) -> Backend:
        """The backend object (imports its module, and CasADi or qpsolvers); ``ImportError`` (saying what to
        install) when its package is missing."""
        if not self.installed():
            raise ImportError(
                f"solver {self.name!r} needs the {self.requires!r} package: pip install {self.requires} "
                f"(or {QP_EXTRA}, every qpsolvers backend)"
            )
        module = importlib.import_module(f"{__package__}.{self.module}")
        return module.BACKEND if self.variant is None else module.backend(self.variant)


_SOLVERS: dict[str, SolverSpec] = {}


def register_solver(spec: SolverSpec) -> SolverSpec:
    """Add a solver (a new name, a known family)."""
    if spec.name in _SOLVERS:
        raise ValueError(f"solver {spec.name!r} is already registered")
    if spec.family not in FAMILIES:
        raise ValueError(f"solver {spec.name!r}: unknown family {spec.family!r}; valid: {', '.join(FAMILIES)}")
    if spec.group not in GROUPS:
        raise ValueError(f"solver {spec.name!r}: unknown group {spec.group!r}; valid: {', '.join(GROUPS)}")
    _SOLVERS[spec.name] = spec
    return spec


def solver_names(family: str | None = None, group: str | None = None, installed: bool = False) -> tuple[str, ...]:
    """Registered solver names in registration order; ``family`` and ``group`` filter, ``installed`` keeps those
    whose package is importable here."""
    return tuple(
        n for n, s in _SOLVERS.items()
        if (family is None or s.family == family) and (group is None or s.group == group)
        and (not installed or s.installed())
    )


def get_solver(name: str) -> SolverSpec:
    """The entry of ``name``; an unknown name raises ``ValueError`` listing the valid ones."""
    try:
        return _SOLVERS[name]
    except KeyError:
        raise ValueError(f"unknown solver {name!r}; valid solvers: {', '.join(_SOLVERS)}") from None


def load_backend(name: str) -> Backend:
    """The backend of solver ``name`` (``ValueError`` for an unknown name)."""
    return get_solver(name).load()


# ------------------------------------------------------------------------------------------- the solvers
register_solver(SolverSpec("ipopt", "ipopt", "nlp", "IPOPT: the true field constraint, warm-started from the linearised step"))
register_solver(SolverSpec("qrqp", "qrqp", "qp", "CasADi's QRQP active-set QP solver (false success checked, retried)"))
register_solver(SolverSpec("osqp", "osqp", "qp", "OSQP, the ADMM QP solver (warm-started primal)"))
register_solver(SolverSpec("qpoases", "qpoases", "qp", "qpOASES, the online active-set QP solver (rebuilt after a failure)"))
# The step QP through qpsolvers (``qpsolvers_qp``): one entry per solver that installs from PyPI (``.[qp]``).
# qpOASES is not on qpsolvers' PyPI list (CasADi's above is); OSQP is CasADi's above.
for _name, _package, _what in (
    ("daqp", "daqp", "DAQP, the dual active-set QP solver"),
    ("proxqp", "proxsuite", "ProxQP (proxsuite), the proximal augmented-Lagrangian QP solver"),
    ("quadprog", "quadprog", "quadprog, Goldfarb-Idnani's dual active-set solver"),
    ("piqp", "piqp", "PIQP, the proximal interior-point QP solver"),
    ("clarabel", "clarabel", "Clarabel, the interior-point conic solver (sparse matrices)"),
    ("highs", "highspy", "HiGHS's QP solver (highspy; sparse matrices)"),
):
    register_solver(SolverSpec(f"qp-{_name}", "qpsolvers_qp", "qp", f"{_what}, through qpsolvers (steps only)",
                               group="qpsolvers", variant=_name, requires=_package))
