"""MyArmBackend: the Backend protocol over the myArm 300 Pi's serial protocol (``serial://``).

Start-up probe: versions, power (switched on if off), fresh mode 1 set and read back, the
firmware's joint limits intersected with the configured ones (the narrower wins). Each
``write`` becomes one streamed position target — where the commanded velocity leads in one
period, clipped to the limits — at a speed percentage derived from that velocity; nothing
outside the limits ever reaches the wire. A position target cannot run away: if the
supervisor stops talking, the arm stops at most one period's motion further on, which is this
backend's watchdog. ``read`` queries the angles every time (a missing reply is a
``LinkTimeout``, never the last value) and estimates velocity from successive readings; every
``power_check_every`` reads it also asks whether the controller is powered (a powered-off
controller still answers GET_ANGLES: the reading then carries the fault ``power_off``). The
gripper's opening is read at connect (a restarted supervisor may find it closed on a cube) and
again while a gripper command plays out; in between it is the last reading.

URL: ``serial:///dev/ttyAMA0?baud=115200&timeout=0.1&full_speed_deg_s=180&lead=0.05`` (any pyserial URL
after ``serial://``, e.g. ``serial://socket://127.0.0.1:5000``).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from myarm_hil.backend import BackendBase, Clock, JointCommand, JointState, VelocityEstimate, WallClock
from myarm_hil.driver.link import BAUD, SerialLink
from myarm_hil.driver.myarm import MyArm
from myarm_hil.driver.protocol import DEFAULT_FULL_SPEED, speed_percent
from myarm_hil.errors import BackendError, ConfigError, NotConnected
from myarm_hil.kinematics.arm import ArmModel

log = logging.getLogger(__name__)

# How much further than the supervisor's one-period target to aim [s]: a servo that plans
# a rest-to-rest move to each target slows down before it, so a target only one period ahead
# makes it stop and start every tick (measured on the emulator: 10° of lag on a 0.8 rad/s
# joint with no extra lead, 1.3° with one more period). Bounded: if the stream stops, the
# arm stops at most this much motion further on.
DEFAULT_LEAD = 0.05
POWER_CHECK_EVERY = 10
# The gripper is read back for this long after its stroke time following a command [s].
_GRIPPER_WATCH = 3.0


def _split_serial_url(url: str) -> tuple[str, dict[str, str]]:
    if not url.startswith("serial://"):
        raise ConfigError("--backend", "url", url, "must start with serial://")
    rest = url[len("serial://") :]
    target, _, query = rest.partition("?")
    if not target:
        raise ConfigError("--backend", "url", url, "needs a device, e.g. serial:///dev/ttyAMA0")
    options = dict(kv.partition("=")[::2] for kv in query.split("&") if kv)
    return target, options


class MyArmBackend(BackendBase):
    """The real arm (or anything speaking its protocol) behind the Backend seam."""

    def __init__(
        self,
        link: SerialLink,
        model: ArmModel,
        *,
        clock: Clock | None = None,
        full_speed: float = DEFAULT_FULL_SPEED,
        lead: float = DEFAULT_LEAD,
        url: str = "",
    ) -> None:
        self.url = url or f"serial://{link.url}"
        self.lead = lead
        self.link = link
        self.arm = MyArm(link)
        self.model = model
        self.n_joints = model.n
        self.clock: Clock = clock if clock is not None else WallClock()
        self.full_speed = full_speed
        self.q_min = model.q_min.copy()
        self.q_max = model.q_max.copy()
        self.firmware: dict[str, object] = {}
        self._velocity = VelocityEstimate()
        # Between readings of the gripper (at connect, and while a command plays out) its
        # opening is estimated from the last command and the stroke time.
        self.gripper_time = 0.5
        self._gripper_from = 1.0
        self._gripper_to = 1.0
        self._gripper_t = -math.inf
        self._gripper_measured: float | None = None
        self._connected = False
        # Every this many reads the power state is asked too (one extra query): a controller
        # that lost its power still answers GET_ANGLES, and its servos ignore every target.
        self.power_check_every = POWER_CHECK_EVERY
        self._reads = 0

    @classmethod
    def from_url(cls, url: str, *, model: ArmModel, clock: Clock | None = None) -> MyArmBackend:
        target, options = _split_serial_url(url)
        allowed = {"baud", "timeout", "full_speed_deg_s", "retries", "lead"}
        for key in options:
            if key not in allowed:
                raise ConfigError(
                    "--backend", key, options[key], f"unknown serial:// option; allowed: {sorted(allowed)}"
                )

        def number(key: str, default: float, lo: float, hi: float) -> float:
            try:
                x = float(options.get(key, default))
            except ValueError:
                raise ConfigError("--backend", key, options[key], "must be a number") from None
            if not (math.isfinite(x) and lo <= x <= hi):
                raise ConfigError("--backend", key, x, f"must be in [{lo}, {hi}]")
            return x

        link = SerialLink(
            target,
            baudrate=int(number("baud", BAUD, 1200, 4_000_000)),
            timeout=number("timeout", 0.1, 0.005, 5.0),
            retries=int(number("retries", 2, 0, 10)),
        )
        full = math.radians(number("full_speed_deg_s", math.degrees(DEFAULT_FULL_SPEED), 1.0, 2000.0))
        lead = number("lead", DEFAULT_LEAD, 0.0, 1.0)
        return cls(link, model, clock=clock, full_speed=full, lead=lead, url=url)

    # -- lifecycle
    def connect(self) -> None:
        self.link.open()
        try:
            self._probe()
        except BaseException:
            self.link.close()
            raise
        self._connected = True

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
        fw_min, fw_max = arm.joint_limits(self.n_joints)
        self.firmware["q_min"], self.firmware["q_max"] = fw_min, fw_max
        self.q_min = np.maximum(self.model.q_min, fw_min)
        self.q_max = np.minimum(self.model.q_max, fw_max)
        if np.any(self.q_min >= self.q_max):
            raise BackendError(f"{self.url}: firmware and configured joint limits do not overlap")
        narrower = np.nonzero((fw_min > self.model.q_min) | (fw_max < self.model.q_max))[0]
        if narrower.size:
            log.warning("%s: firmware limits narrower on joints %s", self.url, [int(i) + 1 for i in narrower])
        # Where the gripper is, not where it would be after a fresh power-up: a supervisor
        # restarted mid-transport finds it closed on the cube.
        opening = arm.gripper_value()
        if opening > 100:
            raise BackendError(f"{self.url}: the gripper reads {opening}, outside 0-100")
        self._gripper_from = self._gripper_to = opening / 100.0
        self._gripper_measured = opening / 100.0
        self._gripper_t = -math.inf

    def close(self) -> None:
        if self._connected and self.link.is_open:
            try:
                self.arm.stop()
            except BackendError as exc:
                log.warning("%s: stop on close failed: %s", self.url, exc)
        self._connected = False
        self._velocity.reset()
        self.link.close()

    def _need(self) -> None:
        if not self._connected:
            raise NotConnected(f"{self.url}: not connected (call connect() first)")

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
    def read(self) -> JointState:
        self._need()
        # No retry in the loop: a missing reading is the supervisor's fault to handle this
        # period, not a half-second stall waiting for a second try.
        q = self.arm.angles(retries=0)
        t = self.clock.now()
        self._reads += 1
        faults: tuple[str, ...] = ()
        if (
            self.power_check_every
            and self._reads % self.power_check_every == 0
            and not self.arm.is_powered(retries=0)
        ):
            faults = ("power_off",)
        gripper = self._gripper_estimate(t)
        if t - self._gripper_t < self.gripper_time + _GRIPPER_WATCH:
            # While a gripper command is playing out, read the opening back (one more query):
            # a gripper that does not move must not pass for one that did.
            gripper = self.arm.gripper_value(retries=0) / 100.0
            self._gripper_measured = gripper
        elif self._gripper_measured is not None:
            gripper = self._gripper_measured
        return JointState(q, self._velocity.update(t, q), gripper, t, faults)

    def _gripper_estimate(self, t: float) -> float:
        a = min(1.0, max(0.0, (t - self._gripper_t) / self.gripper_time))
        return self._gripper_from + (self._gripper_to - self._gripper_from) * a

    def write(self, command: JointCommand) -> None:
        self._need()
        q = np.asarray(command.q, dtype=np.float64)
        dq = np.asarray(command.dq, dtype=np.float64)
        if q.shape != (self.n_joints,) or not np.all(np.isfinite(q)) or not np.all(np.isfinite(dq)):
            raise BackendError(f"{self.url}: command must be {self.n_joints} finite targets")
        # The last line of defence: the wire never carries a target outside the limits.
        target = np.clip(q + dq * self.lead, self.q_min, self.q_max)
        self.arm.send_angles(target, speed_percent(dq, self.full_speed))

    def hold(self) -> None:
        self._need()
        self.arm.stop()

    def set_gripper(self, opening: float) -> None:
        self._need()
        if not (math.isfinite(opening) and 0.0 <= opening <= 1.0):
            raise BackendError(f"{self.url}: gripper opening must be in [0, 1], got {opening}")
        self.arm.set_gripper_value(round(opening * 100))
        t = self.clock.now()
        self._gripper_from = self._gripper_estimate(t)
        self._gripper_to = opening
        self._gripper_t = t
