"""Batched OptimizeToBoundary, the paper's adaptive refinement sampling (Algorithm 1) and the CDF library.

Everything runs on ``TorchPanda`` (the torch mirror of the Drake robot, exact point distance) in float64,
thousands of problems at once, with the analytic gradient ``ds/dq`` (no autograd graph).

Structure used (docs/design.md, "Definitions"):

- **Link prefix.** ``ds/dq_j`` is zero for the joints after the closest link, so the SQP step below only moves
  ``q_1..q_k`` when the contact is on link ``k`` and keeps ``q'_{k+1..7} = q_{k+1..7}``; the local
  refinement ball is drawn in those ``k`` coordinates only, and the CDF library stores, per entry, the
  number ``k`` of joints that matter.
- **Joint-1 symmetry.** Queries use points ``p = (r, 0, z)`` (azimuth 0) and ``q_1`` *relative* to the
  point's azimuth. Joint 1 is treated as unlimited (periodic) in the field's definition: the field is then an
  exact function of ``(r, z, q_1 - atan2(p_y, p_x), q_2..q_7)``. Near the joint-1 stops (±2.8973 rad) the true,
  limit-respecting minimum can only be farther, so the stored distance is a lower bound there (conservative
  for collision avoidance); planners keep ``q_1`` in its limits as a box constraint anyway.
  ``q'_1`` is stored unwrapped next to ``q_1`` (``|q'_1 - q_1| <= pi``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..limits import DATASHEET, JointLimits

TWO_PI = 2.0 * np.pi


def _bounds(limits: JointLimits, periodic_q1: bool, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    lo = torch.as_tensor(limits.lower, dtype=dtype).clone()
    hi = torch.as_tensor(limits.upper, dtype=dtype).clone()
    if periodic_q1:
        lo[0], hi[0] = -float("inf"), float("inf")
    return lo, hi


def wrap_q1(qp: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``qp`` with joint 1 shifted by a multiple of 2 pi to lie within pi of ``q``'s joint 1."""
    out = qp.clone()
    out[..., 0] = q[..., 0] + torch.remainder(qp[..., 0] - q[..., 0] + np.pi, TWO_PI) - np.pi
    return out


def link_groups(robot) -> list[list[int]]:
    """Link groups by joint prefix: group 0 = every moving link (the full robot), group k (1..7) = the links
    whose pose depends on exactly ``q_1..q_k`` (group 7: link7, hand and fingers)."""
    moving = [i for i in range(robot.n_links) if robot.prefix[i] > 0]
    return [moving] + [[i for i in moving if robot.prefix[i] == k] for k in range(1, 8)]


SHOULDER = (0.0, 0.0, 0.333)  # on joint 1's and joint 2's axes: links move rigidly about it under q1, q2


def group_reach(robot, n: int = 500, seed: int = 0) -> np.ndarray:
    """(8, 2) interval of ``|y - shoulder|`` over the surfaces y of each link group, over sampled configurations.

    Joints 1 and 2 rotate about axes through the shoulder point, so only q3.. change these distances; a point
    outside a group's interval (with a margin) cannot touch that group, and its problems are skipped.
    """
    cached = getattr(robot, "_group_reach", None)
    if cached is not None:
        return cached
    rng = np.random.default_rng(seed)
    q = torch.as_tensor(DATASHEET.sample(n, rng), dtype=robot.dtype)
    S = torch.tensor([SHOULDER], dtype=robot.dtype)
    X = robot.fk(q)
    out = np.zeros((8, 2))
    for k, links in enumerate(link_groups(robot)):
        rmax = 0.0
        for li in links:
            V = torch.as_tensor(robot.meshes[li].vertices, dtype=robot.dtype)
            W = torch.einsum("bij,vj->bvi", X[:, li, :3, :3], V) + X[:, li, None, :3, 3]
            rmax = max(rmax, float((W - S).norm(dim=-1).max()))
        rmin = float(robot.link_distances(q, S, links=links).abs().min())
        out[k] = rmin, rmax
    robot._group_reach = out
    return out


