"""MyArmBackend: the Backend protocol over the myArm 300 Pi's serial protocol (``serial://``).

Start-up probe: versions, power (switched on if off), fresh mode 1 set and read back, the
firmware's joint limits intersected with the configured ones (the narrower wins). Each
``write`` becomes one streamed position target — the supervisor's, led on by the commanded
velocity for ``lead_periods`` control periods (by default as far as the fastest joint needs to
brake at its speed), clipped to the limits and sent as the nearest hundredth of a degree — at a
speed percentage derived from that velocity; nothing outside the limits ever reaches the wire. A position
target cannot run away: if the supervisor stops talking, the arm stops at most that lead's
motion beyond the supervisor's last target, which is this backend's watchdog. ``read``
queries the angles every time (a missing reply is a ``LinkTimeout``, never the last value)
and estimates velocity from successive readings; every ``power_check_every`` reads it also
asks whether the controller is powered (a powered-off controller still answers GET_ANGLES:
the reading then carries the fault ``power_off``). The gripper's opening is read at connect
(a restarted supervisor may find it closed on a cube) and again while a gripper command plays
out; in between it is the last reading. A reading is stamped with the time its query went out:
the controller samples the joints when the query arrives and answers some 20 ms later.

:attr:`MyArmBackend.dynamics` is the arm's model for the loop's prediction and the planner's
dry run: each query takes ``query_time``, the servos accelerate at ``servo_accel_deg_s2``, both
assumed (``protocol.QUERY_TIME``, ``protocol.SERVO_ACCEL``) until measured on the arm
(``myarm-hil check --dynamics`` prints the URL options that set them).

URL: ``serial:///dev/ttyAMA0?baud=115200&timeout=0.1&retries=2&full_speed_deg_s=180&lead_periods=auto&query_time=0.02&servo_accel_deg_s2=600``
(any pyserial URL after ``serial://``, e.g. ``serial://socket://127.0.0.1:5000``; ``lead_periods``:
how many control periods of motion beyond the supervisor's target to aim, ``auto`` by default,
see :func:`streamed_target`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from myarm_hil.backend import (
    BackendBase,
    Clock,
    Dynamics,
    JointCommand,
    JointLimits,
    JointState,
    UrlOptions,
    WallClock,
)
from myarm_hil.config.reader import read_toml
from myarm_hil.driver.link import SerialLink
from myarm_hil.driver.myarm import MyArm
from myarm_hil.driver.protocol import (
    DEFAULT_FULL_SPEED,
    QUERY_TIME,
    SERVO_ACCEL,
    nearest_on_wire,
    speed_of_percent,
    speed_percent,
)
from myarm_hil.errors import BackendError, ConfigError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array

log = logging.getLogger(__name__)

# How much further than the supervisor's one-period target to aim, in control periods (the
# lead is this times the command's period: 0.05 s at 20 Hz): a servo that plans a rest-to-rest
# move to each target slows down before it, so a target only one period ahead makes it stop
# and start every tick (measured on the emulator at 20 Hz: 10° of lag on a 0.8 rad/s joint
# with no extra lead, 1.3° with one more period). None: the braking distance of the fastest
# joint at its speed (``auto``), which does not overshoot a slow move (the speed byte cannot go
# below 1 %) nor make a fast one brake early; on the emulator's default task it tracks to
# 0.40 mm / 3.1 mrad, one period to 0.28 mm / 3.9 mrad (before the speed byte was dithered:
# 0.85 mm / 7.6 mrad against 0.97 mm / 12.8 mrad). Bounded: if the stream stops, the arm stops
# at most this much motion further on (3 periods at full speed with ``auto``).
LEAD_PERIODS: float | None = None
_MAX_LEAD_PERIODS = 20.0  # the most a URL may ask for (1 s at 20 Hz)
_QUERY_TIME = (0.0, 1.0)  # [s] what a URL may set
_SERVO_ACCEL_DEG_S2 = (10.0, 100_000.0)
POWER_CHECK_EVERY = 10
# The gripper is read back for at most this long after its stroke time following a command
# [s], and only until it reads its commanded opening (within _GRIPPER_THERE, 0…1): each read is
# one more query (20 ms), which delays the tick's command and the next reading.
_GRIPPER_WATCH = 3.0
_GRIPPER_THERE = 0.02
# The link's settings a URL may change, with their bounds: baud, timeout [s], retries.
_BAUD = (1200, 4_000_000)
_WIRE_STEP = math.radians(0.01)  # [rad] a position's step on the wire
_TIMEOUT = (0.005, 5.0)
_RETRIES = (0, 10)
_FULL_SPEED_DEG_S = (1.0, 2000.0)


@dataclass
class VelocityEstimate:
    """Joint velocity [rad/s] by differencing successive position readings."""

    _last: tuple[float, Array] | None = None

    def update(self, t: float, q: Array) -> Array:
        dq = np.zeros_like(q)
        if self._last is not None and t > self._last[0]:
            dq = (q - self._last[1]) / (t - self._last[0])
        self._last = (t, q)
        return dq

    @property
    def last_q(self) -> Array | None:
        """The last reading [rad], if any."""
        return None if self._last is None else self._last[1]

    def reset(self) -> None:
        self._last = None


def _serial_link(options: UrlOptions) -> SerialLink:
    """The link a ``serial://`` URL asks for: the link's own settings where it says nothing."""
    if not options.target:
        raise ConfigError("--backend", "url", options.url, "needs a device, e.g. serial:///dev/ttyAMA0")
    link = SerialLink(options.target)
    link.baudrate = options.integer("baud", link.baudrate, *_BAUD)
    link.timeout = options.number("timeout", link.timeout, *_TIMEOUT, "s")
    link.retries = options.integer("retries", link.retries, *_RETRIES)
    return link


