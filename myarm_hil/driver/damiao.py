"""Damiao DM-J motors on CAN, MIT mode, as a pure codec: no I/O, no clocks.

Frames (8 data bytes, standard 11-bit ids), as Damiao documents them for its DM-J motors and
pymycobot's ``DM_CAN`` module packs them (``tests/test_damiao.py`` holds both to the same bytes):

- MIT command, to the motor's CAN id: ``q`` u16 over ±PMAX, ``dq`` u12 over ±VMAX, ``kp`` u12 over
  0…500, ``kd`` u12 over 0…5, ``τ`` u12 over ±TMAX, packed
  ``q>>8, q&FF, dq>>4, (dq&F)<<4 | kp>>8, kp&FF, kd>>4, (kd&F)<<4 | τ>>8, τ&FF``;
- enable / disable / set zero / clear error, to the CAN id: ``FF×7`` then ``FC`` / ``FD`` / ``FE`` / ``FB``;
- parameter refresh / read / write / save, to 0x7FF: ``id_lo id_hi CC|33|55|AA RID d0..d3``
  (a float32 LE, or a uint32 LE for the integer RIDs);
- feedback, from the motor to its master id: ``d0 = state<<4 | id&F``, ``q`` u16, ``dq`` u12,
  ``τ`` u12, T_MOS and T_rotor in °C.

Scaling is Damiao's (and pymycobot's): clamp to the range, then
``u = trunc((x − min) / (max − min) · (2^bits − 1))``; decoding ``x = u / (2^bits − 1) · span + min``.
Values here are the motor's own: radians of its output shaft; the joint mapping (direction, zero
offset) is the backend's.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

from myarm_hil.errors import ProtocolError

PARAM_ID = 0x7FF  # parameter frames (refresh, read, write, save)
KP_MAX = 500.0
KD_MAX = 5.0


@dataclass(frozen=True)
class MotorModel:
    """A motor type's MIT-mode ranges: position ±pmax [rad], velocity ±vmax [rad/s], torque ±tmax [N·m]."""

    name: str
    pmax: float
    vmax: float
    tmax: float


# Damiao's defaults per model (the PMAX/VMAX/TMAX parameters as shipped).
MODELS: dict[str, MotorModel] = {
    m.name: m
    for m in (
        MotorModel("DM4310", 12.5, 30.0, 10.0),
        MotorModel("DM4310_48V", 12.5, 50.0, 10.0),
        MotorModel("DM4340", 12.5, 10.0, 28.0),
        MotorModel("DM4340_48V", 12.5, 10.0, 28.0),
        MotorModel("DM6006", 12.5, 45.0, 20.0),
        MotorModel("DM8006", 12.5, 45.0, 40.0),
        MotorModel("DM8009", 12.5, 45.0, 54.0),
        MotorModel("DM10010L", 12.5, 25.0, 200.0),
        MotorModel("DM10010", 12.5, 20.0, 200.0),
        MotorModel("DM3507", 12.566, 50.0, 5.0),
        MotorModel("DM2325", 12.5, 45.0, 10.0),
    )
}


class Special(enum.IntEnum):
    """The last byte of the ``FF×7`` command frames."""

    CLEAR_ERROR = 0xFB
    ENABLE = 0xFC
    DISABLE = 0xFD
    SET_ZERO = 0xFE


class ParamOp(enum.IntEnum):
    """Byte 2 of a 0x7FF parameter frame."""

    REFRESH = 0xCC
    READ = 0x33
    WRITE = 0x55
    SAVE = 0xAA


class Rid(enum.IntEnum):
    """Parameter (register) ids used here."""

    TIMEOUT = 9  # CAN command timeout, in 50 µs units (0: off)
    CONTROL_MODE = 10  # 1 MIT, 2 position-velocity, 3 velocity, 4 force-position
    PMAX = 21  # the MIT ranges (float32): position ±PMAX [rad], velocity ±VMAX, torque ±TMAX
    VMAX = 22
    TMAX = 23


