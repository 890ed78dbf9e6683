"""Bring-up's speed measurement (``check --move``) against the firmware emulator: the full-scale
speed it reports is the emulator's configured one, at low and high settings, measured on the
constant-velocity part of the wiggle from timestamped readings (so a loaded machine's late
readings and the servo's acceleration phases do not bias it)."""

from __future__ import annotations

import pytest

from myarm_hil.backend import WallClock, open_backend
from myarm_hil.config import load_robot
from myarm_hil.driver.backend import MyArmBackend
from myarm_hil.driver.bringup import bring_up_report

MODEL = load_robot()

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("full_speed_deg_s", [60.0, 100.0, 180.0])
def test_the_wiggle_measures_the_configured_full_speed(full_speed_deg_s: float) -> None:
    # The emulator's default query delay (20 ms, as the real controller): the read pattern a
    # user of `check --move` gets.
    url = f"emulator://?full_speed_deg_s={full_speed_deg_s:g}"
    backend = open_backend(url, model=MODEL, clock=WallClock())
    assert isinstance(backend, MyArmBackend)
    with backend:
        report = bring_up_report(backend, move=True, samples=5)
    wiggle = report["wiggle"]
    assert "error" not in wiggle, wiggle
    assert wiggle["implied_full_speed_deg_s"] == pytest.approx(full_speed_deg_s, rel=0.05), wiggle
    # It says how it was measured: the method, the readings used, the range and the uncertainty.
    assert "fit" in wiggle["method"]
    assert wiggle["samples_used"] >= 6
    assert wiggle["samples_used"] <= wiggle["samples"]
    assert wiggle["range_deg"] == pytest.approx([-2.0, 2.0])
    assert 0.0 <= wiggle["implied_full_speed_uncertainty_deg_s"] < 0.05 * full_speed_deg_s
