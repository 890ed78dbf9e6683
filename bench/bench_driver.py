"""Benchmark: our myArm 300 Pi driver against pymycobot 4.0.7, both on the firmware emulator.

Everything runs in this process: a :class:`FirmwareEmulator` serves a real pseudo-terminal,
and each client opens that pty as it would open ``/dev/ttyAMA0``. Three measurements:

1. **Cycle rate** of our driver: one ``MyArmBackend.read()`` (GET_ANGLES request and reply)
   plus one ``write()`` (one SEND_ANGLES frame), against an emulator that answers at once
   (``query_delay=0``), in cycles per second and as a share of what a 115200-baud 8N1 wire
   carries for the same 44 bytes (~262 cycles/s). A pty does not throttle to the baud rate,
   so the share can exceed 100 %.
2. **The same cycle with pymycobot 4.0.7's** ``MyArm``: ``get_angles()`` + ``send_radians()``
   (no wait) and ``get_angles()`` + ``send_angles()`` (waits for an ACK), with and without
   motion ACKs from the emulator, at 0 and at the emulator's default 20 ms query delay; ours is
   run under each setting too, and the table gives ours / theirs.
3. **One late reply**: the arm is moved to distinct known positions; one reply is delayed past
   the reader's timeout; after every move the angles are read and compared with the emulator's
   true position (0.02° tolerance). pymycobot keeps returning the previous reply from then on.

Run: ``PYTHONPATH=. python bench/bench_driver.py [--quick] [--json]`` (see bench/README.md).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import statistics
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np
import serial

from myarm_hil.backend import JointCommand
from myarm_hil.config import load_robot
from myarm_hil.driver.backend import MyArmBackend
from myarm_hil.driver.link import BAUD, SerialLink
from myarm_hil.driver.protocol import (
    DEFAULT_FULL_SPEED,
    Command,
    encode_angles_reply,
    encode_query,
    encode_send_angles_deg,
    frame,
    speed_percent,
)
from myarm_hil.errors import LinkTimeout
from myarm_hil.kinematics import ArmModel
from myarm_hil.kinematics.lie import Array
from myarm_hil.sim_backend.emulator import FirmwareEmulator

# ------------------------------------------------------------------------------- wire budget

N = 7
GET_ANGLES_REQUEST = len(encode_query(Command.GET_ANGLES))  # 5 bytes
GET_ANGLES_REPLY = len(frame(Command.GET_ANGLES, encode_angles_reply([0.0] * N)))  # 19 bytes
SEND_ANGLES_FRAME = len(encode_send_angles_deg([0.0] * N, 50))  # 20 bytes
CYCLE_BYTES = GET_ANGLES_REQUEST + GET_ANGLES_REPLY + SEND_ANGLES_FRAME  # 44 bytes
BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit
WIRE_CYCLE_S = CYCLE_BYTES * BITS_PER_BYTE / BAUD  # 3.82 ms
WIRE_LIMIT_HZ = 1.0 / WIRE_CYCLE_S  # ~262 cycles/s
TARGET_SHARE = 0.80

TOLERANCE_DEG = 0.02  # a reading "matches" when every joint is within this of the truth
OUR_LATE_S = 0.3  # past our link's default 0.1 s timeout
VENDOR_LATE_S = 0.7  # past pymycobot's 0.5 s read window
DEFAULT_QUERY_DELAY = 0.02  # the emulator's default, about the real controller's


@dataclass(frozen=True)
class Settings:
    duration: float  # [s] of timed cycles per rate measurement
    blocking_cycles: int  # send_angles cycles without ACK (0.5 s each)
    moves: int  # moves in the late-reply scenario
    late_at: int  # the move after which one reply is late (0-based)
    stream_reads: int  # back-to-back reads in the streaming variant
    stream_late_at: int  # the one of them whose reply is late


DEFAULT = Settings(duration=2.0, blocking_cycles=4, moves=8, late_at=2, stream_reads=30, stream_late_at=5)
QUICK = Settings(duration=0.25, blocking_cycles=2, moves=4, late_at=1, stream_reads=10, stream_late_at=3)


# ------------------------------------------------------------------------------- helpers


def versions() -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pyserial": serial.__version__,
        "pymycobot": str(_pymycobot().__version__),
    }


def _pymycobot() -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its import calls locale.getdefaultlocale (deprecated)
        return importlib.import_module("pymycobot")


@contextmanager
def emulator(
    model: ArmModel, *, query_delay: float, motion_ack: bool
) -> Iterator[tuple[FirmwareEmulator, str]]:
    """A fresh emulator on a new pty; closed however the block ends."""
    emu = FirmwareEmulator(model, query_delay=query_delay, motion_ack=motion_ack)
    try:
        yield emu, emu.serve_pty()
    finally:
        emu.close()


@contextmanager
def our_backend(path: str, model: ArmModel) -> Iterator[MyArmBackend]:
    """Our serial:// backend on the pty, connected (start-up probe done)."""
    backend = MyArmBackend(SerialLink(path), model)
    try:
        backend.connect()
        yield backend
    finally:
        backend.close()


