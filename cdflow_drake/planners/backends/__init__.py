"""Step solvers as backends: one module per solver family behind one step-solver interface (``base``).

``base`` holds the interface (``StepProblem``, ``StepSolver``, ``Backend``) and the one list of solver names
(``register_solver``; ``planners.registry.SOLVERS`` reads it). Each solver is a module here with its quirks:
``ipopt`` (the NLP step: warm start from the linearised step and its fallback), ``osqp``, ``qrqp`` (false
success checked, active-set retries) and ``qpoases`` (rebuilt after a failed solve), the CasADi QP ones on the
shared ``qp`` step; ``qpsolvers_qp``, the same QP step through ``qpsolvers.solve_problem`` with one backend per
solver (``qp-daqp``, ``qp-proxqp``, ``qp-quadprog``, ``qp-piqp``, ``qp-clarabel``, ``qp-highs``; each optional,
``pip install -e '.[qp]'``). Both QP steps take their rows and answer check from ``linear``. Adding a solver:
one module with a ``BACKEND`` object (or ``backend(variant)``) and one ``register_solver`` line in ``base``.

Light on purpose: importing this package (or ``base``) loads no CasADi or qpsolvers; a backend module is
imported on use.
"""

from __future__ import annotations

from .base import (
    FAMILIES,
    GROUPS,
    Backend,
    FieldRowValue,
    SolverSpec,
    StepAnswer,
    StepProblem,
    StepSolver,
    get_solver,
    load_backend,
    register_solver,
    solver_names,
)

__all__ = [
    "FAMILIES",
    "GROUPS",
    "Backend",
    "FieldRowValue",
    "SolverSpec",
    "StepAnswer",
    "StepProblem",
    "StepSolver",
    "get_solver",
    "load_backend",
    "register_solver",
    "solver_names",
]