def lead_option(options: UrlOptions) -> float | None:
    """The ``lead_periods`` option: ``auto`` (None, the default) or a number of periods."""
    if options.text("lead_periods", "auto") == "auto":
        return None
    return options.number("lead_periods", 1.0, 0.0, _MAX_LEAD_PERIODS, "periods (or auto)")


def emulator_dynamics(query_time: float, full_speed: float, servo_accel: float, source: str) -> Dynamics:
    """The :class:`Dynamics` of a myArm whose queries take ``query_time`` [s] and whose servos
    run at up to ``full_speed`` [rad/s] and ``servo_accel`` [rad/s²]: the firmware emulator with
    those settings, driven by this driver by direct calls, is its model."""
    query = (
        f"pty=0&query_delay={query_time:g}&full_speed_deg_s={math.degrees(full_speed):g}"
        f"&max_accel_deg_s2={math.degrees(servo_accel):g}"
    )
    return Dynamics(
        read_delay=query_time,
        servo="position",
        max_accel=servo_accel,
        resolution=_WIRE_STEP,
        model_url=f"emulator://?{query}",
        source=source,
    )


@dataclass
class WireDither:
    """What the wire's steps would lose, made good.

    The speed byte comes in 1 % steps (1.8°/s at 180°/s), and the servos move the fastest joint
    at the byte's speed (the others at their share of it): the ceiling alone runs the arm up to
    a step too fast, which the feedback corrects only in part (measured on the emulator's
    default task: the joints 2–7 mrad ahead in depart, 13 mrad of tool rotation; 2.9 mrad with
    this). So the byte is the floor or the ceiling by turns, ``speed`` [rad] carrying how far
    the fastest joint is behind what was asked (within a step's distance a period). Targets
    come in hundredths of a degree: a correction smaller than half of one rounds back to where
    the joint is, a dead band that held the arm 0.11 mm / 1.1 mrad off at the release (and
    the cube 0.13 mm off its goal; 0.02 mm with this): :meth:`on_wire` moves such a target one
    step on."""

    speed: float = 0.0

    def byte(self, speed: float, period: float, full_speed: float) -> int:
        """The byte for the fastest joint's wanted ``speed`` [rad/s] over ``period`` [s]."""
        step = full_speed / 100.0
        if period <= 0.0 or speed <= 0.0 or speed > 100 * step:
            return speed_percent([speed], full_speed)
        percent = int(min(100, max(1, round((speed + self.speed / period) / step))))
        self.speed = max(-step * period, min(step * period, self.speed + (speed - percent * step) * period))
        return percent

    def on_wire(self, q: Array, q_now: Array | None) -> Array:
        """``q`` [rad] as the wire will carry it: the nearest step, or, where that is the step
        the joint reads now (``q_now``) and ``q`` asks for a quarter of a step or more away
        from it, the next step that way."""
        sent = np.array(nearest_on_wire(q.tolist()))
        if q_now is None:
            return sent
        here = np.array(nearest_on_wire(q_now.tolist()))
        ask = q - q_now
        stuck = (np.abs(sent - here) < 0.5 * _WIRE_STEP) & (np.abs(ask) >= 0.25 * _WIRE_STEP)
        out: Array = np.where(stuck, here + np.sign(ask) * _WIRE_STEP, sent)
        return out

    def reset(self) -> None:
        self.speed = 0.0


