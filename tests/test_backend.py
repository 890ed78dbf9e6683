"""Tests for the seam (myarm_hil.backend) and the in-process simulator behind ``sim://``
(myarm_hil.sim_backend.kinematic.KinematicSim).

Time is a SimClock shared by the test and the simulator: the test moves it by hand, so every
figure below is exact arithmetic of the integrator, not timing luck.
"""

from __future__ import annotations

import itertools
import math
import time
from typing import Any

import numpy as np
import pytest

from myarm_hil.backend import (
    BACKENDS,
    Backend,
    BackendBase,
    JointCommand,
    JointLimits,
    JointState,
    SimClock,
    UrlOptions,
    WallClock,
    open_backend,
    parse_url,
)
from myarm_hil.errors import ArmError, BackendError, BackendNotFound, ConfigError, NotConnected
from myarm_hil.kinematics import ArmModel
from myarm_hil.sim_backend.kinematic import KinematicSim

# A velocity that moves every joint, none of them toward a limit from home within a second.
DQ = np.array([0.3, -0.2, 0.25, 0.1, -0.3, 0.15, 0.4])


@pytest.fixture
def clock() -> SimClock:
    return SimClock()


def _sim(model: ArmModel, clock: SimClock, **kwargs: Any) -> KinematicSim:
    sim = KinematicSim(model, clock=clock, **kwargs)
    sim.connect()
    return sim


def _cmd(q: np.ndarray, dq: np.ndarray, valid_for: float, t: float) -> JointCommand:
    return JointCommand(q + dq * valid_for, dq, valid_for, t, period=0.05)


# ------------------------------------------------------------------ open_backend and URLs


def test_open_backend_sim_satisfies_the_protocol(model: ArmModel, clock: SimClock) -> None:
    b = open_backend("sim://", model=model, clock=clock)
    assert isinstance(b, KinematicSim)
    assert isinstance(b, Backend)
    assert b.url == "sim://"
    assert b.n_joints == model.n == 7
    with b:
        s = b.read()
    assert isinstance(s, JointState)
    np.testing.assert_array_equal(s.q, model.home_q)
    np.testing.assert_array_equal(s.dq, np.zeros(7))
    assert s.gripper == 1.0
    assert s.t == 0.0
    assert s.healthy and s.faults == ()


def test_backend_table_names_importable_classes() -> None:
    assert "sim" in BACKENDS
    for scheme, (module, cls) in BACKENDS.items():
        assert module.startswith("myarm_hil."), scheme
        assert cls.isidentifier(), scheme


@pytest.mark.parametrize("url", ["nope://", "nope:///dev/ttyUSB0?baud=9600", "lin://bus0"])
def test_unknown_scheme_raises_backend_not_found(model: ArmModel, url: str) -> None:
    with pytest.raises(BackendNotFound) as info:
        open_backend(url, model=model)
    err = info.value
    assert isinstance(err, NotImplementedError)
    assert isinstance(err, BackendError) and isinstance(err, ArmError)
    msg = str(err)
    assert repr(url) in msg
    assert "known schemes" in msg
    for scheme in BACKENDS:
        assert f"{scheme}://" in msg


@pytest.mark.parametrize("url", ["", "sim", "/dev/ttyAMA0", "ttyUSB0"])
def test_url_without_scheme_is_a_config_error(model: ArmModel, url: str) -> None:
    with pytest.raises(ConfigError) as info:
        open_backend(url, model=model)
    assert info.value.file == "--backend"
    assert "scheme://" in str(info.value)
    assert not isinstance(info.value, BackendNotFound)


def test_parse_url_splits_scheme_path_and_options() -> None:
    assert parse_url("sim://") == ("sim", "", {})
    assert parse_url("sim://?lag=0.02&latency=0.01") == ("sim", "", {"lag": "0.02", "latency": "0.01"})
    assert parse_url("serial:///dev/ttyAMA0?baud=115200") == ("serial", "/dev/ttyAMA0", {"baud": "115200"})
    assert parse_url("socket://localhost:7000") == ("socket", "localhost:7000", {})


