"""Backends that answer late: their stated dynamics, the loop's prediction over them, the
emulator played by direct calls in simulated time, and the task's bounds on those backends."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from myarm_hil.backend import Dynamics, JointCommand, SimClock, in_process, open_backend
from myarm_hil.config import DATA_DIR, load_robot, load_scene, load_supervisor
from myarm_hil.driver.backend import WireDither
from myarm_hil.driver.protocol import nearest_on_wire
from myarm_hil.errors import LinkTimeout, PlanError
from myarm_hil.rigs import EmulatedArmBackend
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.dry_run import model_backend, sim_backend
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.predict import Predictor, lag_command, response

pytestmark = pytest.mark.timeout(300)

MODEL = load_robot()
SCENE = load_scene()
CFG = load_supervisor()


def test_the_lag_response_is_the_simulators_integration() -> None:
    sim = KinematicSim(MODEL, lag=0.03)
    rng = np.random.default_rng(1)
    v0 = np.zeros(7)
    with sim:
        for k in range(5):
            u = rng.uniform(-0.5, 0.5, 7)
            sim.write(JointCommand(sim.read().q, u, 1.0, 0.0, period=0.05))
            q_before, v_before = sim.truth()
            sim.clock.sleep_until(sim.clock.now() + 0.05)
            q_after, v_after = sim.truth()
            dq, v = response(v_before if k else v0, u, 0.05, 0.03, math.inf)
            # the simulator integrates in 1 ms trapezoid steps: agreement to its error
            np.testing.assert_allclose(q_after - q_before, dq, atol=2e-6)
            np.testing.assert_allclose(v_after, v, atol=1e-12)


def test_the_lag_command_averages_the_wanted_velocity_over_the_period() -> None:
    v_now, v_want = np.array([0.3, -0.2, 0.0]), np.array([0.5, 0.1, -0.4])
    u = lag_command(v_want, v_now, 0.05, 0.03)
    dq, _ = response(v_now, u, 0.05, 0.03, math.inf)
    np.testing.assert_allclose(dq / 0.05, v_want, rtol=1e-12)
    assert lag_command(v_want, v_now, 0.05, 0.0) is v_want


def test_an_accel_bounded_servo_ramps_then_holds() -> None:
    dq, v = response(np.array([0.0, 1.0]), np.array([1.0, 1.0]), 0.2, 0.0, 10.0)
    # 0 → 1 rad/s in 0.1 s at 10 rad/s² (0.05 rad), then 0.1 s at 1 rad/s; the other at 1 rad/s
    np.testing.assert_allclose(dq, [0.15, 0.2])
    np.testing.assert_allclose(v, [1.0, 1.0])


def test_the_prediction_is_where_the_simulated_arm_gets_to() -> None:
    # Latency, lag and a read that takes time: the reading carried forward by the commands sent
    # lands where the simulator's own arm is when the next command acts.
    clock = SimClock()
    sim = KinematicSim(MODEL, clock=clock, lag=0.03, latency=0.02, read_delay=0.01)
    predictor = Predictor(sim.dynamics, 7)
    rng = np.random.default_rng(7)
    with sim:
        for k in range(30):
            clock.sleep_until(k * 0.05)
            st = sim.read()
            t_act = clock.now() + sim.latency
            q_pred, v_pred = predictor.predict(st.q, st.t, t_act)
            assert clock.now() == pytest.approx(k * 0.05 + 0.01)  # the read took its time
            u = rng.uniform(-0.3, 0.3, 7)
            sim.write(JointCommand(st.q, u, 1.0, clock.now(), period=0.05))
            predictor.written(clock.now(), u)
            # The simulator's arm at t_act: the command just written has not acted yet.
            clock.sleep_until(t_act)
            q_true, v_true = sim.truth()
            np.testing.assert_allclose(q_pred, q_true, atol=3e-6)
            np.testing.assert_allclose(v_pred, v_true, atol=1e-9)


def test_a_simulated_read_delay_samples_at_the_start_and_takes_its_time() -> None:
    clock = SimClock(1.0)
    with KinematicSim(MODEL, clock=clock, read_delay=0.02) as sim:
        st = sim.read()
        assert st.t == 1.0
        assert clock.now() == pytest.approx(1.02)
    assert sim.dynamics == Dynamics(
        read_delay=0.02, model_url="sim://?read_delay=0.02", source=sim.dynamics.source
    )
    assert KinematicSim(MODEL).dynamics.ideal


def test_the_emulator_by_direct_calls_is_in_process_and_is_its_own_model() -> None:
    assert in_process("emulator://?pty=0")
    assert not in_process("emulator://")
    backend = open_backend("emulator://?query_delay=0.03&max_accel_deg_s2=300", model=MODEL)
    dyn = backend.dynamics
    assert (dyn.read_delay, dyn.servo) == (0.03, "position")
    assert dyn.max_accel == pytest.approx(math.radians(300))
    model = open_backend(dyn.model_url, model=MODEL, clock=SimClock())
    assert isinstance(model, EmulatedArmBackend) and model.direct
    assert model.dynamics == dyn


def test_a_direct_link_waits_on_its_clock_and_a_dropped_reply_times_out() -> None:
    clock = SimClock()
    backend = open_backend("emulator://?pty=0&query_delay=0.02", model=MODEL, clock=clock)
    assert isinstance(backend, EmulatedArmBackend)
    with backend:
        t0 = clock.now()
        st = backend.read()
        assert (st.t, clock.now()) == (t0, pytest.approx(t0 + 0.02))
        np.testing.assert_allclose(st.q, MODEL.home_q, atol=math.radians(0.011))
        backend.emulator.inject("drop", count=1)
        t1 = clock.now()
        with pytest.raises(LinkTimeout, match=r"no reply to get[-_]angles"):
            backend.read()
        assert clock.now() == pytest.approx(t1 + backend.link.timeout)


def _run_on(url: str) -> tuple[dict[str, object], list[str]]:
    """The default task planned on ``url``'s model and run on ``url``, in simulated time."""
    clock = SimClock()
    said: list[str] = []
    with open_backend(url, model=MODEL, clock=clock) as backend:
        plan = make_plan(
            MODEL,
            SCENE,
            CFG,
            backend.read().q,
            progress=said.append,
            backend_factory=model_backend(backend.dynamics),
        )
        result = Supervisor(backend, MODEL, SCENE, CFG, plan, clock=clock).run()
    return result.summary(), said


