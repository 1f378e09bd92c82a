"""The step-solver interface and the one list of solver names (light: no numpy or CasADi at import time).

A **step** minimises ``(q + u dt - target)^T Q (q + u dt - target) + u^T R u`` over the velocity ``u`` (7,)
rad/s inside the box ``lb <= u <= ub``, subject to the field row and linear rows ``A u >= b``
(``StepProblem``). A QP backend linearises the field row (``dt grad . u >= need``); the NLP backend (IPOPT)
keeps it nonlinear (``C(q + u dt) >= c + need``). Every backend builds a ``StepSolver`` once per planner
(``Backend.make_step``) and the CasADi solvers for trajectory optimisation (``Backend.make_nlpsol``).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

FAMILIES: tuple[str, ...] = ("nlp", "qp")
"""``nlp``: the true field constraint (CasADi ``nlpsol``); ``qp``: the linearised one (CasADi ``conic``)."""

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
    """One registered solver: its name (``solver=...``, ``--solver``, the ``solver`` column), its module in
    this package (holding ``BACKEND``) and its family (``FAMILIES``)."""

    name: str
    module: str
    family: str
    summary: str

    def load(self) -> Backend:
        """The backend object (imports its module, and CasADi)."""
        return importlib.import_module(f"{__package__}.{self.module}").BACKEND


_SOLVERS: dict[str, SolverSpec] = {}


def register_solver(spec: SolverSpec) -> SolverSpec:
    """Add a solver (a new name, a known family)."""
    if spec.name in _SOLVERS:
        raise ValueError(f"solver {spec.name!r} is already registered")
    if spec.family not in FAMILIES:
        raise ValueError(f"solver {spec.name!r}: unknown family {spec.family!r}; valid: {', '.join(FAMILIES)}")
    _SOLVERS[spec.name] = spec
    return spec


def solver_names(family: str | None = None) -> tuple[str, ...]:
    """Registered solver names in registration order; ``family`` filters."""
    return tuple(n for n, s in _SOLVERS.items() if family is None or s.family == family)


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
