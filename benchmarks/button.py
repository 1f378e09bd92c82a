"""The paper's Table I: whole-body button pressing by kinematic projection, in Drake.

    python -m benchmarks.button                       # 1000 placements, fields sdf-ee cdf cdflow cdflow-mc
    python -m benchmarks.button --fields sdf-ee --trials 50 --out results/button_small

Setup (the paper's, with the choices it leaves open made explicit):

- **Button**: a sphere of radius 0.01 m. ``--trials`` placements (default 1000), generated from ``--seed`` and
  saved to ``placements.csv``. Every placement is touchable by construction: a self-collision-free target
  configuration ``q*`` is drawn, then a point ``N`` on a chosen part of the robot's Drake collision geometry at
  ``q*`` (the witness of a Drake point query) and its outward normal ``n`` give the centre ``c = N + r n``
  (the sphere touches the robot at ``q*``, and no other robot geometry overlaps it there). Categories:

  - ``regular`` (60 %): contact on the hand or fingers, the centre in front of the robot
    (x in [0.2, 0.85] m, |y| <= 0.6 m, z in [0.05, 1.1] m), less than 0.88 m from the shoulder.
  - ``close`` (20 %), the paper's close-proximity/occlusion cases: contact on the upper arm, elbow or forearm
    (panda_link2..panda_link5), the centre near the base/torso: x >= 0, horizontal distance to the base axis
    <= 0.35 m, z in [0.03, 0.6] m. The hand does not easily get there; whole-body contact is the natural solution.
  - ``singular`` (20 %), near-singularity cases: ``q*`` with the elbow almost straight (joint 4 in
    [-0.5, -0.0698] rad) and the wrist extended (joint 6 in [1.9, 3.4] rad), contact on the hand or fingers, the
    centre at least 0.88 m from the shoulder (0, 0, 0.333) (the fingertips reach about 1.0 m): the arm must be
    (almost) fully extended.

  Every centre is more than 2 cm from the robot at the start configuration.
- **Trial**: independent, from the Panda's ready pose ``HOME_Q`` (the paper moves the sphere "to the next
  location"; independent trials from one pose are reproducible, order-free and parallel). Each step
  evaluates the field ``C`` (built with ``make_field(name, Scene(obstacles=(button,), points=...))``, the points
  being ``--button-points`` points on the sphere's surface, default 32, a Fibonacci lattice) and projects
  ``q <- clip(q - C(q) grad C(q) / ||grad C(q)||^2)`` (``--step newton``, default: the step onto the zero level
  set of the linearised field; for a unit-gradient CDF it is the paper's "one step along the gradient")
  or ``q <- q - C(q) grad C(q)`` (``--step gradient``), or (``--step search``) the multiple of the Newton step,
  of ``SEARCH_SCALES`` (0.25 to 2), whose field value is nearest the zero level (one batched call of 7
  configurations; still the field alone). With ``--zero-level field`` (default) the projection aims
  at the field's own zero level ``z = SceneField.zero_level`` instead of 0 (``C(q) - z`` in place of ``C(q)``):
  a head trained to under-estimate (safe at the planners' margin) has its zero set outside the true one, and
  ``z`` is its median there, measured on held-out pool pairs (0 for exact and uncalibrated fields;
  ``--zero-level 0``: the uncalibrated projection). Each step is capped at ``--max-step`` rad (norm,
  default 1.5) and clipped into the datasheet joint limits.
- **Contact** (verified by Drake, a ``DrakeOracle`` with the button as its only obstacle): the minimum signed
  distance between the robot's collision geometry (any link) and the sphere is <= ``--contact-tol``
  (default 5 mm; touching or penetrating, like a contact report in a simulator), checked before every step.
  The contact configuration must be free of self-collision (SRDF-filtered pairs, Drake); a contact in
  self-collision ends the trial as a failure.
- **Sample-and-verify** (``--verify-samples``, off by default): ``cdflow-mc`` answers each query with its flow
  samples of collision configurations too (``--mc-samples``, default 32); Drake checks them, and the step goes
  to the nearest one touching the button free of self-collision (else the usual projection step).
- **Failure**: no contact within ``--time-limit`` s of wall time (default 3 s, the paper's; the time counts the
  field evaluations, the steps and the Drake checks, not the per-trial set-up) or ``--max-steps`` steps
  (default 100), or a field error.
- **Metrics** (Table I): success rate; average steps over the successful trials; query time = mean wall time of
  one step's field evaluations (ms; two calls with ``--step search``). ``trials.jsonl`` has one line per (field, trial), resumable like the MBM benchmark.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import sys
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from benchmarks import plots, tables
from benchmarks.common import (
    UsageError,
    add_execution_options,
    add_output_options,
    choose_names,
    plot_message,
    run_cli,
    use_weights,
    warm_up,
)
from benchmarks.runner import (
    EXECUTORS,
    ResultLog,
    check_config,
    import_ray,
    load_config,
    run_and_log,
    update_run_json,
    write_json_atomic,
)
from cdflow_drake.provenance import run_metadata

BUTTON_RADIUS = 0.01
HOME_Q = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])
"""The Panda's ready pose: the start of every trial."""
SHOULDER = np.array([0.0, 0.0, 0.333])
CATEGORIES = ("regular", "close", "singular")
PROPORTIONS = (0.6, 0.2, 0.2)
EE_BODIES = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
ARM_BODIES = ("panda_link2", "panda_link3", "panda_link4", "panda_link5")
SINGULAR_REACH = 0.88
CLOSE_RHO, CLOSE_Z = 0.25, 0.5
DEFAULT_FIELDS = ("sdf-ee", "cdf", "cdflow", "cdflow-mc")
STEP_RULES = ("newton", "gradient", "search")
SEARCH_SCALES = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)
"""``--step search``: the multiples of the Newton step compared in one batched field call."""
ZERO_LEVELS = ("field", "0")
"""``--zero-level``: the field's calibrated zero level, or 0."""
TRIAL_KEYS = (
    "field",
    "trial",
    "category",
    "success",
    "steps",
    "contact_distance_m",
    "contact_body",
    "self_collision",
    "query_time_ms",
    "time_s",
    "final_field_value",
    "failure_reason",
)


