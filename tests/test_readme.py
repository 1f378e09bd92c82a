"""The README's quickstart runs as written and gives the answers its comments print."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_the_readme_has_the_two_quickstart_blocks():
    blocks = python_blocks()
    assert len(blocks) == 2
    assert "import cdflow_drake as cd" in blocks[0] and "cd.plan(" in blocks[1]


@pytest.mark.slow
def test_the_readme_quickstart_runs_and_prints_its_comments():
    ns: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        for block in python_blocks():
            exec(compile(block, str(README), "exec"), ns)  # the README's own code
    lines = out.getvalue().splitlines()
    assert len(lines) == 5, lines
    # block 1: the field constraint is active at the answer; Drake: the target collides, the answer is free
    assert ns["field"].evaluate(ns["q_star"]).value[0] == pytest.approx(0.05, abs=2e-3)
    assert ns["oracle"].min_distance(ns["target"]).distance[0] == pytest.approx(-0.098, abs=1e-3)
    assert ns["oracle"].min_distance(ns["q_star"]).distance[0] > 0
    # block 2: the field-robust plan succeeds in the printed number of steps; its trajectory is executable
    result, timed = ns["result"], ns["timed"]
    assert lines[2] == "True True True"
    assert lines[3] == f"{result.steps} {result.track_error_rad} {result.failure_reason}" == "17 0.0 None"
    assert lines[4] == "1.71 True True" and timed.within_dynamic_limits and timed.collision_free
    np.testing.assert_allclose(timed.duration_s, 1.71, atol=5e-3)