@contextmanager
def vendor_arm(path: str) -> Iterator[Any]:
    """pymycobot 4.0.7's MyArm on the pty; its serial port is closed however the block ends."""
    arm = _pymycobot().MyArm(path, "115200")
    try:
        arm.set_fresh_mode(1)  # no reply; the emulator starts in mode 1 anyway
        yield arm
    finally:
        arm._serial_port.close()


def trajectory(model: ArmModel) -> Callable[[float], tuple[Array, Array]]:
    """A slow 5° sine on J1 around home: (q [rad], dq [rad/s]) at time t [s]."""
    amplitude, omega = math.radians(5.0), 2.0 * math.pi * 0.5
    home = np.asarray(model.home_q, dtype=np.float64)
    axis = np.eye(N)[0]

    def at(t: float) -> tuple[Array, Array]:
        return home + axis * amplitude * math.sin(omega * t), axis * amplitude * omega * math.cos(omega * t)

    return at


def is_angles(result: Any) -> bool:
    """pymycobot answers -1 (or None, or []) instead of raising."""
    return isinstance(result, list) and len(result) == N


# ------------------------------------------------------------------------------- cycle rates


@dataclass(frozen=True)
class Rate:
    cycles: int
    seconds: float
    failures: int  # cycles whose read got no valid reply
    median_ms: float
    p99_ms: float
    unread_bytes: int | None = None  # pymycobot: bytes left in its input buffer after the run

    @property
    def hz(self) -> float:
        return self.cycles / self.seconds

    @property
    def valid_hz(self) -> float:
        """Cycles whose read returned angles, per second."""
        return (self.cycles - self.failures) / self.seconds

    def as_dict(self) -> dict[str, float | int | None]:
        return {
            "cycles_per_s": round(self.hz, 2),
            "valid_cycles_per_s": round(self.valid_hz, 2),
            "cycles": self.cycles,
            "seconds": round(self.seconds, 3),
            "failures": self.failures,
            "median_ms": round(self.median_ms, 3),
            "p99_ms": round(self.p99_ms, 3),
            "unread_bytes": self.unread_bytes,
        }


def measure(cycle: Callable[[], bool], duration: float, max_cycles: int, warmup: int) -> Rate:
    """Time ``cycle`` (returns False when its read failed) for ``duration`` or ``max_cycles``."""
    for _ in range(warmup):
        cycle()
    times: list[float] = []
    failures = 0
    start = now = time.perf_counter()
    while now - start < duration and len(times) < max_cycles:
        t0 = time.perf_counter()
        failures += not cycle()
        now = time.perf_counter()
        times.append(now - t0)
    times.sort()
    p99 = times[min(len(times) - 1, math.ceil(0.99 * len(times)) - 1)]
    return Rate(len(times), now - start, failures, 1000 * statistics.median(times), 1000 * p99)


