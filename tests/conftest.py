import numpy as np
import pytest

from problems.frames import motion_frames
from problems.registry import get_problem


@pytest.fixture(scope="session")
def salute():
    return get_problem("salute")


@pytest.fixture(scope="session")
def salute_frames(salute):
    return motion_frames(salute.model, salute.motion)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
