"""Learned configuration-space fields (``cdf``, ``cdflow``, ``cdflow-mc``) over a scene point cloud.

C(q) = min_{p in P} c±(q, p). Points that cannot be the minimum are culled first: for each configuration
only the ``k_nearest`` points closest to the robot's link bounding spheres are evaluated by the network
(the network's value grows with the task-space distance, so a far point is never the minimum in practice;
``k_nearest=None`` evaluates every point). Points on or inside the fixed base (panda_link0, plus 1 cm)
are dropped: the field is undefined there (every q collides).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from .base import FieldResult, Scene, SceneField, check_points

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
BASE_MARGIN = 0.01  # m


@lru_cache(maxsize=2)
def _torch_panda(dtype: torch.dtype):
    from ..torch_robot import TorchPanda

    return TorchPanda(dtype=dtype)


def weights_path(field: str) -> Path:
    """Path of the shipped weights of ``cdf`` or ``cdflow``."""
    return WEIGHTS_DIR / f"{field}.pt"


@lru_cache(maxsize=4)
def load_network(field: str, path: str | None = None):
    """The trained network of ``cdf`` / ``cdflow`` (shipped weights unless ``path``), in eval mode."""
    from ..models import CDFlowNet, CDFNet
    from ..weights import check_compatible

    cls = {"cdf": CDFNet, "cdflow": CDFlowNet}[field]
    p = Path(path) if path else weights_path(field)
    if not p.is_file():
        raise FileNotFoundError(
            f"no weights for field {field!r} at {p}; train them with "
            f"`python -m cdflow_drake.train --field {field} --preset default` (or pass weights=PATH)"
        )
    net, extra = cls.load_with_extra(p)
    check_compatible(extra, p)
    return net.eval()


def drop_base_points(points: np.ndarray, margin: float = BASE_MARGIN) -> np.ndarray:
    """``points`` without those within ``margin`` m of (or inside) panda_link0."""
    if len(points) == 0:
        return points
    tp = _torch_panda(torch.float64)
    link0 = [i for i, n in enumerate(tp.link_names) if n == "panda_link0"]
    with torch.no_grad():
        d = tp.link_distances(torch.zeros(1, 7, dtype=torch.float64), torch.as_tensor(points), links=link0)
    return points[d[0, :, 0].numpy() > margin]


class SphereCuller:
    """World centres of the robot's link bounding spheres, by a numpy forward kinematics vectorised over B.

    Uses TorchPanda's kinematic tables (read from the Drake plant); ~10x cheaper than the torch FK for the
    small batches a planner sends, which matters in a sub-millisecond query.
    """

    def __init__(self, robot, points: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        self.points = points
        self._p2 = (points * points).sum(1)
        self.tree = cKDTree(points)
        self.steps = robot._steps
        self.link_slot = np.asarray(robot._link_slot)
        self.centers = np.asarray(robot._centers, dtype=np.float64)
        self.radii = np.asarray(robot._radii, dtype=np.float64)

    def sphere_centres(self, q: np.ndarray) -> np.ndarray:
        """(B, L, 3) world centres for ``q`` (B, 7)."""
        B = len(q)
        X = [np.broadcast_to(np.eye(4), (B, 4, 4))]
        for _slot, pslot, X_PF, X_MC, axis, qi, X_FM in self.steps:
            X_WF = X[pslot] @ X_PF
            if axis is None:
                X_WM = X_WF @ X_FM
            else:
                a = np.asarray(axis, dtype=np.float64)
                K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
                th = q[:, qi][:, None, None]
                T = np.zeros((B, 4, 4))
                T[:, :3, :3] = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)
                T[:, 3, 3] = 1.0
                X_WM = X_WF @ T
            X.append(X_WM @ X_MC)
        Xl = np.stack(X, axis=1)[:, self.link_slot]  # (B, L, 4, 4)
        return np.einsum("blij,lj->bli", Xl[..., :3, :3], self.centers) + Xl[..., :3, 3]

    def nearest(self, q: np.ndarray, k: int) -> np.ndarray:
        """(B, k) indices of the points nearest to the spheres (distance to the closest sphere surface).

        The k nearest points of every sphere centre (a KD-tree) form the pool; the k of the pool closest to a
        sphere surface are returned (the exact k nearest up to ties between differently sized spheres).
        """
        c = self.sphere_centres(q)  # (B, L, 3)
        B, L, _ = c.shape
        if B * L * len(self.points) <= 200_000:  # small batches: all distances by one matrix product
            cc = c.reshape(-1, 3)
            d2 = self._p2[:, None] - 2.0 * self.points @ cc.T + (cc * cc).sum(1)[None]  # (M, B L)
            d = (np.sqrt(np.maximum(d2, 0.0)).reshape(-1, B, L) - self.radii).min(axis=2).T  # (B, M)
            return np.argpartition(d, k - 1, axis=1)[:, :k]
        _, pool = self.tree.query(c.reshape(-1, 3), k=k)
        pool = np.sort(pool.reshape(B, L * k), axis=1)  # (B, L k)
        d = (np.linalg.norm(self.points[pool][:, :, None, :] - c[:, None], axis=-1) - self.radii).min(axis=2)
        d[:, 1:][pool[:, 1:] == pool[:, :-1]] = np.inf  # duplicates
        best = np.argpartition(d, k - 1, axis=1)[:, :k]
        return np.take_along_axis(pool, best, axis=1)


class LearnedField(SceneField):
    """A trained network as a scene field.

    Args:
        scene: needs ``points`` (M, 3).
        net: a ``DistanceNet`` (``CDFNet`` or ``CDFlowNet``).
        name: the field name reported.
        mc_samples: if set (``cdflow-mc``), the gradient and value are the flow's Monte-Carlo expectations
            with this many samples at the minimising point.
        k_nearest: points per configuration evaluated after culling (None: all).
        threads: torch intra-op threads used during evaluation.
        seed: seed of the Monte-Carlo samples.
    """

    def __init__(
        self,
        scene: Scene,
        net,
        name: str,
        mc_samples: int | None = None,
        k_nearest: int | None = 64,
        threads: int = 1,
        seed: int = 0,
    ) -> None:
        super().__init__(scene)
        self.name = name
        pts = drop_base_points(check_points(scene.points))
        if len(pts) == 0:
            raise ValueError(f"field {name!r} needs obstacle surface points outside the robot base (Scene.points)")
        self.net = net
        self.dtype = next(net.parameters()).dtype
        self.points = torch.as_tensor(pts, dtype=self.dtype)
        self.mc_samples = mc_samples
        self.k_nearest = k_nearest
        self.threads = threads
        self._gen = torch.Generator().manual_seed(seed)
        self._culler = SphereCuller(_torch_panda(torch.float64), pts)

    def _candidates(self, q: np.ndarray) -> torch.Tensor:
        """(B, K) indices of the points nearest to the robot's bounding spheres."""
        M = len(self.points)
        if self.k_nearest is None or self.k_nearest >= M:
            return torch.arange(M).expand(len(q), M)
        return torch.from_numpy(self._culler.nearest(q, self.k_nearest))

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        prev = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            qt = torch.as_tensor(q, dtype=self.dtype)
            idx = self._candidates(q)  # (B, K)
            cand = self.points[idx]  # (B, K, 3)
            rows = torch.arange(len(qt))
            if self.mc_samples:
                with torch.no_grad():
                    d_all = self.net.distance(qt[:, None, :].expand(-1, cand.shape[1], -1), cand)
                best = cand[rows, d_all.argmin(dim=1)]  # (B, 3)
                d, g = self.net.mc_distance_and_grad(qt, best, n_samples=self.mc_samples, generator=self._gen)
            else:  # values of all candidates in one pass, the gradient of the minimising one only
                d, g, _ = self.net.min_distance_and_grad(qt, cand)
            pp = None
            if per_point:
                with torch.no_grad():
                    P = self.points
                    pp = self.net.distance(qt[:, None, :].expand(-1, len(P), -1), P[None].expand(len(qt), -1, -1))
                    pp = pp.double().numpy()
            return FieldResult(d.detach().double().numpy(), g.detach().double().numpy(), pp)
        finally:
            torch.set_num_threads(prev)


def make_learned_field(name: str, scene: Scene, weights: str | None = None, **kwargs) -> LearnedField:
    """``cdf``, ``cdflow`` (head gradient) or ``cdflow-mc`` (Monte-Carlo gradient) bound to ``scene``."""
    base = "cdf" if name == "cdf" else "cdflow"
    if name == "cdflow-mc":
        kwargs.setdefault("mc_samples", 32)
    return LearnedField(scene, load_network(base, weights), name, **kwargs)