# ----------------------------------------------------------------------------------------------- placements
def _in_region(c: np.ndarray, category: str) -> bool:
    x, y, z = c
    reach = float(np.linalg.norm(c - SHOULDER))
    if category == "regular":
        return 0.2 <= x <= 0.85 and abs(y) <= 0.6 and 0.05 <= z <= 1.1 and reach < SINGULAR_REACH
    if category == "close":
        return x >= 0.0 and math.hypot(x, y) <= CLOSE_RHO and 0.03 <= z <= CLOSE_Z
    if category == "singular":
        return x >= 0.1 and z >= 0.05 and reach >= SINGULAR_REACH
    raise ValueError(category)


def _sample_q(category: str, rng: np.random.Generator, limits) -> np.ndarray:
    q = rng.uniform(limits.lower, limits.upper)
    if category == "singular":
        q[3] = rng.uniform(-0.5, limits.upper[3])
        q[5] = rng.uniform(1.9, 3.4)
        q[1] = rng.uniform(-0.3, 1.6)
    return q


class _Witness:
    """Drake point queries on the robot alone: nearest point of a set of bodies, its normal, the distance."""

    def __init__(self, oracle) -> None:
        self.o = oracle
        self.system = oracle.system
        inspector = self.system.scene_graph.model_inspector()
        plant = self.system.plant
        self.body_of = {
            g: plant.GetBodyFromFrameId(inspector.GetFrameId(g)).name() for g in self.system.robot_geometries
        }

    def hand_tip(self, q: np.ndarray) -> np.ndarray:
        """World position of the point between the fingertips (hand frame z = 0.1034 + 0.05 m)."""
        return self.o.body_pose(q, "panda_hand").multiply(np.array([0.0, 0.0, 0.1534]))

    def nearest(self, q: np.ndarray, p: np.ndarray, bodies: tuple[str, ...] | None):
        """(distance, witness point (3,), unit normal (3,), body) of the nearest allowed robot geometry."""
        qo = self.o.query_object(q)
        best = None
        for r in qo.ComputeSignedDistanceToPoint(np.asarray(p, dtype=np.float64), np.inf):
            body = self.body_of.get(r.id_G)
            if body is None or (bodies is not None and body not in bodies):
                continue
            if best is None or r.distance < best[0]:
                X = qo.GetPoseInWorld(r.id_G)
                best = (float(r.distance), X.multiply(r.p_GN), np.asarray(r.grad_W, dtype=np.float64), body)
        return best


