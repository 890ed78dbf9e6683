"""Bring-up's speed measurement (``check --move``) against the firmware emulator: the full-scale
speed it reports is the emulator's configured one, at low and high settings, measured on the
constant-velocity part of the wiggle from timestamped readings (so a loaded machine's late
readings and the servo's acceleration phases do not bias it); and ``check --dynamics``, the
arm's model (query time, full speed, servo acceleration) measured and written to a file that
``serial://`` reads."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from myarm_hil.backend import SimClock, WallClock, open_backend
from myarm_hil.config import load_robot
from myarm_hil.driver.backend import MyArmBackend
from myarm_hil.driver.bringup import bring_up_report, measure_dynamics
from myarm_hil.errors import ConfigError

MODEL = load_robot()

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("full_speed_deg_s", [60.0, 100.0, 180.0])
def test_the_wiggle_measures_the_configured_full_speed(full_speed_deg_s: float) -> None:
    # The emulator's default query delay (20 ms, as the real controller): the read pattern a
    # user of `check --move` gets. The driver and the firmware by direct calls in simulated
    # time: on the pty in wall time a loaded machine left 5 readings in the fastest wiggle's
    # cruise (a verdict the scheduler decided); the pty run is the test below.
    url = f"emulator://?pty=0&full_speed_deg_s={full_speed_deg_s:g}"
    backend = open_backend(url, model=MODEL, clock=SimClock())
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


def test_the_wiggle_on_a_real_pty_in_wall_time_measures_the_speed() -> None:
    # The slowest setting: the most readings in each cruise, so the fit has enough even when
    # the machine is loaded; the bound is the one the fit states, not a count of readings.
    backend = open_backend("emulator://?full_speed_deg_s=60", model=MODEL, clock=WallClock())
    assert isinstance(backend, MyArmBackend)
    with backend:
        wiggle = bring_up_report(backend, move=True, samples=5)["wiggle"]
    assert "error" not in wiggle, wiggle
    assert "fit" in wiggle["method"] and wiggle["samples_used"] >= 3, wiggle
    assert wiggle["implied_full_speed_deg_s"] == pytest.approx(60.0, rel=0.10), wiggle


@pytest.mark.parametrize(
    ("query", "full_speed", "accel"), [(0.02, 180.0, 600.0), (0.03, 150.0, 400.0), (0.01, 90.0, 1200.0)]
)
def test_check_dynamics_recovers_the_emulators_query_time_speed_and_acceleration(
    query: float, full_speed: float, accel: float
) -> None:
    # The driver and the firmware by direct calls, in simulated time: the measurement is exact
    # to its method, whatever the machine is doing.
    url = (
        f"emulator://?pty=0&query_delay={query:g}&full_speed_deg_s={full_speed:g}&max_accel_deg_s2={accel:g}"
    )
    backend = open_backend(url, model=MODEL, clock=SimClock())
    assert isinstance(backend, MyArmBackend)
    with backend:
        d = measure_dynamics(backend)
    assert "error" not in d, d
    assert d["query_time_s"] == pytest.approx(query, rel=0.1)
    assert d["full_speed_deg_s"] == pytest.approx(full_speed, rel=0.1)
    assert d["servo_accel_deg_s2"] == pytest.approx(accel, rel=0.1)
    assert d["command_delay_s"] == pytest.approx(0.0, abs=0.005)
    # each figure with its uncertainty, and the options that set the model
    assert 0.0 <= d["full_speed_uncertainty_deg_s"] < 0.05 * full_speed
    assert 0.0 <= d["servo_accel_uncertainty_deg_s2"] < 0.5 * accel
    assert d["url_options"].startswith(f"query_time={query:.4f}&")


def test_a_measured_dynamics_file_is_the_serial_backends_model(tmp_path: Path) -> None:
    f = tmp_path / "dyn.toml"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "myarm_hil.cli",
            "check",
            "--backend",
            "emulator://?pty=0&query_delay=0.03&full_speed_deg_s=150&max_accel_deg_s2=400",
            "--dynamics",
            "--out",
            str(f),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert "servo acceleration" in out.stdout and f"dynamics={f}" in out.stdout
    backend = open_backend(f"serial:///dev/null?dynamics={f}", model=MODEL)  # built, not opened
    dyn = backend.dynamics
    assert dyn.read_delay == pytest.approx(0.03, rel=0.1)
    assert dyn.max_accel == pytest.approx(math.radians(400.0), rel=0.1)
    assert "measured" in dyn.source and "max_accel_deg_s2=395" in dyn.model_url
    # a broken file is one error naming the file and the key
    f.write_text("[dynamics]\nquery_time_s = 0.03\n")
    with pytest.raises(ConfigError, match="full_speed_deg_s"):
        open_backend(f"serial:///dev/null?dynamics={f}", model=MODEL)
    bad = subprocess.run(
        [sys.executable, "-m", "myarm_hil.cli", "check", "--backend", "emulator://?pty=0", "--out", str(f)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode != 0 and "Traceback" not in bad.stderr and "--dynamics" in bad.stderr