def lead_seconds(
    dq: Array,
    period: float,
    lead_periods: float | None,
    full_speed: float,
    servo_accel: float,
    percent: int = 0,
) -> float:
    """How far past its one-period target a command ``dq`` [rad/s] is aimed, in seconds of its
    motion: ``lead_periods`` periods of ``period`` [s], or (None) as far as the fastest joint
    needs to brake from the speed byte's speed (``percent``, by default the one that covers
    ``dq``) at ``servo_accel`` [rad/s²]. The servo then cruises to the target and starts braking
    there, where the next target takes over: a fixed lead overshoots slow moves (a servo speed
    cannot go below 1 %) and makes fast ones brake early. Either way, if the stream stops the
    arm stops within this much motion."""
    if lead_periods is not None:
        return lead_periods * period
    percent = percent or speed_percent(dq, full_speed)
    return speed_of_percent(percent, full_speed) / (2.0 * servo_accel)


def streamed_target(
    command: JointCommand,
    lead_periods: float | None,
    full_speed: float,
    servo_accel: float,
    limits: JointLimits,
    dither: WireDither | None = None,
    q_now: Array | None = None,
) -> tuple[Array, int]:
    """(position target [rad], speed byte) that stream ``command`` to a myArm: its one-period
    target led on by the commanded velocity (:func:`lead_seconds`), clipped to ``limits``, at
    the nearest hundredth of a degree on the wire; the speed byte from ``dither`` when given,
    else the one that covers the fastest joint."""
    fastest = max(map(abs, command.dq.tolist()))
    percent = (
        dither.byte(fastest, command.period, full_speed)
        if dither is not None
        else speed_percent(command.dq, full_speed)
    )
    lead = lead_seconds(command.dq, command.period, lead_periods, full_speed, servo_accel, percent)
    target = limits.clip(command.q + command.dq * lead)
    if dither is not None:
        return limits.clip(dither.on_wire(target, q_now)), percent
    return np.array(nearest_on_wire(target.tolist())), percent


def read_dynamics(path: str) -> dict[str, float | str]:
    """The figures a ``check --dynamics --out`` file holds: ``query_time`` [s], ``full_speed``
    [rad/s], ``servo_accel`` [rad/s²] and ``measured`` (where and when). ConfigError naming the
    file and the key for anything missing, out of range or unknown."""
    name, top = read_toml(path, "dynamics")
    t = top.table("dynamics")
    speed = t.number("full_speed_deg_s", lo=_FULL_SPEED_DEG_S[0], hi=_FULL_SPEED_DEG_S[1], unit="°/s")
    accel = t.number("servo_accel_deg_s2", lo=_SERVO_ACCEL_DEG_S2[0], hi=_SERVO_ACCEL_DEG_S2[1], unit="°/s²")
    out: dict[str, float | str] = {
        "query_time": t.number("query_time_s", lo=_QUERY_TIME[0], hi=_QUERY_TIME[1], unit="s"),
        "full_speed": math.radians(speed),
        "servo_accel": math.radians(accel),
        "measured": str(t.raw("measured", f"the file {name}")),
    }
    for key in (
        "query_time_uncertainty_s",
        "full_speed_uncertainty_deg_s",
        "servo_accel_uncertainty_deg_s2",
        "command_delay_s",
        "command_delay_uncertainty_s",
    ):
        t.number(key, 0.0, lo=0.0)  # read and checked; the model does not use them
    t.finish()
    top.finish()
    return out


