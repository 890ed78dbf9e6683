"""Bring-up report for an arm behind our driver (``myarm-hil check``).

What a first session on new hardware needs to know before letting the supervisor move it:
firmware versions, power, fresh mode, the firmware's joint limits against the configured ones,
the measured read rate and round-trip time, servo health, and — only when asked — a ±2° wiggle
of the wrist joint at low speed, with the speed the joint actually reached: the slope of its
timestamped readings on the constant-speed part of each move (neither the servo's acceleration
nor the read delay enters it; a mean over the whole move read 143–148 °/s on an emulator set
to 180).
"""

from __future__ import annotations

import datetime
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from myarm_hil.backend import Backend
from myarm_hil.driver.backend import MyArmBackend
from myarm_hil.errors import BackendError, LinkTimeout
from myarm_hil.kinematics.lie import Array

WIGGLE = math.radians(2.0)
WIGGLE_SPEED = 10  # percent
# The wiggle: out to +2°, full-width sweeps between ±2° until enough readings were taken on
# their constant-speed parts (at least _MIN_SWEEPS, at most _MAX_SWEEPS: a fast joint gives
# few readings per sweep), back to the start.
_MIN_SWEEPS = 3
_MAX_SWEEPS = 12
_ENOUGH = 30  # readings on the constant-speed parts
# The part of each move the speed is fitted on (fraction of the way from start to target):
# the servo's acceleration and braking stay outside it.
_CRUISE = (0.25, 0.75)
_CRUISE_FAST = (0.35, 0.65)  # at 20 %: the ramp takes up to a quarter of the sweep
_ARRIVED = math.radians(0.05)  # [rad] a move is done within this of its target ...
_STILL = math.radians(0.02)  # [rad] ... with two successive readings this close
_MOVE_TIMEOUT = 5.0  # [s]
# A reading's time is the midpoint of its request and reply, off by at most half of how much
# longer its round trip was than the shortest: one more than _LATE longer (a late reply on a
# loaded machine) is dropped.
_LATE = 0.003  # [s]
_OUTLIER = 3.5  # residuals beyond this many robust standard deviations are dropped
_WIRE_STEP = math.radians(0.01)  # [rad] the wire's angle resolution


def bring_up(backend: Backend, *, move: bool = False, dynamics: bool = False) -> dict[str, Any]:
    """Connect, take :func:`bring_up_report` (and with ``dynamics`` :func:`measure_dynamics`),
    close. Raises BackendError, before connecting, for a backend that is not our serial driver
    (``serial://``, ``emulator://``): the report asks the firmware itself."""
    if not isinstance(backend, MyArmBackend):
        raise BackendError(
            f"check talks to an arm through our driver (serial:// or emulator://), not {backend.url}"
        )
    with backend:
        report = bring_up_report(backend, move=move)
        if dynamics:
            report["dynamics"] = measure_dynamics(backend)
        return report


# The measured figures a dynamics file carries, each with its uncertainty's key.
DYNAMICS_KEYS = {
    "query_time_s": "query_time_uncertainty_s",
    "full_speed_deg_s": "full_speed_uncertainty_deg_s",
    "servo_accel_deg_s2": "servo_accel_uncertainty_deg_s2",
    "command_delay_s": "command_delay_uncertainty_s",
}