def can_reach(robot, p: torch.Tensor, margin: float = 0.05) -> torch.Tensor:
    """(N, 8) bool: which link groups (``link_groups``) can touch each point ``p`` (N, 3) (``group_reach`` + margin m)."""
    reach = torch.as_tensor(group_reach(robot), dtype=p.dtype)
    rp = (p - torch.tensor(SHOULDER, dtype=p.dtype)).norm(dim=-1)[:, None]
    return (rp >= reach[:, 0] - margin) & (rp <= reach[:, 1] + margin)


def _eval(robot, x, p, groups, glinks, far):
    """distance_and_grad per row with each row's link group."""
    N = x.shape[0]
    s = torch.empty(N, dtype=x.dtype)
    g = torch.empty(N, 7, dtype=x.dtype)
    lk = torch.empty(N, dtype=torch.long)
    for gi in torch.unique(groups).tolist():
        rows = torch.nonzero(groups == gi).squeeze(1)
        s[rows], g[rows], _, lk[rows] = robot.distance_and_grad(x[rows], p[rows], glinks[gi], far=far)
    return s, g, lk


def optimize_to_boundary(
    robot,
    q_init,
    q,
    p,
    *,
    limits: JointLimits = DATASHEET,
    periodic_q1: bool = False,
    groups=None,
    iters: int = 60,
    max_step: float = 0.5,
    tol_s: float = 1e-7,
    project_only: bool = False,
    far: float = 0.02,
    switch: float = 0.01,
    give_up: float = 0.1,
    t_max: float = 0.2,
):
    """OptimizeToBoundary, batched: ``q'`` on ``Z(p) = {s(q', p) = 0}`` near ``q_init`` minimising ``||q - q'||``.

    Each iteration linearises the constraint at the iterate ``x`` and moves toward the point of the linearised
    boundary closest to ``q`` (an SQP / Gauss-Newton step: ``y = q - (s + g.(q - x)) g / |g|^2``, ``g = ds/dq``)
    as a composite step: the normal (Newton) part ``-s g / |g|^2`` first, then the tangential part (toward
    ``q`` within the constraint's tangent plane) in what is left of the ``max_step`` budget; joint limits are
    enforced by projection; the last 4 iterations
    are pure Newton projections (tighten ``|s|``). ``project_only`` replaces ``q`` by ``x`` throughout (the
    CDF library). While ``|s| > switch`` only the normal part is taken (reach the boundary first, near the
    seed). Converged rows leave the working set; rows still farther than ``give_up`` (m) from the boundary
    after 3/4 of the iterations are abandoned (the point is out of that link group's reach).

    Link prefix: with ``groups`` (N,) int, row ``i`` solves for link group ``groups[i]`` only
    (``link_groups``: 1..7 = the links moved by exactly ``q_1..q_k``, 0 = the full robot). ``g`` is zero beyond
    the group's joints, so only ``q_1..q_k`` move and the others keep ``q``'s values. The result is accepted
    only if the *full* robot's signed distance at ``q'`` is ~0 too (no other link penetrates ``p``).

    Args:
        robot: ``TorchPanda``.
        q_init: (N, 7) starting points.
        q: (N, 7) query configurations.
        p: (N, 3) points, one per row.
        limits: joint limits for ``q'``.
        periodic_q1: treat joint 1 as unlimited (the dataset's convention, see module doc).
        groups: (N,) link group per row (default 0: full robot).

    Returns:
        (q' (N, 7) tensor, s (N,) full-robot signed distance at ``q'``, ok (N,) bool: ``|s| <= 100 tol_s``
        and inside the limits, link (N,) closest link at ``q'``).
    """
    dt = robot.dtype
    x = torch.as_tensor(q_init, dtype=dt).clone()
    q = torch.as_tensor(q, dtype=dt)
    p = torch.as_tensor(p, dtype=dt)
    N = x.shape[0]
    glinks = link_groups(robot)
    groups = torch.zeros(N, dtype=torch.long) if groups is None else torch.as_tensor(groups, dtype=torch.long)
    prefix = torch.tensor([0, 1, 2, 3, 4, 5, 6, 7])[groups]
    prefix[groups == 0] = 7
    act = torch.arange(7)[None] < prefix[:, None]
    x = torch.where(act, x, q)
    lo, hi = _bounds(limits, periodic_q1, dt)
    x = torch.maximum(torch.minimum(x, hi), lo)
    alive = torch.ones(N, dtype=torch.bool)
    active = torch.arange(N)
    tau = torch.full((N,), float(t_max), dtype=dt)  # per-row trust radius of the tangential part
    s_prev = torch.full((N,), float("inf"), dtype=dt)
    for it in range(iters + 4):
        if active.numel() == 0:
            break
        xa, pa = x[active], p[active]
        s, g, _ = _eval(robot, xa, pa, groups[active], glinks, far)
        # trust region: shrink where the last tangential move increased |s| on the boundary, else grow back
        worse = (s.abs() > s_prev[active].abs() + 1e-9) & (s_prev[active].abs() < switch)
        tau[active] = torch.where(worse, tau[active] * 0.5, torch.clamp(tau[active] * 1.25, max=t_max))
        s_prev[active] = s
        # joints at a limit whose gradient step would push outward are frozen (projected gradient)
        at_lo = (xa <= lo + 1e-9) & (s[:, None] * g > 0)
        at_hi = (xa >= hi - 1e-9) & (s[:, None] * g < 0)
        g = g * ~(at_lo | at_hi)
        gg = (g * g).sum(-1).clamp_min(1e-12)
        # composite step: normal (Newton) part first, then the tangential move toward q in what is left
        n_step = -(s / gg)[:, None] * g
        n_len = n_step.norm(dim=-1)
        n_step = n_step * (max_step / n_len.clamp_min(max_step))[:, None]
        step = n_step
        t_len = torch.zeros_like(s)
        if not (project_only or it >= iters):
            d = q[active] - xa
            t_step = d - ((g * d).sum(-1) / gg)[:, None] * g
            t_step = torch.where(at_lo | at_hi, torch.zeros_like(t_step), t_step)
            room = tau[active] * (s.abs() < switch)  # reach the boundary first
            t_len = t_step.norm(dim=-1)
            step = n_step + t_step * (room / t_len.clamp_min(1e-300)).clamp(max=1.0)[:, None]
        nrm = step.norm(dim=-1)
        x[active] = torch.maximum(torch.minimum(xa + step, hi), lo)
        done = (s.abs() < tol_s) & (nrm < 1e-7) & (t_len < 1e-6)
        if it >= (3 * iters) // 4:
            hopeless = s.abs() > give_up
            alive[active[hopeless]] = False
            done = done | hopeless
        active = active[~done]
    s_grp, _, _ = _eval(robot, x, p, groups, glinks, 0.0)
    s, _, _, lk = robot.distance_and_grad(x, p, glinks[0])
    inside = ((x >= lo - 1e-12) & (x <= hi + 1e-12)).all(-1)
    ok = alive & (s_grp.abs() <= 1e2 * tol_s) & (s.abs() <= 1e2 * tol_s) & inside & torch.isfinite(x).all(-1)
    return x, s, ok, lk


