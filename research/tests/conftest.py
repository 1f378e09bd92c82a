"""Fixtures of the research tools' tests (``python3 -m pytest research/tests``): MBM data from the installed
location (never downloaded)."""

from __future__ import annotations

import pytest
import torch

import motionbenchmaker_data as mbm

torch.set_num_threads(2)


@pytest.fixture(scope="session")
def box_problem():
    return mbm.load_problem("box_panda", 1)