def test_sim_url_q0_home_zero_and_degrees(model: ArmModel, clock: SimClock) -> None:
    for url, expected in (
        ("sim://", model.home_q),
        ("sim://?q0=home", model.home_q),
        ("sim://?q0=zero", np.zeros(7)),
        ("sim://?q0=10,-20,30,-40,50,-60,70", np.radians([10, -20, 30, -40, 50, -60, 70])),
    ):
        with open_backend(url, model=model, clock=clock) as b:
            np.testing.assert_allclose(b.read().q, expected, rtol=0, atol=1e-15, err_msg=url)
        assert b.url == url


def test_sim_url_q0_outside_the_limits_starts_clamped(model: ArmModel, clock: SimClock) -> None:
    with open_backend("sim://?q0=170,0,0,-90,0,-90,0", model=model, clock=clock) as b:
        q = b.read().q
    assert q[0] == pytest.approx(model.q_max[0])
    assert np.all(q >= model.q_min) and np.all(q <= model.q_max)


def test_sim_url_timing_options(model: ArmModel, clock: SimClock) -> None:
    b = open_backend("sim://?lag=0.02&latency=0.01&gripper_time=1.5", model=model, clock=clock)
    assert isinstance(b, KinematicSim)
    assert (b.lag, b.latency, b.gripper_time) == (0.02, 0.01, 1.5)
    d = open_backend("sim://", model=model, clock=clock)
    assert isinstance(d, KinematicSim)
    assert (d.lag, d.latency, d.gripper_time) == (0.0, 0.0, 0.5)


