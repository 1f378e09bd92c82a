"""OptimizeToBoundary, Algorithm 1, the CDF library and the dataset command (tiny preset)."""

import json

import numpy as np
import pytest
import torch

from cdflow_drake.limits import DATASHEET
from cdflow_drake.sampling import (
    adaptive_refinement_sampling,
    build_library,
    cdf_from_library,
    count_modes,
    optimize_to_boundary,
)
from cdflow_drake.sampling.dataset import PRESETS, generate, load_split
from cdflow_drake.sampling.verify import boundary_check, limits_check
from cdflow_drake.torch_robot import TorchPanda

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def robot():
    return TorchPanda()


def test_optimize_to_boundary_on_drake_boundary(robot):
    rng = np.random.default_rng(0)
    n = 40
    q = DATASHEET.sample(n, rng)
    p = np.tile([[0.5, 0.0, 0.5]], (n, 1))
    x, _, ok, _ = optimize_to_boundary(robot, DATASHEET.sample(n, rng), q, p, groups=np.full(n, 5))
    assert ok.sum() >= 5
    x = x[ok].numpy()
    assert np.all(DATASHEET.contains(x, tol=1e-9))
    # link prefix: group 5 moves joints 1..5 only
    np.testing.assert_allclose(x[:, 5:], q[ok.numpy()][:, 5:])
    assert np.abs(boundary_check(x, p[: len(x)])).max() < 1e-6


def test_algorithm1_targets_and_sign(robot):
    rng = np.random.default_rng(1)
    n = 12
    q = DATASHEET.sample(n, rng)
    q[:, 0] = rng.uniform(-np.pi, np.pi, n)
    p = np.tile([[0.45, 0.0, 0.45]], (n, 1))
    res = adaptive_refinement_sampling(robot, q, p, n_global=1, n_local=2, seed=0, iters=40)
    found = np.isfinite(res.d_min)
    assert found.sum() >= 4
    for i in np.nonzero(found)[0]:
        S = res.qp[i][res.mask[i]]
        d = np.linalg.norm(q[i] - S, axis=1)
        sgn = -1.0 if res.s[i] < 0 else 1.0
        np.testing.assert_allclose(res.y_d[i], sgn * d.mean(), rtol=1e-9)
        np.testing.assert_allclose(res.y_g[i], sgn * ((q[i] - S) / d[:, None]).mean(0), atol=1e-9)
        assert d.max() <= res.d_min[i] + max(0.01, 0.01 * res.d_min[i]) + 1e-9
    assert np.abs(res.s_qp[res.mask]).max() < 1e-5
    assert (count_modes(res.qp, res.mask) >= 1).sum() == found.sum()


def test_library_cdf(robot):
    pts = np.array([[0.5, 0.0, 0.5]])
    lq, lk, lm = build_library(robot, pts, 48, seed=0)
    assert lm.sum() > 5
    e = np.nonzero(lm[0])[0][0]
    # a library entry itself has CDF 0; trailing joints beyond its prefix do not matter
    q = lq[0, e].copy()
    q[lk[0, e]:] += 0.3
    assert cdf_from_library(q[None], lq, lk, lm)[0] < 1e-9


def test_library_reachable_groups_cover_the_edge_of_the_workspace(robot):
    """Near full extension only the hand's group touches the point: drawing among the groups that reach it
    finds several times more entries, and every entry touches the point."""
    pts = np.array([[0.6, 0.0, 1.05]])  # 0.93 m from the shoulder
    _, _, uniform = build_library(robot, pts, 96, seed=0, iters=60)
    lq, lk, lm = build_library(robot, pts, 96, seed=0, iters=60, reachable_groups=True)
    assert lm.sum() >= 3 * max(uniform.sum(), 1)
    assert set(lk[lm].tolist()) <= {6, 7}  # link7 / hand / fingers (prefix 7) or link6
    s = robot.signed_distance(lq[0, lm[0]], pts).numpy()[:, 0]
    assert np.abs(s).max() < 1e-4


def test_dataset_tiny_deterministic_and_resumable(tmp_path):
    cfg = PRESETS["tiny"]
    a, b = tmp_path / "a", tmp_path / "b"
    m = generate(cfg, a, seed=3, workers=1, preset="tiny")
    assert m["n_shards"] == 2 and (a / "manifest.json").is_file()
    man = json.loads((a / "manifest.json").read_text())
    assert man["seed"] == 3 and "torch" in man["versions"] and man["statistics"]["train"]["kept"] > 0
    (b / "shards").mkdir(parents=True)
    generate(cfg, b, seed=3, workers=1, preset="tiny")
    da, db = load_split(a), load_split(b)
    for k in da:
        np.testing.assert_array_equal(da[k], db[k])
    # kill simulation: drop one shard's completion marker and file; rerun redoes only that shard
    (b / "shards" / "done_0001.json").unlink()
    (b / "shards" / "train_0001.npz").unlink()
    t0 = (b / "shards" / "train_0000.npz").stat().st_mtime_ns
    generate(cfg, b, seed=3, workers=1, preset="tiny")
    assert (b / "shards" / "train_0000.npz").stat().st_mtime_ns == t0
    np.testing.assert_array_equal(load_split(b)["qp"], da["qp"])
    d = load_split(a)
    assert d["q"].dtype == np.float32 and d["qp"].shape[1:] == (cfg.s_max, 7) and d["mask"].dtype == bool
    lim = limits_check(d["q"].astype(float), d["qp"].astype(float), d["mask"])
    assert lim["joints2to7_inside"] and lim["q1_within_pi_of_query"]


def test_grid_excludes_base_and_unreachable(robot):
    from dataclasses import replace

    from cdflow_drake.sampling.dataset import grid_points

    cfg = replace(PRESETS["default"], r_min=0.05, grid_step=0.05)
    pts, excl = grid_points(cfg, robot)
    assert excl["excluded_base"] > 0 and excl["excluded_reach"] > 0
    s0 = robot.signed_distance(np.zeros(7), pts, links=[0]).numpy()
    assert s0.min() >= cfg.base_margin
    assert np.all(pts[:, 1] == 0) and len(pts) + excl["excluded_base"] + excl["excluded_reach"] == excl["grid"]