def _ball(n: int, k: torch.Tensor, eps: float, gen: torch.Generator, dt) -> torch.Tensor:
    """(n, 7) uniform samples in the eps-ball of the first ``k`` coordinates (per row), zero elsewhere."""
    v = torch.randn(n, 7, generator=gen, dtype=dt)
    v = v * (torch.arange(7)[None] < k[:, None])
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    r = eps * torch.rand(n, generator=gen, dtype=dt) ** (1.0 / k.clamp_min(1).to(dt))
    return v * r[:, None]


def _dedupe_order(cand: torch.Tensor, valid: torch.Tensor, dist: torch.Tensor, thr: float, s_max: int):
    """Greedy selection per query: candidates by increasing distance, dropping those within ``thr`` of a kept one.

    cand (N, C, 7), valid (N, C), dist (N, C). Returns (index (N, s_max) into C, mask (N, s_max)).
    """
    N, C, _ = cand.shape
    order = torch.argsort(torch.where(valid, dist, torch.full_like(dist, float("inf"))), dim=1)
    c = torch.gather(cand, 1, order[..., None].expand(-1, -1, 7))
    v = torch.gather(valid, 1, order)
    pair = torch.cdist(c, c)  # (N, C, C)
    keep = torch.zeros(N, C, dtype=torch.bool)
    for j in range(C):
        if j == 0:
            keep[:, 0] = v[:, 0]
            continue
        close = ((pair[:, j, :j] < thr) & keep[:, :j]).any(-1)
        keep[:, j] = v[:, j] & ~close
    rank = torch.cumsum(keep.long(), 1) - 1
    idx = torch.zeros(N, s_max, dtype=torch.long)
    mask = torch.zeros(N, s_max, dtype=torch.bool)
    rows, cols = torch.nonzero(keep & (rank < s_max), as_tuple=True)
    idx[rows, rank[rows, cols]] = order[rows, cols]
    mask[rows, rank[rows, cols]] = True
    return idx, mask


