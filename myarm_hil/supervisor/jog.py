"""Jogging: the arm moved by a stream of velocity commands, each valid for a short time.

As MoveIt Servo's joint-jog and twist streams: a message asks for joint velocities or a tool
twist in a named frame, unitless (each component in [-1, 1], scaled by the supervisor file's
``[jog]`` speeds) or in SI units; it moves the arm for ``jog_timeout`` seconds, after which the
arm halts. Every command goes through the task's safety layer (joint bands, the velocity and
acceleration bounds, slowing and halting at a singularity, the table, the box and the
workspace), and the jog slows down as the arm nears the table, the box or a joint limit.

A jog message as JSON (``myarm/<id>/jog``), one of:

- ``{"joints": [n numbers]}``: joint velocities;
- ``{"twist": [vx, vy, vz, wx, wy, wz], "frame": "base" | "tool"}``: the tool point's velocity
  and the tool's angular velocity, both given in the named frame (default ``base``);

with ``"units": "unitless"`` (the default) or ``"si"`` (rad/s, m/s).

Halting: the arm is at rest within ``jog_timeout`` plus one control period of the last
message. The speed is kept under the acceleration bound times the time left before that
deadline, so the halt is a ramp at the bound, never a jump, whatever the speed and the rate.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from myarm_hil.backend import Backend, Clock, JointCommand
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import BackendError, SafetyViolation, TargetError
from myarm_hil.kinematics.arm import (
    ArmModel,
    condition_number,
    jacobian_from_transforms,
    joint_transforms,
)
from myarm_hil.kinematics.lie import Array, all_finite
from myarm_hil.supervisor.controller import Gains, control
from myarm_hil.supervisor.loop import STALE_PERIODS
from myarm_hil.supervisor.safety import SafetyContext, SafetyResult, body_clearance, limit_command
from myarm_hil.supervisor.targets import finite_numbers, shown
from myarm_hil.supervisor.trajectory import Reference

FRAMES = ("base", "tool")
UNITS = ("unitless", "si")
_KEYS = ("joints", "twist", "frame", "units")
_AT_REST = 1e-9  # a commanded speed below this is rest [rad/s]


@dataclass(frozen=True, eq=False)
class JogCommand:
    """One jog message, checked: ``joints`` (n,) or ``twist`` (6,) [v; ω] in ``frame``; SI when
    ``unitless`` is False; ``t`` when it arrived, on the supervisor's clock [s]."""

    joints: Array | None
    twist: Array | None
    frame: str
    unitless: bool
    t: float


def parse_jog(obj: Mapping[str, object], n: int, t: float) -> JogCommand:
    """The jog command of a JSON object (the module docstring's forms), arrived at ``t`` [s];
    TargetError says what is wrong and what is allowed."""
    unknown = sorted(set(obj) - set(_KEYS))
    if unknown:
        raise TargetError(f"jog: unknown key {unknown[0]!r}; allowed: {', '.join(_KEYS)}")
    units = obj.get("units", "unitless")
    if units not in UNITS:
        raise TargetError(f'jog: "units" must be one of {", ".join(UNITS)}, got {units!r}')
    unitless = units == "unitless"
    given = [k for k in ("joints", "twist") if k in obj]
    if len(given) != 1:
        raise TargetError(
            f'jog: give exactly one of "joints" ({n} joint velocities) or "twist" '
            "([vx, vy, vz, wx, wy, wz] with a frame)"
        )
    frame = obj.get("frame", "base")
    if given[0] == "joints":
        if "frame" in obj:
            raise TargetError('jog: "frame" belongs to a twist, not to joint velocities')
        joints = _numbers(obj["joints"], n, "joints", unitless)
        return JogCommand(joints, None, "base", unitless, t)
    if frame not in FRAMES:
        raise TargetError(f'jog: "frame" must be one of {", ".join(FRAMES)}, got {frame!r}')
    twist = _numbers(obj["twist"], 6, "twist", unitless)
    return JogCommand(None, twist, str(frame), unitless, t)


def jog_request(
    model: ArmModel, cfg: SupervisorConfig, cmd: JogCommand, q: Array, P: Array, J: Array
) -> Array:
    """The joint velocity [rad/s] a jog command asks for at q (partial products P, space
    Jacobian J): joint velocities as given, or the twist through the controller's damped
    least-squares inverse (no feedback: the tool is moved, not held to a path)."""
    if cmd.joints is not None:
        return cmd.joints * (cfg.jog_joint_speed if cmd.unitless else 1.0)
    assert cmd.twist is not None
    v, w = cmd.twist[:3], cmd.twist[3:]
    if cmd.unitless:
        v, w = v * cfg.jog_linear_speed, w * cfg.jog_angular_speed
    T_s_ee = P[-1] @ model.M
    if cmd.frame == "tool":
        v, w = T_s_ee[:3, :3] @ v, T_s_ee[:3, :3] @ w
    # The space twist [ω; v_s] that moves the tool point p at v: v_s = v − ω × p.
    V_s = np.concatenate([w, v - np.cross(w, T_s_ee[:3, 3])])
    ref = Reference(T_s_ee, V_s, q, np.zeros_like(q), "jog")
    return control(q, T_s_ee, J, ref, _gains(cfg)).dq