def rate_ours(model: ArmModel, s: Settings, *, query_delay: float, motion_ack: bool) -> Rate:
    traj = trajectory(model)
    with (
        emulator(model, query_delay=query_delay, motion_ack=motion_ack) as (_, path),
        our_backend(path, model) as backend,
    ):
        t0 = time.perf_counter()

        def cycle() -> bool:
            ok = True
            try:
                backend.read()
            except LinkTimeout:
                ok = False
            t = time.perf_counter() - t0
            q, dq = traj(t)
            backend.write(JointCommand(q, dq, valid_for=0.1, t=backend.clock.now(), period=0.05))
            return ok

        return measure(cycle, s.duration, max_cycles=10**9, warmup=5)


def rate_vendor(model: ArmModel, s: Settings, *, query_delay: float, motion_ack: bool, motion: str) -> Rate:
    """pymycobot: get_angles() + send_radians() (``motion="radians"``) or send_angles()."""
    traj = trajectory(model)
    blocking = motion == "angles" and not motion_ack
    with (
        emulator(model, query_delay=query_delay, motion_ack=motion_ack) as (_, path),
        vendor_arm(path) as arm,
    ):
        t0 = time.perf_counter()

        def cycle() -> bool:
            ok = is_angles(arm.get_angles())
            q, dq = traj(time.perf_counter() - t0)
            speed = speed_percent(dq, DEFAULT_FULL_SPEED)
            if motion == "radians":
                arm.send_radians([float(x) for x in q], speed)
            else:
                arm.send_angles([float(x) for x in np.degrees(q)], speed)
            return ok

        if blocking:  # 0.5 s per call: a few cycles tell the story
            rate = measure(cycle, math.inf, max_cycles=s.blocking_cycles, warmup=0)
        else:
            rate = measure(cycle, s.duration, max_cycles=10**9, warmup=5)
        time.sleep(0.05)  # let the last reply or ACK arrive: what is left was never read
        return replace(rate, unread_bytes=int(arm._serial_port.in_waiting))


# ------------------------------------------------------------------------------- late reply


@dataclass(frozen=True)
class Reading:
    move: int
    late: bool  # this read's reply was delayed past the reader's timeout
    true_deg: list[float]
    read_deg: list[float] | None  # None: the library returned -1 (or another non-list)
    status: str  # "ok", "none" (pymycobot's -1, our LinkTimeout), "previous" (one move back), "wrong"
    read_ms: float