@pytest.mark.parametrize("url", ["emulator://?pty=0", "sim://?lag=0.03&latency=0.02"])
def test_the_task_keeps_the_plans_bounds_on_arm_like_backends(url: str) -> None:
    summary, said = _run_on(url)
    assert summary["result"] == "done"
    assert summary["peak_position_error_m"] <= 1e-3  # type: ignore[operator]
    assert summary["peak_orientation_error_rad"] <= 10e-3  # type: ignore[operator]
    assert summary["cube_position_error_m"] <= 0.1e-3  # type: ignore[operator]
    assert summary["min_joint_margin_rad"] >= math.radians(2.0) - 1e-6  # type: ignore[operator]
    # The dry run played the backend's model and said what it predicted.
    assert any(m.startswith("dry run passed") for m in said), said


def test_the_dry_run_plays_the_backends_model() -> None:
    assert model_backend(Dynamics()) is sim_backend
    url = "emulator://?pty=0"
    clock = SimClock()
    with open_backend(url, model=MODEL, clock=clock) as backend:
        factory = model_backend(backend.dynamics)
        built = factory(MODEL, SimClock(), MODEL.home_q)
        assert isinstance(built, EmulatedArmBackend) and built.direct
        assert built.dynamics == backend.dynamics


def test_a_plan_the_backends_model_cannot_track_is_refused_before_motion_with_the_figure() -> None:
    # Bounds tighter than the emulated servos can keep: the dry run on their model slows and
    # mends, then refuses, saying what it predicted.
    cfg = dataclasses.replace(CFG, plan_max_position_error=0.0003)
    backend = open_backend("emulator://?pty=0", model=MODEL, clock=SimClock())
    with pytest.raises(PlanError, match=r"dry run: tracking error \d+\.\d\d mm / \d+\.\d mrad") as info:
        make_plan(MODEL, SCENE, cfg, MODEL.home_q, backend_factory=model_backend(backend.dynamics))
    assert "every yaw candidate failed" in str(info.value)


