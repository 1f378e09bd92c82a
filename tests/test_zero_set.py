"""The per-link zero-set sampler and pool: exact contacts, projection labels checked against Drake's geometry
(the torch mirror) and against Algorithm 1, bounds, determinism and resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cdflow_drake.sampling.core import adaptive_refinement_sampling, link_groups
from cdflow_drake.sampling.pool import POOL_PRESETS, generate_pool, load_pool
from cdflow_drake.sampling.zero_set import (
    ZeroSetConfig,
    _group_eval,
    group_lipschitz,
    make_pairs,
    project,
    sample_zero_set,
)


@pytest.fixture(scope="module")
def robot():
    from cdflow_drake.fields.learned import _torch_panda

    return _torch_panda(torch.float64)


@pytest.fixture(scope="module")
def pairs(robot):
    return make_pairs(robot, 300, seed=3)


def test_contacts_lie_on_their_groups_surface_outside_the_base(robot):
    q0, p, group, nrm = sample_zero_set(robot, 200, np.random.default_rng(0))
    assert len(q0) > 150 and set(np.unique(group)) <= set(range(1, 8))
    s, _g = _group_eval(robot, torch.as_tensor(q0), torch.as_tensor(p), torch.as_tensor(group), "hull")
    assert s.abs().max() < 1e-7  # q0 is an exact member of Z_k(p)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-9)
    # the C-space normal only moves the group's joints
    assert np.all(nrm[np.arange(7)[None] >= group[:, None]] == 0.0)
    base = [i for i in range(robot.n_links) if robot.prefix[i] == 0]
    sb = robot.link_distances(torch.zeros(1, 7, dtype=torch.float64), torch.as_tensor(p), links=base)[0, :, 0]
    assert sb.min() > 0.01


def test_projection_lands_on_the_surface_and_is_locally_closest(robot):
    gen = np.random.default_rng(1)
    q0, p, group, nrm = sample_zero_set(robot, 120, gen)
    t = gen.uniform(-0.1, 0.3, len(q0))
    q = q0 + t[:, None] * nrm
    qt, pt, gt = torch.as_tensor(q), torch.as_tensor(p), torch.as_tensor(group)
    x, conv, s0, _ = project(robot, qt, pt, gt)
    assert conv.float().mean() > 0.7
    s, _ = _group_eval(robot, x[conv], pt[conv], gt[conv], "hull")
    assert s.abs().max() <= ZeroSetConfig().tol_s
    d = (qt - x).norm(dim=1)[conv].numpy()
    # mostly no farther than the known member q0 (make_pairs caps the label by |q - q0| where it is)
    assert np.mean(d <= np.abs(t[conv.numpy()]) + 2e-3) > 0.8
    # signs: small positive offsets along the normal are outside, negative ones inside
    small = (np.abs(t) > 0.01) & (np.abs(t) < 0.05)
    assert np.mean(np.sign(s0.numpy()[small]) == np.sign(t[small])) > 0.95


def test_labels_are_consistent_intervals_and_bounds_hold(robot, pairs):
    d = pairs
    assert set(d) >= {"q", "p", "group", "lo", "hi", "exact", "y_g", "qp", "s", "kind"}
    assert np.all(d["lo"] <= d["hi"] + 1e-6) and np.all(np.abs(d["hi"]) <= 1.0 + 1e-6)
    assert np.all(d["p"][:, 1] == 0) and np.all(np.abs(d["q"][:, 0]) <= np.pi + 1e-6)
    ex = d["exact"]
    assert ex.mean() > 0.4 and not np.any(ex & (d["kind"] == 3))
    np.testing.assert_allclose(d["lo"][ex], d["hi"][ex])
    np.testing.assert_allclose(np.linalg.norm(d["y_g"][ex], axis=1), 1.0, atol=1e-5)
    # the sign of the label is the sign of s_k(q, p)
    assert np.all((d["lo"] >= 0) == (d["s"] >= 0))
    # |c_k| >= |s| / L_k (the Lipschitz bound), for every row
    L = group_lipschitz(robot)[d["group"] - 1]
    assert np.all(np.abs(d["hi"]) >= np.minimum(np.abs(d["s"]) / L, 1.0) - 1e-4)
    # exact rows: q' sits on group k's surface, and |q - q'| is the label
    q, qp, p = (torch.as_tensor(d[k], dtype=torch.float64) for k in ("q", "qp", "p"))
    s, _ = _group_eval(robot, qp[ex], p[ex], torch.as_tensor(d["group"][ex]).long(), "hull")
    assert s.abs().max() < 1e-3
    # (the label is min(|q - q'|, |q - q0|), within the convergence tolerance of each other)
    np.testing.assert_allclose((q - qp).norm(dim=1)[ex].numpy(), np.abs(d["lo"][ex]), atol=2.5e-3)


def test_exact_labels_agree_with_algorithm_1_on_a_sample(robot, pairs):
    """Algorithm 1 (global search, whole robot restricted to the group) never finds a closer zero-set member."""
    d = pairs
    rows = np.nonzero(d["exact"] & (np.abs(d["lo"]) < 0.3) & (d["lo"] > 0))[0][:16]
    q, p = d["q"][rows].astype(np.float64), d["p"][rows].astype(np.float64)
    res = adaptive_refinement_sampling(robot, q, p, n_global=2, n_local=4, periodic_q1=True, seed=0, iters=40)
    found = np.isfinite(res.d_min)
    # Algorithm 1 answers for the whole robot (min over groups): it can only be <= the group's label
    assert found.mean() > 0.8
    assert np.all(res.d_min[found] <= np.abs(d["lo"][rows][found]) + 0.02)
    # and on most rows it agrees with the label to 0.02 rad (the group is the closest one there)
    close = np.abs(res.d_min[found] - np.abs(d["lo"][rows][found])) < 0.02
    assert close.mean() > 0.5


def test_make_pairs_is_deterministic(robot):
    a, b = make_pairs(robot, 80, seed=11), make_pairs(robot, 80, seed=11)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(make_pairs(robot, 80, seed=12)["q"], a["q"])


def test_lipschitz_bounds_the_point_speed(robot):
    L = group_lipschitz(robot)
    assert np.all(np.diff(L) > 0) and 0.05 < L[0] < 0.3 and L[-1] < 2.5
    # a random joint step moves every surface point of group k by at most L_k |dq|
    gen = np.random.default_rng(2)
    q = torch.as_tensor(gen.uniform(-1, 1, (50, 7)))
    dq = torch.as_tensor(gen.normal(size=(50, 7))) * 1e-4
    for k, links in enumerate(link_groups(robot)[1:], start=1):
        m = torch.zeros(7, dtype=torch.float64)
        m[:k] = 1
        X0, X1 = robot.fk(q)[:, links], robot.fk(q + dq * m)[:, links]
        V = torch.as_tensor(robot.hulls[links[0]].vertices)
        w0 = torch.einsum("bij,vj->bvi", X0[:, 0, :3, :3], V) + X0[:, 0, None, :3, 3]
        w1 = torch.einsum("bij,vj->bvi", X1[:, 0, :3, :3], V) + X1[:, 0, None, :3, 3]
        speed = (w1 - w0).norm(dim=-1).max(dim=1).values / (dq * m).norm(dim=1)
        assert speed.max() <= L[k - 1]


def test_pool_writes_chunks_resumes_and_loads(tmp_path):
    preset = POOL_PRESETS["tiny"]
    small = type(preset)(train=300, test=100, chunk=200)
    m = generate_pool(tmp_path, small, seed=0, workers=1, progress=False)
    assert m["statistics"]["train"]["pairs"] > 250 and m["sizes"]["train"] == 300
    files = sorted((tmp_path / "chunks").glob("*.npz"))
    assert [f.name for f in files] == ["test_0000.npz", "train_0000.npz", "train_0001.npz"]
    stamp = files[1].stat().st_mtime_ns
    generate_pool(tmp_path, small, seed=0, workers=1, progress=False)  # resume: nothing redone
    assert files[1].stat().st_mtime_ns == stamp
    assert len(load_pool(tmp_path, "test")["q"]) > 80
    with pytest.raises(FileNotFoundError, match=r"sampling\.pool"):
        load_pool(tmp_path / "nothing", "train")


def test_link_uniform_gives_the_small_links_their_share_of_contacts(robot):
    """By area the fingers get ~6 % of the hand group's contacts; ``link_uniform=1`` draws the group's 4 links evenly."""
    g7 = link_groups(robot)[7]
    fingers = {i for i in g7 if "finger" in robot.link_names[i]}
    share = {}
    for u in (0.0, 1.0):
        q0, p, group, _ = sample_zero_set(robot, 3000, np.random.default_rng(5), ZeroSetConfig(link_uniform=u))
        sel = group == 7
        li = robot.link_index(torch.as_tensor(q0[sel]), torch.as_tensor(p[sel])[:, None, :], links=g7, geometry="hull")
        share[u] = float(np.isin(li.reshape(-1).numpy(), list(fingers)).mean())
    assert share[0.0] < 0.15 and share[1.0] > 0.35, share


def test_pool_refuses_to_resume_with_another_config(tmp_path):
    small = type(POOL_PRESETS["tiny"])(train=200, test=100, chunk=200)
    generate_pool(tmp_path, small, seed=0, workers=1, progress=False, cfg=ZeroSetConfig(link_uniform=0.0))
    with pytest.raises(ValueError, match=r"link_uniform: 0\.0 on disk, 0\.5 asked.*another --out"):
        generate_pool(tmp_path, small, seed=0, workers=1, progress=False, cfg=ZeroSetConfig(link_uniform=0.5))


def test_bank_contacts_sit_near_the_bank_and_on_its_closest_groups(robot, tmp_path):
    """A bank (``visited``'s configurations) moves the contacts there: jittered by ``bank_sigma``, on the bank's
    closest group for a ``bank_closest`` share, still exact members of Z_k(p)."""
    from cdflow_drake.sampling.zero_set import load_bank

    gen = np.random.default_rng(1)
    bq = np.clip(gen.normal(0.0, 0.5, (40, 7)), -1.5, 1.5)
    bq[:, 3] = -1.5  # inside joint 4's range
    np.savez(tmp_path / "set-1.npz", q=bq, group=np.full(40, 6))  # visited's 0-based group 6 = link7 + hand
    q, g = load_bank(tmp_path)
    assert q.shape == (40, 7) and set(g) == {7}
    cfg = ZeroSetConfig(bank=str(tmp_path), bank_sigma=0.02, bank_closest=1.0)
    q0, p, group, _ = sample_zero_set(robot, 300, np.random.default_rng(2), cfg)
    assert len(q0) > 200 and set(np.unique(group)) == {7}
    near = np.min(np.linalg.norm(q0[:, None, :] - bq[None], axis=2), axis=1)
    assert np.median(near) < 0.1  # 7 joints x 0.02 rad jitter: ~0.05 rad; uniform draws lie > 2 rad away
    s, _ = _group_eval(robot, torch.as_tensor(q0), torch.as_tensor(p), torch.as_tensor(group), "hull")
    assert s.abs().max() < 1e-7
    half = sample_zero_set(robot, 600, np.random.default_rng(3), ZeroSetConfig(bank=str(tmp_path)))[2]
    assert 0.45 < (half == 7).mean() < 0.7  # half on the closest group, the rest uniform over 7 groups
    with pytest.raises(FileNotFoundError, match="configuration bank"):
        load_bank(tmp_path / "nowhere")


def test_bank_pool_records_its_bank_and_trains_beside_a_uniform_pool(tmp_path):
    """``--bank`` pools: near-contact pairs only, the bank's hash in the manifest; training reads two pools."""
    import json
    from dataclasses import replace

    from cdflow_drake.sampling.pool import PoolPreset, main
    from cdflow_drake.train import PRESETS, train

    np.savez(tmp_path / "bank.npz", q=np.random.default_rng(0).uniform(-1.0, 1.0, (30, 7)) - [0, 0, 0, 1.5, 0, 0, 0])
    assert main(["--out", str(tmp_path / "bank"), "--preset", "tiny", "--train", "300", "--test", "200",
                 "--bank", str(tmp_path / "bank.npz"), "--workers", "1"]) == 0
    m = json.loads((tmp_path / "bank" / "manifest.json").read_text())
    assert m["bank"]["configurations"] == 30 and len(m["bank"]["sha256"]) == 64
    assert m["statistics"]["train"]["kinds"]["far"] == 0
    assert main(["--out", str(tmp_path / "x"), "--bank", str(tmp_path / "none.npz")]) == 2
    generate_pool(tmp_path / "uniform", PoolPreset(train=300, test=200, chunk=300), workers=1, progress=False)
    preset = replace(PRESETS["link"], steps=4, batch_size=64, checkpoint_every=2, hidden=(8, 8))
    train("cdflow", [tmp_path / "uniform", tmp_path / "bank"], tmp_path / "run", preset, progress=False)
    card = json.loads((tmp_path / "run" / "cdflow.json").read_text())
    assert card["data_dir"] == f"{tmp_path / 'uniform'} {tmp_path / 'bank'}"
    assert card["extra_data_manifests"][str(tmp_path / "bank")]["bank"]["sha256"] == m["bank"]["sha256"]