def positions(model: ArmModel, n: int) -> list[list[float]]:
    """``n`` distinct targets [deg], a few degrees around home, in whole hundredths."""
    home = np.degrees(np.asarray(model.home_q, dtype=np.float64))
    step = np.array([1.0, -0.75, 1.25, 0.5, -1.0, 0.75, 1.5])
    scale = [(k // 2 + 1) * (1 if k % 2 == 0 else -1) for k in range(n)]
    return [[round(float(x), 2) for x in home + a * step] for a in scale]


def wait_until_at(emu: FirmwareEmulator, target_deg: list[float], timeout: float = 3.0) -> None:
    end = time.perf_counter() + timeout
    want = np.array(target_deg)
    while time.perf_counter() < end:
        if not emu.moving and np.max(np.abs(np.degrees(emu.q) - want)) <= TOLERANCE_DEG:
            return
        time.sleep(0.005)
    raise RuntimeError(f"the emulated arm did not reach {target_deg} within {timeout} s")


def classify(read: list[float] | None, truth: list[float], previous: list[float] | None) -> str:
    if read is None:
        return "none"
    r = np.array(read)
    if np.max(np.abs(r - np.array(truth))) <= TOLERANCE_DEG:
        return "ok"
    if previous is not None and np.max(np.abs(r - np.array(previous))) <= TOLERANCE_DEG:
        return "previous"
    return "wrong"


def late_reply_run(
    emu: FirmwareEmulator,
    targets: list[list[float]],
    late_at: int,
    late_s: float,
    move: Callable[[list[float]], None],
    read: Callable[[], list[float] | None],
) -> list[Reading]:
    """Move to each target, wait until the emulator is there, read; reply ``late_at`` is late."""
    out: list[Reading] = []
    previous: list[float] | None = None
    for k, target in enumerate(targets):
        move(target)
        wait_until_at(emu, target)
        truth = [float(x) for x in np.degrees(emu.q)]
        if k == late_at:
            emu.inject("delay", seconds=late_s)
        t0 = time.perf_counter()
        got = read()
        ms = 1000 * (time.perf_counter() - t0)
        out.append(Reading(k, k == late_at, truth, got, classify(got, truth, previous), ms))
        previous = truth
    return out


def link_counters(link: SerialLink) -> dict[str, int]:
    st = link.stats
    return {
        "requests": st.requests,
        "timeouts": st.timeouts,
        "retries": st.retries,
        "foreign_frames": st.foreign_frames,
        "stale_bytes": st.stale_bytes,
    }


def counters_since(link: SerialLink, before: dict[str, int]) -> dict[str, int]:
    return {k: v - before[k] for k, v in link_counters(link).items()}


def lag_ours(
    model: ArmModel, s: Settings, late_s: float
) -> tuple[list[Reading], dict[str, int], dict[str, object]]:
    """Our driver: the move-and-read run, then (same emulator) the back-to-back run."""
    targets = positions(model, s.moves)
    with (
        emulator(model, query_delay=DEFAULT_QUERY_DELAY, motion_ack=False) as (emu, path),
        our_backend(path, model) as backend,
    ):
        before = link_counters(backend.link)

        def move(deg: list[float]) -> None:
            backend.arm.send_angles(np.radians(deg), 100)

        def read() -> list[float] | None:
            # A control read fails fast: a reply later than the link's timeout is a LinkTimeout
            # (no value), never an older reading.
            try:
                return [float(x) for x in np.degrees(backend.read().q)]
            except LinkTimeout:
                return None

        readings = late_reply_run(emu, targets, s.late_at, late_s, move, read)
        counters = counters_since(backend.link, before)
        time.sleep(0.05)
        backend.read()  # a clean start for the second run: what was left is discarded now
        return readings, counters, back_to_back(emu, backend, s, late_s)


def lag_vendor(model: ArmModel, s: Settings, late_s: float) -> list[Reading]:
    targets = positions(model, s.moves)
    with (
        emulator(model, query_delay=DEFAULT_QUERY_DELAY, motion_ack=False) as (emu, path),
        vendor_arm(path) as arm,
    ):

        def move(deg: list[float]) -> None:
            arm.send_radians([math.radians(x) for x in deg], 100)

        def read() -> list[float] | None:
            got = arm.get_angles()
            return [float(x) for x in got] if is_angles(got) else None

        return late_reply_run(emu, targets, s.late_at, late_s, move, read)


def summary(readings: list[Reading]) -> dict[str, object]:
    status = [r.status for r in readings]
    late = next(r for r in readings if r.late)
    return {
        "reads": len(readings),
        "mismatches": sum(x != "ok" for x in status),
        "no_value": status.count("none"),
        "previous_position": status.count("previous"),
        "wrong": status.count("wrong"),
        "after_late_reply": [x for r, x in zip(readings, status, strict=True) if r.move > late.move],
        "late_read_ms": round(late.read_ms, 1),
        "other_read_ms_median": round(statistics.median(r.read_ms for r in readings if not r.late), 2),
    }


def back_to_back(
    emu: FirmwareEmulator, backend: MyArmBackend, s: Settings, late_s: float
) -> dict[str, object]:
    """Back-to-back reads while J1 moves steadily; one reply is ``late_s`` late.

    The age of a reading is (true J1 - read J1) / J1 velocity when the read returns: about the
    query delay normally. Afterwards, one more read after a pause shows whether a reply was
    still unread (the link was answering each request with the previous one's reply).
    """
    target = np.array(emu.model.home_q, dtype=np.float64)
    target[0] += math.radians(90.0)
    backend.arm.send_angles(target, 10)  # J1 alone at 18 deg/s, for longer than the run
    time.sleep(0.2)  # past the acceleration
    before = link_counters(backend.link)
    ages: list[float | None] = []  # None: no value (the read failed fast with LinkTimeout)
    for k in range(s.stream_reads):
        if k == s.stream_late_at:
            emu.inject("delay", seconds=late_s)
        try:
            q = backend.read().q
        except LinkTimeout:
            ages.append(None)
            continue
        ages.append(1000.0 * (float(emu.q[0]) - float(q[0])) / float(emu.dq[0]))
    time.sleep(0.1)
    stale = backend.link.stats.stale_bytes
    backend.read()  # after a pause: its request first discards any reply still unread
    unread = backend.link.stats.stale_bytes - stale
    others = [a for k, a in enumerate(ages) if k != s.stream_late_at and a is not None]
    late_age = ages[s.stream_late_at]
    return {
        "late_s": late_s,
        "reads": len(ages),
        "late_read_age_ms": None if late_age is None else round(late_age, 1),
        "failed_reads": ages.count(None),
        "other_read_age_ms_median": round(statistics.median(others), 1),
        "other_read_age_ms_max": round(max(others), 1),
        "unread_bytes_after": unread,
        "link": counters_since(backend.link, before),
    }


# ------------------------------------------------------------------------------- output


def table(headers: list[str], rows: list[list[str]], indent: str = "   ") -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]

    def line(cells: list[str]) -> str:
        parts = [c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True))]
        return indent + "  ".join(parts)

    return "\n".join([line(headers), line(["-" * w for w in widths]), *(line(r) for r in rows)])


