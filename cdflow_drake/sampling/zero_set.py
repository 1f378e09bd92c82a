"""Per-link training pairs from the zero-level set itself: forward kinematics, local projection, bounds.

For a configuration ``q0`` and a point ``y`` on the collision surface of link group ``k`` (``link_groups``:
the links moved by exactly ``q_1..q_k``), ``p = X_k(q0) y`` touches group ``k`` at ``q0``, so ``q0`` is an
exact member of ``Z_k(p) = {q' : s_k(q', p) = 0}``. Queries ``q`` are drawn around ``q0`` (across and along
the configuration-space normal ``grad_q s_k``, and in Gaussian balls) and labelled by the per-group field

    c_k(q, p) = sign(s_k(q, p)) min_{q' in Z_k(p)} ||q - q'||      (rad; depends on q_1..q_k and p only)

computed by local projection onto ``s_k = 0`` (Gauss-Newton toward the closest point of the linearised
surface, started from the first-order estimate ``q - s g / |g|^2``) and capped by ``||q - q0||`` (``q0`` is
on ``Z_k(p)``). The scene field of the whole robot is ``C = min_k c_k``, exact outside the robot.

Every label is an interval ``[lo, hi]`` of the signed value: exact (``lo = hi``) where the projection
converged (``|s_k(q')| <= tol`` and ``q - q'`` parallel to ``grad s_k(q')``), otherwise bounded:
``|c_k| >= |s_k(q, p)| / L_k`` (``L_k`` bounds how fast a point of group ``k`` moves per radian, m/rad,
measured from the geometry) and ``|c_k| <= ||q - q0||``. ``far`` pairs (uniform ``q``, uniform ``p`` in the
workspace) carry these bounds only, so a group's value is pushed up where that group cannot be.

Joint 1 is treated as unlimited (the field's convention, see ``sampling.core``) and so are the other joints
for ``q'`` (the limit-respecting distance can only be larger: the labels are conservative). Points within
``BASE_MARGIN`` of panda_link0 are dropped. Pairs are stored with ``p = (r, 0, z)`` and ``q_1`` relative to
the point's azimuth (the joint-1 symmetry).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..limits import MBM
from .core import link_groups

N_GROUPS = 7
KINDS = ("across", "along", "ball", "far")


@dataclass(frozen=True)
class ZeroSetConfig:
    """Mix and ranges of the pairs (m, rad). Fractions of ``kind`` are ``across, along, ball, far``."""

    mix: tuple[float, float, float, float] = (0.35, 0.2, 0.25, 0.2)
    across: tuple[float, float] = (-0.2, 0.6)  # signed offset along the C-space normal, rad
    along_sigma: float = 0.25  # tangential Gaussian (rad per joint) of the ``along`` queries
    across_sigma: float = 0.03  # tangential jitter of the ``across`` queries
    ball_sigmas: tuple[float, ...] = (0.05, 0.15, 0.4)
    workspace_r: tuple[float, float] = (0.0, 1.2)
    workspace_z: tuple[float, float] = (-0.4, 1.5)
    truncate: float = 1.0  # labels are clipped to [-truncate, truncate] rad
    iters: int = 25
    max_step: float = 0.25
    tol_s: float = 2e-4  # m: converged projection
    tol_kkt: float = 2e-3  # rad: tangential residual of q - q' at convergence
    base_margin: float = 0.01
    geometry: str = "hull"  # Drake's robot collision geometry
    link_uniform: float = 0.5  # share of contacts whose link is drawn uniformly in its group (the rest by area)
    bank: str = ""  # configurations where planners go (``load_bank``): contacts are drawn there, not uniformly
    bank_sigma: float = 0.05  # rad: Gaussian jitter of a bank configuration
    bank_closest: float = 0.5  # share of bank contacts on the group Drake found closest there (the rest: uniform)


BANK_MIX = (0.4, 0.25, 0.35, 0.0)
"""``mix`` of a pool drawn from a bank: near-contact pairs only (``far`` pairs are uniform in q, not the bank's)."""

_BANKS: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def load_bank(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Configurations ``q`` (N, 7) rad and the closest link group (N,) in 1..7, 0 where unknown, of a bank.

    ``path`` is an ``.npz`` file or a folder of them (``cdflow_drake.visited``'s ``configurations/``, or a folder
    holding it) with arrays ``q`` and optionally ``group`` (0-based, as ``visited.GROUP_NAMES``; -1: none).
    """
    key = str(path)
    if key not in _BANKS:
        path = Path(path)
        files = (sorted(path.glob("*.npz")) or sorted(path.glob("configurations/*.npz"))) if path.is_dir() else [path]
        if not files or not all(f.is_file() for f in files):
            raise FileNotFoundError(f"no configuration bank at {path}: give an .npz with an array 'q' (N, 7), or a "
                                    "folder of them such as `python -m cdflow_drake.visited --out DIR`'s")
        qs, gs = [], []
        for f in files:
            d = np.load(f)
            q = np.asarray(d["q"], dtype=np.float64).reshape(-1, 7)
            qs.append(q)
            gs.append(np.asarray(d["group"], dtype=np.int64) + 1 if "group" in d else np.zeros(len(q), np.int64))
        q, g = np.concatenate(qs), np.concatenate(gs)
        if not len(q) or not np.isfinite(q).all():
            raise ValueError(f"the configuration bank at {path} is empty or holds non-finite values")
        _BANKS[key] = (q, np.clip(g, 0, N_GROUPS))
    return _BANKS[key]


def _area_sampler(robot, geometry: str):
    """Per link: (triangles (F, 3, 3), cumulative area (F,), total area)."""
    geos = robot.hulls if geometry == "hull" else robot.meshes
    out = []
    for g in geos:
        tv = g.vertices[g.faces]
        a = 0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1)
        out.append((tv, np.cumsum(a), float(a.sum())))
    return out


def group_lipschitz(robot, n: int = 2000, seed: int = 0) -> np.ndarray:
    """(7,) bound ``L_k`` (m/rad, +10 %) on ``||d x / d q||`` for surface points ``x`` of each link group.

    ``||J||_2 <= ||J||_F = sqrt(sum_j r_j^2)`` with ``r_j`` the distance of the point from joint ``j``'s axis;
    the maximum over sampled configurations and every hull vertex (the farthest points of a convex link).
    """
    cached = getattr(robot, "_group_lipschitz", None)
    if cached is not None:
        return cached
    rng = np.random.default_rng(seed)
    q = torch.as_tensor(MBM.sample(n, rng), dtype=robot.dtype)
    with torch.no_grad():
        X = robot.fk(q)
        o, a = robot.joint_axes(q)
        out = np.zeros(N_GROUPS)
        for k, links in enumerate(link_groups(robot)[1:], start=1):
            best = 0.0
            for li in links:
                V = torch.as_tensor(robot.hulls[li].vertices, dtype=robot.dtype)
                W = torch.einsum("bij,vj->bvi", X[:, li, :3, :3], V) + X[:, li, None, :3, 3]  # (B, V, 3)
                lever = W[:, :, None, :] - o[:, None, :k, :]  # (B, V, k, 3)
                r = torch.cross(a[:, None, :k, :].expand_as(lever), lever, dim=-1).norm(dim=-1)
                best = max(best, float(r.square().sum(-1).sqrt().max()))
            out[k - 1] = 1.1 * best
    robot._group_lipschitz = out
    return out


def _group_eval(robot, q, p, group, geometry):
    """s_k, ds_k/dq (masked to q_1..q_k) per row, each row with its own group (1..7)."""
    glinks = link_groups(robot)
    s = torch.empty(len(q), dtype=q.dtype)
    g = torch.empty(len(q), 7, dtype=q.dtype)
    for k in torch.unique(group).tolist():
        rows = torch.nonzero(group == k).squeeze(1)
        s[rows], g[rows], _, _ = robot.distance_and_grad(q[rows], p[rows], glinks[k], geometry=geometry)
    return s, g


def project(robot, q, p, group, cfg: ZeroSetConfig = ZeroSetConfig(), x0=None):
    """Local projection of ``q`` onto ``Z_k(p)``: (q' (N, 7), converged (N,) bool, s_k(q, p) (N,), g (N, 7)).

    Gauss-Newton on ``min ||q - x|| s.t. s_k(x, p) = 0``: ``x <- q - (s + g.(q - x)) g / |g|^2``, the closest
    point of the surface linearised at ``x``, with steps clipped to ``max_step``; converged where
    ``|s_k(x)| <= tol_s`` and the part of ``q - x`` orthogonal to ``g(x)`` is below ``tol_kkt``.
    """
    s0, g0 = _group_eval(robot, q, p, group, cfg.geometry)
    if x0 is None:
        gg = (g0 * g0).sum(-1).clamp_min(1e-12)
        step = -(s0 / gg)[:, None] * g0
        x = q + step * (cfg.max_step / step.norm(dim=-1).clamp_min(cfg.max_step))[:, None]
    else:
        x = x0.clone()
    conv = torch.zeros(len(q), dtype=torch.bool)
    active = torch.arange(len(q))
    last = torch.full((len(q),), float("inf"), dtype=q.dtype)
    for it in range(cfg.iters):
        if active.numel() == 0:
            break
        xa, qa = x[active], q[active]
        s, g = _group_eval(robot, xa, p[active], group[active], cfg.geometry)
        gg = (g * g).sum(-1).clamp_min(1e-12)
        d = qa - xa
        y = qa - ((s + (g * d).sum(-1)) / gg)[:, None] * g
        tang = d - ((g * d).sum(-1) / gg)[:, None] * g
        # on a polyhedral link the C-space normal jumps across edges: stationarity also counts as converged
        ok = (s.abs() <= cfg.tol_s) & ((tang.norm(dim=-1) <= cfg.tol_kkt) | (last[active] <= 0.1 * cfg.tol_kkt))
        conv[active[ok]] = True
        st = y - xa
        st = st * (cfg.max_step / st.norm(dim=-1).clamp_min(cfg.max_step))[:, None]
        if it >= cfg.iters // 2:  # damped second half: stops the edge-to-edge oscillation
            st = 0.5 * st
        x[active[~ok]] = xa[~ok] + st[~ok]
        last[active] = st.norm(dim=-1)
        active = active[~ok]
    return x, conv, s0, g0


def sample_zero_set(robot, n: int, gen: np.random.Generator, cfg: ZeroSetConfig = ZeroSetConfig()):
    """``n`` contacts (q0 (n, 7), p (n, 3), group (n,) in 1..7, C-space normal (n, 7)); base points dropped.

    ``q0`` is uniform in the joint limits, or with ``cfg.bank`` a bank configuration with Gaussian jitter
    ``cfg.bank_sigma`` (clipped to the limits), its group the bank's closest one for a share ``cfg.bank_closest``.

    Groups are drawn uniformly; within a group a link uniformly for a share ``cfg.link_uniform`` of the contacts
    and by its surface area for the rest, then a point uniformly on its surface. By area alone the fingers (6 %
    of the hand group's area, and where most contacts of a reaching hand are) got so few pairs that the head
    over-estimated their distance near contact (held-out median +0.01 rad, against -0.01 rad on the hand).
    """
    glinks = link_groups(robot)[1:]
    areas = _area_sampler(robot, cfg.geometry)
    if cfg.bank:
        bq, bg = load_bank(cfg.bank)
        i = gen.integers(0, len(bq), n)
        q0 = MBM.clip(bq[i] + cfg.bank_sigma * gen.normal(size=(n, 7)))
        group = gen.integers(1, N_GROUPS + 1, n)
        closest = (gen.uniform(size=n) < cfg.bank_closest) & (bg[i] > 0)
        group[closest] = bg[i][closest]
    else:
        q0 = MBM.sample(n, gen)
        group = gen.integers(1, N_GROUPS + 1, n)
    link = np.empty(n, dtype=np.int64)
    for k in range(1, N_GROUPS + 1):
        rows = np.nonzero(group == k)[0]
        w = np.array([areas[li][2] for li in glinks[k - 1]])
        w = (1.0 - cfg.link_uniform) * w / w.sum() + cfg.link_uniform / len(w)
        link[rows] = np.asarray(glinks[k - 1])[gen.choice(len(w), len(rows), p=w)]
    y = np.empty((n, 3))
    for li in np.unique(link):
        rows = np.nonzero(link == li)[0]
        tv, cum, tot = areas[li]
        f = np.searchsorted(cum, gen.uniform(0, tot, len(rows)))
        u, v = gen.uniform(size=(2, len(rows)))
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        t = tv[f]
        y[rows] = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    qt = torch.as_tensor(q0, dtype=robot.dtype)
    with torch.no_grad():
        X = robot.fk(qt)[torch.arange(n), torch.as_tensor(link)]
        p = torch.einsum("bij,bj->bi", X[:, :3, :3], torch.as_tensor(y, dtype=robot.dtype)) + X[:, :3, 3]
        base = [i for i in range(robot.n_links) if robot.prefix[i] == 0]
        s_base = robot.link_distances(torch.zeros(1, 7, dtype=robot.dtype), p, links=base)[0, :, 0]
        s, g = _group_eval(robot, qt, p, torch.as_tensor(group), cfg.geometry)
    # a surface point of one link can lie inside another link of its group (hand and fingers): not on Z_k
    keep = (s_base > cfg.base_margin).numpy() & (g.norm(dim=-1) > 1e-6).numpy() & (s.abs() < 1e-7).numpy()
    nrm = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return q0[keep], p.numpy()[keep], group[keep], nrm.numpy()[keep]


def _canonical(q: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate about z so that ``p = (r, 0, z)``; ``q_1`` relative to the point's azimuth, wrapped to [-pi, pi)."""
    az = np.arctan2(p[:, 1], p[:, 0])
    q = q.copy()
    q[:, 0] = np.remainder(q[:, 0] - az + np.pi, 2 * np.pi) - np.pi
    pc = np.stack([np.hypot(p[:, 0], p[:, 1]), np.zeros(len(p)), p[:, 2]], 1)
    return q, pc


def make_pairs(robot, n: int, seed: int, cfg: ZeroSetConfig = ZeroSetConfig()) -> dict[str, np.ndarray]:
    """About ``n`` labelled pairs (deterministic in ``seed``); see the module docstring.

    Returns arrays: ``q`` (N, 7) float32 (q_1 relative), ``p`` (N, 3) float32 ``(r, 0, z)``, ``group`` (N,) int8
    (1..7), ``lo``, ``hi`` (N,) float32 interval of the signed label c_k (rad), ``exact`` (N,) bool,
    ``y_g`` (N, 7) float32 unit gradient target of c_k (exact rows), ``qp`` (N, 7) float32 the projection q'
    (exact rows), ``s`` (N,) float32 s_k(q, p) in m, ``kind`` (N,) int8 (``KINDS``).
    """
    gen = np.random.default_rng(seed)
    dt = robot.dtype
    L = group_lipschitz(robot)
    counts = gen.multinomial(n, np.asarray(cfg.mix) / np.sum(cfg.mix))
    n_near = int(counts[:3].sum())
    q0, p, group, nrm = sample_zero_set(robot, int(n_near * 1.15) + 8, gen, cfg)
    q0, p, group, nrm = q0[:n_near], p[:n_near], group[:n_near], nrm[:n_near]
    n_near = len(q0)
    kind = np.repeat(np.arange(3), counts[:3])[:n_near]
    k_mask = np.arange(7)[None] < group[:, None]  # joints the group depends on
    noise = gen.normal(size=(n_near, 7)) * k_mask
    tang = noise - (noise * nrm).sum(1, keepdims=True) * nrm
    q = q0.copy()
    a = kind == 0
    q[a] += gen.uniform(*cfg.across, a.sum())[:, None] * nrm[a] + cfg.across_sigma * tang[a]
    b = kind == 1
    q[b] += gen.uniform(-0.05, 0.05, b.sum())[:, None] * nrm[b] + cfg.along_sigma * tang[b]
    c = kind == 2
    q[c] += np.asarray(cfg.ball_sigmas)[gen.integers(0, len(cfg.ball_sigmas), c.sum())][:, None] * noise[c]
    # joints after the group's are irrelevant to c_k: redraw them (the flow and the checks see variety)
    ub_near = np.linalg.norm((q - q0) * k_mask, axis=1)
    later = MBM.sample(n_near, gen)
    q = np.where(k_mask, q, later)
    # far pairs: uniform q and p in the workspace cylinder, bounds only
    n_far = int(counts[3])
    qf = MBM.sample(n_far, gen)
    rr = np.sqrt(gen.uniform(cfg.workspace_r[0] ** 2, cfg.workspace_r[1] ** 2, n_far))
    th = gen.uniform(-np.pi, np.pi, n_far)
    pf = np.stack([rr * np.cos(th), rr * np.sin(th), gen.uniform(*cfg.workspace_z, n_far)], 1)
    gf = gen.integers(1, N_GROUPS + 1, n_far)
    with torch.no_grad():
        pft = torch.as_tensor(pf, dtype=dt)
        base = [i for i in range(robot.n_links) if robot.prefix[i] == 0]
        s_base = robot.link_distances(torch.zeros(1, 7, dtype=dt), pft, links=base)[0, :, 0].numpy()
    okf = s_base > cfg.base_margin
    qf, pf, gf = qf[okf], pf[okf], gf[okf]

    Q = np.concatenate([q, qf])
    P = np.concatenate([p, pf])
    G = np.concatenate([group, gf])
    K = np.concatenate([kind, np.full(len(qf), 3)])
    ub = np.concatenate([ub_near, np.full(len(qf), np.inf)])
    with torch.no_grad():
        qt, pt, gt = torch.as_tensor(Q, dtype=dt), torch.as_tensor(P, dtype=dt), torch.as_tensor(G)
        x, conv, s, _ = project(robot, qt, pt, gt, cfg)
        # where the first projection failed or found a farther branch than q0, start again from q0
        ubt = torch.as_tensor(ub, dtype=dt)
        redo = torch.nonzero(((~conv) | ((qt - x).norm(dim=1) > ubt + cfg.tol_kkt)) & torch.isfinite(ubt)).squeeze(1)
        if redo.numel():
            q0t = torch.as_tensor(np.where(k_mask, q0, q), dtype=dt)[redo]
            x2, conv2, _, _ = project(robot, qt[redo], pt[redo], gt[redo], cfg, x0=q0t)
            better = conv2 & (~conv[redo] | ((qt[redo] - x2).norm(dim=1) < (qt[redo] - x[redo]).norm(dim=1)))
            x[redo[better]] = x2[better]
            conv[redo[better]] = True
    x, conv, s = x.numpy(), conv.numpy(), s.numpy()
    d_proj = np.linalg.norm(Q - x, axis=1)
    exact = conv & (d_proj <= ub + cfg.tol_kkt) & (K < 3)
    d_proj = np.where(exact, np.minimum(d_proj, ub), d_proj)
    lb = np.abs(s) / L[G - 1]
    hi_abs = np.where(exact, d_proj, np.minimum(ub, np.where(conv, d_proj, np.inf)))
    lo_abs = np.where(exact, d_proj, np.minimum(lb, hi_abs))
    T = cfg.truncate
    lo_abs, hi_abs = np.minimum(lo_abs, T), np.minimum(hi_abs, T)
    sign = np.where(s < 0, -1.0, 1.0)
    lo = np.where(sign > 0, lo_abs, -hi_abs)
    hi = np.where(sign > 0, hi_abs, -lo_abs)
    diff = Q - x
    y_g = sign[:, None] * diff / np.maximum(np.linalg.norm(diff, axis=1, keepdims=True), 1e-12)
    y_g[~exact] = 0.0
    qp = np.where(exact[:, None], x, 0.0)
    Qc, Pc = _canonical(Q, P)
    qp = np.where(exact[:, None], qp - Q + Qc, 0.0)  # the same displacement in the canonical frame
    return {
        "q": Qc.astype(np.float32), "p": Pc.astype(np.float32), "group": G.astype(np.int8),
        "lo": lo.astype(np.float32), "hi": hi.astype(np.float32), "exact": exact, "y_g": y_g.astype(np.float32),
        "qp": qp.astype(np.float32), "s": s.astype(np.float32), "kind": K.astype(np.int8),
    }


def config_dict(cfg: ZeroSetConfig) -> dict:
    """The config as JSON-friendly values."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()}