@dataclass
class SamplingResult:
    """Output of ``adaptive_refinement_sampling`` for N queries (numpy arrays).

    Attributes:
        qp: (N, S, 7) the set S(q, p) (padded), float64.
        mask: (N, S) bool, valid entries of ``qp``.
        link: (N, S) int8, contact link index (into ``TorchPanda.link_names``) of each entry.
        s_qp: (N, S) signed distance at each entry (torch mirror; ~0).
        s: (N,) signed distance s(q, p) of the query.
        d_min: (N,) min ||q - q'|| found (rad); NaN where no boundary configuration was found.
        y_d: (N,) sign(s) * mean ||q - q'|| over S.
        y_g: (N, 7) sign(s) * mean (q - q') / ||q - q'|| over S (the gradient of c± w.r.t. q).
        n_global_ok: (N,) converged global seeds; n_local_ok: (N,) accepted refinement samples.
        n_pruned: global problems skipped by the link-prefix reach test (out of ``N * (7 n_global + 1)``).
    """

    qp: np.ndarray
    mask: np.ndarray
    link: np.ndarray
    s_qp: np.ndarray
    s: np.ndarray
    d_min: np.ndarray
    y_d: np.ndarray
    y_g: np.ndarray
    n_global_ok: np.ndarray
    n_local_ok: np.ndarray
    n_pruned: int = 0


