"""The planners' presets: the exact option values of each (the benchmark's runs and their staleness check read
them by key), and the reactive presets as a composition of named option groups."""

from __future__ import annotations

import pytest

from cdflow_drake.planners import REACTIVE_PRESETS, TRAJOPT_PRESETS, ReactiveOptions, reactive

FIELD_MARGIN = {"m": 0.02, "rad": 0.05}
EXPECTED_REACTIVE = {
    "paper": {},
    "field": {
        "escapes": 5,
        "escape_growth": 1.0,
        "connect": 4,
        "max_steps": 4000,
        "lookahead": 2,
        "margin": FIELD_MARGIN,
        "u_max": 1.0,
        "row_conflict": "relax",
    },
    "field-robust": {
        "field_guard": True,
        "escapes": 5,
        "escape_growth": 1.0,
        "connect": 72,
        "plain_drives": 2,
        "max_steps": 24000,
        "dt": 0.08,
        "shortcut": True,
        "join_radius": 0.2,
        "lookahead": 2,
        "margin": FIELD_MARGIN,
        "row_conflict": "relax",
        "goal_approach": 0.05,
    },
    "robust": {
        "safety": True,
        "escapes": 5,
        "escape_growth": 1.0,
        "connect": 72,
        "plain_drives": 2,
        "max_steps": 24000,
        "dt": 0.08,
        "shortcut": True,
        "safety_check_every": 4,
        "join_radius": 0.2,
    },
}
EXPECTED_TRAJOPT = {
    "paper": {},
    "robust": {"init_path": "reactive", "exact_rounds": 4, "tol_du": 1e-2, "max_iter": 20, "trust_radius": 0.1},
    "field-robust": {
        "init_path": "field-reactive",
        "margin": FIELD_MARGIN,
        "between": 3,
        "link_rows": False,
        "w_acc": 1.0,
        "tol_du": 0.01,
        "max_iter": 10,
        "n_knots": 16,
    },
}


def _typed(x):
    """Values with their types (``1 == 1.0 == True`` in Python; an option's type is part of its value)."""
    if isinstance(x, dict):
        return {k: _typed(v) for k, v in x.items()}
    return (type(x).__name__, x)


def test_the_presets_hold_exactly_these_options():
    assert list(REACTIVE_PRESETS) == list(EXPECTED_REACTIVE)  # the order of --preset's choices
    assert _typed(REACTIVE_PRESETS) == _typed(EXPECTED_REACTIVE)
    assert _typed(TRAJOPT_PRESETS) == _typed(EXPECTED_TRAJOPT)
    for opts in REACTIVE_PRESETS.values():
        ReactiveOptions(**opts)


def test_the_reactive_presets_are_named_choices_of_option_groups():
    groups = reactive.OPTION_GROUPS
    assert list(groups) == ["guard", "strategy", "step", "refine", "rows", "approach"]
    names = set(ReactiveOptions.names())
    owned = {}
    for group, choices in groups.items():
        assert choices["paper"] == {}  # the paper's planner: the defaults
        for opts in choices.values():
            assert set(opts) <= names
            for key in opts:  # each option belongs to one group
                assert owned.setdefault(key, group) == group, key
    assert reactive.compose() == {} == REACTIVE_PRESETS["paper"]
    assert REACTIVE_PRESETS["field-robust"] == reactive.compose(
        guard="field-guard",
        strategy="connect-first",
        step="coarse",
        refine="shortcut-join",
        rows="learned-field",
        approach="hand-retreat",
    )
    assert list(REACTIVE_PRESETS["field-robust"]) == list(EXPECTED_REACTIVE["field-robust"])  # the default's order
    with pytest.raises(ValueError, match="unknown guard 'nope'; valid: paper, drake-filter, field-guard"):
        reactive.compose(guard="nope")
    with pytest.raises(TypeError):
        reactive.compose(speed="fast")
    a, b = reactive.compose(step="coarse"), reactive.compose(step="coarse")
    a["dt"] = 1.0
    assert b["dt"] == reactive.ROBUST_DT and reactive.STEPS["coarse"]["dt"] == reactive.ROBUST_DT
