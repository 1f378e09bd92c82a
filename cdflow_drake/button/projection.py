"""One button trial: project the start onto the button with a field until Drake reports contact.

Each step evaluates the field ``C`` of the button scene (``placements.button_scene``) and, by ``step_rule``
(``STEP_RULES``), projects ``q <- clip(q - (C(q) - z) grad C(q) / ||grad C(q)||^2)`` (``newton``: the step onto
the zero level set of the linearised field; for a unit-gradient CDF it is the paper's "one step along the
gradient"), ``q <- q - (C(q) - z) grad C(q)`` (``gradient``), or takes the multiple of the Newton step, of
``SEARCH_SCALES`` (0.25 to 2), whose field value is nearest ``z`` (``search``: one batched call of 7
configurations; still the field alone). ``z`` is the level aimed at (``zero_level``: 0, or the field's calibrated
``SceneField.zero_level``). Each step is capped at ``max_step`` rad (norm) and clipped into the joint limits.

Contact is Drake's: the minimum signed distance between the robot's collision geometry (any link) and the button
is <= ``contact_tol`` m, checked before every step; the contact configuration must be free of self-collision
(SRDF-filtered pairs), else the trial fails. A trial also fails on no contact within ``time_limit`` s of wall time
(field evaluations, steps and Drake checks) or ``max_steps`` steps, or on a field error. Options off by default
(the paper's projection): a guarded approach (``creep``), a self-distance correction of every step
(``self_safe_step``), and sample-and-verify (``touching_sample``: Drake checks a Monte-Carlo field's samples).
"""

from __future__ import annotations

import time
from functools import lru_cache

import numpy as np

from .placements import HOME_Q

STEP_RULES = ("newton", "gradient", "search")
SEARCH_SCALES = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)
"""``step_rule="search"``: the multiples of the Newton step compared in one batched field call."""


@lru_cache(maxsize=1)
def robot_alone():
    """A ``DrakeOracle`` of the robot with no obstacle (self-collision checks), built once per process."""
    from cdflow_drake.oracle import DrakeOracle

    return DrakeOracle(())