def generate_placements(n: int, seed: int = 0, proportions=PROPORTIONS, max_tries: int = 200_000) -> list[dict]:
    """``n`` button placements (see the module doc), deterministic for a seed.

    Returns dicts: trial (0-based), category, center (3,), target_q (7,) (a configuration touching the button),
    target_body (the link touching it there).
    """
    from cdflow_drake.limits import DATASHEET
    from cdflow_drake.oracle import DrakeOracle

    if n < 0:
        raise ValueError("n must be >= 0")
    props = np.asarray(proportions, dtype=np.float64)
    counts = np.floor(props / props.sum() * n).astype(int)
    counts[0] += n - counts.sum()
    rng = np.random.default_rng(seed)
    alone = DrakeOracle(())
    w = _Witness(alone)
    out: list[dict] = []
    for category, count in zip(CATEGORIES, counts):
        made = tries = 0
        while made < count:
            # close: one arm link at random (contact spread over the upper arm, elbow and forearm)
            bodies = (ARM_BODIES[int(rng.integers(len(ARM_BODIES)))],) if category == "close" else EE_BODIES
            tries += 1
            if tries > max_tries:
                raise RuntimeError(f"could not place {count} {category} buttons in {max_tries} tries")
            q = _sample_q(category, rng, DATASHEET)
            if alone.in_collision(q)[0]:
                continue
            if category == "close":
                rho, phi = rng.uniform(0.08, CLOSE_RHO), rng.uniform(-math.pi / 2, math.pi / 2)
                z = rng.uniform(0.03, CLOSE_Z)
                probe = np.array([rho * math.cos(phi), rho * math.sin(phi), z])
            else:
                tip = w.hand_tip(q)
                out_dir = (tip - SHOULDER) / max(np.linalg.norm(tip - SHOULDER), 1e-9)
                probe = tip + 0.1 * (out_dir + 0.5 * rng.standard_normal(3))
            hit = w.nearest(q, probe, bodies)
            if hit is None or hit[0] <= 1e-4:  # probe inside the link: no usable outward normal
                continue
            _, point, normal, body = hit
            c = point + BUTTON_RADIUS * normal / max(np.linalg.norm(normal), 1e-12)
            if not _in_region(c, category):
                continue
            # the chosen link touches the sphere at q; no other geometry may overlap it there
            if w.nearest(q, c, None)[0] < BUTTON_RADIUS - 1e-4:
                continue
            if w.nearest(HOME_Q, c, None)[0] - BUTTON_RADIUS <= 0.02:
                continue
            out.append({"category": category, "center": c, "target_q": q, "target_body": body})
            made += 1
    order = rng.permutation(len(out))  # categories interleaved, so a partial run samples all of them
    return [{"trial": k, **out[i]} for k, i in enumerate(order)]


def fibonacci_sphere(center: np.ndarray, radius: float, n: int) -> np.ndarray:
    """(n, 3) evenly spread points on a sphere (n = 0: the centre alone)."""
    if n <= 0:
        return np.asarray(center, dtype=np.float64).reshape(1, 3)
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (1 + 5**0.5) * k
    rr = np.sqrt(1 - z * z)
    return np.asarray(center) + radius * np.stack([rr * np.cos(phi), rr * np.sin(phi), z], axis=1)


def button_scene(center: np.ndarray, n_points: int = 32):
    """``Scene`` with the button as its obstacle and its surface points (``n_points``; 0: the centre)."""
    from cdflow_drake.fields import Scene
    from motionbenchmaker_data import Pose, Sphere

    c = np.asarray(center, dtype=np.float64)
    sphere = Sphere("button", Pose(c, np.array([0.0, 0.0, 0.0, 1.0])), BUTTON_RADIUS)
    return Scene(obstacles=(sphere,), points=fibonacci_sphere(c, BUTTON_RADIUS, n_points))