@pytest.mark.parametrize(
    ("query", "key"),
    [
        ("q0=up", "q0"),
        ("q0=1,2,3", "q0"),
        ("q0=1,2,3,4,5,6,7,8", "q0"),
        ("q0=1,2,3,x,5,6,7", "q0"),
        ("lag=abc", "lag"),
        ("lag=-0.1", "lag"),
        ("lag=nan", "lag"),
        ("lag=inf", "lag"),
        ("latency=11", "latency"),
        ("latency=fast", "latency"),
        ("gripper_time=-1", "gripper_time"),
        ("speed=2", "speed"),
        ("lag=0.01&Latency=0.02", "Latency"),
    ],
)
def test_sim_url_bad_options_raise_config_error(model: ArmModel, query: str, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        open_backend(f"sim://?{query}", model=model)
    assert info.value.file == "--backend"
    assert info.value.key == key
    assert key in str(info.value)


def test_unknown_option_error_lists_the_allowed_ones(model: ArmModel) -> None:
    with pytest.raises(ConfigError) as info:
        open_backend("sim://?speed=2", model=model)
    for allowed in ("q0", "lag", "latency", "gripper_time"):
        assert allowed in str(info.value)


@pytest.mark.parametrize("query", ["lag=", "bogus"])
def test_sim_url_option_without_value_is_rejected(model: ArmModel, query: str) -> None:
    with pytest.raises(ConfigError):
        open_backend(f"sim://?{query}", model=model)


# ------------------------------------------------------------------ lifecycle


def test_use_before_connect_raises_not_connected(model: ArmModel, clock: SimClock) -> None:
    sim = KinematicSim(model, clock=clock)
    cmd = _cmd(model.home_q, DQ, 0.1, 0.0)
    for call in (sim.read, lambda: sim.write(cmd), sim.hold, lambda: sim.set_gripper(0.5)):
        with pytest.raises(NotConnected, match="connect"):
            call()
    assert issubclass(NotConnected, BackendError)
    assert sim.commands_received == 0


def test_context_manager_connects_and_closes(model: ArmModel, clock: SimClock) -> None:
    sim = KinematicSim(model, clock=clock)
    with sim as entered:
        assert entered is sim
        assert sim.read().t == 0.0
    with pytest.raises(NotConnected):
        sim.read()
    with pytest.raises(NotConnected):
        sim.write(_cmd(model.home_q, DQ, 0.1, 0.0))


def test_context_manager_closes_on_error(model: ArmModel, clock: SimClock) -> None:
    sim = KinematicSim(model, clock=clock)
    with pytest.raises(RuntimeError, match="boom"), sim:
        sim.read()
        raise RuntimeError("boom")
    with pytest.raises(NotConnected):
        sim.read()


def test_reconnect_after_close_works(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    sim.close()
    sim.connect()
    clock.t = 0.5
    s = sim.read()
    assert s.t == 0.5
    np.testing.assert_array_equal(s.q, model.home_q)


def test_close_drops_the_active_command(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    sim.write(_cmd(model.home_q, DQ, 0.1, 0.0))
    sim.close()
    sim.connect()
    clock.t = 0.05
    np.testing.assert_array_equal(sim.read().q, model.home_q)


def test_bad_q0_to_the_constructor_is_a_backend_error(model: ArmModel) -> None:
    with pytest.raises(BackendError, match="7 values"):
        KinematicSim(model, q0=np.zeros(6))


# ------------------------------------------------------------------ integration


def test_no_command_no_motion(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    clock.t = 3.0
    s = sim.read()
    assert s.t == 3.0
    np.testing.assert_array_equal(s.q, model.home_q)
    np.testing.assert_array_equal(s.dq, np.zeros(7))


def test_forward_euler_is_exact(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    q0 = sim.read().q
    sim.write(_cmd(q0, DQ, 0.1, 0.0))
    assert sim.commands_received == 1
    clock.t = 0.05
    s = sim.read()
    np.testing.assert_array_equal(s.q, q0 + DQ * 0.05)
    np.testing.assert_array_equal(s.dq, DQ)
    assert s.t == 0.05


def test_a_stream_of_commands_integrates_each_for_its_period(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    q = sim.read().q
    expected = q.copy()
    rng = np.random.default_rng(3)
    for k in range(20):
        dq = rng.uniform(-0.5, 0.5, 7)
        sim.write(_cmd(q, dq, 0.1, clock.t))
        clock.t = round((k + 1) * 0.05, 10)
        expected = expected + dq * 0.05
        s = sim.read()
        np.testing.assert_allclose(s.q, expected, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(s.dq, dq)
        q = s.q
    assert sim.commands_received == 20


def test_a_newer_command_replaces_the_older(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    q0 = sim.read().q
    sim.write(_cmd(q0, DQ, 0.1, 0.0))
    clock.t = 0.05
    sim.write(_cmd(q0, -DQ, 0.1, 0.05))
    clock.t = 0.1
    s = sim.read()
    np.testing.assert_allclose(s.q, q0, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(s.dq, -DQ)


def test_watchdog_stops_the_joints_after_valid_for(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    q0 = sim.read().q
    sim.write(_cmd(q0, DQ, 0.1, 0.0))
    clock.t = 0.05
    sim.read()
    clock.t = 1.05
    s = sim.read()
    np.testing.assert_allclose(s.q, q0 + DQ * 0.1, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(s.dq, np.zeros(7))
    clock.t = 5.0
    np.testing.assert_array_equal(sim.read().q, s.q)


@pytest.mark.parametrize("latency", [0.0, 0.05])
def test_watchdog_fires_even_without_reads_in_between(
    model: ArmModel, clock: SimClock, latency: float
) -> None:
    sim = _sim(model, clock, latency=latency)
    q0 = sim.read().q
    sim.write(_cmd(q0, DQ, 0.1, 0.0))
    clock.t = 1.0
    s = sim.read()
    np.testing.assert_allclose(s.q, q0 + DQ * 0.1, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(s.dq, np.zeros(7))


def test_clamped_joint_stops_and_reports_zero_speed(model: ArmModel, clock: SimClock) -> None:
    q0 = model.home_q.copy()
    q0[0] = model.q_max[0] - 0.01
    q0[3] = model.q_min[3] + 0.02
    sim = _sim(model, clock, q0=q0)
    dq = np.zeros(7)
    dq[0], dq[3], dq[2] = 0.5, -0.5, 0.1
    sim.write(_cmd(q0, dq, 0.2, 0.0))
    clock.t = 0.1
    s = sim.read()
    assert s.q[0] == model.q_max[0]
    assert s.q[3] == model.q_min[3]
    assert s.dq[0] == 0.0 and s.dq[3] == 0.0
    assert s.q[2] == pytest.approx(0.1 * 0.1, abs=1e-15)
    assert s.dq[2] == 0.1
    assert np.all(s.q >= model.q_min) and np.all(s.q <= model.q_max)
    # Moving back in from the limit is allowed.
    sim.write(_cmd(s.q, -dq, 0.1, 0.1))
    clock.t = 0.15
    s2 = sim.read()
    assert s2.q[0] == pytest.approx(model.q_max[0] - 0.025, abs=1e-15)
    assert s2.dq[0] == -0.5


def test_latency_delays_the_command(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock, latency=0.03)
    q0 = sim.read().q
    sim.write(_cmd(q0, DQ, 0.1, 0.0))
    clock.t = 0.02
    s = sim.read()
    np.testing.assert_array_equal(s.q, q0)
    np.testing.assert_array_equal(s.dq, np.zeros(7))
    clock.t = 0.05
    s = sim.read()
    np.testing.assert_allclose(s.q, q0 + DQ * 0.02, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(s.dq, DQ)
    # Valid for 0.1 s from the moment it took effect (0.03 … 0.13).
    clock.t = 0.5
    s = sim.read()
    np.testing.assert_allclose(s.q, q0 + DQ * 0.1, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(s.dq, np.zeros(7))


def test_latency_keeps_the_order_of_commands(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock, latency=0.05)
    q0 = sim.read().q
    sim.write(_cmd(q0, DQ, 0.1, 0.0))
    clock.t = 0.025
    sim.write(_cmd(q0, -2.0 * DQ, 0.1, 0.025))
    clock.t = 0.1
    # DQ from 0.05 to 0.075, then -2 DQ from 0.075 to 0.1.
    s = sim.read()
    np.testing.assert_allclose(s.q, q0 + DQ * 0.025 - 2.0 * DQ * 0.025, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(s.dq, -2.0 * DQ)


def test_lag_is_a_first_order_velocity_response(model: ArmModel, clock: SimClock) -> None:
    tau = 0.1
    sim = _sim(model, clock, lag=tau)
    q0 = sim.read().q
    sim.write(_cmd(q0, DQ, 5.0, 0.0))
    qs, dqs = [q0], [np.zeros(7)]
    for k in range(1, 21):
        clock.t = k * 0.01
        s = sim.read()
        qs.append(s.q)
        dqs.append(s.dq)
    # After one time constant: 1 - 1/e ≈ 63 % of the command.
    np.testing.assert_allclose(dqs[10], DQ * (1.0 - math.exp(-1.0)), rtol=1e-9)
    np.testing.assert_allclose(dqs[20], DQ * (1.0 - math.exp(-2.0)), rtol=1e-9)
    # q integrates the lagged speed: q(t) = q0 + dq (t − τ (1 − e^(−t/τ))).
    for k in (5, 10, 20):
        t = k * 0.01
        np.testing.assert_allclose(
            qs[k] - q0, DQ * (t - tau * (1.0 - math.exp(-t / tau))), rtol=1e-4, atol=1e-12
        )
    # Smooth: speed grows monotonically toward the command, q moves monotonically.
    steps = np.diff(np.array(qs), axis=0) * np.sign(DQ)
    assert np.all(steps > 0)
    assert np.all(np.diff(np.abs(np.array(dqs)), axis=0) > 0)
    assert np.all(np.abs(dqs[-1]) < np.abs(DQ))


def test_lag_decays_after_the_watchdog(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock, lag=0.05)
    q0 = sim.read().q
    sim.write(_cmd(q0, DQ, 0.5, 0.0))
    clock.t = 0.5
    s = sim.read()
    np.testing.assert_allclose(s.dq, DQ * (1.0 - math.exp(-10.0)), rtol=1e-9)
    clock.t = 0.55
    s = sim.read()
    np.testing.assert_allclose(s.dq, DQ * (1.0 - math.exp(-10.0)) * math.exp(-1.0), rtol=1e-9)
    clock.t = 2.0
    s = sim.read()
    assert np.all(np.abs(s.dq) < 1e-10)


def test_hold_stops_immediately(model: ArmModel, clock: SimClock) -> None:
    for lag, latency in ((0.0, 0.0), (0.05, 0.0), (0.0, 0.05)):
        clk = SimClock()
        sim = _sim(model, clk, lag=lag, latency=latency)
        q0 = sim.read().q
        sim.write(_cmd(q0, DQ, 1.0, 0.0))
        clk.t = 0.1
        sim.write(_cmd(q0, DQ, 1.0, 0.1))  # still pending when the latency is on
        sim.hold()
        held = sim.read()
        np.testing.assert_array_equal(held.dq, np.zeros(7))
        clk.t = 1.0
        later = sim.read()
        np.testing.assert_array_equal(later.q, held.q)
        np.testing.assert_array_equal(later.dq, np.zeros(7))
        if latency == 0.0:
            assert np.all(np.abs(held.q - q0) > 0), (lag, latency)


def test_gripper_moves_at_its_rate(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock, gripper_time=0.5)
    assert sim.read().gripper == 1.0
    sim.set_gripper(0.0)
    for t, opening in ((0.1, 0.8), (0.25, 0.5), (0.4, 0.2), (0.5, 0.0), (2.0, 0.0)):
        clock.t = t
        assert sim.read().gripper == pytest.approx(opening, abs=1e-12), t
    sim.set_gripper(0.6)
    clock.t = 2.15
    assert sim.read().gripper == pytest.approx(0.3, abs=1e-12)
    clock.t = 3.0
    assert sim.read().gripper == pytest.approx(0.6, abs=1e-12)


def test_gripper_time_zero_is_instant(model: ArmModel, clock: SimClock) -> None:
    sim = open_backend("sim://?gripper_time=0", model=model, clock=clock)
    with sim:
        sim.set_gripper(0.25)
        clock.t = 0.001
        assert sim.read().gripper == 0.25


def test_gripper_does_not_move_the_joints(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    sim.set_gripper(0.0)
    clock.t = 1.0
    np.testing.assert_array_equal(sim.read().q, model.home_q)


@pytest.mark.parametrize("opening", [-0.01, 1.01, math.nan, math.inf])
def test_bad_gripper_value_raises(model: ArmModel, clock: SimClock, opening: float) -> None:
    sim = _sim(model, clock)
    with pytest.raises(BackendError, match="gripper"):
        sim.set_gripper(opening)
    clock.t = 1.0
    assert sim.read().gripper == 1.0


@pytest.mark.parametrize(
    "dq",
    [
        np.zeros(6),
        np.zeros(8),
        np.zeros((7, 1)),
        np.array([0.1, 0, 0, math.nan, 0, 0, 0]),
        np.array([0, 0, 0, 0, 0, 0, math.inf]),
    ],
    ids=["6", "8", "7x1", "nan", "inf"],
)
def test_bad_command_raises_and_is_not_applied(model: ArmModel, clock: SimClock, dq: np.ndarray) -> None:
    sim = _sim(model, clock)
    with pytest.raises(BackendError, match="finite"):
        sim.write(JointCommand(model.home_q, dq, 0.1, 0.0, period=0.05))
    assert sim.commands_received == 0
    clock.t = 0.05
    np.testing.assert_array_equal(sim.read().q, model.home_q)


def test_read_returns_copies(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    s = sim.read()
    s.q[:] = 99.0
    s.dq[:] = 99.0
    s2 = sim.read()
    np.testing.assert_array_equal(s2.q, model.home_q)
    np.testing.assert_array_equal(s2.dq, np.zeros(7))


def test_joint_values_are_frozen() -> None:
    s = JointState(np.zeros(7), np.zeros(7), 1.0, 0.0, ("overcurrent",))
    assert not s.healthy
    with pytest.raises(AttributeError):
        s.t = 1.0  # type: ignore[misc]
    c = JointCommand(np.zeros(7), np.zeros(7), 0.1, 0.0, period=0.05)
    with pytest.raises(AttributeError):
        c.valid_for = 1.0  # type: ignore[misc]


# ------------------------------------------------------------------ clocks


def test_sim_clock_jumps_and_never_goes_back() -> None:
    c = SimClock()
    assert c.now() == 0.0
    c.sleep_until(2.5)
    assert c.now() == 2.5
    c.sleep_until(1.0)
    assert c.now() == 2.5


def test_wall_clock_is_monotonic_and_starts_near_zero() -> None:
    c = WallClock()
    first = c.now()
    assert 0.0 <= first < 0.5
    samples = [c.now() for _ in range(1000)]
    assert all(b >= a for a, b in itertools.pairwise(samples))
    assert samples[0] >= first


def test_wall_clock_sleep_until_waits() -> None:
    c = WallClock()
    target = c.now() + 0.05
    start = time.monotonic()
    c.sleep_until(target)
    waited = time.monotonic() - start
    assert c.now() >= target
    assert 0.045 <= waited < 0.5
    start = time.monotonic()
    c.sleep_until(c.now() - 1.0)  # in the past: no wait
    assert time.monotonic() - start < 0.01


def test_sim_runs_on_a_wall_clock(model: ArmModel) -> None:
    clock = WallClock()
    sim = KinematicSim(model, clock=clock)
    with sim:
        q0 = sim.read().q
        sim.write(_cmd(q0, DQ, 0.5, clock.now()))
        clock.sleep_until(clock.now() + 0.05)
        s = sim.read()
    moved = (s.q - q0) / DQ
    assert np.all(moved >= 0.045) and np.all(moved < 0.5)
    np.testing.assert_allclose(moved, moved[0], rtol=1e-9)


@pytest.mark.parametrize(
    ("url", "inside"),
    [
        ("sim://", True),
        ("sim://?lag=0.02", True),
        ("can://virtual/arm0", True),
        ("can://virtual/arm0?emulator=0", False),
        ("can://socketcan/can0", False),
        ("emulator://", False),
        ("serial:///dev/ttyAMA0", False),
    ],
)
def test_in_process_tells_which_urls_may_run_on_simulated_time(url: str, inside: bool) -> None:
    from myarm_hil.backend import in_process

    assert in_process(url) is inside


# ------------------------------------------------------------------ the template and the URL options


class _Leading(BackendBase):
    """A backend whose targets lead by the period: records what reaches its ``_write``."""

    leads_by_period = True

    def __init__(self, model: ArmModel) -> None:
        super().__init__("test://", model.n, JointLimits(model.q_min, model.q_max, model.dq_max))
        self.written: list[JointCommand] = []
        self.closes = 0

    def _connect(self) -> None:
        pass

    def _close(self) -> None:
        self.closes += 1

    def _write(self, command: JointCommand) -> None:
        self.written.append(command)


@pytest.mark.parametrize(
    ("valid_for", "period", "match"),
    [
        (math.nan, 0.05, "valid_for"),
        (-0.1, 0.05, "valid_for"),
        (0.1, math.inf, "period"),
        (0.1, 0.0, "period"),
        (0.1, -0.05, "period"),
    ],
)
def test_the_template_refuses_bad_timing_before_the_backend_sees_it(
    model: ArmModel, valid_for: float, period: float, match: str
) -> None:
    b = _Leading(model)
    with b:
        with pytest.raises(BackendError, match=match):
            b.write(JointCommand(model.home_q, np.zeros(7), valid_for, 0.0, period=period))
        b.write(JointCommand(model.home_q.tolist(), np.zeros(7), 0.1, 0.0, period=0.05))  # type: ignore[arg-type]
    assert len(b.written) == 1 and b.written[0].q.dtype == np.float64
    b.close()
    assert b.closes == 2  # every close reaches the backend; the second one is harmless


def test_a_simulator_takes_a_zero_period_and_validity(model: ArmModel, clock: SimClock) -> None:
    # (the DM motor emulator stops its arm so: nothing leads by the period there)
    sim = _sim(model, clock)
    sim.write(JointCommand(model.home_q, np.zeros(7), 0.0, 0.0, period=0.0))
    assert sim.commands_received == 1


def test_limits_simulated_and_truth_are_in_the_protocol(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    assert sim.simulated
    np.testing.assert_array_equal(sim.limits.q_min, model.q_min)
    np.testing.assert_array_equal(sim.limits.q_max, model.q_max)
    assert np.all(np.isinf(sim.limits.dq_max))  # the integrator follows any velocity
    with pytest.raises(ValueError):
        sim.limits.q_min[0] = 0.0  # read-only
    q, dq = sim.truth()
    np.testing.assert_array_equal(q, model.home_q)
    np.testing.assert_array_equal(dq, np.zeros(7))
    assert sim.report() == {}
    real = _Leading(model)
    assert not real.simulated
    with pytest.raises(BackendError, match="truth"):
        real.truth()


def test_joint_limits_narrow_and_refuse_an_empty_range(model: ArmModel) -> None:
    limits = JointLimits(model.q_min, model.q_max, model.dq_max)
    narrow = limits.narrowed(model.q_min + 0.1, model.q_max + 1.0)
    np.testing.assert_array_equal(narrow.q_min, model.q_min + 0.1)
    np.testing.assert_array_equal(narrow.q_max, model.q_max)
    np.testing.assert_array_equal(narrow.clip(model.q_min), model.q_min + 0.1)
    with pytest.raises(ValueError):
        limits.narrowed(model.q_max + 0.1, model.q_max + 1.0)
    with pytest.raises(ValueError):
        JointLimits(model.q_min, model.q_max[:6], model.dq_max)


def test_reconnect_is_close_then_connect(model: ArmModel, clock: SimClock) -> None:
    sim = _sim(model, clock)
    sim.inject("disconnect")
    with pytest.raises(ArmError, match="link lost"):
        sim.read()
    sim.reconnect()
    assert sim.read().healthy


def test_an_option_given_twice_is_refused(model: ArmModel) -> None:
    with pytest.raises(ConfigError, match="given twice") as info:
        open_backend("sim://?lag=0.1&lag=0.2", model=model)
    assert info.value.key == "lag"


def test_the_unknown_option_error_names_the_backend_and_the_allowed_keys(model: ArmModel) -> None:
    with pytest.raises(ConfigError) as info:
        open_backend("serial:///dev/ttyAMA0?lead=0.05", model=model)
    msg = str(info.value)
    assert info.value.key == "lead" and "unknown serial:// option" in msg
    for allowed in ("baud", "timeout", "retries", "full_speed_deg_s", "lead_periods"):
        assert allowed in msg


def test_url_options_types_bounds_and_defaults() -> None:
    o = UrlOptions("x://target?n=1e3&i=7&f=yes&c=b&t=text", ("n", "i", "f", "c", "t", "absent"))
    assert (o.scheme, o.target) == ("x", "target")
    assert o.number("n", 0.0, 0.0, 1e4, "s") == 1000.0
    assert o.integer("n", 0, 0, 10_000) == 1000
    assert o.integer("i", 0, 0, 10) == 7
    assert o.flag("f", False) is True
    assert o.choice("c", "a", ("a", "b")) == "b"
    assert o.text("t", "") == "text"
    assert o.number("absent", 2.5, 0.0, 1.0) == 2.5  # the owner's default, as given
    assert o.number("absent", None, 0.0, 1.0) is None
    assert "absent" not in o and "n" in o
    for call, key in (
        (lambda: o.number("n", 0.0, 0.0, 10.0, "s"), "n"),
        (lambda: o.integer("t", 0, 0, 10), "t"),
        (lambda: o.flag("t", False), "t"),
        (lambda: o.choice("t", "a", ("a", "b")), "t"),
    ):
        with pytest.raises(ConfigError) as info:
            call()
        assert info.value.key == key and info.value.file == "--backend"
    with pytest.raises(ConfigError, match="whole number"):
        UrlOptions("x://?i=1.5", ("i",)).integer("i", 0, 0, 10)


def test_in_process_refuses_a_malformed_emulator_flag() -> None:
    from myarm_hil.backend import in_process

    with pytest.raises(ConfigError, match="emulator"):
        in_process("can://virtual/arm0?emulator=maybe")
