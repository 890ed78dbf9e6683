"""Firmware emulator: the myArm 300 Pi base controller, answering its serial protocol byte for byte.

A :class:`FirmwareEmulator` serves the wire protocol (``FE FE LEN CMD payload FA``, see
``driver.protocol``) on a real pseudo-terminal (:meth:`~FirmwareEmulator.serve_pty`) or on a
loopback TCP socket (:meth:`~FirmwareEmulator.serve_tcp`, for ``socket://HOST:PORT``). Behind it
runs a joint-state simulation in wall-clock time (``time.monotonic``), integrated lazily: the
state is brought up to date whenever a frame arrives or a property is read, so the reply pacing
never blocks the joints.

Servo model (SI inside, degrees only on the wire): every SEND_ANGLES / SEND_ANGLE target moves
each joint on its own time-optimal trapezoid toward it, at ``speed/100 · full_speed`` [rad/s]
(for SEND_ANGLES scaled per joint by its share of the largest move, so the joints arrive together)
with acceleration ``max_accel`` [rad/s²], exactly (piecewise constant acceleration, no
integration error, whatever the read pattern). Targets are clamped to the firmware limits (the
model's until SET_JOINT_MIN/MAX changes them). Fresh mode 1: the newest target replaces the
current one; fresh mode 0: targets queue and run one after the other (the next starts when
every joint is at rest on the current one). STOP and PAUSE brake at ``max_accel``; a released
servo (RELEASE_SERVO / RELEASE_ALL_SERVOS / POWER_OFF) stops where it is and ignores targets
until it is focused (or powered) again, and then holds its measured position.

Replies: queries are answered ``query_delay`` [s] after they arrive (the real controller takes
about 20 ms per read), and the controller, single-threaded like the real one, reads the next
frame only after that. Motion commands (SEND_ANGLE(S), SET_GRIPPER_VALUE) get an ACK frame
(same CMD, payload ``01``) after the same delay, only when ``motion_ack`` is set. Unknown or
unsupported commands are ignored and counted (:attr:`FirmwareEmulator.ignored`); malformed
payloads too (:attr:`FirmwareEmulator.malformed`).

Records, for tests: every target received (:attr:`~FirmwareEmulator.targets`, SI, with its
time and whether it was outside the model limits), :attr:`~FirmwareEmulator.out_of_limit_targets`
and a counter of every command (:attr:`~FirmwareEmulator.commands`).

Faults (:meth:`~FirmwareEmulator.inject`) apply to the next ``count`` replies (query answers and
ACKs): ``drop``, ``corrupt``, ``delay``, ``wrong_cmd``, ``garbage``, ``close``; ``power_loss``
cuts the power at once.

Command line: ``python -m myarm_hil.sim_backend.emulator [--pty | --tcp HOST:PORT]`` (also
``myarm-hil emulate``) prints the device path (or ``HOST:PORT``) on its first line and serves
until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import select
import signal
import socket
import struct
import sys
import threading
import time
import tty
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from myarm_hil.driver.protocol import (
    DEFAULT_FULL_SPEED,
    N_JOINTS,
    OPTIONAL_ACK,
    Command,
    Frame,
    FrameParser,
    frame,
    speed_of_percent,
)
from myarm_hil.errors import ArmError, BackendError, ConfigError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array

log = logging.getLogger(__name__)

BoolArray = NDArray[np.bool_]

RECORD_LIMIT = 100_000  # recorded targets kept (about 80 min of a 20 Hz stream)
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
ACK_PAYLOAD = b"\x01"

# Identity constants (the wire carries versions ×10).
ROBOT_VERSION = 1
SYSTEM_VERSION = 12  # 1.2
BASIC_VERSION = 11  # 1.1
ATOM_VERSION = 62  # 6.2
SERVO_VOLTAGE = 120  # 12.0 V (×10)
SERVO_TEMPERATURE = 34  # °C
ENCODER_ZERO = 2048
ENCODER_PER_RAD = 4096 / (2.0 * math.pi)

_EPS_Q = 1e-9  # [rad] "at the target"
_EPS_V = 1e-9  # [rad/s] "at rest"
_POLL = 0.01  # [s] longest select() wait: close() is noticed within this
_FAR = 1e9


# ----------------------------------------------------------------------------- servo profile


def _next_segment(q: float, v: float, x: float, vmax: float, a: float) -> tuple[float, float, bool]:
    """The next constant-acceleration piece of the time-optimal move from (q, v) to rest at x.

    Returns ``(duration [s], acceleration [rad/s²], lands)``; ``lands`` means the piece ends at
    rest exactly on ``x``. At rest on the target the duration is infinite.
    """
    e = x - q
    if abs(e) <= _EPS_Q and abs(v) <= _EPS_V:
        return math.inf, 0.0, False
    if e > 0.0:
        s = 1.0
    elif e < 0.0:
        s = -1.0
    else:
        s = -1.0 if v > 0.0 else 1.0
    d, u = e * s, v * s  # distance to go (≥ 0) and speed toward the target
    if u < -_EPS_V:  # moving away: brake (that is, accelerate toward the target) to rest
        return -u / a, s * a, False
    u = max(u, 0.0)
    stop = u * u / (2.0 * a)
    if stop > d + _EPS_Q:  # cannot stop in time: brake to rest, come back afterwards
        return u / a, -s * a, False
    if u > vmax + _EPS_V:  # faster than the (new) speed: slow down to it
        return (u - vmax) / a, -s * a, False
    if d - stop <= _EPS_Q:  # on the braking curve: land on the target
        if u <= _EPS_V or d <= 0.0:
            return 0.0, 0.0, True
        return 2.0 * d / u, -s * u * u / (2.0 * d), True
    if u < vmax - _EPS_V:  # accelerate until vmax or until braking must start
        t_brake = (-u + math.sqrt(u * u / 2.0 + a * d)) / a
        return min(t_brake, (vmax - u) / a), s * a, False
    return (d - stop) / u, 0.0, False  # cruise to the braking point


def profile_step(
    q: float, v: float, x: float, vmax: float, a: float, dt: float
) -> tuple[float, float, float]:
    """Advance one servo ``dt`` [s] along its time-optimal move to rest at ``x`` [rad].

    ``v`` [rad/s] is the current velocity, ``vmax`` > 0 [rad/s] the speed limit, ``a`` > 0
    [rad/s²] the acceleration limit. Returns ``(q, v, t_rest)``: the new state and the time [s]
    within ``dt`` at which the servo came to rest on ``x`` (``math.inf`` if it has not). Exact:
    stepping by ``dt₁`` then ``dt₂`` equals one step of ``dt₁ + dt₂`` (up to rounding). With
    ``dt = math.inf`` it runs to the end and ``t_rest`` is the time the move takes.
    """
    t = 0.0
    for _ in range(32):
        T, acc, lands = _next_segment(q, v, x, vmax, a)
        if math.isinf(T):  # at rest within _EPS_Q of the target: sit exactly on it
            return x, 0.0, t
        tau = min(T, dt - t)
        q += v * tau + 0.5 * acc * tau * tau
        v += acc * tau
        t += tau
        if tau >= T and lands:
            q, v = x, 0.0
        if t >= dt:
            at_rest = abs(x - q) <= _EPS_Q and abs(v) <= _EPS_V
            return q, v, (t if at_rest else math.inf)
    # Only reachable through rounding trouble; the profile always converges in a few pieces.
    log.debug("servo profile did not converge from q=%r v=%r to x=%r; snapping", q, v, x)
    return x, 0.0, t


# ----------------------------------------------------------------------------- records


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


@dataclass(frozen=True)
class _Fault:
    kind: str
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Reply:
    due: float
    cmd: int
    data: bytes
    fault: _Fault | None


# ----------------------------------------------------------------------------- transports


class _Link:
    """One byte stream to one client (a pty master or an accepted socket)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.parser = FrameParser()
        self.inbox: deque[Frame] = deque()
        self.out = bytearray()
        self.pending: _Reply | None = None
        self.closed = False

    def fileno(self) -> int:
        raise NotImplementedError

    def recv(self) -> bytes | None:
        """Bytes read; ``b""`` at end of stream, ``None`` when nothing is there yet."""
        raise NotImplementedError

    def send(self, data: bytes) -> int:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _PtyLink(_Link):
    """The master side of a pty; the emulator keeps the slave open too, so clients may come and go."""

    def __init__(self) -> None:
        master, slave = os.openpty()
        try:
            tty.setraw(slave)
            os.set_blocking(master, False)
            path = os.ttyname(slave)
        except OSError:
            os.close(master)
            os.close(slave)
            raise
        super().__init__(path)
        self.master, self.slave, self.path = master, slave, path

    def fileno(self) -> int:
        return self.master

    def recv(self) -> bytes | None:
        try:
            return os.read(self.master, 4096) or None
        except OSError:  # EAGAIN; EIO would mean no slave is open, but we keep ours open
            return None

    def send(self, data: bytes) -> int:
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            os.close(self.master)
            os.close(self.slave)


