"""The myArm 300 Pi base-controller protocol as a pure codec: no I/O, no clocks.

Frames are ``FE FE LEN CMD payload… FA`` with LEN = len(payload) + 2 and no checksum. Angles go
on the wire as big-endian int16 hundredths of a degree, truncated toward zero exactly as
pymycobot's ``int(deg * 100)`` does (so our bytes equal the vendor library's); joint limits in
tenths of a degree; speeds, flags and gripper values as one raw byte.

Both ends of the wire are here. The driver's end: request encoders in two layers (``*_deg``
functions take the vendor library's units and are byte-identical to it; the SI functions,
radians, convert and call them), :class:`FrameParser`, which finds frames in any byte stream,
and the ``decode_*`` reply decoders. The firmware's end, for the emulator: the
``decode_*_request`` decoders and the ``encode_*_reply`` encoders. One module on purpose, over
the usual size: each encoder sits beside its decoder, so the two ends cannot drift apart.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from myarm_hil.errors import ProtocolError

HEADER = 0xFE
FOOTER = 0xFA
MAX_LEN = 30  # the longest LEN pymycobot accepts (payload ≤ 28 bytes)
N_JOINTS = 7


class Command(enum.IntEnum):
    """Command codes of the myArm 300 Pi (pymycobot 4.0.7's ProtocolCode, MyArm subset)."""

    GET_ROBOT_VERSION = 0x01
    GET_SYSTEM_VERSION = 0x02
    GET_ROBOT_ID = 0x03
    GET_ERROR_INFORMATION = 0x07
    CLEAR_ERROR_INFORMATION = 0x08
    GET_ATOM_VERSION = 0x09
    POWER_ON = 0x10
    POWER_OFF = 0x11
    IS_POWER_ON = 0x12
    RELEASE_ALL_SERVOS = 0x13
    IS_CONTROLLER_CONNECTED = 0x14
    READ_NEXT_ERROR = 0x15
    SET_FRESH_MODE = 0x16
    GET_FRESH_MODE = 0x17
    GET_ANGLES = 0x20
    SEND_ANGLE = 0x21
    SEND_ANGLES = 0x22
    GET_COORDS = 0x23
    SEND_COORD = 0x24
    SEND_COORDS = 0x25
    PAUSE = 0x26
    IS_PAUSED = 0x27
    RESUME = 0x28
    STOP = 0x29
    IS_IN_POSITION = 0x2A
    IS_MOVING = 0x2B
    JOG_ANGLE = 0x30
    JOG_ABSOLUTE = 0x31
    JOG_COORD = 0x32
    JOG_INCREMENT = 0x33
    GET_ENCODER = 0x3B
    GET_ENCODERS = 0x3D
    GET_JOINT_MIN_ANGLE = 0x4A
    GET_JOINT_MAX_ANGLE = 0x4B
    SET_JOINT_MIN = 0x4C
    SET_JOINT_MAX = 0x4D
    IS_SERVO_ENABLE = 0x50
    IS_ALL_SERVO_ENABLE = 0x51
    RELEASE_SERVO = 0x56
    FOCUS_SERVO = 0x57
    GET_GRIPPER_VALUE = 0x65
    SET_GRIPPER_STATE = 0x66
    SET_GRIPPER_VALUE = 0x67
    SET_COLOR = 0x70
    GET_BASIC_VERSION = 0xC1
    GET_ANGLES_COORDS = 0xD5
    GET_SERVO_SPEEDS = 0xE1
    GET_SERVO_VOLTAGES = 0xE3
    GET_SERVO_STATUS = 0xE4
    GET_SERVO_TEMPS = 0xE5


def command_name(cmd: int) -> str:
    """A command in words for messages: ``get-angles`` for 0x20; unknown codes as ``command 0x5F``."""
    try:
        return Command(cmd).name.lower().replace("_", "-")
    except ValueError:
        return f"command 0x{cmd:02X}"


# Motion commands pymycobot 4.0.7 waits on; the firmware may or may not acknowledge them.
OPTIONAL_ACK = frozenset(
    {
        Command.SEND_ANGLE,
        Command.SEND_ANGLES,
        Command.SEND_COORD,
        Command.SEND_COORDS,
        Command.SET_GRIPPER_VALUE,
    }
)


@dataclass(frozen=True)
class Frame:
    """One frame: a command code and its payload bytes."""

    cmd: int
    payload: bytes = b""

    def encode(self) -> bytes:
        return frame(self.cmd, self.payload)


# ----------------------------------------------------------------------------------- encoding


def frame(cmd: int, payload: bytes = b"") -> bytes:
    """``FE FE LEN CMD payload FA`` with LEN = len(payload) + 2."""
    if not 0 <= cmd <= 0xFF:
        raise ProtocolError(f"command code {cmd} is not a byte")
    if len(payload) + 2 > MAX_LEN:
        raise ProtocolError(f"payload of {len(payload)} bytes is longer than the protocol carries (28)")
    return bytes((HEADER, HEADER, len(payload) + 2, cmd)) + payload + bytes((FOOTER,))


def _u8(value: int, what: str, lo: int = 0, hi: int = 255) -> bytes:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ProtocolError(f"{what} must be a whole number in [{lo}, {hi}], got {value!r}")
    return bytes((value,))


def _i16(value: int, what: str) -> bytes:
    if not -32768 <= value <= 32767:
        raise ProtocolError(f"{what} = {value} does not fit the wire's int16")
    return struct.pack(">h", value)


def _centideg(deg: float, what: str) -> bytes:
    if not math.isfinite(deg):
        raise ProtocolError(f"{what} is not finite: {deg}")
    return _i16(int(deg * 100), what)  # int() truncates toward zero, as pymycobot does


# Full-scale joint speed at speed byte 100 [rad/s]: unpublished for the myArm 300 (the maker's
# FAQ says 180°/s); a configuration value until measured on the arm (`myarm-hil check --move`).
DEFAULT_FULL_SPEED = math.radians(180.0)
# The controller's time per query [s] (reported at about 20 ms) and its servos' acceleration
# [rad/s²] (unpublished; assumed): the emulator's defaults, and the serial driver's model of the
# arm until `myarm-hil check --dynamics` has measured them.
QUERY_TIME = 0.02
SERVO_ACCEL = math.radians(600.0)


def nearest_on_wire(q: Iterable[float]) -> list[float]:
    """Joint positions [rad] moved to the middle of the hundredth of a degree nearest to each,
    so that the wire's truncation (``int(deg * 100)``) carries the nearest hundredth instead
    of the one toward zero: a target that truncates falls short by up to 0.01° a joint, a
    dead band the feedback cannot close (measured on the emulator: the cube 0.22 mm from its
    goal at the release, 0.02 mm with this)."""
    out = []
    for x in q:
        n = round(math.degrees(x) * 100.0)
        out.append(math.radians((n + (0.5 if n > 0 else -0.5 if n < 0 else 0.0)) / 100.0))
    return out


def speed_percent(dq: Iterable[float], full_speed: float) -> int:
    """The speed byte (1–100 %) that lets the fastest joint move at |dq| [rad/s]."""
    peak = max((abs(float(x)) for x in dq), default=0.0)
    return int(min(100, max(1, math.ceil(100.0 * peak / full_speed))))


def speed_of_percent(percent: int, full_speed: float) -> float:
    """The joint speed [rad/s] a speed byte asks for (out-of-range bytes clamped to 1–100 %)."""
    return max(1, min(100, percent)) / 100.0 * full_speed


def _speed(speed: int) -> bytes:
    return _u8(speed, "speed [%]", 1, 100)


def _joint_id(joint: int) -> bytes:
    return _u8(joint, "joint id", 1, N_JOINTS)


def encode_query(cmd: Command) -> bytes:
    """A request without payload (every query but the per-joint ones)."""
    return frame(cmd)


def encode_send_angles_deg(angles_deg: Sequence[float], speed: int) -> bytes:
    """SEND_ANGLES: 7 × int16 (deg × 100, truncated) + speed byte."""
    if len(angles_deg) != N_JOINTS:
        raise ProtocolError(f"send_angles needs {N_JOINTS} angles, got {len(angles_deg)}")
    body = b"".join(_centideg(a, f"angle J{i + 1}") for i, a in enumerate(angles_deg))
    return frame(Command.SEND_ANGLES, body + _speed(speed))


def encode_send_angles(q: Sequence[float], speed: int) -> bytes:
    """SEND_ANGLES from joint positions [rad]."""
    return encode_send_angles_deg([math.degrees(x) for x in q], speed)


def encode_send_angle_deg(joint: int, angle_deg: float, speed: int) -> bytes:
    """SEND_ANGLE: joint id, int16 deg × 100, speed."""
    return frame(
        Command.SEND_ANGLE, _joint_id(joint) + _centideg(angle_deg, f"angle J{joint}") + _speed(speed)
    )


def encode_send_angle(joint: int, q: float, speed: int) -> bytes:
    """SEND_ANGLE from a joint position [rad]."""
    return encode_send_angle_deg(joint, math.degrees(q), speed)


def encode_is_in_position_deg(angles_deg: Sequence[float]) -> bytes:
    """IS_IN_POSITION for joint angles: the flag (0 = angles) comes FIRST, as in MyArm 4.0.7."""
    if len(angles_deg) != N_JOINTS:
        raise ProtocolError(f"is_in_position needs {N_JOINTS} angles, got {len(angles_deg)}")
    body = b"".join(_centideg(a, f"angle J{i + 1}") for i, a in enumerate(angles_deg))
    return frame(Command.IS_IN_POSITION, b"\x00" + body)


def encode_set_fresh_mode(mode: int) -> bytes:
    """SET_FRESH_MODE: 1 = newest target wins, 0 = queue."""
    return frame(Command.SET_FRESH_MODE, _u8(mode, "fresh mode", 0, 1))


def encode_joint_query(cmd: Command, joint: int) -> bytes:
    """Per-joint queries: GET_JOINT_MIN/MAX_ANGLE, IS_SERVO_ENABLE, GET_ENCODER."""
    return frame(cmd, _joint_id(joint))


def encode_set_joint_limit_deg(cmd: Command, joint: int, angle_deg: float) -> bytes:
    """SET_JOINT_MIN / SET_JOINT_MAX: joint id, int16 deg × 10 (0.1° units)."""
    if cmd not in (Command.SET_JOINT_MIN, Command.SET_JOINT_MAX):
        raise ProtocolError(f"{cmd!r} is not a joint-limit command")
    if not math.isfinite(angle_deg):
        raise ProtocolError(f"joint limit is not finite: {angle_deg}")
    return frame(cmd, _joint_id(joint) + _i16(int(angle_deg * 10), f"limit J{joint}"))


def encode_release_servo(joint: int) -> bytes:
    return frame(Command.RELEASE_SERVO, _joint_id(joint))


def encode_focus_servo(joint: int) -> bytes:
    """FOCUS_SERVO; joint 0 = every servo (pymycobot's focus_all_servos)."""
    return frame(Command.FOCUS_SERVO, _u8(joint, "joint id", 0, N_JOINTS))


def encode_release_all_servos(no_damping: int | None = None) -> bytes:
    """RELEASE_ALL_SERVOS; with 1 the servos go limp without damping."""
    return frame(
        Command.RELEASE_ALL_SERVOS,
        b""
        if no_damping is None
        else _u8(int(no_damping) if isinstance(no_damping, bool) else no_damping, "release mode", 0, 1),
    )


def encode_gripper_state(flag: int, speed: int) -> bytes:
    """SET_GRIPPER_STATE: 0 open, 1 close, 254 release."""
    if isinstance(flag, bool) or not isinstance(flag, int) or flag not in (0, 1, 254):
        raise ProtocolError(f"gripper flag must be 0 (open), 1 (close) or 254 (release), got {flag!r}")
    return frame(Command.SET_GRIPPER_STATE, bytes((flag,)) + _speed(speed))


def encode_gripper_value(value: int, speed: int) -> bytes:
    """SET_GRIPPER_VALUE: opening 0–100, speed."""
    return frame(Command.SET_GRIPPER_VALUE, _u8(value, "gripper value", 0, 100) + _speed(speed))


def encode_color(r: int, g: int, b: int) -> bytes:
    return frame(Command.SET_COLOR, _u8(r, "red") + _u8(g, "green") + _u8(b, "blue"))


# ----------------------------------------------------------------------------------- parsing


class FrameParser:
    """Streaming frame finder: ``feed(bytes)`` returns the complete frames seen so far.

    Survives garbage before a frame, FE and FA inside a payload, a tripled header (FE FE FE),
    truncated frames and LEN out of range: a candidate whose footer is not FA is dropped and the
    search restarts one byte after its first header byte, so a real frame that began inside the
    rejected bytes is still found. Counts what it dropped (``dropped_bytes``, ``bad_frames``).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.dropped_bytes = 0
        self.bad_frames = 0

    def reset(self) -> None:
        """Forget any partial frame (the link does this before each new request)."""
        self.dropped_bytes += len(self._buf)
        self._buf.clear()

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Frame]:
        self._buf.extend(data)
        out: list[Frame] = []
        buf = self._buf
        i = 0
        while True:
            j = buf.find(HEADER, i)
            if j < 0:
                self.dropped_bytes += len(buf) - i
                i = len(buf)
                break
            self.dropped_bytes += j - i
            i = j
            if len(buf) - i < 3:
                break  # need more bytes
            if buf[i + 1] != HEADER:
                self.dropped_bytes += 1
                i += 1
                continue
            length = buf[i + 2]
            if length == HEADER:
                # FE FE FE …: the frame may start at the second FE.
                self.dropped_bytes += 1
                i += 1
                continue
            if not 2 <= length <= MAX_LEN:
                self.bad_frames += 1
                self.dropped_bytes += 1
                i += 1
                continue
            end = i + 3 + length  # index just past the footer
            if len(buf) < end:
                break
            if buf[end - 1] != FOOTER:
                self.bad_frames += 1
                self.dropped_bytes += 1
                i += 1
                continue
            out.append(Frame(buf[i + 3], bytes(buf[i + 4 : end - 1])))
            i = end
        del buf[:i]
        return out


# ----------------------------------------------------------------------------------- decoding


def _int16s(payload: bytes, n: int, what: str) -> tuple[int, ...]:
    if len(payload) != 2 * n:
        raise ProtocolError(f"{what}: expected {2 * n} payload bytes, got {len(payload)}")
    return struct.unpack(f">{n}h", payload)


def decode_angles_deg(payload: bytes) -> list[float]:
    """GET_ANGLES reply: 7 × int16 / 100 [deg], rounded to 3 decimals as pymycobot does."""
    return [round(v / 100.0, 3) for v in _int16s(payload, N_JOINTS, "GET_ANGLES reply")]


def decode_angles(payload: bytes) -> list[float]:
    """GET_ANGLES reply in radians (from the exact hundredths, not the rounded degrees)."""
    return [math.radians(v / 100.0) for v in _int16s(payload, N_JOINTS, "GET_ANGLES reply")]


def decode_u8(payload: bytes, what: str) -> int:
    """A one-byte reply (flags, modes, versions ×10)."""
    if len(payload) != 1:
        raise ProtocolError(f"{what}: expected 1 payload byte, got {len(payload)}")
    return payload[0]


def decode_joint_limit_deg(payload: bytes, joint: int) -> float:
    """GET_JOINT_MIN/MAX_ANGLE reply ``[id, int16 deg × 10]`` [deg]."""
    if len(payload) != 3:
        raise ProtocolError(f"joint limit reply: expected 3 payload bytes, got {len(payload)}")
    if payload[0] != joint:
        raise ProtocolError(f"joint limit reply is for J{payload[0]}, asked for J{joint}")
    return float(struct.unpack(">h", payload[1:])[0]) / 10.0


def decode_joint_flag(payload: bytes, joint: int) -> int:
    """IS_SERVO_ENABLE reply ``[id, state]``."""
    if len(payload) != 2 or payload[0] != joint:
        raise ProtocolError(f"servo reply for J{joint} malformed: {payload.hex(' ')}")
    return payload[1]


def decode_bytes7(payload: bytes, what: str) -> tuple[int, ...]:
    """Seven raw bytes, one per servo (voltages ×10, status bits, temperatures)."""
    if len(payload) != N_JOINTS:
        raise ProtocolError(f"{what}: expected {N_JOINTS} payload bytes, got {len(payload)}")
    return tuple(payload)


def decode_int16s(payload: bytes, n: int, what: str) -> tuple[int, ...]:
    """n big-endian int16 values (encoders, servo speeds, angles+coords)."""
    return _int16s(payload, n, what)


def decode_joint_limit(payload: bytes, joint: int) -> float:
    """GET_JOINT_MIN/MAX_ANGLE reply in radians."""
    return math.radians(decode_joint_limit_deg(payload, joint))


def decode_version(payload: bytes, what: str) -> float:
    """A version reply (GET_SYSTEM/BASIC/ATOM_VERSION): one byte, the version × 10."""
    return decode_u8(payload, what) / 10.0


def decode_error_information(payload: bytes) -> int:
    """GET_ERROR_INFORMATION reply: its last byte, 0 = no error, 1–7 a joint over its limit."""
    if not payload:
        raise ProtocolError("get-error-information reply has no payload")
    return payload[-1]


def decode_voltages(payload: bytes) -> tuple[float, ...]:
    """GET_SERVO_VOLTAGES reply: seven bytes, volts × 10 → [V]."""
    return tuple(v / 10.0 for v in decode_bytes7(payload, "get-servo-voltages reply"))


# ------------------------------------------------------------------- the firmware's side
# What the controller reads from a request and what it writes in a reply, for the emulator:
# beside the driver's encoders and decoders, so the two ends of the wire cannot drift apart.
# Request decoders raise ProtocolError on a payload the firmware cannot use (it ignores such
# a frame); reply encoders saturate at the int16 range, as the firmware's conversion does.

# Encoder counts: 4096 a turn, 2048 at zero (the servos' 12-bit magnetic encoders).
ENCODER_ZERO = 2048
ENCODER_PER_RAD = 4096 / (2.0 * math.pi)


def _need_length(payload: bytes, what: str, *sizes: int) -> None:
    if len(payload) not in sizes:
        expected = " or ".join(map(str, sizes))
        raise ProtocolError(f"{what}: payload of {len(payload)} bytes, expected {expected}")


def _joint_of(payload: bytes, lo: int = 1) -> int:
    if not payload or not lo <= payload[0] <= N_JOINTS:
        raise ProtocolError(f"joint id must be in [{lo}, {N_JOINTS}]")
    return payload[0]


def _radians_of(payload: bytes) -> list[float]:
    """Big-endian int16 hundredths of a degree → [rad]."""
    return [math.radians(v / 100.0) for v in struct.unpack(f">{len(payload) // 2}h", payload)]


def decode_send_angles_request(payload: bytes) -> tuple[list[float], int]:
    """SEND_ANGLES → (7 joint targets [rad], the speed byte as sent, unchecked)."""
    _need_length(payload, "send-angles", 2 * N_JOINTS + 1)
    return _radians_of(payload[:-1]), payload[-1]


def decode_send_angle_request(payload: bytes) -> tuple[int, float, int]:
    """SEND_ANGLE → (joint 1–7, its target [rad], the speed byte as sent, unchecked)."""
    _need_length(payload, "send-angle", 4)
    return _joint_of(payload), _radians_of(payload[1:3])[0], payload[3]


def decode_is_in_position_request(payload: bytes) -> list[float] | None:
    """IS_IN_POSITION → the 7 joint angles [rad] asked about, or ``None`` for coordinates."""
    if not payload or payload[0] not in (0, 1):
        raise ProtocolError("is-in-position needs the flag byte 0 (angles) or 1 (coords) first")
    if payload[0] == 1:
        _need_length(payload, "is-in-position (coords)", 13)
        return None
    _need_length(payload, "is-in-position", 1 + 2 * N_JOINTS)
    return _radians_of(payload[1:])


def decode_joint_request(payload: bytes) -> int:
    """The joint 1–7 of a per-joint query (GET_JOINT_MIN/MAX_ANGLE, IS_SERVO_ENABLE, GET_ENCODER)."""
    _need_length(payload, "per-joint query", 1)
    return _joint_of(payload)


def decode_release_servo_request(payload: bytes) -> int:
    """RELEASE_SERVO → joint 1–7 (a second byte, the release mode, is allowed and unused)."""
    _need_length(payload, "release-servo", 1, 2)
    return _joint_of(payload)


def decode_focus_servo_request(payload: bytes) -> int:
    """FOCUS_SERVO → joint 1–7, or 0 for every servo."""
    _need_length(payload, "focus-servo", 1)
    return _joint_of(payload, lo=0)


def decode_release_all_servos_request(payload: bytes) -> int | None:
    """RELEASE_ALL_SERVOS → its release-mode byte as sent (unchecked), ``None`` without one."""
    _need_length(payload, "release-all-servos", 0, 1)
    return payload[0] if payload else None


def decode_set_fresh_mode_request(payload: bytes) -> int:
    """SET_FRESH_MODE → 1 (newest target wins) or 0 (queue)."""
    _need_length(payload, "set-fresh-mode", 1)
    if payload[0] not in (0, 1):
        raise ProtocolError("fresh mode must be 0 or 1")
    return payload[0]


def decode_set_joint_limit_request(payload: bytes) -> tuple[int, float]:
    """SET_JOINT_MIN / SET_JOINT_MAX → (joint 1–7, the limit [rad] from its int16 deg × 10)."""
    _need_length(payload, "set-joint-limit", 3)
    (raw,) = struct.unpack(">h", payload[1:])
    return _joint_of(payload), math.radians(raw / 10.0)


def decode_gripper_state_request(payload: bytes) -> int:
    """SET_GRIPPER_STATE → its flag byte as sent (0 open, 1 close, others leave it)."""
    _need_length(payload, "set-gripper-state", 2, 3)
    return payload[0]


def decode_gripper_value_request(payload: bytes) -> int:
    """SET_GRIPPER_VALUE → the opening 0–100."""
    _need_length(payload, "set-gripper-value", 2, 3)
    if payload[0] > 100:
        raise ProtocolError("gripper value must be in [0, 100]")
    return payload[0]


def decode_color_request(payload: bytes) -> tuple[int, int, int]:
    """SET_COLOR → (red, green, blue)."""
    _need_length(payload, "set-color", 3)
    return payload[0], payload[1], payload[2]


def _saturated(values: Iterable[int]) -> bytes:
    return b"".join(struct.pack(">h", max(-32768, min(32767, v))) for v in values)


def _truncated(q: float, scale: float) -> int:
    """[rad] → degrees × ``scale``, truncated toward zero once float noise is rounded off (so a
    target sent as 28 hundredths reads back as 28, not 27)."""
    return int(round(math.degrees(q) * scale, 6))


def encode_angles_reply(q: Iterable[float]) -> bytes:
    """GET_ANGLES reply payload: joint positions [rad] as int16 deg × 100."""
    return _saturated(_truncated(x, 100.0) for x in q)


def encode_u8_reply(value: int, what: str) -> bytes:
    """A one-byte reply payload (flags, modes, the gripper's opening); raises ProtocolError
    outside [0, 255]."""
    return _u8(value, what)


def encode_version_reply(version: float) -> bytes:
    """A version reply payload: the version × 10 in one byte."""
    return _u8(round(version * 10.0), "version × 10")


def encode_joint_limit_reply(joint: int, q: float) -> bytes:
    """GET_JOINT_MIN/MAX_ANGLE reply payload ``[id, int16 deg × 10]`` from a limit [rad]."""
    return _joint_id(joint) + _saturated((_truncated(q, 10.0),))


def encode_joint_flag_reply(joint: int, flag: int) -> bytes:
    """IS_SERVO_ENABLE reply payload ``[id, state]``."""
    return _joint_id(joint) + _u8(flag, "servo state")


def encode_encoders_reply(q: Iterable[float]) -> bytes:
    """GET_ENCODERS (or, with one joint, GET_ENCODER) reply payload from positions [rad]."""
    return _saturated(ENCODER_ZERO + int(x * ENCODER_PER_RAD) for x in q)


def encode_servo_speeds_reply(dq: Iterable[float]) -> bytes:
    """GET_SERVO_SPEEDS reply payload: |velocity| [rad/s] in encoder counts per second."""
    return _saturated(int(abs(v) * ENCODER_PER_RAD) for v in dq)


def encode_bytes7_reply(values: Sequence[int], what: str) -> bytes:
    """Seven one-byte values, one per servo (status bits, temperatures [°C], error codes)."""
    if len(values) != N_JOINTS:
        raise ProtocolError(f"{what}: needs {N_JOINTS} values, got {len(values)}")
    return b"".join(_u8(v, what) for v in values)


def encode_voltages_reply(volts: Sequence[float]) -> bytes:
    """GET_SERVO_VOLTAGES reply payload from seven voltages [V] (volts × 10 a byte)."""
    return encode_bytes7_reply([round(v * 10.0) for v in volts], "servo voltage × 10")