def adaptive_refinement_sampling(
    robot,
    q,
    p,
    *,
    n_global: int = 2,
    n_local: int = 4,
    eps: float = 0.1,
    tol_abs: float = 0.01,
    tol_rel: float = 0.01,
    n_keep: int = 4,
    s_max: int = 16,
    dup_thr: float = 1e-3,
    limits: JointLimits = DATASHEET,
    periodic_q1: bool = True,
    seed: int = 0,
    iters: int = 60,
    include_query_seed: bool = True,
    reach_margin: float = 0.05,
) -> SamplingResult:
    """The paper's Algorithm 1 (Adaptive Refinement Sampling), batched over N queries ``(q, p)``.

    1. Global exploration: for each link group k = 1..7 (link prefix), ``n_global`` seeds (the query itself,
       if ``include_query_seed``, then uniform samples of the joint box; joint 1 uniform within pi of ``q_1``
       when periodic) optimised by ``optimize_to_boundary`` for that group, plus one full-robot run from the
       query; ``d_min`` = the smallest ``||q - q'||`` among the boundary configurations found. Groups that
       cannot reach ``p`` (``group_reach``) are skipped.
    2. Keep the solutions within ``tol = max(tol_abs, tol_rel * d_min)`` of ``d_min`` (distinct, at most
       ``n_keep``).
    3. Local refinement: ``n_local`` starts in the ``eps``-ball around each kept solution, in the coordinates
       of its contact link's joint prefix, optimised again; accepted when within ``tol`` of ``d_min`` (if a
       refinement finds a smaller distance, ``d_min`` is updated and everything is re-filtered).
    4. S = the accepted distinct solutions (at most ``s_max``, closest first);
       ``y_d = sign(s) mean ||q - q'||``, ``y_g = sign(s) mean (q - q')/||q - q'||``.
    """
    dt = robot.dtype
    gen = torch.Generator().manual_seed(int(seed))
    q = torch.as_tensor(q, dtype=dt)
    p = torch.as_tensor(p, dtype=dt)
    N = q.shape[0]
    lo, hi = _bounds(limits, False, dt)
    s_q = robot.distance_and_grad(q, p, link_groups(robot)[0])[0]

    # 1. global exploration: per link group 1..7, n_global seeds (the query itself first); plus one full-robot
    #    run from the query (exits several links at once for inside queries)
    G = 7 * n_global + 1
    seeds = lo + (hi - lo) * torch.rand(N, G, 7, generator=gen, dtype=dt)
    if periodic_q1:
        seeds[..., 0] = q[:, None, 0] + (torch.rand(N, G, generator=gen, dtype=dt) * 2 - 1) * np.pi
    grp = torch.cat([torch.arange(1, 8).repeat_interleave(n_global), torch.zeros(1, dtype=torch.long)])
    if include_query_seed:
        seeds[:, ::n_global] = q[:, None]
    qq = q[:, None].expand(N, G, 7).reshape(-1, 7)
    pp = p[:, None].expand(N, G, 3).reshape(-1, 3)
    gg = grp.repeat(N)
    # link-prefix pruning: skip groups that cannot reach the point (shoulder-distance intervals, 5 cm margin)
    can = can_reach(robot, pp, reach_margin)[torch.arange(len(gg)), gg]
    run = torch.nonzero(can).squeeze(1)
    xg = seeds.reshape(-1, 7).clone()
    sg = torch.full((N * G,), float("nan"), dtype=dt)
    okg = torch.zeros(N * G, dtype=torch.bool)
    lkg = torch.zeros(N * G, dtype=torch.long)
    if run.numel():
        xg[run], sg[run], okg[run], lkg[run] = optimize_to_boundary(
            robot, xg[run], qq[run], pp[run], limits=limits, periodic_q1=periodic_q1, groups=gg[run], iters=iters)
    n_pruned = int((~can).sum())
    if periodic_q1:
        xg = wrap_q1(xg, qq)
    xg, sg, okg, lkg = xg.view(N, G, 7), sg.view(N, G), okg.view(N, G), lkg.view(N, G)
    dg = (xg - q[:, None]).norm(dim=-1)
    dg_m = torch.where(okg, dg, torch.full_like(dg, float("inf")))
    d_min = dg_m.min(dim=1).values

    def tol_of(dm):
        return torch.clamp(tol_rel * dm, min=tol_abs)

    # 2. keep near-minimal distinct solutions
    keep_ok = okg & (dg_m <= (d_min + tol_of(d_min))[:, None])
    kidx, kmask = _dedupe_order(xg, keep_ok, dg_m, dup_thr, n_keep)
    kept = torch.gather(xg, 1, kidx[..., None].expand(-1, -1, 7))  # (N, K, 7)
    kept_link = torch.gather(lkg, 1, kidx)

    # 3. local refinement in the eps-ball of each kept solution (link-prefix coordinates)
    K, L = kept.shape[1], n_local
    rows = torch.nonzero(kmask.reshape(-1)).squeeze(1)
    prefix = torch.as_tensor(robot.prefix)
    xl = torch.zeros(N * K, L, 7, dtype=dt)
    sl = torch.zeros(N * K, L, dtype=dt)
    okl = torch.zeros(N * K, L, dtype=torch.bool)
    lkl = torch.zeros(N * K, L, dtype=torch.long)
    if rows.numel() and L > 0:
        base = kept.reshape(-1, 7)[rows]
        kk = prefix[kept_link.reshape(-1)[rows]]
        init = base[:, None] + _ball(rows.numel() * L, kk.repeat_interleave(L), eps, gen, dt).view(-1, L, 7)
        qrow = q[:, None].expand(N, K, 7).reshape(-1, 7)[rows]
        prow = p[:, None].expand(N, K, 3).reshape(-1, 3)[rows]
        qr = qrow[:, None].expand(-1, L, 7).reshape(-1, 7)
        x2, s2, ok2, lk2 = optimize_to_boundary(robot, init.reshape(-1, 7), qr,
                                                prow[:, None].expand(-1, L, 3).reshape(-1, 3), limits=limits,
                                                periodic_q1=periodic_q1, groups=kk.repeat_interleave(L),
                                                iters=iters)
        if periodic_q1:
            x2 = wrap_q1(x2, qr)
        xl[rows], sl[rows], okl[rows], lkl[rows] = x2.view(-1, L, 7), s2.view(-1, L), ok2.view(-1, L), lk2.view(-1, L)
    xl, sl, okl, lkl = xl.view(N, K * L, 7), sl.view(N, K * L), okl.view(N, K * L), lkl.view(N, K * L)
    dl = (xl - q[:, None]).norm(dim=-1)
    dl_m = torch.where(okl, dl, torch.full_like(dl, float("inf")))

    # 4. S: all accepted candidates within tol of the (possibly improved) d_min
    cand = torch.cat([xg, xl], 1)
    cd = torch.cat([dg_m, dl_m], 1)
    cs = torch.cat([sg, sl], 1)
    clk = torch.cat([lkg, lkl], 1)
    d_min = cd.min(dim=1).values
    valid = torch.isfinite(cd) & (cd <= (d_min + tol_of(d_min))[:, None])
    idx, mask = _dedupe_order(cand, valid, cd, dup_thr, s_max)
    qp = torch.gather(cand, 1, idx[..., None].expand(-1, -1, 7))
    d = torch.gather(cd, 1, idx)
    sgn = torch.where(s_q < 0, -1.0, 1.0).to(dt)
    m = mask.to(dt)
    cnt = m.sum(1).clamp_min(1)
    y_d = sgn * (torch.where(mask, d, torch.zeros_like(d)).sum(1) / cnt)
    unit = (q[:, None] - qp) / d.clamp_min(1e-12)[..., None]
    y_g = sgn[:, None] * (unit * m[..., None]).sum(1) / cnt[:, None]
    none = ~mask.any(1)
    y_d[none] = float("nan")
    y_g[none] = float("nan")
    d_min[none] = float("nan")
    n_local_ok = (okl & (dl_m <= (d_min + tol_of(d_min))[:, None])).sum(1)
    return SamplingResult(
        qp=np.where(mask.numpy()[..., None], qp.numpy(), 0.0),
        mask=mask.numpy(),
        link=torch.gather(clk, 1, idx).numpy().astype(np.int8),
        s_qp=np.where(mask.numpy(), torch.gather(cs, 1, idx).numpy(), 0.0),
        s=s_q.numpy(),
        d_min=d_min.numpy(),
        y_d=y_d.numpy(),
        y_g=y_g.numpy(),
        n_global_ok=okg.sum(1).numpy(),
        n_local_ok=n_local_ok.numpy(),
        n_pruned=n_pruned,
    )


