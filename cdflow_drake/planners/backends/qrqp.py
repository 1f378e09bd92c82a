"""CasADi's QRQP (active set): warm-started with an active-set guess and retried after a false success.

QRQP can report success at a point that violates the constraints (CasADi issue #3141); ``QPStep`` checks
every answer. The guesses, in order: the previous step's multipliers (single-row steps only), a row active if
the box-clipped unconstrained minimiser violates it, twice the bounds the last bad answer crossed with every
row active, and finally every row active with the bounds active at the box-clipped minimiser.
"""

from __future__ import annotations

import numpy as np

from .qp import Hint, QPBackend, QPData, QPStep


class QrqpBackend(QPBackend):
    name = "qrqp"

    def conic_options(self) -> dict:
        return {"print_iter": False, "print_header": False, "print_info": False, "max_iter": 1000}

    def hints(self, step: QPStep, data: QPData) -> list[Hint]:
        lb, ub, lba = data.lb, data.ub, data.lba
        u_free_raw = np.linalg.solve(data.H, -data.g)
        u_free = np.clip(u_free_raw, lb, ub)
        guess = {"lam_a0": np.where(data.Af @ u_free < lba, -1.0, 0.0), "lam_x0": np.zeros(7)}
        active = np.where(np.isfinite(lba), -1.0, 0.0)
        box = np.where(u_free_raw > ub, 1.0, np.where(u_free_raw < lb, -1.0, 0.0))

        def crossed(u: np.ndarray) -> dict:
            bounds = np.where(u >= ub - 1e-9, 1.0, np.where(u <= lb + 1e-9, -1.0, 0.0))
            return {"lam_a0": np.where(np.isfinite(lba), -1.0, 0.0), "lam_x0": bounds}

        prev = [] if step.warm is None or data.k > 1 else [step.warm]
        return [*prev, guess, crossed, crossed, {"lam_a0": active, "lam_x0": box}]

    def accepted(self, step: QPStep, sol: dict, data: QPData) -> None:
        if data.k == 1:  # the signs of the multipliers: the next single-row step's active-set guess
            step.warm = {
                "lam_x0": np.sign(np.asarray(sol["lam_x"]).reshape(7)),
                "lam_a0": np.sign(np.asarray(sol["lam_a"]).reshape(len(data.lba))),
            }


BACKEND = QrqpBackend()