def full_speed_option(options: UrlOptions) -> float:
    """The ``full_speed_deg_s`` option [rad/s]: the joint speed at speed byte 100."""
    deg_s = options.number("full_speed_deg_s", math.degrees(DEFAULT_FULL_SPEED), *_FULL_SPEED_DEG_S, "°/s")
    return math.radians(deg_s)


class MyArmBackend(BackendBase):
    """The real arm (or anything speaking its protocol) behind the Backend seam.

    ``full_speed``: the joint speed at speed byte 100 [rad/s] (the fastest a joint moves, so
    ``limits.dq_max``); ``lead_periods``: see :data:`LEAD_PERIODS`; ``query_time`` [s] and
    ``servo_accel`` [rad/s²]: the arm's model (:attr:`dynamics`); ``measured``: where they come
    from, when not the assumed defaults.
    """

    leads_by_period = True

    def __init__(
        self,
        link: SerialLink,
        model: ArmModel,
        *,
        clock: Clock | None = None,
        full_speed: float = DEFAULT_FULL_SPEED,
        lead_periods: float | None = LEAD_PERIODS,
        query_time: float = QUERY_TIME,
        servo_accel: float = SERVO_ACCEL,
        measured: str = "",
        url: str = "",
    ) -> None:
        # The configured limits until the start-up probe narrows them to the firmware's.
        limits = JointLimits(model.q_min, model.q_max, np.full(model.n, full_speed))
        super().__init__(url or f"serial://{link.url}", model.n, limits)
        self.lead_periods = lead_periods
        self.query_time = query_time
        self._servo_accel = servo_accel
        self._measured = measured
        self.link = link
        self.arm = MyArm(link)
        self.model = model
        self.clock: Clock = clock if clock is not None else WallClock()
        self.full_speed = full_speed
        self.firmware: dict[str, object] = {}
        self._velocity = VelocityEstimate()
        # Between readings of the gripper (at connect, and while a command plays out) its
        # opening is estimated from the last command and the stroke time.
        self.gripper_time = 0.5
        self._gripper_from = 1.0
        self._gripper_to = 1.0
        self._gripper_t = -math.inf
        self._gripper_measured: float | None = None
        # Every this many reads the power state is asked too (one extra query): a controller
        # that lost its power still answers GET_ANGLES, and its servos ignore every target.
        self.power_check_every = POWER_CHECK_EVERY
        self._reads = 0
        self._side_due = False  # a reading's side queries are still to be made
        self._dither = WireDither()
        self._power_off = False  # what the last power check found

    @classmethod
    def from_url(cls, url: str, *, model: ArmModel, clock: Clock | None = None) -> MyArmBackend:
        """``serial://<pyserial URL>?baud=&timeout=&retries=&full_speed_deg_s=&lead_periods=`` and the
        model's ``query_time=&servo_accel_deg_s2=``; ConfigError for a URL without a device, an
        unknown option or a bad value."""
        options = UrlOptions(
            url,
            (
                "baud",
                "timeout",
                "retries",
                "full_speed_deg_s",
                "lead_periods",
                "query_time",
                "servo_accel_deg_s2",
                "dynamics",
            ),
        )
        # The model: a measured file (check --dynamics --out), then the URL's own options.
        measured = read_dynamics(options.text("dynamics", "")) if "dynamics" in options else {}
        query = float(measured.get("query_time", QUERY_TIME))
        accel = float(measured.get("servo_accel", SERVO_ACCEL))
        given = [k for k in ("query_time", "servo_accel_deg_s2") if k in options]
        source = f"measured: {measured['measured']}" if measured else ""
        if given:
            source = (f"{source}; " if source else "") + f"the URL's {' and '.join(given)}"
        full_speed = full_speed_option(options)
        if measured and "full_speed_deg_s" not in options:
            full_speed = float(measured["full_speed"])
        return cls(
            _serial_link(options),
            model,
            clock=clock,
            full_speed=full_speed,
            lead_periods=lead_option(options),
            query_time=options.number("query_time", query, *_QUERY_TIME, "s"),
            servo_accel=math.radians(
                options.number("servo_accel_deg_s2", math.degrees(accel), *_SERVO_ACCEL_DEG_S2, "°/s²")
            ),
            measured=source,
            url=url,
        )

    def lead_seconds(self, dq: Array, period: float) -> float:
        """How far past its one-period target a command ``dq`` is aimed [s of its motion]."""
        return lead_seconds(dq, period, self.lead_periods, self.full_speed, self._servo_accel)

    @property
    def dynamics(self) -> Dynamics:
        """The arm's model: queries of ``query_time``, position servos at ``servo_accel``;
        played by the emulator with those settings (the same driver, by direct calls)."""
        source = self._measured or (
            "assumed: the reported 20 ms query, 600°/s² servos; "
            "measure them with `myarm-hil check --dynamics`"
        )
        return emulator_dynamics(self.query_time, self.full_speed, self._servo_accel, f"serial://: {source}")

    # -- lifecycle
    def _connect(self) -> None:
        self.link.open()
        try:
            self._probe()
        except BaseException:
            self.link.close()
            raise

    def _probe(self) -> None:
        arm = self.arm
        self.firmware["system_version"] = arm.system_version()
        if not arm.is_powered():
            log.info("%s: controller reports power off; powering on", self.url)
            arm.power_on()
            if not arm.is_powered():
                raise BackendError(f"{self.url}: the controller stays powered off after power_on")
        arm.set_fresh_mode(1)
        mode = arm.fresh_mode()
        if mode != 1:
            raise BackendError(
                f"{self.url}: fresh mode reads back {mode} after setting 1 (streaming needs 1)"
            )
        self._take_firmware_limits()
        # Where the gripper is, not where it would be after a fresh power-up: a supervisor
        # restarted mid-transport finds it closed on the cube.
        opening = arm.gripper_value()
        if opening > 100:
            raise BackendError(f"{self.url}: the gripper reads {opening}, outside 0-100")
        self._gripper_from = self._gripper_to = opening / 100.0
        self._gripper_measured = opening / 100.0
        self._dither.reset()
        self._side_due = False
        self._power_off = False
        self._gripper_t = -math.inf

    def _take_firmware_limits(self) -> None:
        """The narrower of the firmware's and the configured joint limits become ``limits``."""
        fw_min, fw_max = self.arm.joint_limits(self.n_joints)
        self.firmware["q_min"], self.firmware["q_max"] = fw_min, fw_max
        configured = JointLimits(self.model.q_min, self.model.q_max, np.full(self.n_joints, self.full_speed))
        try:
            self.limits = configured.narrowed(fw_min, fw_max)
        except ValueError:
            raise BackendError(f"{self.url}: firmware and configured joint limits do not overlap") from None
        narrower = np.nonzero((fw_min > self.model.q_min) | (fw_max < self.model.q_max))[0]
        if narrower.size:
            log.warning("%s: firmware limits narrower on joints %s", self.url, [int(i) + 1 for i in narrower])

    def _close(self) -> None:
        if self.connected and self.link.is_open:
            try:
                self.arm.stop()
            except BackendError as exc:
                log.warning("%s: stop on close failed: %s", self.url, exc)
        self._velocity.reset()
        self.link.close()

    def report(self) -> dict[str, object]:
        """What the link saw (for the run summary and the bring-up report)."""
        st = self.link.stats
        rtt = sorted(st.round_trip_s)
        return {
            "requests": st.requests,
            "sends": st.sends,
            "timeouts": st.timeouts,
            "retries": st.retries,
            "foreign_frames": st.foreign_frames,
            "stale_bytes": st.stale_bytes,
            "round_trip_median_ms": 1000 * rtt[len(rtt) // 2] if rtt else None,
        }

    # -- the Backend protocol
    def _read(self) -> JointState:
        # No retry in the loop: a missing reading is the supervisor's fault to handle this
        # period, not a half-second stall waiting for a second try.
        if self._side_due:  # no write came after the last reading: its side queries now
            self._side_queries()
        # The controller samples the joints when the query arrives and answers some 20 ms
        # later: the reading is of the time the query went out.
        t = self.clock.now()
        q = self.arm.angles(retries=0)
        self._reads += 1
        self._side_due = True
        faults: tuple[str, ...] = ("power_off",) if self._power_off else ()
        gripper = self._gripper_measured if self._gripper_measured is not None else self._gripper_estimate(t)
        return JointState(q, self._velocity.update(t, q), gripper, t, faults)

    def _side_queries(self) -> None:
        """The queries besides the angles, after the command a reading led to, so that every
        reading takes one query and the command follows it by the same time (measured on the
        emulator's default task: a 40–60 ms read on one tick in ten, and on every tick while the
        gripper was watched, put 3 mrad more of tracking error in the return). Every
        ``power_check_every`` reads: is the controller powered (a powered-off one still answers
        GET_ANGLES; the next reading carries the fault ``power_off``). While a gripper command
        plays out: the opening, read back (a gripper that does not move must not pass for one
        that did) until it is there."""
        self._side_due = False
        if self.power_check_every and self._reads % self.power_check_every == 0:
            self._power_off = not self.arm.is_powered(retries=0)
        if self.clock.now() - self._gripper_t < self.gripper_time + _GRIPPER_WATCH:
            opening = self.arm.gripper_value(retries=0) / 100.0
            self._gripper_measured = opening
            if abs(opening - self._gripper_to) <= _GRIPPER_THERE:
                self._gripper_t = -math.inf  # there: the watch is over

    def _gripper_estimate(self, t: float) -> float:
        a = min(1.0, max(0.0, (t - self._gripper_t) / self.gripper_time))
        return self._gripper_from + (self._gripper_to - self._gripper_from) * a

    def _write(self, command: JointCommand) -> None:
        # The last line of defence: the wire never carries a target outside the limits.
        target, speed = streamed_target(
            command,
            self.lead_periods,
            self.full_speed,
            self._servo_accel,
            self.limits,
            self._dither,
            self._velocity.last_q,
        )
        self.arm.send_angles(target, speed)
        if self._side_due:
            self._side_queries()

    def _hold(self) -> None:
        self._dither.reset()
        self.arm.stop()

    def _release_servos(self) -> None:
        # RELEASE_ALL_SERVOS, read back: a person must not push against servos that still hold.
        self._dither.reset()
        self.arm.release_all_servos()
        if self.arm.all_servos_enabled():
            self.arm.focus_all_servos()
            raise BackendError(
                f"{self.url}: the controller still reports every servo enabled after RELEASE_ALL_SERVOS"
            )

    def _engage_servos(self) -> None:
        # FOCUS_SERVO 0: every servo holds where it is now, where the person left the arm.
        self.arm.focus_all_servos()
        self._dither.reset()
        if not self.arm.all_servos_enabled():
            raise BackendError(
                f"{self.url}: not every servo reports enabled after FOCUS_SERVO 0: the arm may be limp"
            )

    def _set_gripper(self, opening: float) -> None:
        self.arm.set_gripper_value(round(opening * 100))
        t = self.clock.now()
        self._gripper_from = self._gripper_estimate(t)
        self._gripper_to = opening
        self._gripper_t = t
        self._side_due = True  # read it back before the next reading