def write_dynamics(path: Path, measured: dict[str, Any], backend: str) -> None:
    """Write the model :func:`measure_dynamics` measured as TOML, for
    ``serial://...?dynamics=FILE`` (:func:`myarm_hil.driver.backend.read_dynamics`)."""
    stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    lines = [
        f"# The arm's model, measured by `myarm-hil check --dynamics` on {backend} at {stamp}.",
        "[dynamics]",
    ]
    for key, uncertainty in DYNAMICS_KEYS.items():
        lines.append(f"{key} = {measured[key]:.6g}")
        lines.append(f"{uncertainty} = {measured[uncertainty]:.3g}")
    lines.append(f'measured = "{backend} at {stamp}"')
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def bring_up_report(backend: MyArmBackend, *, move: bool = False, samples: int = 30) -> dict[str, Any]:
    """Probe a connected backend; with ``move`` wiggle the last joint ±2° and measure it."""
    arm = backend.arm
    limits = backend.limits
    report: dict[str, Any] = {"backend": backend.url}
    report["system_version"] = backend.firmware.get("system_version")
    report["powered"] = arm.is_powered()
    report["fresh_mode"] = arm.fresh_mode()
    fw_min = np.asarray(backend.firmware["q_min"])
    fw_max = np.asarray(backend.firmware["q_max"])
    report["joint_limits_deg"] = [
        {
            "joint": j + 1,
            "firmware": [round(math.degrees(fw_min[j]), 1), round(math.degrees(fw_max[j]), 1)],
            "config": [
                round(math.degrees(backend.model.q_min[j]), 1),
                round(math.degrees(backend.model.q_max[j]), 1),
            ],
            "used": [round(math.degrees(limits.q_min[j]), 1), round(math.degrees(limits.q_max[j]), 1)],
        }
        for j in range(backend.n_joints)
    ]
    rtts = []
    clock = backend.clock
    t0 = clock.now()
    for _ in range(samples):
        t = clock.now()
        arm.angles()
        rtts.append(clock.now() - t)
    elapsed = clock.now() - t0
    report["read_rate_hz"] = samples / elapsed
    report["round_trip_ms"] = {
        "median": 1000 * statistics.median(rtts),
        "max": 1000 * max(rtts),
    }
    try:
        health = arm.servo_health()
        report["servos"] = {
            "voltages_v": list(health.voltages),
            "temperatures_c": list(health.temperatures),
            "status": list(health.status),
            "healthy": health.healthy,
        }
    except (LinkTimeout, BackendError) as exc:
        report["servos"] = {"error": str(exc)}
    if move:
        report["wiggle"] = _wiggle(backend)
    return report


