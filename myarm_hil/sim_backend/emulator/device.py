"""FirmwareEmulator: the firmware served on a pty or a TCP socket, with faults, in wall-clock time.

It ties the parts together: the :class:`~.firmware.Firmware` (behind one lock, brought up to
date with ``time.monotonic()`` whenever a frame arrives or a property is read), the
:class:`~.transport.LinkLoop` that serves it, and the injected faults, which it applies to the
replies in the order they leave.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Any, Self

import numpy as np

from myarm_hil.driver import protocol as p
from myarm_hil.driver.protocol import DEFAULT_FULL_SPEED, N_JOINTS, QUERY_TIME, SERVO_ACCEL, Command, Frame
from myarm_hil.errors import BackendError, ConfigError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array
from myarm_hil.sim_backend.emulator.faults import Fault, damage, make_fault
from myarm_hil.sim_backend.emulator.firmware import RECORD_LIMIT, Firmware, TargetRecord
from myarm_hil.sim_backend.emulator.servo import BoolArray, Servos
from myarm_hil.sim_backend.emulator.transport import Link, LinkLoop, Reply
from myarm_hil.sim_backend.hand import Hand

log = logging.getLogger(__name__)


def _bad(key: str, value: object, allowed: str) -> ConfigError:
    return ConfigError("FirmwareEmulator", key, value, allowed)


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
        clock: its time source [s], ``time.monotonic`` by default; with another one (a
            simulated clock) it answers only :meth:`exchange`, not a pty or a socket.
        hand: the person's hand that moves the released servos (:attr:`hand`); None: nobody.

    Raises ConfigError for any argument out of its range.
    """

    def __init__(
        self,
        model: ArmModel,
        *,
        query_delay: float = QUERY_TIME,
        motion_ack: bool = False,
        full_speed: float = DEFAULT_FULL_SPEED,
        max_accel: float = SERVO_ACCEL,
        fresh_mode: int = 1,
        power_on: bool = True,
        q0: Array | Sequence[float] | None = None,
        clock: Callable[[], float] = time.monotonic,
        hand: Hand | None = None,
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
        self._clock = clock
        self.query_delay = float(query_delay)
        self.full_speed = float(full_speed)
        self.max_accel = float(max_accel)
        servos = Servos(
            q_init,
            model.q_min,
            model.q_max,
            full_speed=self.full_speed,
            max_accel=self.max_accel,
            fresh_mode=int(fresh_mode),
            powered=bool(power_on),
        )
        servos.hand = hand
        self._lock = threading.RLock()
        self._fw = Firmware(
            model, servos, full_speed=self.full_speed, motion_ack=bool(motion_ack), now=clock()
        )
        self._faults: deque[Fault] = deque()
        # Every reply an injected fault changed: (its time on the clock, kind, command byte).
        self.fault_log: deque[tuple[float, str, int]] = deque(maxlen=RECORD_LIMIT)
        self._loop = LinkLoop(self._answer, self._emit)
        self._parser = p.FrameParser()  # exchange()'s: frames split across writes
        self._closed = False

    # ------------------------------------------------------------------ lifecycle / transports

    def serve_pty(self) -> str:
        """Open a pseudo-terminal (raw mode) and serve it; returns the device path to open.

        Raises BackendError when closed or when no pty can be opened.
        """
        self._need_open()
        self._need_wall_clock()
        try:
            path = self._loop.add_pty()
        except OSError as exc:
            raise BackendError(f"emulator: cannot open a pseudo-terminal: {exc}") from exc
        log.info("emulator serving on %s", path)
        return path

    def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Listen on ``host:port`` (0 = any free port), one client at a time; returns the address.

        Raises ConfigError for a bad port, BackendError when closed or when it cannot listen.
        """
        self._need_open()
        self._need_wall_clock()
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise _bad("port", port, "must be a whole number in [0, 65535]")
        try:
            address = self._loop.add_tcp(host, port)
        except OSError as exc:
            raise BackendError(f"emulator: cannot listen on {host}:{port}: {exc}") from exc
        log.info("emulator listening on %s:%d", *address)
        return address

    def close(self) -> None:
        """Stop serving and close every pty, socket and client connection (idempotent)."""
        self._closed = True
        self._loop.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _need_open(self) -> None:
        if self._closed:
            raise BackendError("emulator: already closed")

    def _need_wall_clock(self) -> None:
        if self._clock is not time.monotonic:
            raise BackendError("emulator: on a clock of its own it answers exchange() only, not a link")

    def exchange(self, data: bytes) -> list[tuple[float, bytes]]:
        """The bytes of one write to the controller, handled at once on the emulator's clock:
        each reply as (when it is due [s], its bytes), faults applied as on a link (a dropped
        reply is missing). A pty or a socket does the same from a thread in wall time; this is
        for a driver that runs in this process on a simulated clock."""
        self._need_open()
        out: list[tuple[float, bytes]] = []
        for fr in self._parser.feed(data):
            reply = self._answer(fr, self._clock())
            if reply is not None:
                emitted = self._reply_bytes(reply)
                if emitted is not None:
                    out.append((reply.due, emitted))
        return out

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

        Raises ConfigError for an unknown kind, a bad count or a bad parameter.
        """
        fault = make_fault(kind, count, params, self.model.n)
        with self._lock:
            if kind == "power_loss":
                self._fw.advance(self._clock())
                self._fw.servos.cut_power()
                log.info("emulator: injected power loss")
                return
            if kind == "gripper_stuck":
                self._fw.advance(self._clock())
                self._fw.gripper.stuck = True
                return
            self._faults.extend([fault] * count)

    def _next_fault(self, cmd: int) -> Fault | None:
        """The fault for the reply to ``cmd``; a glitch waits for a GET_ANGLES reply."""
        if not self._faults or (self._faults[0].kind == "glitch" and cmd != Command.GET_ANGLES):
            return None
        return self._faults.popleft()

    # ------------------------------------------------------------------ serving (the loop's thread)

    def _answer(self, fr: Frame, now: float) -> Reply | None:
        with self._lock:
            payload = self._fw.handle(fr, now)
            if payload is None:
                return None
            fault = self._next_fault(fr.cmd)
            if fault is not None and fault.kind == "glitch":
                q = self._fw.servos.q.copy()
                q[int(fault.params["joint"])] += float(fault.params["offset"])
                payload = p.encode_angles_reply(q)
        delay = self.query_delay
        if fault is not None and fault.kind == "delay":
            delay = float(fault.params["seconds"])
        return Reply(now + delay, fr.cmd, payload, fault)

    def _emit(self, link: Link, reply: Reply) -> None:
        data = self._reply_bytes(reply)
        if data is not None:
            self._loop.write(link, data)
        elif reply.fault is not None and reply.fault.kind == "close":
            self._loop.drop(link, "closed by an injected fault")

    def _reply_bytes(self, reply: Reply) -> bytes | None:
        """The bytes a reply puts on the line, its fault applied (None: nothing is sent)."""
        fault = reply.fault
        if fault is None:
            return p.frame(reply.cmd, reply.data)
        log.info("emulator: fault %r on the 0x%02X reply", fault.kind, reply.cmd)
        if fault.kind in ("drop", "close"):
            self.fault_log.append((self._clock(), fault.kind, reply.cmd))
            return None
        data, changed = damage(fault, reply.cmd, reply.data)
        if changed:
            self.fault_log.append((self._clock(), fault.kind, reply.cmd))
        return data

    # ------------------------------------------------------------------ observation

    def _now(self) -> Firmware:
        """The firmware brought up to date (call with the lock held)."""
        self._fw.advance(self._clock())
        return self._fw

    @property
    def hand(self) -> Hand | None:
        """The person's hand on the released servos (:mod:`~myarm_hil.sim_backend.hand`): it
        takes the arm at each release and moves the released joints; None: nobody guides them."""
        return self._fw.servos.hand

    @hand.setter
    def hand(self, hand: Hand | None) -> None:
        with self._lock:
            self._now().servos.hand = hand

    @property
    def motion_ack(self) -> bool:
        return self._fw.motion_ack

    @property
    def q(self) -> Array:
        """(n,) joint positions now [rad]."""
        with self._lock:
            return self._now().servos.q.copy()

    @property
    def dq(self) -> Array:
        """(n,) joint velocities now [rad/s]."""
        with self._lock:
            return self._now().servos.v.copy()

    @property
    def gripper_value(self) -> float:
        """Gripper opening now, 0 (closed) … 100 (open)."""
        with self._lock:
            return self._now().gripper.value

    @property
    def moving(self) -> bool:
        with self._lock:
            return self._now().servos.moving()

    @property
    def powered(self) -> bool:
        return self._fw.servos.powered

    @property
    def fresh_mode(self) -> int:
        return self._fw.servos.fresh_mode

    @property
    def paused(self) -> bool:
        return self._fw.servos.paused

    @property
    def servo_enabled(self) -> BoolArray:
        """(n,) bool: the servo holds and follows targets (powered and focused)."""
        with self._lock:
            return self._fw.servos.holding().copy()

    @property
    def q_min(self) -> Array:
        """(n,) the firmware's lower joint limits now [rad]."""
        with self._lock:
            return self._fw.servos.q_min.copy()

    @property
    def q_max(self) -> Array:
        """(n,) the firmware's upper joint limits now [rad]."""
        with self._lock:
            return self._fw.servos.q_max.copy()

    @property
    def color(self) -> tuple[int, int, int]:
        return self._fw.color

    @property
    def targets(self) -> list[TargetRecord]:
        """The joint targets received, in order (the latest ``RECORD_LIMIT``)."""
        with self._lock:
            return list(self._fw.targets)

    @property
    def out_of_limit_targets(self) -> list[TargetRecord]:
        """The targets that were outside the model's joint limits (since the last clear)."""
        with self._lock:
            return list(self._fw.out_of_limit)

    def clear_records(self) -> None:
        """Forget the recorded targets and the fault log (a soak test between cycles)."""
        with self._lock:
            self._fw.targets.clear()
            self._fw.out_of_limit.clear()
            self.fault_log.clear()

    @property
    def commands(self) -> Counter[int]:
        """How many frames of each command code arrived (keys are :class:`Command` when known)."""
        with self._lock:
            return Counter(self._fw.commands)

    @property
    def ignored(self) -> Counter[int]:
        """Frames of unknown or unsupported commands, by code (no effect, no reply)."""
        with self._lock:
            return Counter(self._fw.ignored)

    @property
    def malformed(self) -> Counter[int]:
        """Frames of known commands whose payload could not be used, by code."""
        with self._lock:
            return Counter(self._fw.malformed)

    @property
    def faults_pending(self) -> int:
        with self._lock:
            return len(self._faults)
