"""A CAN arm's motor table: the ``[can]`` table of a robot file → :class:`CanArmConfig`.

One Damiao motor per joint, in joint order, and optionally the gripper's; the bus settings
(bitrate, read timeout, re-requests, refresh frame). Angles in the file are degrees where a key
says ``_deg``, loaded as radians. Every problem raises :class:`~myarm_hil.errors.ConfigError`
naming the file, the key, the value and what is allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from myarm_hil.config.reader import DATA_DIR, Num, Table, field_defaults, read_toml
from myarm_hil.driver.damiao import KD_MAX, KP_MAX, MODELS, PARAM_ID
from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.arm import ArmModel


@dataclass(frozen=True, kw_only=True)
class CanMotor:
    """One joint's motor on the bus: ids, Damiao model, mounting and gains.

    motor angle = direction · joint angle + zero_offset [rad]; q_min / q_max: the joint's limits
    on this arm [rad], the robot's where the table has none. pmax / vmax / tmax: the MIT ranges,
    position ±pmax [rad], velocity ±vmax [rad/s], torque ±tmax [N·m], the model's where the table
    has none.
    """

    joint: str
    can_id: int
    master_id: int
    model: str
    direction: int = 1
    zero_offset: float = 0.0
    q_min: float
    q_max: float
    kp: float
    kd: float
    pmax: float
    vmax: float
    tmax: float


@dataclass(frozen=True, kw_only=True)
class CanGripper:
    """The gripper's motor: its angle at opening 0 (closed) and 1 (open) [rad]."""

    can_id: int
    master_id: int
    model: str
    closed: float
    open: float
    kp: float
    kd: float
    pmax: float
    vmax: float
    tmax: float


@dataclass(frozen=True, kw_only=True)
class CanArmConfig:
    """The ``[can]`` table of a robot file: the motor table and the bus settings."""

    motors: tuple[CanMotor, ...]
    gripper: CanGripper | None = None
    bitrate: int = 1_000_000  # [bit/s]
    timeout: float = 0.01  # how long a read waits for every motor's feedback [s]
    retries: int = 1  # refresh requests re-sent to a motor that has not answered, within one read
    refresh: str = "cc"  # "cc": Damiao's 0xCC status request; "resend": the last command again
    source: str


# The bus settings' bounds. A timeout under 0.1 ms is shorter than one frame at 1 Mbit/s.
BITRATE = Num("bitrate", 10_000, 1_000_000, unit="bit/s")
TIMEOUT = Num("timeout", 1e-4, 1.0, unit="s")
RETRIES = Num("retries", 0, 10)
REFRESH = ("cc", "resend")
# A motor's keys.
_ZERO_OFFSET = Num("zero_offset_deg", -720.0, 720.0, unit="deg")
_KP = Num("kp", 0.0, KP_MAX, lo_open=True, unit="N·m/rad")
_KD = Num("kd", 0.0, KD_MAX, unit="N·m·s/rad")
_RANGES = (  # the MIT ranges: motor registers, the model's as shipped or the table's
    Num("pmax", 0.1, 100.0, unit="rad"),
    Num("vmax", 0.1, 500.0, unit="rad/s"),
    Num("tmax", 0.1, 500.0, unit="N·m"),
)
_IDS = ("can_id", "master_id")
_ID_ALLOWED = "must be a whole number (an 11-bit CAN id, 0x7FF is reserved)"


def load_can_arm(path: str | Path, model: ArmModel) -> CanArmConfig:
    """Read the ``[can]`` motor table of a robot file, checked against ``model`` (one motor per
    joint, in joint order; ids unique; limits within the model's and the motor's range).

    Raises ConfigError naming the file, the key, the value and what is allowed.
    """
    file, top = read_toml(path, "robot")
    if "can" not in top.data:
        raise ConfigError(
            file,
            "can",
            "<missing>",
            "a CAN arm needs a [can] table with its motors (the shipped example: --robot "
            f"{DATA_DIR / 'robot-can-arm.toml'})",
        )
    c = top.table("can")
    d = field_defaults(CanArmConfig)
    bitrate = c.num(BITRATE, d["bitrate"])
    timeout = c.num(TIMEOUT, d["timeout"])
    retries = c.whole(RETRIES, d["retries"], f"must be a whole number {RETRIES.lo}..{RETRIES.hi}")
    refresh = c.string("refresh", d["refresh"], choices=REFRESH)
    items = c.raw("motors")
    if not isinstance(items, list) or len(items) != model.n:
        raise c.fail(
            "motors", items, f"must be a list of {model.n} motor tables, one per joint of {model.name}"
        )
    seen: dict[int, str] = {}
    motors = tuple(_motor(c, i, item, model, seen) for i, item in enumerate(items))
    gripper = _gripper(c.table("gripper"), seen) if "gripper" in c.data else None
    c.finish()
    top.raw("robot", None)
    top.finish()
    return CanArmConfig(
        motors=motors,
        gripper=gripper,
        bitrate=int(bitrate),
        timeout=timeout,
        retries=retries,
        refresh=refresh,
        source=file,
    )


