"""Button placements: seeded, every one touchable by construction.

A button is a sphere of radius ``BUTTON_RADIUS`` (0.01 m). A self-collision-free target configuration ``q*`` is
drawn, then a point ``N`` on a chosen part of the robot's Drake collision geometry at ``q*`` (the witness of a
Drake point query) and its outward normal ``n`` give the centre ``c = N + r n`` (the sphere touches the robot at
``q*``, and no other robot geometry overlaps it there). Categories (``CATEGORIES``, in ``PROPORTIONS``):

- ``regular`` (60 %): contact on the hand or fingers (``EE_BODIES``), the centre in front of the robot
  (x in [0.2, 0.85] m, |y| <= 0.6 m, z in [0.05, 1.1] m), less than ``SINGULAR_REACH`` (0.88 m) from the shoulder.
- ``close`` (20 %), the paper's close-proximity/occlusion cases: contact on the upper arm, elbow or forearm
  (``ARM_BODIES``, panda_link2..panda_link5), the centre near the base/torso: x >= 0, horizontal distance to the
  base axis <= ``CLOSE_RHO`` m, z in [0.03, ``CLOSE_Z``] m. The hand does not easily get there; whole-body contact
  is the natural solution.
- ``singular`` (20 %), near-singularity cases: ``q*`` with the elbow almost straight (joint 4 in
  [-0.5, -0.0698] rad) and the wrist extended (joint 6 in [1.9, 3.4] rad), contact on the hand or fingers, the
  centre at least ``SINGULAR_REACH`` from the shoulder ``SHOULDER`` (the fingertips reach about 1.0 m): the arm
  must be (almost) fully extended.

Every centre is more than 2 cm from the robot at the start configuration ``HOME_Q``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

BUTTON_RADIUS = 0.01
"""m: the button sphere's radius."""
HOME_Q = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])
"""The Panda's ready pose: the start of every trial."""
SHOULDER = np.array([0.0, 0.0, 0.333])
"""m: the shoulder (joint 2's axis), where the reach is measured from."""
CATEGORIES = ("regular", "close", "singular")
PROPORTIONS = (0.6, 0.2, 0.2)
"""The share of each of ``CATEGORIES``."""
EE_BODIES = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
ARM_BODIES = ("panda_link2", "panda_link3", "panda_link4", "panda_link5")
SINGULAR_REACH = 0.88
"""m from ``SHOULDER``: regular centres are nearer, singular ones at least this far."""
CLOSE_RHO, CLOSE_Z = 0.25, 0.5
"""m: close centres lie within this horizontal distance of the base axis and below this height."""


def in_region(c: np.ndarray, category: str) -> bool:
    """Whether the centre ``c`` (3,) (m, world) lies in ``category``'s region (see the module doc)."""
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
    """A target configuration (7,) within ``limits``; ``singular``: elbow almost straight, wrist extended."""
    q = rng.uniform(limits.lower, limits.upper)
    if category == "singular":
        q[3] = rng.uniform(-0.5, limits.upper[3])
        q[5] = rng.uniform(1.9, 3.4)
        q[1] = rng.uniform(-0.3, 1.6)
    return q


class Witness:
    """Drake point queries on the robot alone: nearest point of a set of bodies, its normal, the distance."""

    def __init__(self, oracle) -> None:
        """``oracle``: a ``DrakeOracle`` (its obstacles are ignored: only robot geometries are queried)."""
        self.o = oracle
        self.system = oracle.system
        inspector = self.system.scene_graph.model_inspector()
        plant = self.system.plant
        self.body_of = {
            g: plant.GetBodyFromFrameId(inspector.GetFrameId(g)).name() for g in self.system.robot_geometries
        }

    def hand_tip(self, q: np.ndarray) -> np.ndarray:
        """World position (3,) of the point between the fingertips (hand frame z = 0.1034 + 0.05 m) at ``q`` (7,)."""
        return self.o.body_pose(q, "panda_hand").multiply(np.array([0.0, 0.0, 0.1534]))

    def nearest(self, q: np.ndarray, p: np.ndarray, bodies: tuple[str, ...] | None):
        """(distance m, witness point (3,), unit normal (3,), body) of the robot geometry nearest ``p`` (3,) at
        ``q`` (7,), among ``bodies`` (None: all); None if there is none."""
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


def generate_placements(
    n: int, seed: int = 0, proportions: Sequence[float] = PROPORTIONS, max_tries: int = 200_000
) -> list[dict]:
    """``n`` button placements (see the module doc), deterministic for a seed.

    Returns dicts: trial (0-based), category, center (3,) m, target_q (7,) rad (a configuration touching the
    button), target_body (the link touching it there). Categories are interleaved (a seeded permutation), so the
    first trials sample all of them.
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
    w = Witness(alone)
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
            if not in_region(c, category):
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
    """(n, 3) evenly spread points on the sphere of ``radius`` m about ``center`` (3,) (n = 0: the centre, (1, 3))."""
    if n <= 0:
        return np.asarray(center, dtype=np.float64).reshape(1, 3)
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (1 + 5**0.5) * k
    rr = np.sqrt(1 - z * z)
    return np.asarray(center) + radius * np.stack([rr * np.cos(phi), rr * np.sin(phi), z], axis=1)


def button_scene(center: np.ndarray, n_points: int = 32):
    """The ``Scene`` of one button at ``center`` (3,) m: the sphere as its obstacle and ``n_points`` points on its
    surface (a Fibonacci lattice; 0: the centre alone)."""
    from cdflow_drake.fields import Scene
    from motionbenchmaker_data import Pose, Sphere

    c = np.asarray(center, dtype=np.float64)
    sphere = Sphere("button", Pose(c, np.array([0.0, 0.0, 0.0, 1.0])), BUTTON_RADIUS)
    return Scene(obstacles=(sphere,), points=fibonacci_sphere(c, BUTTON_RADIUS, n_points))
