"""Faults the emulator can inject: what each kind takes, and what it does to a reply on the wire.

:func:`make_fault` checks a fault's parameters and fills in their defaults; :func:`damage`
turns a reply into the bytes a faulted reply puts on the wire. Which reply a fault hits, and
the kinds that act on the controller instead of a reply (``power_loss``, ``gripper_stuck``)
or on the link (``drop``, ``close``, ``delay``), are the emulator's business.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from myarm_hil.driver.protocol import frame
from myarm_hil.errors import ConfigError

FAULT_KINDS = (
    "drop",
    "corrupt",
    "delay",
    "wrong_cmd",
    "garbage",
    "close",
    "power_loss",
    "noise",
    "glitch",
    "gripper_stuck",
)
# What a servo-bus reply ending in its checksum FE looks like before an Atom frame (pymycobot #28).
DEFAULT_GARBAGE = b"\x55\xff\xff\x01\x02\x00\xfe"


@dataclass(frozen=True)
class Fault:
    """One injected fault: its kind (one of :data:`FAULT_KINDS`) and its checked parameters."""

    kind: str
    params: dict[str, Any] = field(default_factory=dict)


def _bad(key: str, value: object, allowed: str) -> ConfigError:
    return ConfigError("FirmwareEmulator", key, value, allowed)


def _corrupt(p: dict[str, Any], n_joints: int) -> None:
    given = dict(p)
    p.setdefault("index", -1)
    p.setdefault("xor", 0xFF)
    if not isinstance(p["index"], int) or not (isinstance(p["xor"], int) and 1 <= p["xor"] <= 255):
        raise _bad("inject.corrupt", given, "index must be an int, xor an int in [1, 255]")


def _delay(p: dict[str, Any], n_joints: int) -> None:
    seconds = p.setdefault("seconds", 0.6)
    if not (isinstance(seconds, int | float) and math.isfinite(seconds) and 0.0 <= seconds <= 60.0):
        raise _bad("inject.seconds", seconds, "must be a number in [0, 60] s")


def _wrong_cmd(p: dict[str, Any], n_joints: int) -> None:
    cmd = p.get("cmd")
    if cmd is not None and not (isinstance(cmd, int) and 0 <= cmd <= 255):
        raise _bad("inject.cmd", cmd, "must be a command byte in [0, 255]")


def _garbage(p: dict[str, Any], n_joints: int) -> None:
    data = p.setdefault("data", DEFAULT_GARBAGE)
    if not isinstance(data, bytes | bytearray) or not data:
        raise _bad("inject.data", data, "must be non-empty bytes")
    p["data"] = bytes(data)


def _noise(p: dict[str, Any], n_joints: int) -> None:
    prob = p.setdefault("p", 1e-3)
    if not (isinstance(prob, int | float) and 0.0 < prob <= 1.0):
        raise _bad("inject.p", prob, "must be a probability in (0, 1]")
    p["rng"] = np.random.default_rng(int(p.setdefault("seed", 0)))


def _glitch(p: dict[str, Any], n_joints: int) -> None:
    joint = p.setdefault("joint", 0)
    offset = p.setdefault("offset", 0.3)
    if not (isinstance(joint, int) and 0 <= joint < n_joints):
        raise _bad("inject.joint", joint, f"must be a joint index in [0, {n_joints})")
    if not (isinstance(offset, int | float) and math.isfinite(offset)):
        raise _bad("inject.offset", offset, "must be a finite number of radians")


def _no_check(p: dict[str, Any], n_joints: int) -> None:
    pass


# Each kind: its parameter names, and the check that fills in their defaults.
_KINDS: dict[str, tuple[frozenset[str], Callable[[dict[str, Any], int], None]]] = {
    "drop": (frozenset(), _no_check),
    "corrupt": (frozenset({"index", "xor"}), _corrupt),
    "delay": (frozenset({"seconds"}), _delay),
    "wrong_cmd": (frozenset({"cmd"}), _wrong_cmd),
    "garbage": (frozenset({"data"}), _garbage),
    "close": (frozenset(), _no_check),
    "power_loss": (frozenset(), _no_check),
    "noise": (frozenset({"p", "seed"}), _noise),
    "glitch": (frozenset({"joint", "offset"}), _glitch),
    "gripper_stuck": (frozenset(), _no_check),
}


def make_fault(kind: str, count: int, params: dict[str, Any], n_joints: int) -> Fault:
    """A checked fault with its defaults filled in (see ``FirmwareEmulator.inject`` for the kinds).

    Raises ConfigError for an unknown kind, a ``count`` that is not a whole number ≥ 1, or a
    parameter the kind does not take or cannot use.
    """
    if kind not in FAULT_KINDS:
        raise _bad("inject.kind", kind, "must be one of " + ", ".join(FAULT_KINDS))
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise _bad("inject.count", count, "must be a whole number ≥ 1")
    allowed, check = _KINDS[kind]
    for key in params:
        if key not in allowed:
            raise _bad(
                f"inject.{key}", params[key], f"not a parameter of {kind!r}; allowed: {sorted(allowed)}"
            )
    p = dict(params)
    check(p, n_joints)
    return Fault(kind, p)


def damage(fault: Fault, cmd: int, payload: bytes) -> tuple[bytes, bool]:
    """The reply frame ``cmd`` + ``payload`` as the fault puts it on the wire, and whether it was
    changed (line noise may leave a short frame intact). Kinds that do not touch the bytes
    (``delay``, ``glitch``: its payload is already wrong) pass it through, counted as changed.
    """
    data = frame(cmd, payload)
    p = fault.params
    if fault.kind == "corrupt":
        buf = bytearray(data)
        buf[int(p["index"]) % len(buf)] ^= int(p["xor"])
        return bytes(buf), True
    if fault.kind == "wrong_cmd":
        other = p.get("cmd")
        return frame(cmd ^ 0x01 if other is None else int(other), payload), True
    if fault.kind == "garbage":
        return bytes(p["data"]) + data, True
    if fault.kind == "noise":
        rng = p["rng"]
        buf = bytearray(data)
        flips = np.nonzero(rng.random(len(buf)) < float(p["p"]))[0]
        for i in flips:
            buf[int(i)] ^= int(rng.integers(1, 256))
        return bytes(buf), bool(flips.size)
    return data, True
