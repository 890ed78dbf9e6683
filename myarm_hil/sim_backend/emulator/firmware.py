"""The base controller's firmware: what it does with each command, and what it answers.

:class:`Firmware` holds the controller's state (the :class:`~.servo.Servos`, the gripper, the
LED colour) and the records tests read; it has no I/O, no threads and no clock of its own: the
caller passes ``now`` (``time.monotonic()`` [s]) and serialises the calls. The command table is
declarative: :data:`CONSTANT_REPLIES` for the queries whose answer never changes, and one
handler per command, registered by ``@_serves(Command.X)``. Payloads are read and replies
written with the wire codec of ``driver.protocol`` (the driver's codec), so the two ends of the
wire cannot drift apart. A payload the codec rejects makes the frame malformed: ignored,
counted.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from myarm_hil.driver import protocol as p
from myarm_hil.driver.protocol import N_JOINTS, OPTIONAL_ACK, Command, Frame
from myarm_hil.errors import ProtocolError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array
from myarm_hil.sim_backend.emulator.servo import Gripper, Servos

log = logging.getLogger(__name__)

RECORD_LIMIT = 100_000  # recorded targets kept (about 80 min of a 20 Hz stream)
ACK_PAYLOAD = b"\x01"
IN_POSITION_TOLERANCE = math.radians(0.5)  # IS_IN_POSITION [rad]
GRIPPER_TIME = 0.5  # [s] for a full 0 ↔ 100 stroke

# Identity and health: what the emulated controller reports about itself.
ROBOT_VERSION = 1
SYSTEM_VERSION = 1.2
BASIC_VERSION = 1.1
ATOM_VERSION = 6.2
SERVO_VOLTAGE = 12.0  # [V]
SERVO_TEMPERATURE = 34  # [°C]

# Queries whose answer never changes: their reply payloads.
CONSTANT_REPLIES: dict[int, bytes] = {
    Command.GET_ROBOT_VERSION: p.encode_u8_reply(ROBOT_VERSION, "robot version"),
    Command.GET_SYSTEM_VERSION: p.encode_version_reply(SYSTEM_VERSION),
    Command.GET_BASIC_VERSION: p.encode_version_reply(BASIC_VERSION),
    Command.GET_ATOM_VERSION: p.encode_version_reply(ATOM_VERSION),
    Command.GET_ROBOT_ID: p.encode_u8_reply(0, "robot id"),
    Command.GET_ERROR_INFORMATION: p.encode_u8_reply(0, "error information"),
    Command.IS_CONTROLLER_CONNECTED: p.encode_u8_reply(1, "controller connected"),
    Command.READ_NEXT_ERROR: p.encode_bytes7_reply([0] * N_JOINTS, "servo error"),
    Command.GET_SERVO_VOLTAGES: p.encode_voltages_reply([SERVO_VOLTAGE] * N_JOINTS),
    Command.GET_SERVO_STATUS: p.encode_bytes7_reply([0] * N_JOINTS, "servo status"),
    Command.GET_SERVO_TEMPS: p.encode_bytes7_reply([SERVO_TEMPERATURE] * N_JOINTS, "servo temperature"),
}

# The other commands: request payload → reply payload (``None``: no reply).
_HANDLERS: dict[int, Callable[[Firmware, bytes], bytes | None]] = {}
_H = TypeVar("_H", bound=Callable[..., bytes | None])


def _serves(cmd: Command) -> Callable[[_H], _H]:
    """Register the decorated method as the handler of ``cmd``."""

    def register(handler: _H) -> _H:
        _HANDLERS[cmd] = handler
        return handler

    return register


def _flag(value: bool, what: str) -> bytes:
    return p.encode_u8_reply(int(value), what)


@dataclass(frozen=True, eq=False)
class TargetRecord:
    """One joint target as it arrived on the wire.

    Attributes:
        t: arrival time, ``time.monotonic()`` [s].
        cmd: SEND_ANGLES or SEND_ANGLE.
        q: (n,) the requested joint target [rad], before clamping (for SEND_ANGLE the other
            joints are the target it was merged into).
        speed: the speed byte [% of full speed].
        joint: 1-based joint of a SEND_ANGLE, ``None`` for SEND_ANGLES.
        out_of_limits: the request was outside the model's joint limits.
        clamped: the request was outside the firmware limits and was clamped to them.
        accepted: the controller acted on it (false when powered off).
    """

    t: float
    cmd: Command
    q: Array
    speed: int
    joint: int | None
    out_of_limits: bool
    clamped: bool
    accepted: bool


class Firmware:
    """The myArm 300 Pi base controller's behaviour, command by command.

    Args:
        model: the arm (``n`` = 7); its limits are the initial firmware limits and the limits a
            target is recorded as out of.
        servos: the servo model, in its initial state.
        full_speed: joint speed [rad/s] at speed byte 100.
        motion_ack: answer the motion commands of ``OPTIONAL_ACK`` with an ACK payload.
        now: ``time.monotonic()`` [s] of the initial state.
    """

    def __init__(
        self, model: ArmModel, servos: Servos, *, full_speed: float, motion_ack: bool, now: float
    ) -> None:
        self.model = model
        self.servos = servos
        self.full_speed = full_speed
        self.motion_ack = motion_ack
        self.gripper = Gripper(GRIPPER_TIME)
        self.color = (0, 0, 0)
        self._t = now
        # Bounded: a long-running emulator must not grow; the out-of-limit ones are kept apart.
        self.targets: deque[TargetRecord] = deque(maxlen=RECORD_LIMIT)
        self.out_of_limit: deque[TargetRecord] = deque(maxlen=RECORD_LIMIT)
        self.commands: Counter[int] = Counter()
        self.ignored: Counter[int] = Counter()
        self.malformed: Counter[int] = Counter()

    def advance(self, now: float) -> None:
        """Bring the joints and the gripper up to ``now`` (exactly; an earlier ``now`` is a no-op)."""
        dt = now - self._t
        if dt < 0.0:
            return
        self._t = now
        self.gripper.advance(dt)
        self.servos.advance(dt)

    def handle(self, fr: Frame, now: float) -> bytes | None:
        """Run one frame at ``now``; returns the reply payload, or ``None`` for no reply."""
        self.advance(now)
        try:
            cmd: int = Command(fr.cmd)
        except ValueError:
            cmd = fr.cmd
        self.commands[cmd] += 1
        if cmd in CONSTANT_REPLIES:
            return CONSTANT_REPLIES[cmd]
        handler = _HANDLERS.get(cmd)
        if handler is None:
            self.ignored[cmd] += 1
            log.debug("emulator: command 0x%02X not supported; ignored", fr.cmd)
            return None
        try:
            reply = handler(self, fr.payload)
        except ProtocolError as exc:
            self.malformed[cmd] += 1
            log.warning(
                "emulator: malformed 0x%02X frame ignored: %s (payload %s)", fr.cmd, exc, fr.payload.hex(" ")
            )
            return None
        if reply is None and self.motion_ack and cmd in OPTIONAL_ACK:
            return ACK_PAYLOAD
        return reply

    def _take_target(self, cmd: Command, q_req: Array, vmax: Array, speed: int, joint: int | None) -> None:
        """Record a joint target ``q_req`` [rad] (at the frame's time) and, when powered, move to it
        (clamped)."""
        lo, hi = self.model.q_min, self.model.q_max
        mask = slice(None) if joint is None else slice(joint - 1, joint)
        out = bool(np.any((q_req[mask] < lo[mask]) | (q_req[mask] > hi[mask])))
        x = self.servos.clip(q_req)
        clamped = bool(np.any(x[mask] != q_req[mask]))
        accepted = self.servos.powered
        record = TargetRecord(self._t, cmd, q_req.copy(), speed, joint, out, clamped, accepted)
        self.targets.append(record)
        if out:
            self.out_of_limit.append(record)
        if out or clamped:
            log.warning(
                "emulator: %s target %s deg outside the %s limits, clamped",
                cmd.name,
                np.round(np.degrees(q_req), 2).tolist(),
                "model" if out else "firmware",
            )
        if accepted:
            self.servos.set_target(x, vmax)

    # ------------------------------------------------------------------ queries

    @_serves(Command.IS_POWER_ON)
    def _is_power_on(self, payload: bytes) -> bytes:
        return _flag(self.servos.powered, "power")

    @_serves(Command.GET_FRESH_MODE)
    def _get_fresh_mode(self, payload: bytes) -> bytes:
        return p.encode_u8_reply(self.servos.fresh_mode, "fresh mode")

    @_serves(Command.IS_PAUSED)
    def _is_paused(self, payload: bytes) -> bytes:
        return _flag(self.servos.paused, "paused")

    @_serves(Command.IS_MOVING)
    def _is_moving(self, payload: bytes) -> bytes:
        return _flag(self.servos.moving(), "moving")

    @_serves(Command.GET_ANGLES)
    def _get_angles(self, payload: bytes) -> bytes:
        return p.encode_angles_reply(self.servos.q)

    @_serves(Command.IS_IN_POSITION)
    def _is_in_position(self, payload: bytes) -> bytes:
        want = p.decode_is_in_position_request(payload)
        if want is None:  # coordinates are not modelled: never in position
            return _flag(False, "in position")
        return _flag(bool(np.all(np.abs(self.servos.q - want) <= IN_POSITION_TOLERANCE)), "in position")

    @_serves(Command.GET_ENCODER)
    def _get_encoder(self, payload: bytes) -> bytes:
        j = p.decode_joint_request(payload)
        return p.encode_encoders_reply(self.servos.q[j - 1 : j])

    @_serves(Command.GET_ENCODERS)
    def _get_encoders(self, payload: bytes) -> bytes:
        return p.encode_encoders_reply(self.servos.q)

    @_serves(Command.GET_JOINT_MIN_ANGLE)
    def _get_joint_min_angle(self, payload: bytes) -> bytes:
        j = p.decode_joint_request(payload)
        return p.encode_joint_limit_reply(j, float(self.servos.q_min[j - 1]))

    @_serves(Command.GET_JOINT_MAX_ANGLE)
    def _get_joint_max_angle(self, payload: bytes) -> bytes:
        j = p.decode_joint_request(payload)
        return p.encode_joint_limit_reply(j, float(self.servos.q_max[j - 1]))

    @_serves(Command.IS_SERVO_ENABLE)
    def _is_servo_enable(self, payload: bytes) -> bytes:
        j = p.decode_joint_request(payload)
        return p.encode_joint_flag_reply(j, int(bool(self.servos.holding()[j - 1])))

    @_serves(Command.IS_ALL_SERVO_ENABLE)
    def _is_all_servo_enable(self, payload: bytes) -> bytes:
        return _flag(bool(np.all(self.servos.holding())), "all servos enabled")

    @_serves(Command.GET_GRIPPER_VALUE)
    def _get_gripper_value(self, payload: bytes) -> bytes:
        return p.encode_u8_reply(round(self.gripper.value), "gripper value")

    @_serves(Command.GET_SERVO_SPEEDS)
    def _get_servo_speeds(self, payload: bytes) -> bytes:
        return p.encode_servo_speeds_reply(self.servos.v)

    # ------------------------------------------------------------------ power and servos

    @_serves(Command.POWER_ON)
    def _power_on(self, payload: bytes) -> None:
        self.servos.power_on()

    @_serves(Command.POWER_OFF)
    def _power_off(self, payload: bytes) -> None:
        self.servos.cut_power()

    @_serves(Command.RELEASE_ALL_SERVOS)
    def _release_all_servos(self, payload: bytes) -> None:
        p.decode_release_all_servos_request(payload)  # the damping mode is not modelled
        self.servos.release(slice(None))

    @_serves(Command.RELEASE_SERVO)
    def _release_servo(self, payload: bytes) -> None:
        j = p.decode_release_servo_request(payload)
        self.servos.release(slice(j - 1, j))

    @_serves(Command.FOCUS_SERVO)
    def _focus_servo(self, payload: bytes) -> None:
        j = p.decode_focus_servo_request(payload)
        self.servos.focus(slice(None) if j == 0 else slice(j - 1, j))

    @_serves(Command.SET_FRESH_MODE)
    def _set_fresh_mode(self, payload: bytes) -> None:
        self.servos.fresh_mode = p.decode_set_fresh_mode_request(payload)

    # ------------------------------------------------------------------ motion

    @_serves(Command.SEND_ANGLES)
    def _send_angles(self, payload: bytes) -> None:
        angles, speed = p.decode_send_angles_request(payload)
        q_req = np.array(angles, dtype=np.float64)
        # Joint-interpolated, as robot controllers move a multi-joint target: each joint's
        # speed is its share of the largest move, so all arrive together (an assumption to
        # check on the real controller with `myarm-hil check --move`).
        dist = np.abs(self.servos.clip(q_req) - self.servos.q)
        share = dist / max(float(np.max(dist)), 1e-12)
        vmax = np.maximum(share, 1e-3) * p.speed_of_percent(speed, self.full_speed)
        self._take_target(Command.SEND_ANGLES, q_req, vmax, speed, None)

    @_serves(Command.SEND_ANGLE)
    def _send_angle(self, payload: bytes) -> None:
        j, angle, speed = p.decode_send_angle_request(payload)
        x, vmax = self.servos.last_target()
        x[j - 1] = angle
        vmax[j - 1] = p.speed_of_percent(speed, self.full_speed)
        self._take_target(Command.SEND_ANGLE, x, vmax, speed, j)

    @_serves(Command.PAUSE)
    def _pause(self, payload: bytes) -> None:
        self.servos.pause()

    @_serves(Command.RESUME)
    def _resume(self, payload: bytes) -> None:
        self.servos.resume()

    @_serves(Command.STOP)
    def _stop(self, payload: bytes) -> None:
        self.servos.stop()

    def _set_limit(self, payload: bytes, *, upper: bool) -> None:
        j, value = p.decode_set_joint_limit_request(payload)
        try:
            self.servos.set_limit(j - 1, value, upper=upper)
        except ValueError as exc:  # crossing the other limit: the firmware ignores the frame
            raise ProtocolError(str(exc)) from None

    @_serves(Command.SET_JOINT_MIN)
    def _set_joint_min(self, payload: bytes) -> None:
        self._set_limit(payload, upper=False)

    @_serves(Command.SET_JOINT_MAX)
    def _set_joint_max(self, payload: bytes) -> None:
        self._set_limit(payload, upper=True)

    # ------------------------------------------------------------------ gripper and LED

    @_serves(Command.SET_GRIPPER_STATE)
    def _set_gripper_state(self, payload: bytes) -> None:
        flag = p.decode_gripper_state_request(payload)
        if not self.servos.powered:
            return
        if flag == 0:
            self.gripper.command(100.0)
        elif flag == 1:
            self.gripper.command(0.0)
        # 254 / 10 (release) and other flags: the gripper stays where it is.

    @_serves(Command.SET_GRIPPER_VALUE)
    def _set_gripper_value(self, payload: bytes) -> None:
        value = p.decode_gripper_value_request(payload)
        if self.servos.powered:
            self.gripper.command(float(value))

    @_serves(Command.SET_COLOR)
    def _set_color(self, payload: bytes) -> None:
        self.color = p.decode_color_request(payload)