def fmt_rate(r: Rate) -> str:
    text = f"{r.hz:.1f}/s ({r.median_ms:.2f} ms)"
    return text + (f", {100 * r.failures / r.cycles:.0f} % -1" if r.failures else "")


def fmt_ratio(ours: Rate, theirs: Rate) -> str:
    text = f"{ours.hz / theirs.hz:.2f}x"
    if theirs.failures:
        text += f" ({ours.valid_hz / theirs.valid_hz:.2f}x valid)"
    return text


def fmt_link(c: dict[str, int]) -> str:
    return (
        f"{c['timeouts']} timeout, {c['retries']} retry, {c['foreign_frames']} late frame dropped,"
        f" {c['stale_bytes']} stale bytes discarded"
    )


def fmt_deg(values: list[float] | None) -> str:
    return "-1" if values is None else " ".join(f"{x:6.2f}" for x in values)


def run_rates(model: ArmModel, s: Settings) -> tuple[Rate, list[dict[str, object]]]:
    """Parts 1 and 2: every client under every emulator setting; prints the tables."""
    configs = [(0.0, False), (0.0, True), (DEFAULT_QUERY_DELAY, False), (DEFAULT_QUERY_DELAY, True)]
    results: list[dict[str, object]] = []
    rows: list[list[str]] = []
    base: Rate | None = None
    for delay, ack in configs:
        ours = rate_ours(model, s, query_delay=delay, motion_ack=ack)
        radians = rate_vendor(model, s, query_delay=delay, motion_ack=ack, motion="radians")
        angles = rate_vendor(model, s, query_delay=delay, motion_ack=ack, motion="angles")
        base = base or ours
        results.append(
            {
                "query_delay_s": delay,
                "motion_ack": ack,
                "ours": ours.as_dict(),
                "pymycobot_send_radians": radians.as_dict(),
                "pymycobot_send_angles": angles.as_dict(),
                "ratio_vs_send_radians": round(ours.hz / radians.hz, 2),
                "ratio_vs_send_angles": round(ours.hz / angles.hz, 2),
                "valid_ratio_vs_send_radians": round(ours.valid_hz / max(radians.valid_hz, 1e-9), 2),
                "valid_ratio_vs_send_angles": round(ours.valid_hz / max(angles.valid_hz, 1e-9), 2),
            }
        )
        rows.append(
            [
                f"{delay * 1000:.0f} ms, ACK {'on' if ack else 'off'}",
                fmt_rate(ours),
                fmt_rate(radians),
                fmt_ratio(ours, radians),
                f"{radians.unread_bytes}",
                fmt_rate(angles),
                fmt_ratio(ours, angles),
            ]
        )
    assert base is not None
    share = base.hz / WIRE_LIMIT_HZ
    verdict = "meets" if share >= TARGET_SHARE else "MISSES"
    frames = f"{GET_ANGLES_REQUEST}+{GET_ANGLES_REPLY}+{SEND_ANGLES_FRAME}"
    print()
    print("1. Our cycle: MyArmBackend.read() + write() = GET_ANGLES request/reply + one SEND_ANGLES frame")
    print(
        f"   emulator query_delay 0, no ACK: {base.hz:.1f} cycles/s"
        f" (median {base.median_ms:.3f} ms, p99 {base.p99_ms:.3f} ms)"
    )
    print(
        f"   115200 8N1 wire limit for {CYCLE_BYTES} bytes ({frames}, {BITS_PER_BYTE} bits each):"
        f" {WIRE_CYCLE_S * 1000:.2f} ms/cycle = {WIRE_LIMIT_HZ:.1f} cycles/s"
    )
    print(
        f"   share of the wire limit: {100 * share:.0f} %"
        f" ({verdict} the >= {100 * TARGET_SHARE:.0f} % target)"
    )
    print("   note: the pty does not throttle to the baud rate, so the share can exceed 100 %; above 100 %")
    print("   it means the host side is not the bottleneck at 115200 baud, not that the UART goes faster.")
    print()
    print("2. Read+write cycles per second (median cycle), ours vs pymycobot 4.0.7; ratio = ours / theirs")
    print("   (same process; a fresh emulator for each client, with the settings in the first column)")
    print(
        table(
            [
                "emulator",
                "ours",
                "get_angles+send_radians",
                "ratio",
                "unread B",
                "get_angles+send_angles",
                "ratio",
            ],
            rows,
        )
    )
    print("   send_radians does not wait; send_angles waits for an ACK, 0.5 s per call when none comes.")
    print("   '% -1': cycles whose get_angles returned -1; 'valid' ratio counts only cycles that got angles.")
    print("   'unread B': bytes left in pymycobot's input after its run. With ACKs on, send_radians never")
    print(
        "   reads them, so get_angles alternates -1 (it read an ACK) and an older reply; the backlog grows."
    )
    return base, results