def halt_cap(cfg: SupervisorConfig, cmd: JogCommand, t: float) -> float:
    """The largest joint speed [rad/s] the tick at ``t`` may command so that a ramp down at
    ``ddq_max`` has the arm at rest within ``jog_timeout`` plus one period of the message."""
    return cfg.ddq_max * max(0.0, cmd.t + cfg.jog_timeout - t)


def approach_scale(ctx: SafetyContext, q: Array, dq: Array, dt: float, P: Array) -> float:
    """0 … 1: slow a motion that closes on the table, the box or a joint limit, linearly over
    the last ``jog_slow_distance`` to the clearance and ``jog_slow_angle`` to the joint margin
    (MoveIt Servo's proximity scaling). A motion that opens the gap is not slowed."""
    cfg = ctx.cfg
    scale = 1.0
    lim = ctx.limits
    for qi, dqi, lo, hi in zip(q.tolist(), dq.tolist(), lim.q_lo_list, lim.q_hi_list, strict=True):
        if dqi != 0.0:
            room = (hi - qi) if dqi > 0.0 else (qi - lo)
            scale = min(scale, max(0.0, room) / cfg.jog_slow_angle)
    gap = body_clearance(ctx, P)
    if gap < cfg.jog_slow_distance and scale > 0.0:
        gap_next = body_clearance(ctx, joint_transforms(ctx.model, q + dq * (scale * dt)))
        if gap_next < gap:
            scale = min(scale, max(0.0, gap) / cfg.jog_slow_distance)
    return min(scale, 1.0)


@dataclass(frozen=True, eq=False)
class JogTick:
    """One jog tick, for the sinks: the reading, the command sent, why it changed (the safety
    layer's reasons, ``slowed`` near an obstacle or a limit, ``halting`` past the timeout), and
    ``held``: the code of a limit that held the arm this tick (empty when none)."""

    t: float
    q: Array
    dq_read: Array
    gripper: float
    T_s_ee: Array
    dq: Array
    q_target: Array
    reasons: tuple[str, ...]
    cond: float
    held: str = ""
    message: str = ""


@dataclass
class JogResult:
    """How a jog session ended: ``result`` ``halted`` (the stream stopped and the arm is at
    rest) or ``stopped`` (asked to); the ticks run; how many ticks a limit held the arm, and the
    last limit that did. Times on the supervisor's clock [s]: the last command's arrival, the
    tick whose command was rest, and the latest any tick began after its due time."""

    result: str
    ticks: int
    held_ticks: int
    last_held: str = ""
    last_message: str = ""
    last_command_t: float = math.nan
    rest_t: float = math.nan
    max_late: float = 0.0

    @property
    def rest_after(self) -> float:
        """From the last command's arrival to the arm at rest [s]: at most ``jog_timeout`` plus
        one period, plus ``max_late`` when the ticks ran late."""
        return self.rest_t - self.last_command_t


