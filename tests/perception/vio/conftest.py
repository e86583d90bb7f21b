"""Shared synthetic sequences (built once per test session: they cost seconds)."""

import pytest
from vio_synth import Trajectory, make_sequence


@pytest.fixture(scope="session")
def static_seq():
    """10 s: still for 1 s, then drone-like motion with fast yaw; 1 px feature noise."""
    return make_sequence(duration=10.0, seed=11, pixel_noise=1.0)


@pytest.fixture(scope="session")
def short_seq():
    """5 s like ``static_seq`` (for the tests that disturb the data)."""
    return make_sequence(duration=5.0, seed=13, pixel_noise=1.0)


@pytest.fixture(scope="session")
def moving_seq():
    """6 s of motion from the first frame on (no still phase)."""
    return make_sequence(duration=6.0, seed=12, traj=Trajectory(t_still=-10.0),
                         pixel_noise=1.0)