# ----------------------------------------------------------------------------------------------- trial
@lru_cache(maxsize=1)
def _robot_alone():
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
    return make_step("osqp", Q=eye, R=0.0 * eye, dt=1.0, n_rows=16, options=SELF_STEP_OPTIONS, evaluator=None,
                     should_stop=lambda: False, hessian="exact", shortcut=False)


def self_safe_step(
    self_oracle, q: np.ndarray, dq: np.ndarray, margin: float, limits, activation: float = SELF_ACTIVATION,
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
    """``--step search``: of ``s dq`` for s in ``SEARCH_SCALES`` (``dq`` (7,) the Newton step, rad), the one whose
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
    Returns the trial's metrics (``TRIAL_KEYS`` less field/trial/category) and ``q`` (the last configuration).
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


def _trial_row(unit: dict, placement: dict, **values) -> dict:
    row = {k: None for k in TRIAL_KEYS}
    row.update({"field": unit["field"], "trial": int(placement["trial"]), "category": placement["category"]})
    row.update({"success": False, "steps": 0})
    row.update({k: v for k, v in values.items() if k in TRIAL_KEYS})
    return row


def failure_rows(unit: dict, reason: str) -> list[dict]:
    return [_trial_row(unit, p, failure_reason=reason) for p in unit["placements"]]


def run_unit(unit: dict) -> list[dict]:
    """Trials of one field on a chunk of placements; never raises."""
    from cdflow_drake.fields import make_field
    from cdflow_drake.oracle import DrakeOracle

    o = unit["options"]
    rows = []
    try:
        alone = _robot_alone()
    except Exception as exc:
        return failure_rows(unit, f"error: building the robot: {type(exc).__name__}: {exc}")
    for p in unit["placements"]:
        try:
            scene = button_scene(np.asarray(p["center"]), o["button_points"])
            oracle = DrakeOracle(scene.obstacles)
            extra = {"mc_samples": o["mc_samples"]} if o.get("mc_samples") and unit["field"] == "cdflow-mc" else {}
            field = make_field(unit["field"], scene, **extra)
            warm_up(unit["field"], field, HOME_Q)
        except Exception as exc:
            rows.append(_trial_row(unit, p, failure_reason=f"error: set-up: {type(exc).__name__}: {exc}"))
            continue
        try:
            res = run_trial(
                field,
                oracle,
                alone,
                contact_tol=o["contact_tol"],
                time_limit=o["time_limit"],
                max_steps=o["max_steps"],
                step_rule=o["step"],
                max_step=o["max_step"],
                creep=o.get("creep", 0.0),
                self_margin=o.get("self_margin", 0.0),
                verify_samples=o.get("verify_samples", False),
                zero_level=field.zero_level if o.get("zero_level", "0") == "field" else 0.0,
            )
            rows.append(_trial_row(unit, p, **res))
        except Exception as exc:
            rows.append(_trial_row(unit, p, failure_reason=f"error: {type(exc).__name__}: {exc}"))
    return rows


# ----------------------------------------------------------------------------------------------- main
def _choose_fields(values: list[str] | None) -> list[str]:
    from cdflow_drake.fields import field_names

    return choose_names(values, field_names(), "field", DEFAULT_FIELDS)


def write_placements(path: Path, placements: list[dict]) -> None:
    rows = []
    for p in placements:
        c, q = p["center"], p["target_q"]
        rows.append(
            {
                "trial": p["trial"],
                "category": p["category"],
                "x": c[0],
                "y": c[1],
                "z": c[2],
                "target_body": p["target_body"],
                **{f"target_q{j + 1}": q[j] for j in range(7)},
            }
        )
    tables.write_csv(path, rows)


def describe_options(config: dict) -> str:
    """The options of a run that differ from the paper's projection, as command-line flags ('' for none)."""
    flags = []
    for key, flag in (("self_margin", "--self-margin"), ("creep", "--creep"), ("mc_samples", "--mc-samples")):
        if config.get(key):
            flags.append(f"{flag} {config[key]:g}")
    if config.get("verify_samples"):
        flags.append("--verify-samples")
    if config.get("step", "newton") != "newton":
        flags.append(f"--step {config['step']}")
    if config.get("zero_level", "0") != "0":
        flags.append(f"--zero-level {config['zero_level']}")
    return " ".join(flags)


def report(rows: list[dict], out: Path, quiet: bool = False, config: dict | None = None) -> None:
    text, t1, ctext, cat = tables.table1(rows, describe_options(config or {}))
    tables.write_csv(out / "table1.csv", t1)
    tables.write_csv(out / "table1_by_category.csv", cat)
    if not quiet:
        print(text)
        print()
        print(ctext)
        print(f"\nCSV: {out / 'table1.csv'}, {out / 'table1_by_category.csv'}")
    png = plots.save_table1_plot(t1, cat, rows, out / "table1.png")
    if not quiet:
        print(plot_message(png, len(rows)))


def make_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.button", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--fields", "--field", nargs="+", default=None, help=f"default: {' '.join(DEFAULT_FIELDS)}")
    ap.add_argument("--trials", type=int, default=1000, help="button placements (default 1000)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the placements (default 0)")
    ap.add_argument("--time-limit", type=float, default=3.0, help="per trial, s (default 3, the paper's)")
    ap.add_argument("--max-steps", type=int, default=100, help="per trial (default 100)")
    ap.add_argument(
        "--contact-tol", type=float, default=0.005, help="contact: Drake distance <= this, m (default 0.005)"
    )
    ap.add_argument("--step", default="newton", help=f"{' | '.join(STEP_RULES)} (default newton; search: the "
                    "multiple of the Newton step whose field value is nearest the zero level)")
    ap.add_argument("--max-step", type=float, default=1.5, help="cap on ||dq|| per step, rad (default 1.5)")
    ap.add_argument(
        "--creep",
        type=float,
        default=0.0,
        help="guarded approach: once the projection step is shorter than this (rad), step this far along -grad "
        "until Drake reports contact (default 0: off, the paper's projection)",
    )
    ap.add_argument(
        "--self-margin",
        type=float,
        default=0.0,
        help="keep the robot this far (m) from itself at every step, by a Drake-linearised correction of the step "
        "(default 0: off, the paper's projection)",
    )
    ap.add_argument(
        "--verify-samples",
        action="store_true",
        help="sample-and-verify: Drake checks the flow samples of a Monte-Carlo field (cdflow-mc) at every step and "
        "goes to the nearest one touching the button (default off: the paper's projection)",
    )
    ap.add_argument(
        "--mc-samples",
        type=int,
        default=None,
        help="flow samples per query of cdflow-mc (default: the field's, 32); more samples, fewer steps with "
        "--verify-samples",
    )
    ap.add_argument(
        "--zero-level",
        default="field",
        choices=ZERO_LEVELS,
        help="field: project onto the field's calibrated zero level (SceneField.zero_level, from its model card); "
        "0: onto C = 0 (default field)",
    )
    ap.add_argument("--button-points", type=int, default=32, help="surface points of the button (0: the centre)")
    ap.add_argument("--chunk", type=int, default=10, help="trials per work unit (default 10)")
    add_execution_options(ap, EXECUTORS)
    add_output_options(ap, "results/button", "trials.jsonl")
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_cli(make_parser(), argv, _main)