def build_library(robot, points, n_per_point: int = 128, *, limits: JointLimits = DATASHEET,
                  periodic_q1: bool = True, seed: int = 0, iters: int = 25, reachable_groups: bool = False,
                  reach_margin: float = 0.05):
    """The CDF baseline's per-point zero-level-set library (Li et al.), batched over points.

    For each point, ``n_per_point`` uniform configurations, each assigned a random link group, are projected
    onto that group's zero-level set by Newton steps (``optimize_to_boundary(..., project_only=True)``). Each entry keeps its contact link's joint prefix ``k``:
    the CDF of ``(q, p)`` is then ``min over entries ||q_{1:k} - q'_{1:k}||`` (``cdf_from_library``), because
    with contact on link ``k`` the trailing joints can take ``q``'s values.

    ``reachable_groups``: draw each entry's group among those that can reach the point (``group_reach``, with
    ``reach_margin`` m) instead of among all 7; near the edge of the workspace only the hand's can, and uniform
    groups leave those points with almost no entries.

    Returns (lib_q (G, n, 7) float64, lib_k (G, n) int8 prefix length, mask (G, n) bool).
    """
    dt = robot.dtype
    gen = torch.Generator().manual_seed(int(seed))
    pts = torch.as_tensor(points, dtype=dt)
    G, n = pts.shape[0], n_per_point
    lo, hi = _bounds(limits, False, dt)
    x0 = lo + (hi - lo) * torch.rand(G * n, 7, generator=gen, dtype=dt)
    if periodic_q1:
        x0[:, 0] = (torch.rand(G * n, generator=gen, dtype=dt) * 2 - 1) * np.pi
    pp = pts[:, None].expand(G, n, 3).reshape(-1, 3)
    if reachable_groups:
        can = can_reach(robot, pts, reach_margin)[:, 1:]  # groups 1..7
        can[~can.any(1)] = True  # out of every group's reach: no entry converges anyway
        draw = torch.multinomial(can.to(dt), n, replacement=True, generator=gen)  # (G, n) in 0..6
        groups = (draw + 1).reshape(-1)
    else:
        groups = torch.randint(1, 8, (G * n,), generator=gen)
    x, _, ok, lk = optimize_to_boundary(robot, x0, x0, pp, limits=limits, periodic_q1=periodic_q1, iters=iters,
                                        project_only=True, groups=groups)
    if periodic_q1:
        x[:, 0] = torch.remainder(x[:, 0] + np.pi, TWO_PI) - np.pi
    k = torch.as_tensor(robot.prefix)[lk]
    return x.view(G, n, 7).numpy(), k.view(G, n).numpy().astype(np.int8), ok.view(G, n).numpy()