def run_lag(model: ArmModel, s: Settings) -> dict[str, object]:
    """Part 3: the one-reply-lag scenario; prints the tables."""
    ours, ours_link, stream = lag_ours(model, s, OUR_LATE_S)
    ours_same, ours_same_link, stream_same = lag_ours(model, s, VENDOR_LATE_S)
    vendor = lag_vendor(model, s, VENDOR_LATE_S)
    print()
    print(f"3. One late reply: {s.moves} moves at speed 100 (emulator query_delay 20 ms, no ACK);")
    print(f"   after each, wait until the arm is there, then read. Read {s.late_at} gets its reply late:")
    print(f"   {OUR_LATE_S} s for ours (link timeout 0.1 s), {VENDOR_LATE_S} s for pymycobot (window 0.5 s);")
    print(f"   ok = every joint within {TOLERANCE_DEG} deg of the emulator's true position.")
    rows = [
        [
            f"{o.move}{' late' if o.late else ''}",
            fmt_deg(o.true_deg),
            f"{o.status} {o.read_ms:.0f} ms",
            f"{p.status} {p.read_ms:.0f} ms",
            fmt_deg(p.read_deg),
        ]
        for o, p in zip(ours, vendor, strict=True)
    ]
    print(table(["move", "true position [deg]", "ours", "pymycobot", "pymycobot read [deg]"], rows))
    so, ss, sv = summary(ours), summary(ours_same), summary(vendor)
    for label, sm, link in (("ours", so, ours_link), (f"ours, {VENDOR_LATE_S} s late", ss, ours_same_link)):
        print(
            f"   {label}: {sm['mismatches']} mismatches in {sm['reads']} reads; the late read took"
            f" {sm['late_read_ms']} ms\n      (link: {fmt_link(link)})"
        )
    print("      (the arm stands still while the reply is late; 3b reads back to back while it moves)")
    print(
        f"   pymycobot: {sv['mismatches']} mismatches in {sv['reads']} reads ({sv['no_value']} x -1,"
        f" {sv['previous_position']} x the previous position, {sv['wrong']} x other)"
    )

    streams = [stream, stream_same]
    print()
    print(
        f"3b. Ours, {s.stream_reads} back-to-back reads while J1 moves at 18 deg/s; read {s.stream_late_at}"
        " gets a late reply.\n    Age = how old the returned position is when the read returns."
    )
    rows = [
        [
            f"{st['late_s']} s",
            "no value (LinkTimeout)" if st["late_read_age_ms"] is None else f"{st['late_read_age_ms']} ms",
            f"{st['other_read_age_ms_median']} / {st['other_read_age_ms_max']} ms",
            f"{st['unread_bytes_after']}",
        ]
        for st in streams
    ]
    print(table(["late by", "late read's age", "other reads' age median / max", "unread B after"], rows))
    for st in streams:
        late, usual = cast(float | None, st["late_read_age_ms"]), cast(float, st["other_read_age_ms_max"])
        fresh = (late is None or late <= 2 * usual) and st["unread_bytes_after"] == 0
        verdict = (
            "fresh, nothing left over"
            if fresh
            else "STALE: an old reply was taken, or one was left to be read as the next answer"
        )
        print(f"   {st['late_s']} s late: {verdict}")
    return {
        "tolerance_deg": TOLERANCE_DEG,
        "ours": {"late_s": OUR_LATE_S, **so, "link": ours_link},
        "ours_same_delay": {"late_s": VENDOR_LATE_S, **ss, "link": ours_same_link},
        "pymycobot": {"late_s": VENDOR_LATE_S, **sv},
        "ours_back_to_back": streams,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (under ~15 s)")
    ap.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    ap.add_argument("--duration", type=float, metavar="S", help="timed seconds per rate measurement")
    args = ap.parse_args(argv)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        ap.error("--duration must be a positive number of seconds")
    s = QUICK if args.quick else DEFAULT
    if args.duration is not None:
        s = replace(s, duration=args.duration)
    warnings.simplefilter("ignore")  # pymycobot's DeprecationWarnings are not results
    started = time.perf_counter()
    model = load_robot()

    v = versions()
    print("myarm-hil driver benchmark: in-process FirmwareEmulator on a real pty")
    print(
        "  " + ", ".join(f"{k} {x}" for k, x in v.items()) + f"; {platform.machine()}, {os.cpu_count()} CPUs"
    )
    base, rates = run_rates(model, s)
    lag = run_lag(model, s)
    runtime = time.perf_counter() - started
    print()
    print(f"runtime {runtime:.1f} s{' (--quick)' if args.quick else ''}")
    if args.json:
        share = base.hz / WIRE_LIMIT_HZ
        result = {
            "versions": v,
            "cpus": os.cpu_count(),
            "quick": args.quick,
            "runtime_s": round(runtime, 2),
            "wire": {
                "bytes_per_cycle": CYCLE_BYTES,
                "cycle_ms": round(WIRE_CYCLE_S * 1000, 3),
                "limit_cycles_per_s": round(WIRE_LIMIT_HZ, 1),
            },
            "ours_cycles_per_s": round(base.hz, 1),
            "ours_share_of_wire": round(share, 3),
            "meets_target": share >= TARGET_SHARE,
            "rates": rates,
            "late_reply": lag,
        }
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
