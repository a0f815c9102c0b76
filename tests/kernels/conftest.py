from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from kernels_sim import SimData, simulate  # noqa: E402


@pytest.fixture(scope="session")
def c_road_paper() -> SimData:
    """C road, 36 km/h, paper noise 0.001 m/s^2, 40 s."""
    return simulate(40.0, 10.0, "C", 0.001, seed=11)


@pytest.fixture(scope="session")
def c_road_realistic() -> SimData:
    """C road, 36 km/h, realistic noise 0.03 m/s^2, 40 s."""
    return simulate(40.0, 10.0, "C", 0.03, seed=12)
