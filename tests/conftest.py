"""Shared fixtures: MBM data from the installed location (never downloaded)."""

from __future__ import annotations

import pytest
import torch

import motionbenchmaker_data as mbm

torch.set_num_threads(2)


@pytest.fixture(scope="session")
def mbm_sets() -> list[str]:
    try:
        return mbm.list_sets()
    except mbm.DataNotFoundError as e:  # pragma: no cover - CI installs the data first
        pytest.fail(str(e))


@pytest.fixture(scope="session")
def box_problem():
    return mbm.load_problem("box_panda", 1)


@pytest.fixture(scope="session")
def box_oracle(box_problem):
    from cdflow_drake.oracle import DrakeOracle

    return DrakeOracle.for_problem(box_problem)