MIT_MODE = 1
# Integer registers (uint32 on the wire); the others are float32.
_INT_RIDS = frozenset({7, 8, 9, 10, 13, 14, 15, 16, 35, 36})

# Feedback state codes (the high nibble of d0).
STATE_DISABLED = 0
STATE_ENABLED = 1
STATES: dict[int, str] = {
    0x0: "disabled",
    0x1: "enabled",
    0x8: "over-voltage",
    0x9: "under-voltage",
    0xA: "over-current",
    0xB: "MOS over-temperature",
    0xC: "rotor over-temperature",
    0xD: "communication lost",
    0xE: "overload",
}


def state_name(code: int) -> str:
    """What a feedback state code means."""
    return STATES.get(code, f"error 0x{code:X}")


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """x clamped to [lo, hi] and scaled to an unsigned ``bits``-bit integer (truncated)."""
    if not math.isfinite(x):
        raise ProtocolError(f"cannot encode {x!r}: not finite")
    x = min(max(x, lo), hi)
    return int((x - lo) / (hi - lo) * ((1 << bits) - 1))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """The value an unsigned ``bits``-bit integer stands for over [lo, hi]."""
    return u / ((1 << bits) - 1) * (hi - lo) + lo


@dataclass(frozen=True)
class MitCommand:
    """One MIT-mode command: τ = kp (q − q_m) + kd (dq − dq_m) + tau [motor's radians, N·m]."""

    q: float
    dq: float
    kp: float
    kd: float
    tau: float = 0.0


def encode_mit(cmd: MitCommand, model: MotorModel) -> bytes:
    """The 8 data bytes of an MIT command (values outside the ranges are clamped)."""
    q = float_to_uint(cmd.q, -model.pmax, model.pmax, 16)
    dq = float_to_uint(cmd.dq, -model.vmax, model.vmax, 12)
    kp = float_to_uint(cmd.kp, 0.0, KP_MAX, 12)
    kd = float_to_uint(cmd.kd, 0.0, KD_MAX, 12)
    tau = float_to_uint(cmd.tau, -model.tmax, model.tmax, 12)
    return bytes(
        (
            q >> 8,
            q & 0xFF,
            dq >> 4,
            (dq & 0xF) << 4 | kp >> 8,
            kp & 0xFF,
            kd >> 4,
            (kd & 0xF) << 4 | tau >> 8,
            tau & 0xFF,
        )
    )


def decode_mit(data: bytes, model: MotorModel) -> MitCommand:
    """An MIT command from its 8 data bytes (what the motor sees)."""
    _need8(data, "MIT command")
    q = data[0] << 8 | data[1]
    dq = data[2] << 4 | data[3] >> 4
    kp = (data[3] & 0xF) << 8 | data[4]
    kd = data[5] << 4 | data[6] >> 4
    tau = (data[6] & 0xF) << 8 | data[7]
    return MitCommand(
        uint_to_float(q, -model.pmax, model.pmax, 16),
        uint_to_float(dq, -model.vmax, model.vmax, 12),
        uint_to_float(kp, 0.0, KP_MAX, 12),
        uint_to_float(kd, 0.0, KD_MAX, 12),
        uint_to_float(tau, -model.tmax, model.tmax, 12),
    )


def special(kind: Special) -> bytes:
    """Enable / disable / set-zero / clear-error data bytes."""
    return b"\xff" * 7 + bytes((kind,))


def special_kind(data: bytes) -> Special | None:
    """Which special command these data bytes are, or None for an MIT command."""
    if len(data) == 8 and data[:7] == b"\xff" * 7 and data[7] in Special._value2member_map_:
        return Special(data[7])
    return None


@dataclass(frozen=True)
class Feedback:
    """A motor's feedback frame: state code, its id's low nibble, q [rad], dq [rad/s], τ [N·m], °C."""

    state: int
    motor: int
    q: float
    dq: float
    tau: float
    t_mos: int
    t_rotor: int

    @property
    def ok(self) -> bool:
        return self.state == STATE_ENABLED


