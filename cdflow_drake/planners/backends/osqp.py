"""OSQP (ADMM) through CasADi's ``conic``: tight tolerances, a warm-started primal, no quirks to work around."""

from __future__ import annotations

from .qp import QPBackend


class OsqpBackend(QPBackend):
    name = "osqp"

    def conic_options(self) -> dict:
        return {
            "osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 10000, "polish": False},
            "warm_start_primal": True,
            "warm_start_dual": False,
        }


BACKEND = OsqpBackend()