def _main(args, argv) -> int:
    t_run = time.perf_counter()
    use_weights(args.weights)
    fields = _choose_fields(args.fields)
    if args.step not in STEP_RULES:
        raise UsageError(f"unknown step rule {args.step!r}; valid: {', '.join(STEP_RULES)}")
    if args.executor not in EXECUTORS:
        raise UsageError(f"unknown executor {args.executor!r}; valid executors: {', '.join(EXECUTORS)}")
    if args.executor == "ray":
        import_ray()  # a missing ray is a usage error before anything is written
    for name, v in (("--trials", args.trials), ("--max-steps", args.max_steps), ("--chunk", args.chunk - 1)):
        if v < 0:
            raise UsageError(f"{name} must be >= {1 if name == '--chunk' else 0}")
    if args.mc_samples is not None and args.mc_samples < 1:
        raise UsageError("--mc-samples must be >= 1")
    if args.time_limit <= 0 or args.contact_tol < 0 or args.max_step <= 0 or args.creep < 0 or args.self_margin < 0:
        raise UsageError("--time-limit and --max-step must be > 0, --contact-tol, --creep and --self-margin >= 0")
    if args.self_margin >= SELF_ACTIVATION:
        raise UsageError(f"--self-margin must be below {SELF_ACTIVATION:g} m (the pairs the correction sees); got {args.self_margin:g}")
    out: Path = args.out
    results = out / "trials.jsonl"
    log = ResultLog(results, ("field", "trial"), TRIAL_KEYS)
    if args.report:
        if not results.exists():
            raise UsageError(f"no results at {results}")
        log.load()
        rows = [r for r in log.rows.values() if r["field"] in fields and r["trial"] < args.trials]
        report(rows, out, args.quiet, load_config(out))
        return 0
    options = {
        "contact_tol": args.contact_tol,
        "time_limit": args.time_limit,
        "max_steps": args.max_steps,
        "step": args.step,
        "max_step": args.max_step,
        "creep": args.creep,
        "self_margin": args.self_margin,
        "button_points": args.button_points,
        "verify_samples": args.verify_samples,
        "mc_samples": args.mc_samples,
        "zero_level": args.zero_level,
    }
    config = {"seed": args.seed, "proportions": list(PROPORTIONS), "trials": args.trials, **options}
    if results.exists() and not args.resume:
        if not args.overwrite:
            raise UsageError(f"{results} exists: pass --resume to continue that run or --overwrite to start over")
        results.unlink()
    if args.resume and results.exists():
        diffs = check_config(
            out,
            config,
            ("seed", "trials", "proportions", *options),
            {"verify_samples": False, "mc_samples": None, "zero_level": "0"},
        )
        if diffs:
            raise UsageError(f"--resume with settings that differ from the run in {out}: " + "; ".join(diffs))
    done = log.load()
    if any((f, t) not in done for f in fields for t in range(args.trials)):
        from cdflow_drake.fields import make_field

        for f in fields:
            try:
                make_field(f, button_scene(np.array([0.5, 0.0, 0.4]), args.button_points))
            except Exception as exc:
                raise UsageError(f"field {f!r} is not available: {type(exc).__name__}: {exc}") from None
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    placements = generate_placements(args.trials, args.seed)
    t_place = time.perf_counter() - t0
    write_placements(out / "placements.csv", placements)
    chunk = max(1, args.chunk)
    units = []
    for f in fields:
        todo = [p for p in placements if (f, p["trial"]) not in done]
        for k in range(0, len(todo), chunk):
            units.append(
                {
                    "field": f,
                    "placements": [
                        {"trial": p["trial"], "category": p["category"], "center": [float(x) for x in p["center"]]}
                        for p in todo[k : k + chunk]
                    ],
                    "options": options,
                }
            )
    n_lines = sum(len(u["placements"]) for u in units)
    meta = run_metadata(["benchmarks.button", *(sys.argv[1:] if argv is None else argv)])
    meta.update(
        {
            "benchmark": "button",
            "fields": fields,
            "executor": args.executor,
            "workers": args.workers,
            "placement_time_s": round(t_place, 3),
            "lines_before": len(done),
            "lines_to_run": n_lines,
        }
    )
    update_run_json(out, meta, config)
    print(
        f"{args.trials} placements ({t_place:.1f} s) x ({', '.join(fields)}): {len(done)} trials done, "
        f"{n_lines} to run -> {results}",
        file=sys.stderr,
    )
    status = run_and_log(units, "benchmarks.button", log, n_lines, args, failure_rows, "button", "trials")
    rows = [r for r in log.rows.values() if r["field"] in fields and r["trial"] < args.trials]
    meta["end_time"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    meta["wall_s"] = round(time.perf_counter() - t_run, 3)
    meta["status"] = status
    meta["summary"] = {"trials": len(rows), "successes": sum(bool(r["success"]) for r in rows)}
    history = []
    try:
        import json

        history = json.loads((out / "run.json").read_text()).get("history", [])
    except (OSError, ValueError):
        pass
    write_json_atomic(out / "run.json", {**meta, "config": config, "history": history})
    report(rows, out, args.quiet, config)
    return 0 if status == "complete" else 130


if __name__ == "__main__":
    raise SystemExit(main())