class _SocketLink(_Link):
    def __init__(self, sock: socket.socket, name: str) -> None:
        super().__init__(name)
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock

    def fileno(self) -> int:
        return self.sock.fileno()

    def recv(self) -> bytes | None:
        try:
            return self.sock.recv(4096)
        except BlockingIOError:
            return None
        except OSError:  # reset by the peer: as good as closed
            return b""

    def send(self, data: bytes) -> int:
        try:
            return self.sock.send(data)
        except BlockingIOError:
            return 0

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.sock.close()


class _TcpServer:
    """A listening socket serving one client at a time (the others wait in the backlog)."""

    def __init__(self, host: str, port: int) -> None:
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind((host, port))
            self.listener.listen(4)
            self.listener.setblocking(False)
        except OSError:
            self.listener.close()
            raise
        self.address: tuple[str, int] = self.listener.getsockname()[:2]
        self.client: _SocketLink | None = None

    def fileno(self) -> int:
        return self.listener.fileno()

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        self.listener.close()


# ----------------------------------------------------------------------------- the emulator


def _bad(key: str, value: object, allowed: str) -> ConfigError:
    return ConfigError("FirmwareEmulator", key, value, allowed)


def _centideg(q: float) -> int:
    """[rad] → int16 deg × 100, truncated toward zero like the firmware (float noise removed)."""
    return int(round(math.degrees(q) * 100.0, 6))


def _decideg(q: float) -> int:
    """[rad] → int16 deg × 10 (the joint-limit unit), truncated toward zero."""
    return int(round(math.degrees(q) * 10.0, 6))


def _i16(value: int) -> bytes:
    return struct.pack(">h", max(-32768, min(32767, value)))


class _Malformed(Exception):
    """A known command with a payload the firmware cannot use (ignored, counted)."""