def cdf_from_library(q, lib_q, lib_k, mask, periodic_q1: bool = True) -> np.ndarray:
    """Unsigned CDF (Li et al.) of queries from their point's library: ``min ||q_{1:k} - q'_{1:k}||``.

    q (B, 7); lib_q (B, n, 7), lib_k (B, n), mask (B, n) (each query's own point's library). Returns (B,)
    (inf where the library is empty). Multiply by ``sign(s(q, p))`` for the signed field.
    """
    q = np.asarray(q, dtype=np.float64)
    diff = q[:, None, :] - lib_q
    if periodic_q1:
        diff[..., 0] = np.remainder(diff[..., 0] + np.pi, TWO_PI) - np.pi
    diff = diff * (np.arange(7)[None, None] < lib_k[..., None])
    d = np.linalg.norm(diff, axis=-1)
    d = np.where(mask, d, np.inf)
    return d.min(axis=1)


def count_modes(qp: np.ndarray, mask: np.ndarray, thr: float = 0.1) -> np.ndarray:
    """(N,) number of distinct modes in each S: connected components of the graph ``||q'_i - q'_j|| < thr``."""
    N = qp.shape[0]
    out = np.zeros(N, dtype=np.int64)
    for i in range(N):
        pts = qp[i][mask[i]]
        if len(pts) == 0:
            continue
        adj = np.linalg.norm(pts[:, None] - pts[None], axis=-1) < thr
        label = -np.ones(len(pts), dtype=np.int64)
        c = 0
        for j in range(len(pts)):
            if label[j] >= 0:
                continue
            stack = [j]
            label[j] = c
            while stack:
                a = stack.pop()
                for b in np.nonzero(adj[a] & (label < 0))[0]:
                    label[b] = c
                    stack.append(b)
            c += 1
        out[i] = c
    return out
