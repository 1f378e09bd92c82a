"""Training and evaluation end to end on a tiny real dataset (Algorithm 1 on the Drake-mirrored Panda)."""

from __future__ import annotations

import json

import pytest
import torch

from cdflow_drake.evaluate import evaluate_network
from cdflow_drake.fields import Scene, make_field
from cdflow_drake.models import CDFlowNet, CDFNet
from cdflow_drake.train import get_preset, load_batch, main, prepare_targets, train


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from cdflow_drake.sampling.dataset import PRESETS, generate

    out = tmp_path_factory.mktemp("tiny_data")
    generate(PRESETS["tiny"], out, seed=0, workers=1, preset="tiny")
    return out


@pytest.mark.parametrize("field", ["cdf", "cdflow"])
def test_train_tiny_writes_weights_card_and_curves(tiny_data, tmp_path, field):
    weights = train(field, tiny_data, tmp_path / field, get_preset("tiny"), seed=0, progress=False)
    _, extra = (CDFNet if field == "cdf" else CDFlowNet).load_with_extra(weights)
    assert extra["seed"] == 0 and extra["field"] == field and extra["geometry_hash"]
    assert set(extra["heldout_metrics"]) >= {"grad_cosine", "sign_accuracy", "distance_mae_rad",
                                             "projection_1step_success", "projection_3step_success"}
    assert (tmp_path / field / "losses.csv").is_file()
    assert (tmp_path / field / f"{field}.md").read_text().startswith(f"# Model card: `{field}`")
    if field == "cdflow":  # the paper's NLL objective ran
        assert "nll" in (tmp_path / field / "losses.csv").read_text().splitlines()[0]
    # the trained network works as a scene field through the shipped-weights loader
    import motionbenchmaker_data as mbm

    p = mbm.load_problem("box_panda", 1)
    f = make_field(field, Scene.from_problem(p, density=50), weights=str(weights))
    r = f.evaluate(p.start)
    assert r.value.shape == (1,) and torch.isfinite(torch.as_tensor(r.grad)).all()


def test_resume_is_bit_identical(tiny_data, tmp_path):
    preset = get_preset("tiny")
    full = train("cdf", tiny_data, tmp_path / "full", preset, seed=1, progress=False)
    assert train("cdf", tiny_data, tmp_path / "part", preset, seed=1, progress=False, stop_after=7) is None
    resumed = train("cdf", tiny_data, tmp_path / "part", preset, seed=1, resume=True, progress=False)
    a, b = CDFNet.load(full).state_dict(), CDFNet.load(resumed).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_existing_checkpoint_needs_resume(tiny_data, tmp_path):
    train("cdf", tiny_data, tmp_path / "x", get_preset("tiny"), seed=0, progress=False)
    with pytest.raises(FileExistsError, match="--resume"):
        train("cdf", tiny_data, tmp_path / "x", get_preset("tiny"), seed=0, progress=False)


def test_evaluate_sdf_projection_is_strong(tiny_data):
    """The exact task-space distance with its Jacobian: a sanity check of the projection metric itself."""
    m = evaluate_network(None, load_batch(tiny_data, "test"), "sdf")
    assert m["sign_accuracy"] == 1.0
    assert m["projection_3step_success"] >= 0.5


def test_cli_errors(tmp_path, capsys):
    assert main(["--field", "sdf", "--data", str(tmp_path)]) == 2
    assert "trainable fields: cdf, cdflow" in capsys.readouterr().err
    assert main(["--field", "cdf", "--preset", "huge", "--data", str(tmp_path)]) == 2
    assert "valid presets: tiny, default, fast, link, link-cdf, paper" in capsys.readouterr().err
    assert main(["--field", "cdf", "--data", str(tmp_path / "none")]) == 2
    assert "python -m cdflow_drake.sampling" in capsys.readouterr().err


def test_shipped_weights_load_and_have_cards():
    from cdflow_drake.fields.learned import WEIGHTS_DIR, load_network

    for field in ("cdf", "cdflow"):
        load_network.cache_clear()
        net = load_network(field)
        card = json.loads((WEIGHTS_DIR / f"{field}.json").read_text())
        assert card["n_parameters"] == net.n_parameters()
        assert card["seed"] == 0 and "command" in card


def test_prepare_targets_drops_and_truncates(tiny_data):
    from dataclasses import replace

    batch = load_batch(tiny_data, "train")
    preset = replace(get_preset("tiny"), target_range=(-0.3, 1.0), drop_below=-1.0)
    n_drop = int((batch.y_d < -1.0).sum())
    out = prepare_targets(load_batch(tiny_data, "train"), preset)
    assert len(out) == len(batch) - n_drop
    assert out.y_d.min() >= -0.3 and out.y_d.max() <= 1.0
    kept = batch.y_d >= -1.0
    assert torch.equal(out.y_d, batch.y_d[kept].clamp(-0.3, 1.0)) and torch.equal(out.q, batch.q[kept])


@pytest.mark.parametrize("name", ["tiny", "default", "fast", "paper"])
def test_every_preset_builds_both_networks(name):
    from cdflow_drake.train import PRESETS, build_model

    preset = PRESETS[name]
    for field in ("cdf", "cdflow"):
        net = build_model(field, preset)
        if preset.n_freqs is not None:
            assert net.config.n_freqs == preset.n_freqs