def _ids(t: Table, what: str, seen: dict[int, str]) -> tuple[int, int]:
    """``can_id`` and ``master_id``, neither used before (``seen``: id → its user, updated)."""
    out = []
    for key in _IDS:
        v = t.whole(Num(key, 0, PARAM_ID - 1), None, _ID_ALLOWED)
        if v in seen:
            raise t.fail(key, v, f"is already used by {seen[v]}")
        seen[v] = what
        out.append(v)
    return out[0], out[1]


def _ranges(t: Table, name: str) -> tuple[float, float, float]:
    """pmax, vmax, tmax: the table's, or the model's (``name``) where it has none."""
    m = MODELS[name]
    pmax, vmax, tmax = _RANGES
    return t.num(pmax, m.pmax), t.num(vmax, m.vmax), t.num(tmax, m.tmax)


def _motor(c: Table, i: int, item: object, model: ArmModel, seen: dict[int, str]) -> CanMotor:
    """Motor ``i`` of the ``motors`` list: joint ``i`` of ``model``."""
    t = c.sub("motors", i, item, "must be a table {joint, can_id, master_id, model, ...}")
    d = field_defaults(CanMotor)
    joint = t.raw("joint", model.joint_names[i])
    if joint != model.joint_names[i]:
        raise t.fail("joint", joint, f"must be {model.joint_names[i]!r}: motors are listed in joint order")
    can_id, master_id = _ids(t, f"motors[{i}]", seen)
    name = t.string("model", choices=tuple(MODELS))
    direction = t.number("direction", d["direction"])
    if direction not in (1, -1):
        raise t.fail("direction", direction, "must be 1 or -1")
    zero = t.num(_ZERO_OFFSET, d["zero_offset"])
    # The table may narrow the robot's limits, never widen them.
    lo_deg, hi_deg = math.degrees(float(model.q_min[i])), math.degrees(float(model.q_max[i]))
    within = "deg (within the robot's)"
    q_lo = math.radians(t.number("q_min_deg", lo_deg, lo=lo_deg, hi=hi_deg, unit=within))
    q_hi = math.radians(t.number("q_max_deg", hi_deg, lo=lo_deg, hi=hi_deg, unit=within))
    if q_lo >= q_hi:
        raise t.fail("q_max_deg", math.degrees(q_hi), f"must be above q_min_deg = {math.degrees(q_lo):g}")
    pmax, vmax, tmax = _ranges(t, name)
    ends = [direction * q + zero for q in (q_lo, q_hi)]
    if max(abs(x) for x in ends) > pmax:
        raise t.fail(
            "zero_offset_deg" if "pmax" not in t.data else "pmax",
            math.degrees(zero) if "pmax" not in t.data else pmax,
            f"the joint's range {np.round(np.degrees([q_lo, q_hi]), 1).tolist()}° needs motor angles "
            f"{np.round(ends, 3).tolist()} rad: outside the ±{pmax} rad position range",
        )
    kp, kd = t.num(_KP), t.num(_KD)
    t.finish()
    return CanMotor(
        joint=joint,
        can_id=can_id,
        master_id=master_id,
        model=name,
        direction=int(direction),
        zero_offset=zero,
        q_min=q_lo,
        q_max=q_hi,
        kp=kp,
        kd=kd,
        pmax=pmax,
        vmax=vmax,
        tmax=tmax,
    )


def _gripper(g: Table, seen: dict[int, str]) -> CanGripper:
    """The ``gripper`` table: its motor and its closed and open angles."""
    can_id, master_id = _ids(g, "the gripper", seen)
    name = g.string("model", choices=tuple(MODELS))
    pmax, vmax, tmax = _ranges(g, name)
    closed = g.number("closed_rad", lo=-pmax, hi=pmax, unit="rad")
    opened = g.number("open_rad", lo=-pmax, hi=pmax, unit="rad")
    if closed == opened:
        raise g.fail("open_rad", opened, "must differ from closed_rad")
    kp, kd = g.num(_KP), g.num(_KD)
    g.finish()
    return CanGripper(
        can_id=can_id,
        master_id=master_id,
        model=name,
        closed=closed,
        open=opened,
        kp=kp,
        kd=kd,
        pmax=pmax,
        vmax=vmax,
        tmax=tmax,
    )