@dataclass
class Jogger:
    """One jog session on ``backend``: run it with :meth:`run`; feed it with :meth:`offer` (any
    thread); :meth:`stop` (any thread, or a signal handler: a plain flag) ends it with a ramp down.

    ``between_ticks`` runs after each tick (the service answers its commands there); ``sinks``
    get every :class:`JogTick`."""

    backend: Backend
    model: ArmModel
    scene: SceneConfig
    cfg: SupervisorConfig
    clock: Clock
    sinks: Sequence[Callable[[JogTick], None]] = ()
    between_ticks: Callable[[], None] | None = None
    _latest: JogCommand | None = field(default=None, init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False)
    _stop: bool = field(default=False, init=False)
    _halt: bool = field(default=False, init=False)

    def offer(self, cmd: JogCommand) -> None:
        """The newest jog command (each replaces the one before)."""
        with self._lock:
            self._latest = cmd

    def stop(self, *, immediate: bool = False) -> None:
        """End the session: ramp down at the acceleration bound, then hold; with ``immediate``
        hold at the next tick (an emergency stop)."""
        self._stop = True
        self._halt = self._halt or immediate

    @property
    def latest(self) -> JogCommand | None:
        with self._lock:
            return self._latest

    def fresh(self, t: float) -> bool:
        """True when the newest command still moves the arm at ``t`` [s]."""
        cmd = self.latest
        return cmd is not None and not self._stop and t - cmd.t <= self.cfg.jog_timeout

    def run(self) -> JogResult:
        """Tick at the supervisor's rate until the stream has stopped (or :meth:`stop`) and the
        arm is at rest; then hold. A backend failure or a bad reading holds the arm and raises
        (BackendError, SafetyViolation)."""
        ctx = SafetyContext.build(self.model, self.scene, self.cfg)
        dt = self.cfg.dt
        dq_prev = np.zeros(self.model.n)
        t0 = self.clock.now()
        ticks = held_ticks = 0
        last_held = last_message = ""
        rest_t, max_late = math.nan, 0.0  # rest_t: the first tick of the last run of rest commands
        try:
            while True:
                t = self.clock.now()
                if self._halt:
                    rest_t = t if math.isnan(rest_t) else rest_t
                    break  # held below
                late = t - (t0 + ticks * dt)
                max_late = max(max_late, late)
                if late > self.cfg.overrun:
                    raise SafetyViolation("overrun", f"jog tick {ticks} began {late:.3f} s late")
                tick = self._tick(ctx, t, dq_prev)
                ticks += 1
                dq_prev = tick.dq
                if tick.held:
                    held_ticks += 1
                    last_held, last_message = tick.held, tick.message
                for sink in self.sinks:
                    sink(tick)
                if self.between_ticks is not None:
                    self.between_ticks()
                if max(map(abs, tick.dq.tolist())) > _AT_REST:
                    rest_t = math.nan
                elif math.isnan(rest_t):
                    rest_t = t
                if not math.isnan(rest_t) and not self.fresh(t):
                    break
                self.clock.sleep_until(t0 + ticks * dt)
        finally:
            self.backend.hold()
        last = self.latest
        return JogResult(
            "stopped" if self._stop else "halted",
            ticks,
            held_ticks,
            last_held,
            last_message,
            last.t if last is not None else math.nan,
            rest_t,
            max_late,
        )

    def _tick(self, ctx: SafetyContext, t: float, dq_prev: Array) -> JogTick:
        state = self.backend.read()
        if state.faults:
            raise BackendError("backend reports: " + ", ".join(state.faults))
        if t - state.t > STALE_PERIODS * self.cfg.dt:
            raise BackendError(f"stale joint state: {t - state.t:.3f} s old")
        if not (all_finite(state.q) and all_finite(state.dq)):
            raise SafetyViolation("bad_reading", f"joint reading is not finite: q = {state.q}")
        q = state.q
        P = joint_transforms(self.model, q)
        J = jacobian_from_transforms(self.model, P)
        cond = condition_number(J)
        reasons: list[str] = []
        dq_req = np.zeros(self.model.n)
        cmd = self.latest
        if cmd is not None and self.fresh(t):
            dq_req = jog_request(self.model, self.cfg, cmd, q, P, J)
            peak = max(map(abs, dq_req.tolist()))
            cap = halt_cap(self.cfg, cmd, t)
            if peak > cap:
                dq_req *= cap / peak
                reasons.append("halting")
            s = approach_scale(ctx, q, dq_req, self.cfg.dt, P)
            if s < 1.0:
                dq_req *= s
                reasons.append("slowed")
        res: SafetyResult = limit_command(ctx, q, dq_req, dq_prev, self.cfg.dt, cond_now=cond, P_now=P)
        reasons += [r.value for r in res.reasons]
        held = message = ""
        if res.violation is not None:
            # Held, not latched: a jog into the box stops there, and a jog away is allowed.
            held, message = res.violation.code, res.violation.message
            self.backend.hold()
        else:
            self.backend.write(JointCommand(res.q_target, res.dq, self.cfg.command_timeout, t, self.cfg.dt))
        T_s_ee = P[-1] @ self.model.M
        return JogTick(
            t, q, state.dq, state.gripper, T_s_ee, res.dq, res.q_target, tuple(reasons), cond, held, message
        )


def _gains(cfg: SupervisorConfig) -> Gains:
    # No null-space pull toward a nominal pose: jogging goes where it is told.
    g = Gains.of(cfg)
    return Gains(g.kp_rotation, g.kp_translation, g.damping_max, g.damping_sigma, 0.0)


def _numbers(value: object, n: int, what: str, unitless: bool) -> Array:
    arr = finite_numbers(value, n)
    if arr is None:
        unit = "each in [-1, 1]" if unitless else "SI: rad/s, m/s"
        raise TargetError(f'jog: "{what}" must be {n} finite numbers ({unit}), got {shown(value)}')
    if unitless and float(np.max(np.abs(arr))) > 1.0:
        raise TargetError(f'jog: a unitless "{what}" has every component in [-1, 1], got {shown(value)}')
    return arr
