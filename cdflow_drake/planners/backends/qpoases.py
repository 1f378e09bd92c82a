"""qpOASES through CasADi's ``conic``: silenced (it prints whatever its printLevel), rebuilt after a failure.

qpOASES hot-starts from its last QP; after a failed one that start is bad, so a failed solve rebuilds the
instance and the step is tried once more from scratch.
"""

from __future__ import annotations

import casadi as ca

from .common import quiet_stdout
from .qp import Hint, QPBackend, QPData, QPStep


class QpoasesBackend(QPBackend):
    name = "qpoases"

    def conic_options(self) -> dict:
        return {"printLevel": "none", "sparse": False}

    def hints(self, step: QPStep, data: QPData) -> list[Hint]:
        return [{}, {}]  # the second try runs on the instance rebuilt by ``failed``

    def call(self, qp: ca.Function, kw: dict) -> dict:
        with quiet_stdout():  # qpOASES prints some errors whatever its printLevel
            return qp(**kw)

    def failed(self, step: QPStep) -> None:
        step.qp = step._make()


BACKEND = QpoasesBackend()