SELF_STEP_OPTIONS = {"osqp": {"verbose": False, "eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 10000, "polish": False}}
"""OSQP options of the self-distance correction (tighter than the planners': the step is up to 1.5 rad long)."""
SELF_ACTIVATION = 0.05
"""Self pairs closer than this (m) get a row in the self-distance correction."""


@lru_cache(maxsize=1)
def _self_step():
    """The correction's step solver (OSQP; built once per process, grown for more rows as needed)."""
    from cdflow_drake.planners.solvers import make_step

    eye = np.eye(7)
    return make_step(
        "osqp",
        Q=eye,
        R=0.0 * eye,
        dt=1.0,
        n_rows=16,
        options=SELF_STEP_OPTIONS,
        evaluator=None,
        should_stop=lambda: False,
        hessian="exact",
        shortcut=False,
    )


def self_safe_step(
    self_oracle,
    q: np.ndarray,
    dq: np.ndarray,
    margin: float,
    limits,
    activation: float = SELF_ACTIVATION,
    halvings: int = 6,
) -> np.ndarray:
    """``dq`` (7,) corrected so that the robot keeps ``margin`` m between its own parts (SRDF-filtered pairs aside).

    The least-squares change of ``dq`` that keeps every self pair closer than ``activation`` m at ``margin``: the
    planners' step (``planners.backends``, OSQP) with the Drake safety filter's rows (``SafetyFilter.rows``, every
    pair, the full margin), linearised at ``q`` and again at the tentative ``q + dq`` (the step may be long); the
    joint limits hold. If Drake still finds self-collision at ``q + dq``, the step is halved (up to ``halvings``
    times).
    """
    from cdflow_drake.planners.backends import StepProblem
    from cdflow_drake.planners.rows import StepContext, stack_rows
    from cdflow_drake.planners.safety import SafetyFilter

    lb, ub = limits.lower - q, limits.upper - q
    pairs = SafetyFilter(self_oracle, margin=margin, activation=activation, max_rows=None, max_halvings=halvings)
    ctx = StepContext(dt=1.0, lb=lb, ub=ub, relax_fraction=None)  # no goal: the full margin, never relaxed
    step = _self_step()
    blocks = []
    u = dq
    for tentative in (False, True):  # linearised at q, then at the tentative q + dq
        if tentative:
            off = np.clip(u, lb, ub)
            rows = pairs.rows_at(q + off, off, ctx)  # d + G (dq - off) >= margin
        else:
            rows = pairs.rows(q, ctx)
        if len(rows[1]) == 0:
            continue
        blocks.append(rows)
        A, b = stack_rows(*blocks)
        sol, ok, _, _ = step.solve(StepProblem(np.zeros(7), dq, lb, ub, np.clip(u, lb, ub), None, A, b))
        if ok and np.all(np.isfinite(sol)):
            u = sol
    for _ in range(halvings):
        if not self_oracle.in_collision(limits.clip(q + u))[0]:
            break
        u = 0.5 * u
    return u


def touching_sample(oracle, self_oracle, q: np.ndarray, candidates: np.ndarray, contact_tol: float):
    """The candidate (n, 7) nearest to ``q`` (7,) that touches the scene (Drake distance <= ``contact_tol`` m)
    free of self-collision, or None."""
    d = oracle.min_distance(candidates, max_distance=contact_tol + 0.01).distance
    for k in np.argsort(np.linalg.norm(candidates - q, axis=1)):
        if d[k] <= contact_tol and not self_oracle.in_collision(candidates[k])[0]:
            return candidates[k].copy()
    return None


def search_step(field, q: np.ndarray, dq: np.ndarray, zero_level: float, limits) -> tuple[np.ndarray, float]:
    """``step_rule="search"``: of ``s dq`` for s in ``SEARCH_SCALES`` (``dq`` (7,) the Newton step, rad), the one whose
    field value at the clipped ``q + s dq`` is nearest ``zero_level`` (one batched call of 7 configurations; the
    learned fields' gradient norm varies from step to step, so the Newton length over- or undershoots). Returns
    (the step (7,), the call's wall time s); non-finite values are never chosen (the Newton step if all are)."""
    scales = np.asarray(SEARCH_SCALES)
    cand = limits.clip(q[None, :] + scales[:, None] * dq[None, :])
    r = field.evaluate(cand)
    miss = np.abs(np.asarray(r.value, dtype=np.float64) - zero_level)
    if not np.any(np.isfinite(miss)):
        return dq, r.time_s
    k = int(np.nanargmin(np.where(np.isfinite(miss), miss, np.nan)))
    return cand[k] - q, r.time_s


def run_trial(
    field,
    oracle,
    self_oracle,
    q0: np.ndarray = HOME_Q,
    *,
    contact_tol: float = 0.005,
    time_limit: float = 3.0,
    max_steps: int = 100,
    step_rule: str = "newton",
    max_step: float = 1.5,
    creep: float = 0.0,
    self_margin: float = 0.0,
    verify_samples: bool = False,
    limits=None,
    zero_level: float = 0.0,
) -> dict:
    """Project ``q0`` onto the button with ``field`` until Drake's ``oracle`` reports contact.

    Args:
        field: a ``SceneField`` of the button scene.
        oracle: a ``DrakeOracle`` whose only obstacle is the button (the judge of contact).
        self_oracle: a ``DrakeOracle`` of the robot alone (self-collision of the contact configuration).
        q0: the start (7,) rad.
        contact_tol: m; contact is Drake's robot-button distance <= this.
        time_limit, max_steps: s of wall time and steps before the trial fails.
        step_rule: one of ``STEP_RULES`` (see the module doc).
        max_step: rad, the cap on ``||dq||`` per step.
        creep: a guarded approach, rad (0: off, the paper's projection): when the projection step is shorter
            than this (converged on the field's zero level set) but Drake reports no contact yet, step this
            far along ``-grad C`` from then on, towards the button, until contact (or the step cap).
        self_margin: m (0: off, the paper's projection): every step is corrected by ``self_safe_step`` so that
            the robot does not run into itself (a contact in self-collision is a failure).
        verify_samples: sample-and-verify (off: the paper's projection). A Monte-Carlo field (``cdflow-mc``)
            returns the flow's samples of collision configurations with every evaluation; Drake checks them
            all, and if one touches the button free of self-collision, the step goes there (the nearest such
            sample) instead of along the gradient. Fields without samples project as usual.
        zero_level: the field value the projection aims at (field units; ``SceneField.zero_level``), 0: C = 0.
        limits: the joint limits every step is clipped into (None: ``DATASHEET``).
    Returns a dict: success, steps, contact_distance_m (Drake's at the last configuration), contact_body,
    self_collision (at contact; None without), query_time_ms (mean wall time of one step's field evaluations;
    None without), time_s, final_field_value, failure_reason (None on success) and ``q`` (7,) (the last
    configuration).
    """
    from cdflow_drake.limits import DATASHEET

    limits = limits or DATASHEET
    q = limits.clip(np.asarray(q0, dtype=np.float64).reshape(7))
    steps = 0
    times: list[float] = []
    reason = None
    success = False
    self_coll = None
    value = None
    creeping = False
    t0 = time.perf_counter()
    while True:
        d = oracle.min_distance(q, max_distance=1.0)
        dist, body = float(d.distance[0]), d.robot_body[0]
        if dist <= contact_tol:
            self_coll = bool(self_oracle.in_collision(q)[0])
            if self_coll:
                reason = f"contact on {body} in self-collision"
            else:
                success = True
            break
        if time.perf_counter() - t0 > time_limit:
            reason = f"timeout: no contact within {time_limit:g} s ({steps} steps, {1000 * dist:.1f} mm away)"
            break
        if steps >= max_steps:
            reason = f"step cap: no contact in {max_steps} steps ({1000 * dist:.1f} mm away)"
            break
        try:
            r = field.evaluate(q)
        except Exception as exc:
            reason = f"error: field evaluation failed: {type(exc).__name__}: {exc}"
            break
        times.append(r.time_s)
        value = float(r.value[0])
        g = np.asarray(r.grad[0], dtype=np.float64)
        if not (np.isfinite(value) and np.all(np.isfinite(g))):
            reason = "field returned a non-finite value or gradient"
            break
        if verify_samples and r.samples is not None:
            hit = touching_sample(oracle, self_oracle, q, limits.clip(r.samples[0]), contact_tol)
            if hit is not None:
                q = hit
                steps += 1
                continue
        gg = float(g @ g)
        if gg < 1e-12:
            reason = f"zero field gradient ({1000 * dist:.1f} mm away)"
            break
        dq = -(value - zero_level) * g / gg if step_rule != "gradient" else -(value - zero_level) * g
        norm = float(np.linalg.norm(dq))
        if norm > max_step:
            dq *= max_step / norm
        if creeping or norm < creep:  # converged without contact: approach along -grad from now on
            creeping = True
            dq = -creep * g / np.sqrt(gg)
        elif step_rule == "search":  # the multiple of the Newton step whose field value is nearest the zero level
            try:
                dq, t_search = search_step(field, q, dq, zero_level, limits)
            except Exception as exc:
                reason = f"error: field evaluation failed: {type(exc).__name__}: {exc}"
                break
            times[-1] += t_search
        if self_margin > 0:
            dq = self_safe_step(self_oracle, q, dq, self_margin, limits)
        q = limits.clip(q + dq)
        steps += 1
    return {
        "success": success,
        "steps": steps,
        "contact_distance_m": dist,
        "contact_body": body,
        "self_collision": self_coll,
        "query_time_ms": 1000.0 * float(np.mean(times)) if times else None,
        "time_s": time.perf_counter() - t0,
        "final_field_value": value,
        "failure_reason": reason,
        "q": q,
    }