def measure_dynamics(backend: MyArmBackend, *, samples: int = 20) -> dict[str, Any]:
    """The arm's model (:attr:`MyArmBackend.dynamics`) measured on a connected backend, each
    figure with its uncertainty: the query time (median round trip of ``samples`` readings),
    the full speed (the wiggle at 10 %), and the servos' acceleration with the delay from a
    command to motion, from where the cruise line of each move starts at two speeds (10 % and
    20 %): a servo that waits d and ramps at a reaches speed v on a line that starts
    d + v/(2a) after the command, so two speeds give both. Moves the last joint ±2°."""
    clock = backend.clock
    rtts = []
    for _ in range(samples):
        t = clock.now()
        backend.arm.angles()
        rtts.append(clock.now() - t)
    rtts.sort()
    query = statistics.median(rtts)
    out: dict[str, Any] = {
        "query_time_s": query,
        # half the spread of the middle half of the round trips
        "query_time_uncertainty_s": 0.5 * (rtts[(3 * samples) // 4] - rtts[samples // 4]),
    }
    slow = _wiggle(backend, WIGGLE_SPEED, _CRUISE)
    fast = _wiggle(backend, 2 * WIGGLE_SPEED, _CRUISE_FAST)
    for name, w in (("slow", slow), ("fast", fast)):
        if "error" in w:
            out["error"] = f"the {name} wiggle: {w['error']}"
            return out
    out["full_speed_deg_s"] = slow["implied_full_speed_deg_s"]
    out["full_speed_uncertainty_deg_s"] = slow["implied_full_speed_uncertainty_deg_s"]
    v1, v2 = math.radians(slow["speed_deg_s"]), math.radians(fast["speed_deg_s"])
    (l1, e1), (l2, e2) = slow["start_lag_s"], fast["start_lag_s"]
    if not (l2 > l1 and v2 > v1):
        out["error"] = (
            f"the faster move's cruise did not start later ({l1 * 1000:.1f} ms at 10 %, {l2 * 1000:.1f} ms "
            "at 20 %): the acceleration is too high to measure this way"
        )
        return out
    accel = (v2 - v1) / (2.0 * (l2 - l1))
    out["servo_accel_deg_s2"] = math.degrees(accel)
    out["servo_accel_uncertainty_deg_s2"] = math.degrees(accel) * math.hypot(e1, e2) / (l2 - l1)
    out["command_delay_s"] = max(0.0, l1 - v1 / (2.0 * accel))
    out["command_delay_uncertainty_s"] = e1 + v1 / (2.0 * accel) * math.hypot(e1, e2) / (l2 - l1)
    out["url_options"] = (
        f"query_time={query:.4f}&full_speed_deg_s={out['full_speed_deg_s']:.1f}"
        f"&servo_accel_deg_s2={out['servo_accel_deg_s2']:.0f}"
    )
    out["method"] = (
        f"query time: median round trip of {samples} readings; full speed: "
        f"{slow['method']}; acceleration and delay: where each move's cruise line starts after "
        "its command (readings stamped when their query went out), at 10 % and 20 %"
    )
    return out


@dataclass
class _Move:
    """The readings taken during one move: times [s], joint angle [rad], round trips [s]."""

    start: float
    target: float
    t_cmd: float  # when the target was sent [s]
    t: list[float] = field(default_factory=list)
    t_sent: list[float] = field(default_factory=list)  # when each reading's query went out [s]
    q: list[float] = field(default_factory=list)
    rtt: list[float] = field(default_factory=list)


def _wiggle(
    backend: MyArmBackend, speed: int = WIGGLE_SPEED, cruise: tuple[float, float] = _CRUISE
) -> dict[str, Any]:
    """Sweep the last joint between ±WIGGLE at ``speed`` % and fit its speed on the
    constant-speed parts (the ``cruise`` fractions of each move), on the backend's clock."""
    arm = backend.arm
    clock = backend.clock
    q0 = arm.angles()
    j = backend.n_joints - 1
    out: dict[str, Any] = {
        "joint": j + 1,
        "amplitude_deg": math.degrees(WIGGLE),
        "speed_percent": speed,
    }
    moves: list[_Move] = []

    def move_to(offset: float) -> bool:
        target = q0.copy()
        target[j] = float(np.clip(q0[j] + offset * WIGGLE, backend.limits.q_min[j], backend.limits.q_max[j]))
        arm.send_angles(target, speed)
        move = _Move(moves[-1].target if moves else float(q0[j]), float(target[j]), clock.now())
        moves.append(move)
        deadline = clock.now() + _MOVE_TIMEOUT
        while True:
            t_sent = clock.now()
            q = float(arm.angles()[j])
            t_got = clock.now()
            # The controller sampled the joint somewhere within the round trip.
            move.t.append(0.5 * (t_sent + t_got))
            move.t_sent.append(t_sent)
            move.q.append(q)
            move.rtt.append(t_got - t_sent)
            if abs(q - move.target) < _ARRIVED and len(move.q) > 1 and abs(q - move.q[-2]) <= _STILL:
                return True
            if t_got > deadline:
                out["error"] = (
                    f"J{j + 1} did not reach {math.degrees(move.target):.2f}° within {_MOVE_TIMEOUT:g} s"
                )
                return False

    if not move_to(1.0):
        return out
    sweeps = 0
    while sweeps < _MAX_SWEEPS and (
        sweeps < _MIN_SWEEPS or sum(t.size for t, _ in _cruise_readings(moves, cruise)) < _ENOUGH
    ):
        if not move_to(-1.0 if sweeps % 2 == 0 else 1.0):
            return out
        sweeps += 1
    if not move_to(0.0):
        return out
    span = [m.target - float(q0[j]) for m in moves]
    out["range_deg"] = [round(math.degrees(min(span)), 3), round(math.degrees(max(span)), 3)]
    out["sweeps"] = sweeps
    out.update(_fit_speed(moves, cruise, speed))
    if "speed_deg_s" in out:
        out["start_lag_s"] = _start_lag(moves, cruise, math.radians(out["speed_deg_s"]))
    return out


def _start_lag(moves: list[_Move], cruise: tuple[float, float], speed: float) -> tuple[float, float]:
    """(median, its uncertainty) [s] of how long after its command each move's cruise line (at
    ``speed`` [rad/s], through its readings stamped when their query went out) leaves the start."""
    lags = []
    for m, (t, y) in zip(
        [m for m in moves if abs(m.target - m.start) >= 0.5 * WIGGLE],
        _cruise_readings(moves, cruise, stamps="sent"),
        strict=True,
    ):
        if t.size >= 2:
            y0 = m.start * math.copysign(1.0, m.target - m.start)
            lags.append(float(t.mean()) - (float(y.mean()) - y0) / speed - m.t_cmd)
    if not lags:
        return math.nan, math.inf
    spread = 1.4826 * statistics.median([abs(x - statistics.median(lags)) for x in lags])
    # the spread of the lags over √n, and a wire step's worth of time
    return statistics.median(lags), spread / math.sqrt(len(lags)) + _WIRE_STEP / speed


def _rtt_bound(moves: list[_Move]) -> float:
    """The longest round trip [s] whose reading's time is trusted."""
    return min(min(m.rtt) for m in moves) + _LATE


def _cruise_readings(
    moves: list[_Move], cruise: tuple[float, float] = _CRUISE, stamps: str = "mid"
) -> list[tuple[Array, Array]]:
    """Per move long enough: the times [s] and angles [rad] of its readings on the constant-speed
    part (the ``cruise`` fractions of the way), the angle signed so that every move runs upward;
    late readings left out. ``stamps``: each reading's time is the midpoint of its round trip
    (``mid``) or when its query went out (``sent``)."""
    bound = _rtt_bound(moves)
    out = []
    for m in moves:
        d = m.target - m.start
        if abs(d) < 0.5 * WIGGLE:  # clipped at a joint limit: too short to cruise
            continue
        t = np.array(m.t if stamps == "mid" else m.t_sent)
        q, rtt = np.array(m.q), np.array(m.rtt)
        progress = (q - m.start) / d
        keep = (progress >= cruise[0]) & (progress <= cruise[1]) & (rtt <= bound)
        out.append((t[keep], q[keep] * math.copysign(1.0, d)))
    return out


def _fit_speed(moves: list[_Move], cruise: tuple[float, float], percent: int) -> dict[str, Any]:
    """The speed of the constant-speed parts: one slope for every move, one offset each."""
    result: dict[str, Any] = {
        "method": (
            "least-squares slope of the joint angle against each reading's time (the midpoint "
            f"of its request and reply) over the middle {100 * (cruise[1] - cruise[0]):.0f} % "
            f"of each of {len(moves)} moves, one offset per move; readings with a round trip "
            f"over {1000 * _rtt_bound(moves):.1f} ms and residuals beyond {_OUTLIER:g} robust "
            "sigma dropped; uncertainty: the fit's standard error plus the worst case of the "
            "wire's 0.01° steps"
        ),
        "samples": sum(len(m.t) for m in moves),
    }
    fit = _pooled_slope(_cruise_readings(moves, cruise))
    result["samples_used"] = fit.used
    if fit.slope is None or fit.slope <= 0.0:
        result["error"] = f"only {fit.used} readings on the constant-speed part: too few to fit a speed"
        return result
    speed, err = math.degrees(fit.slope), math.degrees(fit.se + fit.resolution)
    result["speed_deg_s"] = speed
    result["speed_uncertainty_deg_s"] = err
    # The speed at 100 % this implies (the configured full speed should match it).
    result["implied_full_speed_deg_s"] = speed * 100.0 / percent
    result["implied_full_speed_uncertainty_deg_s"] = err * 100.0 / percent
    return result


@dataclass(frozen=True)
class _Fit:
    slope: float | None  # [rad/s]; None: too few readings
    se: float  # its standard error [rad/s]
    resolution: float  # the most the wire's angle steps can move it [rad/s]
    used: int  # readings in the fit


def _pooled_slope(groups: list[tuple[Array, Array]]) -> _Fit:
    """The slope of y [rad] against t [s] shared by all groups, one intercept each, refitted
    without outliers (a reading whose time is off) until none is left."""
    masks = [np.ones(t.size, dtype=bool) for t, _ in groups]
    for _ in range(10):
        parts = [
            (t[m] - t[m].mean(), y[m] - y[m].mean(), y[m])
            for (t, y), m in zip(groups, masks, strict=True)
            if np.count_nonzero(m) >= 2
        ]
        used = sum(tc.size for tc, _, _ in parts)
        dof = used - len(parts) - 1
        if dof < 1:
            return _Fit(None, math.inf, math.inf, used)
        tc = np.concatenate([part[0] for part in parts])
        yc = np.concatenate([part[1] for part in parts])
        sxx = float(tc @ tc)
        slope = float(tc @ yc) / sxx
        resid = yc - slope * tc
        se = math.sqrt(float(resid @ resid) / dof / sxx)
        # A reading is off by at most one wire step, two where it changes sign (truncated
        # toward zero): the worst case puts the error on the later half of each move.
        resolution = (
            sum(
                (2.0 if y.min() < 0.0 < y.max() else 1.0) * _WIRE_STEP * float(np.sum(g[g > 0.0]))
                for g, _, y in parts
            )
            / sxx
        )
        bound = max(_OUTLIER * 1.4826 * float(np.median(np.abs(resid))), _WIRE_STEP)
        changed = False
        for i, (t, y) in enumerate(groups):
            m = masks[i]
            if np.count_nonzero(m) < 2:
                continue
            r = y - y[m].mean() - slope * (t - t[m].mean())
            new = m & (np.abs(r) <= bound)
            changed |= bool(np.count_nonzero(new) != np.count_nonzero(m))
            masks[i] = new
        if not changed:
            break
    return _Fit(slope, se, resolution, used)