def test_a_slow_backend_gets_a_slower_plan() -> None:
    # A lag and a latency ten times the default test's: the plan is stretched until its dry run
    # on that model keeps the bounds, and then the run does.
    summary, said = _run_on("sim://?lag=0.2&latency=0.1")
    assert summary["result"] == "done"
    assert summary["peak_position_error_m"] <= 1e-3  # type: ignore[operator]
    assert summary["peak_orientation_error_rad"] <= 10e-3  # type: ignore[operator]
    assert any("slower" in m for m in said), said


def test_the_speed_byte_is_right_on_average_and_small_corrections_reach_the_wire() -> None:
    full = math.radians(180.0)
    dither = WireDither()
    for speed in (0.4, 0.05, 0.777):  # rad/s: between the 1 % steps
        dither.reset()
        got = [dither.byte(speed, 0.05, full) for _ in range(200)]
        assert set(got) <= {math.floor(speed / full * 100), math.ceil(speed / full * 100)}
        assert np.mean(got) / 100 * full == pytest.approx(speed, abs=full / 100 / 200 * 2)
    # A target a third of a wire step from where the joint reads rounds back to it: sent one
    # step on instead; a tenth of a step is left alone (no chatter at rest).
    step = math.radians(0.01)
    q_now = np.radians(np.full(7, 10.002))
    ask = q_now + np.array([step / 3, -step / 3, step / 10, 0.0, 2 * step, 0.0, 0.0])
    sent = dither.on_wire(ask, q_now)
    here = np.array(nearest_on_wire(q_now.tolist()))
    np.testing.assert_allclose(np.round((sent - here) / step), [1, -1, 0, 0, 2, 0, 0])


CUBE = "position = [0.175, 0.025, 0.025]\nrpy_deg = [0, 0, 0]"
HOLE = "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 45, 0]"
BENT = np.radians([20, 25, -10, -80, 15, -60, 30])


@pytest.mark.parametrize(
    ("edit", "start"),
    [
        ((CUBE, "position = [0.19, -0.03, 0.025]\nrpy_deg = [0, 0, -35]"), BENT),
        ((HOLE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [-15, 45, 0]"), None),
        ((HOLE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 30, 0]"), BENT),
    ],
    ids=["cube-moved-and-turned-bent-start", "hole-rolled-15deg-down", "channel-tilted-30deg-bent-start"],
)
def test_varied_scenes_keep_the_bounds_on_the_emulated_arm(
    tmp_path: Path, edit: tuple[str, str], start: np.ndarray | None
) -> None:
    text = (DATA_DIR / "scene.toml").read_text()
    assert edit[0] in text
    path = tmp_path / "scene.toml"
    path.write_text(text.replace(*edit))
    scene = load_scene(path)
    clock = SimClock()
    with open_backend("emulator://?pty=0", model=MODEL, clock=clock, q0=start) as backend:
        plan = make_plan(MODEL, scene, CFG, backend.read().q, backend_factory=model_backend(backend.dynamics))
        result = Supervisor(backend, MODEL, scene, CFG, plan, clock=clock).run()
    summary = result.summary()
    assert summary["result"] == "done", result.fault
    assert result.peak_position_error <= 1e-3 and result.peak_rotation_error <= 10e-3
    assert summary["cube_position_error_m"] <= 0.1e-3  # type: ignore[operator]
    # the place keeps a wire step beyond the margin, so the readings keep the margin
    assert result.min_joint_margin >= CFG.plan_min_joint_margin - 1e-9