def encode_feedback(fb: Feedback, model: MotorModel) -> bytes:
    """The 8 data bytes a motor sends to its master id."""
    if not (0 <= fb.state <= 0xF and 0 <= fb.t_mos <= 0xFF and 0 <= fb.t_rotor <= 0xFF):
        raise ProtocolError(f"feedback fields out of range: {fb}")
    q = float_to_uint(fb.q, -model.pmax, model.pmax, 16)
    dq = float_to_uint(fb.dq, -model.vmax, model.vmax, 12)
    tau = float_to_uint(fb.tau, -model.tmax, model.tmax, 12)
    return bytes(
        (
            fb.state << 4 | fb.motor & 0xF,
            q >> 8,
            q & 0xFF,
            dq >> 4,
            (dq & 0xF) << 4 | tau >> 8,
            tau & 0xFF,
            fb.t_mos,
            fb.t_rotor,
        )
    )


def decode_feedback(data: bytes, model: MotorModel) -> Feedback:
    """A feedback frame's values."""
    _need8(data, "feedback frame")
    q = data[1] << 8 | data[2]
    dq = data[3] << 4 | data[4] >> 4
    tau = (data[4] & 0xF) << 8 | data[5]
    return Feedback(
        data[0] >> 4,
        data[0] & 0xF,
        uint_to_float(q, -model.pmax, model.pmax, 16),
        uint_to_float(dq, -model.vmax, model.vmax, 12),
        uint_to_float(tau, -model.tmax, model.tmax, 12),
        data[6],
        data[7],
    )


def param_frame(can_id: int, op: ParamOp, rid: int = 0, value: float = 0.0) -> bytes:
    """Data bytes of a 0x7FF frame for motor ``can_id``: refresh, read, write (with ``value``) or save."""
    if not 0 <= can_id <= 0x7FF:
        raise ProtocolError(f"CAN id {can_id} is not an 11-bit id")
    if not 0 <= rid <= 0xFF:
        raise ProtocolError(f"register id {rid} is not a byte")
    return bytes((can_id & 0xFF, can_id >> 8, op, rid)) + (
        _value_bytes(rid, value) if op is ParamOp.WRITE else bytes(4)
    )


@dataclass(frozen=True)
class ParamReply:
    """A parameter frame (request or answer): the motor's id, the operation, the register, its value."""

    can_id: int
    op: int
    rid: int
    value: float


def decode_param(data: bytes) -> ParamReply:
    """A 0x7FF request or a motor's parameter answer."""
    _need8(data, "parameter frame")
    rid = data[3]
    raw = bytes(data[4:8])
    value = float(struct.unpack("<I", raw)[0]) if rid in _INT_RIDS else struct.unpack("<f", raw)[0]
    return ParamReply(data[0] | data[1] << 8, data[2], rid, value)


def param_reply(can_id: int, op: int, rid: int, value: float) -> bytes:
    """A motor's answer to a parameter read or write (the request with the register's value)."""
    return bytes((can_id & 0xFF, can_id >> 8, op, rid)) + _value_bytes(rid, value)


def _value_bytes(rid: int, value: float) -> bytes:
    if rid in _INT_RIDS:
        if not (math.isfinite(value) and value == int(value) and 0 <= value <= 0xFFFFFFFF):
            raise ProtocolError(f"register {rid} takes a uint32, got {value!r}")
        return struct.pack("<I", int(value))
    if not math.isfinite(value):
        raise ProtocolError(f"register {rid} takes a finite float32, got {value!r}")
    return struct.pack("<f", value)


def _need8(data: bytes, what: str) -> None:
    if len(data) != 8:
        raise ProtocolError(f"a {what} has 8 data bytes, got {len(data)}: {bytes(data).hex(' ')}")
