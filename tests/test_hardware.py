"""Bring-up on a real arm. Skipped unless ``pytest --hardware-url URL`` is given (conftest)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from myarm_hil.backend import WallClock, open_backend
from myarm_hil.config import load_robot
from myarm_hil.driver.backend import MyArmBackend
from myarm_hil.driver.bringup import bring_up_report

pytestmark = [pytest.mark.hardware, pytest.mark.timeout(120)]


@pytest.fixture
def arm(request: pytest.FixtureRequest) -> MyArmBackend:
    url = request.config.getoption("--hardware-url")
    backend = open_backend(url, model=load_robot(), clock=WallClock())
    assert isinstance(backend, MyArmBackend), "hardware tests drive the arm through our driver (serial://)"
    return backend


def test_bring_up(arm: MyArmBackend, request: pytest.FixtureRequest) -> None:
    move = bool(request.config.getoption("--hardware-move"))
    with arm:
        report = bring_up_report(arm, move=move)
        q = arm.read().q
    assert report["powered"] and report["fresh_mode"] == 1
    assert report["read_rate_hz"] > 5
    lo, hi = arm.limits.q_min, arm.limits.q_max
    assert np.all(q >= lo - math.radians(1)) and np.all(q <= hi + math.radians(1))
    if move:
        assert "error" not in report["wiggle"]
