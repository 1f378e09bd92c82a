"""One step of the reactive planner: the step solvers now live in ``planners.backends`` (re-exported here).

``QPStep`` (the QP family, ``backends.qp``) and ``IpoptStep`` (``backends.ipopt``) both take a
``StepProblem`` (``backends.base``): the objective's data, the field row, the linear rows and the box.
"""

from __future__ import annotations

from .backends.base import FieldRowValue, StepAnswer, StepProblem, StepSolver
from .backends.ipopt import IpoptStep
from .backends.qp import QPStep

__all__ = ["FieldRowValue", "IpoptStep", "QPStep", "StepAnswer", "StepProblem", "StepSolver"]
