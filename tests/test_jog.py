"""Jogging (myarm_hil.supervisor.jog) in simulated time: a stream that stops halts the arm within
the jog timeout plus one period, a ramp at the acceleration bound; jogging into a joint limit or
the box slows down and is held there, and a jog away moves again; twists in the base and the tool
frame; the messages' grammar. The service's jog over Zenoh is in test_service_jog.py."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from myarm_hil.backend import SimClock, open_backend
from myarm_hil.config import DATA_DIR, SceneConfig, load_robot, load_scene, load_supervisor
from myarm_hil.config.supervisor import SupervisorConfig
from myarm_hil.errors import TargetError
from myarm_hil.kinematics.arm import fk, joint_transforms
from myarm_hil.supervisor.jog import Jogger, JogResult, JogTick, parse_jog
from myarm_hil.supervisor.safety import SafetyContext, body_clearance

pytestmark = pytest.mark.timeout(120)

MODEL = load_robot()
SCENE = load_scene()
CFG = load_supervisor()
BENT = np.radians([20, 25, -10, -80, 15, -60, 30])  # a start away from home


@dataclasses.dataclass
class Session:
    result: JogResult
    ticks: list[JogTick]
    readings: list[np.ndarray]  # q [rad] read after the session, one period apart
    last_message_t: float


def jog(
    message: dict[str, Any] | Callable[[float], dict[str, Any]],
    seconds: float,
    *,
    cfg: SupervisorConfig = CFG,
    scene: SceneConfig = SCENE,
    q0: np.ndarray | None = None,
    backend: str = "sim://",
) -> Session:
    """Stream ``message`` (or ``message(t)``) once a period for ``seconds`` of simulated time,
    then stop streaming; the session to its end, and a few readings after it."""
    clock = SimClock()
    b = open_backend(backend, model=MODEL, clock=clock, **({} if q0 is None else {"q0": q0}))
    ticks: list[JogTick] = []
    with b:
        b.hold()
        jogger = Jogger(b, MODEL, scene, cfg, clock, sinks=[ticks.append])
        t_start = clock.now()
        last = [t_start]

        def feed() -> None:
            t = clock.now()
            if t - t_start < seconds:
                body = message(t - t_start) if callable(message) else message
                jogger.offer(parse_jog(body, MODEL.n, t))
                last[0] = t

        jogger.between_ticks = feed
        feed()
        result = jogger.run()
        readings = []
        for _ in range(4):
            clock.sleep_until(clock.now() + cfg.dt)
            readings.append(b.read().q)
    return Session(result, ticks, readings, last[0])


def accelerations(ticks: list[JogTick], dt: float) -> np.ndarray:
    dq = np.array([t.dq for t in ticks])
    return np.abs(np.diff(dq, axis=0)).max(axis=1) / dt


@pytest.mark.parametrize("rate", [20.0, 100.0])
@pytest.mark.parametrize(
    "message",
    [
        {"joints": [1, 0, 0, 0, 0, 0, 0]},
        {"joints": [0, 0, 0, -1.0, 0, 0.5, 0], "units": "si"},  # faster than can stop in time
        {"twist": [0, 0.6, 0.3, 0, 0, 0]},
        {"twist": [0, 0, 0.02, 0, 0, 0.2], "frame": "tool", "units": "si"},
    ],
    ids=["joint", "joint-si-fast", "twist-base", "twist-tool-si"],
)
def test_a_stream_that_stops_halts_within_the_timeout_plus_one_period(
    rate: float, message: dict[str, Any]
) -> None:
    cfg = load_supervisor(rate_hz=rate)
    s = jog(message, 0.6, cfg=cfg)
    assert s.result.result == "halted" and s.result.held_ticks == 0, s.result
    assert s.result.last_command_t == pytest.approx(s.last_message_t)
    assert s.result.rest_after <= cfg.jog_timeout + cfg.dt + 1e-9, s.result
    moving = [t for t in s.ticks if np.abs(t.dq).max() > 0.0]
    assert moving, "the jog moved nothing"
    # At rest: the ticks from rest_t on command nothing, and the arm reads still afterwards.
    assert all(np.abs(t.dq).max() == 0.0 for t in s.ticks if t.t >= s.result.rest_t)
    assert all(np.array_equal(q, s.readings[0]) for q in s.readings)
    # A ramp, never a jump: the acceleration bound holds on every tick, the halt included.
    assert accelerations(s.ticks, cfg.dt).max() <= cfg.ddq_max * (1 + 1e-9)
    # And never faster than it could stop from in time.
    assert max(np.abs(t.dq).max() for t in s.ticks) <= cfg.ddq_max * cfg.jog_timeout + 1e-9


def test_a_unitless_joint_jog_moves_one_joint_at_its_jog_speed() -> None:
    s = jog({"joints": [0, 0, -0.5, 0, 0, 0, 0]}, 1.0, q0=BENT)
    dq = np.array([t.dq for t in s.ticks])
    assert np.abs(dq[:, [0, 1, 3, 4, 5, 6]]).max() == 0.0
    assert dq[:, 2].min() == pytest.approx(-0.5 * CFG.jog_joint_speed)
    moved = s.readings[-1] - BENT
    assert moved[2] < -0.1 and np.abs(np.delete(moved, 2)).max() < 1e-12


# The tool points down in both: from home it may go 2 cm down, the bent start is 11 cm above the
# table and goes up (down, it slows for the table: the proximity test below).
@pytest.mark.parametrize("start, sign", [("home", +1), ("bent", -1)])
def test_a_tool_frame_twist_moves_along_the_tool_axis_and_keeps_the_orientation(
    start: str, sign: int
) -> None:
    q0 = MODEL.home_q if start == "home" else BENT
    T0 = fk(MODEL, q0)
    s = jog({"twist": [0, 0, 0.02 * sign, 0, 0, 0], "frame": "tool", "units": "si"}, 1.0, q0=q0)
    assert not any("slowed" in t.reasons for t in s.ticks)
    T1 = fk(MODEL, s.readings[-1])
    step = T1[:3, 3] - T0[:3, 3]
    assert np.linalg.norm(step) > 0.015, step  # about 2 cm in 1 s
    assert sign * float(step @ T0[:3, 2]) / np.linalg.norm(step) > 0.999  # along the tool's z
    assert np.degrees(np.arccos(np.clip((np.trace(T0[:3, :3].T @ T1[:3, :3]) - 1) / 2, -1, 1))) < 0.5


def test_a_base_frame_twist_moves_the_tool_point_along_the_base_axis() -> None:
    T0 = fk(MODEL, BENT)
    s = jog({"twist": [0, 0, 0.03, 0, 0, 0], "units": "si"}, 1.0, q0=BENT)
    step = fk(MODEL, s.readings[-1])[:3, 3] - T0[:3, 3]
    assert step[2] > 0.02 and np.linalg.norm(step[:2]) < 0.05 * step[2], step


@pytest.mark.parametrize(
    "start, joint, sign",
    [("home", 0, -1), ("home", 1, -1), ("home", 3, -1), ("bent", 5, +1), ("home", 6, +1)],
)
def test_jogging_into_a_joint_limit_slows_and_is_held_at_the_margin(
    start: str, joint: int, sign: int
) -> None:
    direction = [0.0] * 7
    direction[joint] = 0.4 * sign
    s = jog({"joints": direction, "units": "si"}, 12.0, q0=MODEL.home_q if start == "home" else BENT)
    ctx = SafetyContext.build(MODEL, SCENE, CFG)
    limit = ctx.limits.q_hi[joint] if sign > 0 else ctx.limits.q_lo[joint]
    qs = np.array([t.q for t in s.ticks] + s.readings)
    beyond = sign * (qs[:, joint] - limit)
    assert beyond.max() <= 1e-9, np.degrees(beyond.max())  # never past the margin band
    assert abs(s.readings[-1][joint] - limit) < np.radians(0.5)  # and close to it at the end
    assert any("slowed" in t.reasons for t in s.ticks)
    assert accelerations(s.ticks, CFG.dt).max() <= CFG.ddq_max * (1 + 1e-9)


def test_jogging_into_a_singularity_is_held_short_of_it() -> None:
    # J4 toward 0 from home straightens the elbow: cond(J) rises, the jog slows and is held.
    s = jog({"joints": [0, 0, 0, 0.4, 0, 0, 0], "units": "si"}, 8.0)
    assert s.result.last_held == "singularity", s.result
    assert max(t.cond for t in s.ticks) < CFG.cond_stop * 1.05
    back = jog({"joints": [0, 0, 0, -0.4, 0, 0, 0], "units": "si"}, 0.5, q0=s.readings[-1])
    assert back.result.held_ticks == 0 and back.readings[-1][3] < s.readings[-1][3] - 0.1


BOX = "position = [0.10, 0.125, 0.10]\nsize = [0.20, 0.05, 0.20]\nrpy_deg = [0, 0, 0]"
HOLE = "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 45, 0]"


def moved_box(tmp_path: Path) -> SceneConfig:
    text = (DATA_DIR / "scene.toml").read_text()
    text = text.replace(BOX, "position = [0.12, 0.11, 0.10]\nsize = [0.20, 0.05, 0.20]\nrpy_deg = [0, 0, 8]")
    text = text.replace(HOLE, "position = [0.12, 0.11, 0.10]\nrpy_deg = [0, 45, 8]")
    p = tmp_path / "scene.toml"
    p.write_text(text)
    return load_scene(p)


@pytest.mark.parametrize("which", ["default", "box-moved-and-turned"])
def test_jogging_into_the_box_is_held_at_its_clearance_and_a_jog_away_moves(
    tmp_path: Path, which: str
) -> None:
    scene = SCENE if which == "default" else moved_box(tmp_path)
    ctx = SafetyContext.build(MODEL, scene, CFG)
    T0 = fk(MODEL, MODEL.home_q)
    toward = scene.T_s_box[:3, 3] - T0[:3, 3]
    toward /= np.linalg.norm(toward)
    s = jog({"twist": [*(0.05 * toward), 0, 0, 0], "units": "si"}, 6.0, scene=scene)
    gaps = [body_clearance(ctx, joint_transforms(MODEL, t.q)) for t in s.ticks]
    assert min(gaps) >= -1e-9, min(gaps)  # never inside the clearance
    assert gaps[-1] < 0.002  # it got there: held at the clearance, not short of it
    assert any("slowed" in t.reasons for t in s.ticks)
    # Away again, from where it stopped.
    q_stop = s.readings[-1]
    back = jog({"twist": [*(-0.05 * toward), 0, 0, 0], "units": "si"}, 0.5, scene=scene, q0=q_stop)
    assert back.result.held_ticks == 0
    moved = fk(MODEL, back.readings[-1])[:3, 3] - fk(MODEL, q_stop)[:3, 3]
    assert float(moved @ -toward) > 0.015


def test_a_stop_ramps_down_and_an_immediate_stop_holds_at_the_next_tick() -> None:
    clock = SimClock()
    b = open_backend("sim://", model=MODEL, clock=clock)
    with b:
        ticks: list[JogTick] = []
        jogger = Jogger(b, MODEL, SCENE, CFG, clock, sinks=[ticks.append])

        def feed() -> None:
            jogger.offer(parse_jog({"joints": [1, 0, 0, 0, 0, 0, 0]}, 7, clock.now()))
            if len(ticks) == 10:
                jogger.stop()

        jogger.between_ticks = feed
        feed()
        r = jogger.run()
        assert r.result == "stopped" and np.abs(ticks[-1].dq).max() == 0.0
        assert accelerations(ticks, CFG.dt).max() <= CFG.ddq_max * (1 + 1e-9)

        ticks.clear()
        jogger = Jogger(b, MODEL, SCENE, CFG, clock, sinks=[ticks.append])
        jogger.between_ticks = lambda: jogger.stop(immediate=True) if len(ticks) == 5 else jogger.offer(
            parse_jog({"joints": [1, 0, 0, 0, 0, 0, 0]}, 7, clock.now())
        )  # fmt: skip
        jogger.offer(parse_jog({"joints": [1, 0, 0, 0, 0, 0, 0]}, 7, clock.now()))
        r = jogger.run()
        assert r.result == "stopped" and r.ticks == 5
        clock.sleep_until(clock.now() + CFG.dt)
        assert np.abs(b.read().dq).max() == 0.0  # held


@pytest.mark.parametrize(
    "body, message",
    [
        ({"joints": [1, 0]}, '"joints" must be 7 finite numbers (each in [-1, 1])'),
        ({"joints": [2, 0, 0, 0, 0, 0, 0]}, 'a unitless "joints" has every component in [-1, 1]'),
        ({"twist": [0, 0, 0, 0, 0, float("nan")], "units": "si"}, '"twist" must be 6 finite numbers (SI'),
        ({"twist": [0] * 6, "frame": "world"}, '"frame" must be one of base, tool'),
        ({"joints": [0] * 7, "frame": "tool"}, '"frame" belongs to a twist'),
        ({"joints": [0] * 7, "twist": [0] * 6}, 'give exactly one of "joints"'),
        ({"speed": 1}, "unknown key 'speed'"),
        ({"joints": [0] * 7, "units": "mm"}, '"units" must be one of unitless, si'),
        ({"joints": [True] + [0] * 6}, '"joints" must be 7 finite numbers'),
    ],
)
def test_a_bad_jog_message_says_what_is_wrong(body: dict[str, Any], message: str) -> None:
    with pytest.raises(TargetError) as info:
        parse_jog(body, 7, 0.0)
    assert message in str(info.value), str(info.value)