class FirmwareEmulator:
    """The myArm 300 Pi base controller, served on a pty or a TCP socket.

    Args:
        model: the arm (``n`` must be 7); its limits are the firmware's initial joint limits.
        query_delay: time [s] between a query's arrival and its reply (≥ 0).
        motion_ack: answer SEND_ANGLE(S) and SET_GRIPPER_VALUE with an ACK frame.
        full_speed: joint speed [rad/s] at speed byte 100.
        max_accel: joint acceleration limit [rad/s²].
        fresh_mode: 1 = the newest target replaces the current one, 0 = targets queue.
        power_on: start powered, servos holding.
        q0: (n,) initial joint positions [rad]; default ``model.home_q``.
    """

    in_position_tolerance = math.radians(0.5)  # IS_IN_POSITION [rad]
    gripper_time = 0.5  # [s] for a full 0 ↔ 100 stroke

    def __init__(
        self,
        model: ArmModel,
        *,
        query_delay: float = 0.02,
        motion_ack: bool = False,
        full_speed: float = DEFAULT_FULL_SPEED,
        max_accel: float = math.radians(600),
        fresh_mode: int = 1,
        power_on: bool = True,
        q0: Array | Sequence[float] | None = None,
    ) -> None:
        if model.n != N_JOINTS:
            raise _bad("model.n", model.n, f"the myArm protocol carries {N_JOINTS} joints")
        if not (math.isfinite(query_delay) and 0.0 <= query_delay <= 10.0):
            raise _bad("query_delay", query_delay, "must be a finite number in [0, 10] s")
        if not (math.isfinite(full_speed) and full_speed > 0.0):
            raise _bad("full_speed", full_speed, "must be a finite number > 0 rad/s")
        if not (math.isfinite(max_accel) and max_accel > 0.0):
            raise _bad("max_accel", max_accel, "must be a finite number > 0 rad/s²")
        if fresh_mode not in (0, 1):
            raise _bad("fresh_mode", fresh_mode, "must be 0 (queue) or 1 (newest target wins)")
        q_init = np.array(model.home_q if q0 is None else q0, dtype=np.float64)
        if q_init.shape != (model.n,) or not np.all(np.isfinite(q_init)):
            raise _bad("q0", q0, f"must be {model.n} finite joint positions [rad]")
        self.model = model
        self.query_delay = float(query_delay)
        self.motion_ack = bool(motion_ack)
        self.full_speed = float(full_speed)
        self.max_accel = float(max_accel)

        self._lock = threading.RLock()
        n = model.n
        self._q_min = np.array(model.q_min, dtype=np.float64)
        self._q_max = np.array(model.q_max, dtype=np.float64)
        self._q = np.clip(q_init, self._q_min, self._q_max)
        self._v = np.zeros(n)
        self._x = self._q.copy()  # active target [rad]
        self._vmax = np.full(n, self.full_speed)  # active speed limits [rad/s]
        self._queue: deque[tuple[Array, Array]] = deque()
        self._powered = bool(power_on)
        self._focused = np.full(n, True)
        self._fresh_mode = int(fresh_mode)
        self._paused = False
        self._resume: tuple[Array, Array] | None = None
        self._gripper = 100.0
        self._gripper_target = 100.0
        self._gripper_stuck = False
        self._color = (0, 0, 0)
        self._t = time.monotonic()

        # Bounded: a long-running emulator must not grow; the out-of-limit ones are kept apart.
        self._targets: deque[TargetRecord] = deque(maxlen=RECORD_LIMIT)
        self._out_of_limit: deque[TargetRecord] = deque(maxlen=RECORD_LIMIT)
        self._commands: Counter[int] = Counter()
        self._ignored: Counter[int] = Counter()
        self._malformed: Counter[int] = Counter()
        self._faults: deque[_Fault] = deque()
        # Every reply an injected fault changed: (time.monotonic(), kind, command byte).
        self.fault_log: deque[tuple[float, str, int]] = deque(maxlen=RECORD_LIMIT)
        self._replies_sent = 0

        self._links: list[_Link] = []
        self._servers: list[_TcpServer] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False

        self._queries: dict[int, Callable[[bytes], bytes]] = {
            Command.GET_ROBOT_VERSION: lambda _: bytes((ROBOT_VERSION,)),
            Command.GET_SYSTEM_VERSION: lambda _: bytes((SYSTEM_VERSION,)),
            Command.GET_BASIC_VERSION: lambda _: bytes((BASIC_VERSION,)),
            Command.GET_ATOM_VERSION: lambda _: bytes((ATOM_VERSION,)),
            Command.GET_ROBOT_ID: lambda _: b"\x00",
            Command.GET_ERROR_INFORMATION: lambda _: b"\x00",
            Command.IS_CONTROLLER_CONNECTED: lambda _: b"\x01",
            Command.READ_NEXT_ERROR: lambda _: bytes(N_JOINTS),
            Command.IS_POWER_ON: lambda _: bytes((int(self._powered),)),
            Command.GET_FRESH_MODE: lambda _: bytes((self._fresh_mode,)),
            Command.GET_ANGLES: self._q_get_angles,
            Command.IS_PAUSED: lambda _: bytes((int(self._paused),)),
            Command.IS_MOVING: lambda _: bytes((int(self._moving()),)),
            Command.IS_IN_POSITION: self._q_in_position,
            Command.GET_ENCODER: self._q_encoder,
            Command.GET_ENCODERS: self._q_encoders,
            Command.GET_JOINT_MIN_ANGLE: lambda p: self._q_limit(p, self._q_min),
            Command.GET_JOINT_MAX_ANGLE: lambda p: self._q_limit(p, self._q_max),
            Command.IS_SERVO_ENABLE: self._q_servo_enable,
            Command.IS_ALL_SERVO_ENABLE: lambda _: bytes((int(bool(np.all(self._holding()))),)),
            Command.GET_GRIPPER_VALUE: lambda _: bytes((round(self._gripper),)),
            Command.GET_SERVO_SPEEDS: self._q_servo_speeds,
            Command.GET_SERVO_VOLTAGES: lambda _: bytes((SERVO_VOLTAGE,) * N_JOINTS),
            Command.GET_SERVO_STATUS: lambda _: bytes(N_JOINTS),
            Command.GET_SERVO_TEMPS: lambda _: bytes((SERVO_TEMPERATURE,) * N_JOINTS),
        }
        self._actions: dict[int, Callable[[bytes, float], None]] = {
            Command.POWER_ON: self._a_power_on,
            Command.POWER_OFF: self._a_power_off,
            Command.RELEASE_ALL_SERVOS: self._a_release_all,
            Command.RELEASE_SERVO: self._a_release_servo,
            Command.FOCUS_SERVO: self._a_focus_servo,
            Command.SET_FRESH_MODE: self._a_fresh_mode,
            Command.SEND_ANGLES: self._a_send_angles,
            Command.SEND_ANGLE: self._a_send_angle,
            Command.PAUSE: self._a_pause,
            Command.RESUME: self._a_resume,
            Command.STOP: self._a_stop,
            Command.SET_JOINT_MIN: lambda p, _: self._a_joint_limit(p, upper=False),
            Command.SET_JOINT_MAX: lambda p, _: self._a_joint_limit(p, upper=True),
            Command.SET_GRIPPER_STATE: self._a_gripper_state,
            Command.SET_GRIPPER_VALUE: self._a_gripper_value,
            Command.SET_COLOR: self._a_color,
        }

    # ------------------------------------------------------------------ lifecycle / transports

    def serve_pty(self) -> str:
        """Open a pseudo-terminal (raw mode) and serve it; returns the device path to open."""
        self._need_open()
        try:
            link = _PtyLink()
        except OSError as exc:
            raise BackendError(f"emulator: cannot open a pseudo-terminal: {exc}") from exc
        with self._lock:
            self._links.append(link)
        self._start()
        log.info("emulator serving on %s", link.path)
        return link.path

    def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Listen on ``host:port`` (0 = any free port), one client at a time; returns the address."""
        self._need_open()
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise _bad("port", port, "must be a whole number in [0, 65535]")
        try:
            server = _TcpServer(host, port)
        except OSError as exc:
            raise BackendError(f"emulator: cannot listen on {host}:{port}: {exc}") from exc
        with self._lock:
            self._servers.append(server)
        self._start()
        log.info("emulator listening on %s:%d", *server.address)
        return server.address

    def close(self) -> None:
        """Stop serving and close every pty, socket and client connection (idempotent)."""
        self._closed = True
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        with self._lock:
            for link in self._links:
                link.close()
            for server in self._servers:
                server.close()
            self._links.clear()
            self._servers.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _need_open(self) -> None:
        if self._closed:
            raise BackendError("emulator: already closed")

    def _start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._serve, name="myarm-emulator", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ faults

    def inject(self, kind: str, count: int = 1, **params: Any) -> None:
        """Apply a fault to the next ``count`` replies (query answers and motion ACKs).

        Kinds and their parameters:
            ``drop``: no reply. ``corrupt``: XOR one byte of the reply frame with ``xor``
            (default 0xFF) at ``index`` (default -1, the footer, so the frame no longer parses;
            an index inside the payload gives wrong values instead: there is no checksum).
            ``delay``: send the reply ``seconds`` (default 0.6) after the request instead of
            after ``query_delay``; the controller is busy meanwhile. ``wrong_cmd``: the reply
            carries command byte ``cmd`` (default the request's XOR 1). ``garbage``: ``data``
            (default a stray servo-bus packet) before the reply. ``close``: close the link
            instead of replying (a pty is gone for good; a TCP server accepts a new client).
            ``power_loss``: the power fails now (``count`` is ignored): motion is ignored and
            IS_POWER_ON answers 0 until a POWER_ON. ``noise``: each byte of the reply is
            flipped (XOR a random non-zero byte) with probability ``p`` (default 1e-3), from a
            generator seeded with ``seed`` (default 0): line noise on the cable. ``glitch``: a
            GET_ANGLES reply reports joint ``joint`` (default 0) off by ``offset`` rad (default
            0.3), the joint itself does not move (an encoder glitch; other replies pass).
            ``gripper_stuck``: from now on the gripper ignores every command (``count`` is
            ignored).
        """
        if kind not in FAULT_KINDS:
            raise _bad("inject.kind", kind, "must be one of " + ", ".join(FAULT_KINDS))
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise _bad("inject.count", count, "must be a whole number ≥ 1")
        allowed = {
            "drop": set(),
            "corrupt": {"index", "xor"},
            "delay": {"seconds"},
            "wrong_cmd": {"cmd"},
            "garbage": {"data"},
            "close": set(),
            "power_loss": set(),
            "noise": {"p", "seed"},
            "glitch": {"joint", "offset"},
            "gripper_stuck": set(),
        }[kind]
        for key in params:
            if key not in allowed:
                raise _bad(
                    f"inject.{key}", params[key], f"not a parameter of {kind!r}; allowed: {sorted(allowed)}"
                )
        p = dict(params)
        if kind == "corrupt":
            p.setdefault("index", -1)
            p.setdefault("xor", 0xFF)
            if not isinstance(p["index"], int) or not (isinstance(p["xor"], int) and 1 <= p["xor"] <= 255):
                raise _bad("inject.corrupt", params, "index must be an int, xor an int in [1, 255]")
        elif kind == "delay":
            seconds = p.setdefault("seconds", 0.6)
            if not (isinstance(seconds, int | float) and math.isfinite(seconds) and 0.0 <= seconds <= 60.0):
                raise _bad("inject.seconds", seconds, "must be a number in [0, 60] s")
        elif kind == "wrong_cmd":
            cmd = p.get("cmd")
            if cmd is not None and not (isinstance(cmd, int) and 0 <= cmd <= 255):
                raise _bad("inject.cmd", cmd, "must be a command byte in [0, 255]")
        elif kind == "noise":
            prob = p.setdefault("p", 1e-3)
            if not (isinstance(prob, int | float) and 0.0 < prob <= 1.0):
                raise _bad("inject.p", prob, "must be a probability in (0, 1]")
            p["rng"] = np.random.default_rng(int(p.setdefault("seed", 0)))
        elif kind == "glitch":
            joint = p.setdefault("joint", 0)
            offset = p.setdefault("offset", 0.3)
            if not (isinstance(joint, int) and 0 <= joint < self.model.n):
                raise _bad("inject.joint", joint, f"must be a joint index in [0, {self.model.n})")
            if not (isinstance(offset, int | float) and math.isfinite(offset)):
                raise _bad("inject.offset", offset, "must be a finite number of radians")
        elif kind == "garbage":
            data = p.setdefault("data", DEFAULT_GARBAGE)
            if not isinstance(data, bytes | bytearray) or not data:
                raise _bad("inject.data", data, "must be non-empty bytes")
            p["data"] = bytes(data)
        with self._lock:
            if kind == "power_loss":
                self._advance(time.monotonic())
                self._cut_power()
                log.info("emulator: injected power loss")
                return
            if kind == "gripper_stuck":
                self._advance(time.monotonic())
                self._gripper_stuck = True
                return
            for _ in range(count):
                self._faults.append(_Fault(kind, p))

    # ------------------------------------------------------------------ observation

    @property
    def q(self) -> Array:
        """(n,) joint positions now [rad]."""
        with self._lock:
            self._advance(time.monotonic())
            return self._q.copy()

    @property
    def dq(self) -> Array:
        """(n,) joint velocities now [rad/s]."""
        with self._lock:
            self._advance(time.monotonic())
            return self._v.copy()

    @property
    def gripper_value(self) -> float:
        """Gripper opening now, 0 (closed) … 100 (open)."""
        with self._lock:
            self._advance(time.monotonic())
            return self._gripper

    @property
    def moving(self) -> bool:
        with self._lock:
            self._advance(time.monotonic())
            return self._moving()

    @property
    def powered(self) -> bool:
        return self._powered

    @property
    def fresh_mode(self) -> int:
        return self._fresh_mode

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def servo_enabled(self) -> BoolArray:
        """(n,) bool: the servo holds and follows targets (powered and focused)."""
        with self._lock:
            return self._holding().copy()

    @property
    def q_min(self) -> Array:
        """(n,) the firmware's lower joint limits now [rad]."""
        with self._lock:
            return self._q_min.copy()

    @property
    def q_max(self) -> Array:
        """(n,) the firmware's upper joint limits now [rad]."""
        with self._lock:
            return self._q_max.copy()

    @property
    def color(self) -> tuple[int, int, int]:
        return self._color

    @property
    def targets(self) -> list[TargetRecord]:
        """The joint targets received, in order (the latest ``RECORD_LIMIT``)."""
        with self._lock:
            return list(self._targets)

    @property
    def out_of_limit_targets(self) -> list[TargetRecord]:
        """The targets that were outside the model's joint limits (since the last clear)."""
        with self._lock:
            return list(self._out_of_limit)

    def clear_records(self) -> None:
        """Forget the recorded targets and the fault log (a soak test between cycles)."""
        with self._lock:
            self._targets.clear()
            self._out_of_limit.clear()
            self.fault_log.clear()

    @property
    def commands(self) -> Counter[int]:
        """How many frames of each command code arrived (keys are :class:`Command` when known)."""
        with self._lock:
            return Counter(self._commands)

    @property
    def ignored(self) -> Counter[int]:
        """Frames of unknown or unsupported commands, by code (no effect, no reply)."""
        with self._lock:
            return Counter(self._ignored)

    @property
    def malformed(self) -> Counter[int]:
        """Frames of known commands whose payload could not be used, by code."""
        with self._lock:
            return Counter(self._malformed)

    @property
    def replies_sent(self) -> int:
        """Reply frames written (faulted ones included, dropped ones not)."""
        return self._replies_sent

    @property
    def faults_pending(self) -> int:
        with self._lock:
            return len(self._faults)

    # ------------------------------------------------------------------ joint simulation

    def _holding(self) -> BoolArray:
        return self._focused & self._powered

    def _moving(self) -> bool:
        held = self._holding()
        busy = (np.abs(self._v) > _EPS_V) | (np.abs(self._x - self._q) > _EPS_Q)
        queued = bool(self._queue) and not self._paused
        return bool(np.any(busy & held)) or (queued and bool(np.any(held)))

    def _advance(self, now: float) -> None:
        """Integrate the joints and the gripper from the last update to ``now`` (exactly)."""
        dt = now - self._t
        if dt < 0.0:
            return
        self._t = now
        g_step = dt * 100.0 / self.gripper_time
        self._gripper += float(np.clip(self._gripper_target - self._gripper, -g_step, g_step))
        held = self._holding()
        while True:
            if self._queue and not self._paused and np.any(held):
                t_arrive = max(
                    profile_step(self._q[i], self._v[i], self._x[i], self._vmax[i], self.max_accel, math.inf)[
                        2
                    ]
                    for i in np.flatnonzero(held)
                )
                if t_arrive <= dt:
                    self._step_joints(t_arrive, held)
                    dt -= t_arrive
                    x, vmax = self._queue.popleft()
                    self._x = np.where(held, x, self._q)
                    self._vmax = vmax.copy()
                    continue
            self._step_joints(dt, held)
            return

    def _step_joints(self, h: float, held: BoolArray) -> None:
        # Never past a limit, but a joint left outside a limit moved by SET_JOINT_MIN/MAX is not
        # teleported: the bound is widened to where it already is.
        lo, hi = np.minimum(self._q_min, self._q), np.maximum(self._q_max, self._q)
        for i in range(self.model.n):
            if held[i]:
                if h > 0.0:
                    q, v, _ = profile_step(
                        self._q[i], self._v[i], self._x[i], self._vmax[i], self.max_accel, h
                    )
                    self._q[i], self._v[i] = q, v
            else:
                self._v[i] = 0.0
                self._x[i] = self._q[i]
        clipped = np.clip(self._q, lo, hi)
        self._v = np.where(clipped != self._q, 0.0, self._v)
        self._q = clipped

    def _stopping_points(self) -> Array:
        x = self._q + np.sign(self._v) * self._v**2 / (2.0 * self.max_accel)
        return np.where(self._holding(), np.clip(x, self._q_min, self._q_max), self._q)

    def _brake(self) -> None:
        self._x = self._stopping_points()
        self._vmax = np.maximum(self._vmax, np.abs(self._v))

    def _cut_power(self) -> None:
        self._powered = False
        self._v[:] = 0.0
        self._x = self._q.copy()
        self._queue.clear()
        self._paused = False
        self._resume = None

    def _set_target(self, x: Array, vmax: Array) -> None:
        """Fresh mode 1: replace the current target; 0: queue it."""
        if self._paused:
            if self._fresh_mode == 1:
                self._resume = (x, vmax)
                self._queue.clear()
            else:
                self._queue.append((x, vmax))
            return
        if self._fresh_mode == 1:
            self._queue.clear()
            held = self._holding()
            self._x = np.where(held, x, self._q)
            self._vmax = vmax
        else:
            self._queue.append((x, vmax))

    def _last_target(self) -> tuple[Array, Array]:
        """The target a new SEND_ANGLE is merged into (the last one queued, else the current one)."""
        if self._fresh_mode == 0 and self._queue:
            x, vmax = self._queue[-1]
        elif self._paused and self._resume is not None:
            x, vmax = self._resume
        else:
            x, vmax = self._x, self._vmax
        return x.copy(), vmax.copy()

    def _speed(self, sp: int) -> float:
        return speed_of_percent(sp, self.full_speed)

    def _take_target(self, cmd: Command, q_req: Array, vmax: Array, speed: int, joint: int | None) -> None:
        lo, hi = self.model.q_min, self.model.q_max
        mask = slice(None) if joint is None else slice(joint - 1, joint)
        out = bool(np.any((q_req[mask] < lo[mask]) | (q_req[mask] > hi[mask])))
        x = np.clip(q_req, self._q_min, self._q_max)
        clamped = bool(np.any(x[mask] != q_req[mask]))
        accepted = self._powered
        record = TargetRecord(time.monotonic(), cmd, q_req.copy(), speed, joint, out, clamped, accepted)
        self._targets.append(record)
        if out:
            self._out_of_limit.append(record)
        if out or clamped:
            log.warning(
                "emulator: %s target %s deg outside the %s limits, clamped",
                cmd.name,
                np.round(np.degrees(q_req), 2).tolist(),
                "model" if out else "firmware",
            )
        if accepted:
            self._set_target(x, vmax)

    # ------------------------------------------------------------------ command handlers

    def _handle(self, fr: Frame, now: float) -> bytes | None:
        """Run one frame; returns the reply payload, or ``None`` for no reply."""
        with self._lock:
            self._advance(now)
            try:
                cmd: int = Command(fr.cmd)
            except ValueError:
                cmd = fr.cmd
            self._commands[cmd] += 1
            try:
                if cmd in self._queries:
                    return self._queries[cmd](fr.payload)
                if cmd in self._actions:
                    self._actions[cmd](fr.payload, now)
                    if self.motion_ack and cmd in OPTIONAL_ACK:
                        return ACK_PAYLOAD
                    return None
            except _Malformed as exc:
                self._malformed[cmd] += 1
                log.warning(
                    "emulator: malformed 0x%02X frame ignored: %s (payload %s)",
                    fr.cmd,
                    exc,
                    fr.payload.hex(" "),
                )
                return None
            self._ignored[cmd] += 1
            log.debug("emulator: command 0x%02X not supported; ignored", fr.cmd)
            return None

    @staticmethod
    def _joint_arg(payload: bytes, lo: int = 1) -> int:
        if not payload or not lo <= payload[0] <= N_JOINTS:
            raise _Malformed(f"joint id must be in [{lo}, {N_JOINTS}]")
        return payload[0]

    @staticmethod
    def _length(payload: bytes, *sizes: int) -> None:
        if len(payload) not in sizes:
            raise _Malformed(f"payload of {len(payload)} bytes, expected {' or '.join(map(str, sizes))}")

    # queries
    def _q_get_angles(self, payload: bytes) -> bytes:
        return b"".join(_i16(_centideg(x)) for x in self._q)

    def _q_in_position(self, payload: bytes) -> bytes:
        if not payload or payload[0] not in (0, 1):
            raise _Malformed("IS_IN_POSITION needs the flag byte 0 (angles) or 1 (coords) first")
        if payload[0] == 1:
            self._length(payload, 13)
            return b"\x00"  # coordinates are not modelled: never in position
        self._length(payload, 1 + 2 * N_JOINTS)
        want = np.radians(np.array(struct.unpack(f">{N_JOINTS}h", payload[1:]), dtype=np.float64) / 100.0)
        return bytes((int(bool(np.all(np.abs(self._q - want) <= self.in_position_tolerance))),))

    def _encoder(self, i: int) -> int:
        return ENCODER_ZERO + int(self._q[i] * ENCODER_PER_RAD)

    def _q_encoder(self, payload: bytes) -> bytes:
        self._length(payload, 1)
        return _i16(self._encoder(self._joint_arg(payload) - 1))

    def _q_encoders(self, payload: bytes) -> bytes:
        return b"".join(_i16(self._encoder(i)) for i in range(N_JOINTS))

    def _q_limit(self, payload: bytes, limits: Array) -> bytes:
        self._length(payload, 1)
        j = self._joint_arg(payload)
        return bytes((j,)) + _i16(_decideg(float(limits[j - 1])))

    def _q_servo_enable(self, payload: bytes) -> bytes:
        self._length(payload, 1)
        j = self._joint_arg(payload)
        return bytes((j, int(bool(self._holding()[j - 1]))))

    def _q_servo_speeds(self, payload: bytes) -> bytes:
        return b"".join(_i16(int(abs(v) * ENCODER_PER_RAD)) for v in self._v)

    # actions
    def _a_power_on(self, payload: bytes, now: float) -> None:
        if not self._powered:
            self._x = self._q.copy()
            self._v[:] = 0.0
        self._powered = True
        self._focused[:] = True

    def _a_power_off(self, payload: bytes, now: float) -> None:
        self._cut_power()

    def _release(self, joints: slice) -> None:
        self._focused[joints] = False
        self._v[joints] = 0.0
        self._x[joints] = self._q[joints]

    def _a_release_all(self, payload: bytes, now: float) -> None:
        self._length(payload, 0, 1)
        self._release(slice(None))

    def _a_release_servo(self, payload: bytes, now: float) -> None:
        self._length(payload, 1, 2)
        j = self._joint_arg(payload)
        self._release(slice(j - 1, j))

    def _a_focus_servo(self, payload: bytes, now: float) -> None:
        self._length(payload, 1)
        j = self._joint_arg(payload, lo=0)
        joints = slice(None) if j == 0 else slice(j - 1, j)
        newly = ~self._focused[joints]
        self._x[joints] = np.where(newly, self._q[joints], self._x[joints])
        self._focused[joints] = True

    def _a_fresh_mode(self, payload: bytes, now: float) -> None:
        self._length(payload, 1)
        if payload[0] not in (0, 1):
            raise _Malformed("fresh mode must be 0 or 1")
        self._fresh_mode = payload[0]

    def _a_send_angles(self, payload: bytes, now: float) -> None:
        self._length(payload, 2 * N_JOINTS + 1)
        raw = struct.unpack(f">{N_JOINTS}h", payload[:-1])
        q_req = np.radians(np.array(raw, dtype=np.float64) / 100.0)
        speed = payload[-1]
        # Joint-interpolated, as robot controllers move a multi-joint target: each joint's
        # speed is its share of the largest move, so all arrive together (an assumption to
        # check on the real controller with `myarm-hil check --move`).
        dist = np.abs(np.clip(q_req, self._q_min, self._q_max) - self._q)
        share = dist / max(float(np.max(dist)), 1e-12)
        vmax = np.maximum(share, 1e-3) * self._speed(speed)
        self._take_target(Command.SEND_ANGLES, q_req, vmax, speed, None)

    def _a_send_angle(self, payload: bytes, now: float) -> None:
        self._length(payload, 4)
        j = self._joint_arg(payload)
        (raw,) = struct.unpack(">h", payload[1:3])
        speed = payload[3]
        x, vmax = self._last_target()
        x[j - 1] = math.radians(raw / 100.0)
        vmax[j - 1] = self._speed(speed)
        self._take_target(Command.SEND_ANGLE, x, vmax, speed, j)

    def _a_pause(self, payload: bytes, now: float) -> None:
        if not self._paused:
            self._resume = (self._x.copy(), self._vmax.copy())
            self._brake()
            self._paused = True

    def _a_resume(self, payload: bytes, now: float) -> None:
        if self._paused:
            self._paused = False
            if self._resume is not None:
                x, vmax = self._resume
                self._x = np.where(self._holding(), np.clip(x, self._q_min, self._q_max), self._q)
                self._vmax = vmax
            self._resume = None

    def _a_stop(self, payload: bytes, now: float) -> None:
        self._queue.clear()
        self._paused = False
        self._resume = None
        self._brake()

    def _a_joint_limit(self, payload: bytes, *, upper: bool) -> None:
        """SET_JOINT_MIN/MAX ``[id, int16 deg × 10]``: the firmware limit changes."""
        self._length(payload, 3)
        i = self._joint_arg(payload) - 1
        (raw,) = struct.unpack(">h", payload[1:])
        value = math.radians(raw / 10.0)
        if (upper and value <= self._q_min[i]) or (not upper and value >= self._q_max[i]):
            raise _Malformed(f"J{i + 1} limit {raw / 10:.1f} deg would cross the other limit")
        (self._q_max if upper else self._q_min)[i] = value
        # A move in progress ends at the new limit; a joint at rest holds where it is, even
        # outside the new range (the next target, clamped, brings it back inside).
        on_the_move = self._holding() & (np.abs(self._x - self._q) > _EPS_Q)
        self._x = np.where(on_the_move, np.clip(self._x, self._q_min, self._q_max), self._x)
        self._queue = deque((np.clip(x, self._q_min, self._q_max), v) for x, v in self._queue)
        if self._resume is not None:
            self._resume = (np.clip(self._resume[0], self._q_min, self._q_max), self._resume[1])

    def _a_gripper_state(self, payload: bytes, now: float) -> None:
        self._length(payload, 2, 3)
        if not self._powered or self._gripper_stuck:
            return
        if payload[0] == 0:
            self._gripper_target = 100.0
        elif payload[0] == 1:
            self._gripper_target = 0.0
        # 254 / 10 (release) and other flags: the gripper stays where it is.

    def _a_gripper_value(self, payload: bytes, now: float) -> None:
        self._length(payload, 2, 3)
        if payload[0] > 100:
            raise _Malformed("gripper value must be in [0, 100]")
        if self._powered and not self._gripper_stuck:
            self._gripper_target = float(payload[0])

    def _a_color(self, payload: bytes, now: float) -> None:
        self._length(payload, 3)
        self._color = (payload[0], payload[1], payload[2])

    # ------------------------------------------------------------------ serving thread

    def _serve(self) -> None:
        try:
            while not self._stop.is_set():
                self._serve_once()
        except Exception:  # the thread must not die silently
            log.exception("emulator: serving thread failed")
            raise

    def _serve_once(self) -> None:
        with self._lock:
            links = [link for link in self._links if not link.closed]
            servers = list(self._servers)
        now = time.monotonic()
        timeout = _POLL
        for link in links:
            if link.pending is not None:
                timeout = min(timeout, max(0.0, link.pending.due - now))
            elif link.inbox:
                timeout = 0.0
        readers: list[Any] = [link for link in links if link.pending is None]
        readers += [s for s in servers if s.client is None]
        writers = [link for link in links if link.out]
        try:
            readable, writable, _ = select.select(readers, writers, [], timeout)
        except (OSError, ValueError):  # a descriptor closed under us (close() racing): retry
            if not self._stop.is_set():
                time.sleep(0.001)
            return
        for item in readable:
            if isinstance(item, _TcpServer):
                self._accept(item)
            elif isinstance(item, _Link):
                data = item.recv()
                if data is None:
                    continue
                if not data:
                    self._drop_link(item, "client closed the connection")
                    continue
                item.inbox.extend(item.parser.feed(data))
        for link in links:
            if not link.closed:
                self._pump(link)
        for link in writable:
            if isinstance(link, _Link) and not link.closed:
                self._flush(link)

    def _accept(self, server: _TcpServer) -> None:
        try:
            sock, addr = server.listener.accept()
        except BlockingIOError:
            return
        link = _SocketLink(sock, f"tcp {addr[0]}:{addr[1]}")
        server.client = link
        with self._lock:
            self._links.append(link)
        log.info("emulator: client %s connected", link.name)

    def _drop_link(self, link: _Link, why: str) -> None:
        log.info("emulator: %s: %s", link.name, why)
        link.close()
        with self._lock:
            if link in self._links:
                self._links.remove(link)
            for server in self._servers:
                if server.client is link:
                    server.client = None

    def _pump(self, link: _Link) -> None:
        """Run this link's frames in order; a pending reply holds the next frame back."""
        while not link.closed:
            now = time.monotonic()
            if link.pending is not None:
                if now < link.pending.due:
                    return
                reply, link.pending = link.pending, None
                self._emit(link, reply)
                continue
            if not link.inbox:
                return
            fr = link.inbox.popleft()
            payload = self._handle(fr, now)
            if payload is None:
                continue
            with self._lock:
                fault = self._faults.popleft() if self._faults else None
                if fault is not None and fault.kind == "glitch" and fr.cmd != Command.GET_ANGLES:
                    self._faults.appendleft(fault)  # waits for a reading to corrupt
                    fault = None
                if fault is not None and fault.kind == "glitch":
                    q = self._q.copy()
                    q[int(fault.params["joint"])] += float(fault.params["offset"])
                    payload = b"".join(_i16(_centideg(x)) for x in q)
            delay = self.query_delay
            if fault is not None and fault.kind == "delay":
                delay = float(fault.params["seconds"])
            link.pending = _Reply(now + delay, fr.cmd, payload, fault)

    def _emit(self, link: _Link, reply: _Reply) -> None:
        data = frame(reply.cmd, reply.data)
        fault = reply.fault
        if fault is not None:
            log.info("emulator: fault %r on the 0x%02X reply", fault.kind, reply.cmd)
            if fault.kind != "noise":
                self.fault_log.append((time.monotonic(), fault.kind, reply.cmd))
            if fault.kind == "drop":
                return
            if fault.kind == "close":
                self._drop_link(link, "closed by an injected fault")
                return
            if fault.kind == "corrupt":
                buf = bytearray(data)
                buf[int(fault.params["index"]) % len(buf)] ^= int(fault.params["xor"])
                data = bytes(buf)
            elif fault.kind == "wrong_cmd":
                other = fault.params.get("cmd")
                data = frame(reply.cmd ^ 0x01 if other is None else int(other), reply.data)
            elif fault.kind == "garbage":
                data = bytes(fault.params["data"]) + data
            elif fault.kind == "noise":
                rng = fault.params["rng"]
                buf = bytearray(data)
                flips = np.nonzero(rng.random(len(buf)) < float(fault.params["p"]))[0]
                for i in flips:
                    buf[int(i)] ^= int(rng.integers(1, 256))
                if flips.size:
                    self.fault_log.append((time.monotonic(), "noise", reply.cmd))
                data = bytes(buf)
        self._replies_sent += 1
        link.out += data
        self._flush(link)

    def _flush(self, link: _Link) -> None:
        try:
            n = link.send(bytes(link.out))
        except OSError as exc:
            self._drop_link(link, f"write failed: {exc}")
            return
        del link.out[:n]


# --------------------------------------------------------------------------------- command line


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError("myarm-hil emulate", "--tcp", text, "must be HOST:PORT (PORT 0-65535, 0 = any)")
    return host, int(port)


def _parser() -> argparse.ArgumentParser:
    from myarm_hil.config import DEFAULT_ROBOT

    ap = argparse.ArgumentParser(
        prog="myarm-hil emulate",
        description="Emulate the myArm 300 Pi base controller on a pseudo-terminal or a TCP socket.",
    )
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal (default)")
    where.add_argument("--tcp", metavar="HOST:PORT", help="serve on a TCP socket (for socket://HOST:PORT)")
    ap.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML (joint limits, home)")
    ap.add_argument("--query-delay", type=float, default=0.02, metavar="S", help="reply delay [s] (0.02)")
    ap.add_argument("--motion-ack", action="store_true", help="acknowledge motion commands")
    ap.add_argument("-v", "--verbose", action="store_true", help="log every connection and fault")
    return ap


def main(argv: list[str] | None = None) -> int:
    """``myarm-hil emulate``: print the device path (or HOST:PORT), serve until SIGINT/SIGTERM."""
    from myarm_hil.config import load_robot

    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr)
    stop: list[int] = []

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        model = load_robot(args.robot)
        with FirmwareEmulator(model, query_delay=args.query_delay, motion_ack=args.motion_ack) as emu:
            if args.tcp is not None:
                host, port = emu.serve_tcp(*_host_port(args.tcp))
                print(f"{host}:{port}", flush=True)  # noqa: T201
            else:
                print(emu.serve_pty(), flush=True)  # noqa: T201
            while not stop:
                time.sleep(0.05)
    except ArmError as exc:
        print(f"myarm-hil emulate: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
