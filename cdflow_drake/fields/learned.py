"""Learned configuration-space fields (``cdf``, ``cdflow``, ``cdflow-mc``) over a scene point cloud.

C(q) = min_{p in P} c±(q, p). Points that cannot be the minimum are culled first: for each configuration
only the ``k_nearest`` points closest to the robot's link bounding spheres are evaluated by the network
(the network's value grows with the task-space distance, so a far point is never the minimum in practice;
``k_nearest=None`` evaluates every point). Points on or inside the fixed base (panda_link0, plus 1 cm)
are dropped: the field is undefined there (every q collides).
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from ..models.numpy_head import NumpyDistanceHead
from .base import FieldResult, Scene, SceneField, check_points
from .culling import SphereCuller

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
WEIGHTS_ENV = {"cdf": "CDFLOW_DRAKE_CDF_WEIGHTS", "cdflow": "CDFLOW_DRAKE_CDFLOW_WEIGHTS"}
"""Environment variables naming other weights files than the shipped ones (e.g. a training run's output)."""
BASE_MARGIN = 0.01  # m
PAIRS_PER_CHUNK = 32768  # (configuration, point) pairs per network call on the torch path


def _torch_panda(dtype: torch.dtype):
    from ..torch_robot import default_panda

    return default_panda(dtype)  # the one shared instance (also the weights' geometry hash)


def weights_path(field: str) -> Path:
    """Path of the weights of ``cdf`` or ``cdflow``: ``$CDFLOW_DRAKE_<NET>_WEIGHTS`` if set, else the shipped ones."""
    return Path(os.environ.get(WEIGHTS_ENV[field]) or WEIGHTS_DIR / f"{field}.pt")


def load_network(field: str, path: str | None = None):
    """The trained network of ``cdf`` / ``cdflow`` (``weights_path(field)`` unless ``path``), in eval mode."""
    p = Path(path) if path else weights_path(field)
    if not p.is_file():
        raise FileNotFoundError(
            f"no weights for field {field!r} at {p}; train them with "
            f"`python -m cdflow_drake.train --field {field} --preset default` (or pass weights=PATH)"
        )
    return _load_network(field, str(p.resolve()))


def forget_loaded_networks() -> None:
    """Drop the networks loaded so far (after a weights file changed on disk; the next load reads it again)."""
    _load_network.cache_clear()


NETWORK_CLASSES = {"cdf": ("CDFNet", "LinkCDFNet"), "cdflow": ("CDFlowNet", "LinkCDFlowNet")}
"""Network classes a weights file of each field may hold (whole-robot and per-link-group)."""


def weights_kind(path: str | os.PathLike) -> str:
    """The field a weights file serves, ``cdf`` or ``cdflow``, read from the network class it holds."""
    from ..weights import read_weights

    cls = read_weights(path).get("class")
    net = next((n for n, classes in NETWORK_CLASSES.items() if cls in classes), None)
    if net is None:
        raise ValueError(f"{path} holds a {cls!r} network, not a cdf or cdflow one")
    return net


@lru_cache(maxsize=8)
def _load_network(field: str, path: str):
    from .. import models
    from ..models import link_net
    from ..weights import check_compatible, read_weights

    blob = read_weights(path)
    name = blob.get("class") if isinstance(blob, dict) else None
    if name not in NETWORK_CLASSES[field]:
        raise ValueError(f"{path} holds a {name!r} network; field {field!r} needs one of {NETWORK_CLASSES[field]}")
    cls = getattr(models, name, None) or getattr(link_net, name)
    net, extra = cls.load_with_extra(Path(path))
    check_compatible(extra, Path(path))
    net.zero_level = float(extra.get("zero_level") or 0.0)  # rad; see SceneField.zero_level
    offsets = extra.get("group_offsets")
    net.group_offsets = np.zeros(0) if offsets is None else np.asarray(offsets, dtype=np.float64)
    if offsets is not None and getattr(net, "per_link", False):  # calibrated per-group offsets (evaluate --calibrate --offsets): c_k - offset_k
        with torch.no_grad():
            last = net.layers[-1].bias
            last -= torch.as_tensor(net.group_offsets, dtype=last.dtype).reshape(-1, 1, 1)
    return net.eval()


load_network.cache_clear = _load_network.cache_clear  # type: ignore[attr-defined]  (tests reload weights)


def drop_base_points(points: np.ndarray, margin: float = BASE_MARGIN) -> np.ndarray:
    """``points`` without those within ``margin`` m of (or inside) panda_link0.

    Only the points inside link0's bounding sphere grown by ``margin`` get the exact mesh distance; the others
    are farther than ``margin`` from it by the sphere bound.
    """
    if len(points) == 0:
        return points
    tp = _torch_panda(torch.float64)
    link0 = [i for i, n in enumerate(tp.link_names) if n == "panda_link0"]
    with torch.no_grad():
        centres, radii = tp.bounding_spheres(torch.zeros(1, 7, dtype=torch.float64))
        c, r = centres[0, link0].numpy(), radii[link0].numpy()
        near = np.any(np.linalg.norm(points[:, None, :] - c[None], axis=-1) <= r[None] + margin, axis=1)
        keep = ~near
        if near.any():
            d = tp.link_distances(torch.zeros(1, 7, dtype=torch.float64), torch.as_tensor(points[near]), links=link0)
            keep[near] = d[0, :, :].min(dim=-1).values.numpy() > margin
    return points[keep]


_BLAS = None


@contextmanager
def blas_threads(n: int):
    """Limit numpy's BLAS to ``n`` threads inside the block (threadpoolctl; a few microseconds)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController().select(user_api="blas").lib_controllers
    prev = [lc.get_num_threads() for lc in _BLAS]
    try:
        for lc in _BLAS:
            lc.set_num_threads(n)
        yield
    finally:
        for lc, p in zip(_BLAS, prev, strict=True):
            lc.set_num_threads(p)


class LearnedField(SceneField):
    """A trained network as a scene field.

    Args:
        scene: needs ``points`` (M, 3).
        net: a ``DistanceNet`` (``CDFNet`` or ``CDFlowNet``).
        name: the field name reported.
        mc_samples: if set (``cdflow-mc``), the gradient and value are the flow's Monte-Carlo expectations
            with this many samples at the minimising point.
        k_nearest: points per configuration evaluated after culling (None: all).
        threads: torch intra-op (and numpy BLAS) threads used during evaluation.
        numpy_batch: batches of at most this many configurations (head gradient only) run on a numpy copy of
            the network (``NumpyDistanceHead``: no torch dispatch overhead, ~3-6x faster for one configuration);
            0: always torch. The copy is taken at construction: build a new field after changing the weights.
        seed: seed of the Monte-Carlo samples.
        k_link: points per configuration and link group for the per-link values (each group culled to the
            points nearest its own links' bounding spheres).
        cull: per-link networks' values on the numpy path: ``groups`` (default) = each group over its own
            ``k_link`` nearest points (the per-link values' own candidates, so ``C`` = their minimum);
            ``union`` = every group over the ``k_nearest`` points nearest to any link.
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
        numpy_batch: int = 4,
        k_link: int = 16,
        cull: str = "groups",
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
        self._points_np = np.asarray(pts, dtype=np.float64)
        self.has_per_link = bool(getattr(net, "per_link", False))
        self.zero_level = float(getattr(net, "zero_level", 0.0))
        self.numpy_batch = int(numpy_batch) if mc_samples is None and not self.has_per_link else 0
        self.k_link = k_link
        if cull not in CULL_MODES:
            raise ValueError(f"unknown cull mode {cull!r}; valid: {', '.join(CULL_MODES)}")
        self.cull = cull
        self._groups = None
        self._np_head = NumpyDistanceHead(net) if self.numpy_batch > 0 else None
        self._np_link = None
        if self.has_per_link and mc_samples is None and numpy_batch > 0:
            from ..models.numpy_link_head import NumpyLinkHead

            # the numpy copy is vectorised over configurations: it serves every batch up to this size
            self._np_link, self.numpy_batch = NumpyLinkHead(net), max(int(numpy_batch), 1024)

    def _candidates(self, q: np.ndarray) -> torch.Tensor:
        """(B, K) indices of the points nearest to the robot's bounding spheres."""
        M = len(self.points)
        if self.k_nearest is None or self.k_nearest >= M:
            return torch.arange(M).expand(len(q), M)
        return torch.from_numpy(self._culler.nearest(q, self.k_nearest))

    def _group_candidates(self, q: np.ndarray) -> np.ndarray:
        """(G, B, k_link) indices: each link group's points nearest its own bounding spheres (one fused pass)."""
        if self._groups is None:
            from ..sampling.core import link_groups

            self._groups = link_groups(_torch_panda(torch.float64))[1:]
        return self._culler.nearest_groups(q, self._groups, min(self.k_link, len(self._points_np)))

    def _evaluate(self, q: np.ndarray, per_point: bool) -> FieldResult:
        head = self._np_link if self._np_link is not None else self._np_head
        if self.has_per_link and self.cull == "groups" and not per_point and not self.mc_samples:
            if self._np_link is not None and len(q) <= self.numpy_batch:
                if self._np_link.compiled:  # one kernel call on the culled indices: no gather, no BLAS
                    vals, grads, j = self._np_link.group_values_and_grads(
                        q, self._points_np, self._group_candidates(q), all_groups=False)
                    rows = np.arange(len(q))
                    return FieldResult(vals[rows, j], grads[rows, j])
                with blas_threads(self.threads):
                    d, g = self._np_link.min_over_groups_and_grad(q, self._points_np[self._group_candidates(q)])
                return FieldResult(d, g)
            r = self._evaluate_links(q)  # the torch path: the same candidates, the same minimum
            return FieldResult(r.value, r.grad)
        if head is not None and not per_point and len(q) <= self.numpy_batch:
            with blas_threads(self.threads):
                idx = self._culler.nearest(q, self.k_nearest) if self.k_nearest else None
                P = self._points_np
                cand = P[idx] if idx is not None else np.broadcast_to(P, (len(q), *P.shape))
                d, g, _ = head.min_distance_and_grad(q, cand)
            return FieldResult(d, g)
        prev = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            qt = torch.as_tensor(q, dtype=self.dtype)
            idx = self._candidates(q)  # (B, K)
            cand = self.points[idx]  # (B, K, 3)
            rows = torch.arange(len(qt))
            samples = None
            if self.mc_samples:
                with torch.no_grad():
                    d_all = self.net.distance(qt[:, None, :].expand(-1, cand.shape[1], -1), cand)
                best = cand[rows, d_all.argmin(dim=1)]  # (B, 3)
                d, g, qs = self.net.mc_distance_and_grad(
                    qt, best, n_samples=self.mc_samples, generator=self._gen, return_samples=True
                )
                samples = qs.double().numpy()
            else:  # values of all candidates in one pass, the gradient of the minimising one only
                step = max(1, PAIRS_PER_CHUNK // cand.shape[1])  # bounded memory (per-link nets use autograd)
                parts = [self.net.min_distance_and_grad(qt[i : i + step], cand[i : i + step])
                         for i in range(0, len(qt), step)]
                d, g = torch.cat([x[0] for x in parts]), torch.cat([x[1] for x in parts])
            pp = None
            if per_point:
                with torch.no_grad():
                    P = self.points
                    pp = self.net.distance(qt[:, None, :].expand(-1, len(P), -1), P[None].expand(len(qt), -1, -1))
                    pp = pp.double().numpy()
            return FieldResult(d.detach().double().numpy(), g.detach().double().numpy(), pp, samples=samples)
        finally:
            torch.set_num_threads(prev)


    def _evaluate_links(self, q: np.ndarray) -> FieldResult:
        idx = self._group_candidates(q)  # (G, B, k)
        head = self._np_link
        if head is not None and len(q) <= self.numpy_batch:
            if head.compiled:  # one numba call, no BLAS
                vals, grads, j = head.group_values_and_grads(q, self._points_np, idx)
                rows = np.arange(len(q))
                return FieldResult(vals[rows, j], grads[rows, j], links=vals, link_grads=grads)
            with blas_threads(self.threads):
                vals, grads = head.group_min_and_grad(q, self._points_np[idx])
        else:
            prev = torch.get_num_threads()
            torch.set_num_threads(self.threads)
            try:
                qt = torch.as_tensor(q, dtype=self.dtype)
                step = max(1, PAIRS_PER_CHUNK // idx.shape[2])
                parts = [self.net.group_min_and_grad(qt[i : i + step], self.points[torch.from_numpy(idx[:, i : i + step])])
                         for i in range(0, len(q), step)]
                vals = torch.cat([x[0] for x in parts]).double().numpy()
                grads = torch.cat([x[1] for x in parts]).double().numpy()
            finally:
                torch.set_num_threads(prev)
        j = vals.argmin(axis=1)
        rows = np.arange(len(q))
        return FieldResult(vals[rows, j], grads[rows, j], links=vals, link_grads=grads)


CULL_MODES = ("groups", "union")
"""``LearnedField(cull=...)``: the candidate points of a per-link network's values."""


def make_learned_field(name: str, scene: Scene, weights: str | None = None, **kwargs) -> LearnedField:
    """``cdf``, ``cdflow`` (head gradient) or ``cdflow-mc`` (Monte-Carlo gradient) bound to ``scene``."""
    base = "cdf" if name == "cdf" else "cdflow"
    if name == "cdflow-mc":
        kwargs.setdefault("mc_samples", 32)
    return LearnedField(scene, load_network(base, weights), name, **kwargs)
