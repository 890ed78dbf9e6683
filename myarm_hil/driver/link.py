"""The serial transport: one owner of the port, requests matched to replies, typed errors.

Built on ``serial.serial_for_url``, so a device path, ``socket://host:port``, ``loop://`` and
``spy://`` all work. What pymycobot 4.0.7 gets wrong and this does not:
- stale input is discarded before every request, and after a timeout nothing is sent until
  the late reply has come (or the controller's 500 ms bound has passed) and the line is
  quiet; a reply later even than that is recognised as the first of two answers to the next
  request and dropped, so a late reply is never taken for a later one (the vendor library then
  returns every later reply one request late);
- a reply counts only if its command byte is the request's; anything else is dropped and
  counted;
- on a TCP link (``socket://``) Nagle's algorithm is off and keepalive on (:func:`tune_tcp_socket`);
- timeouts raise :class:`~myarm_hil.errors.LinkTimeout` (a ``TimeoutError``), queries are
  retried a bounded number of times, and motion frames are written without waiting. The last
  timeout raises at once (a control loop learns of it within its period): the wait for the late
  reply is then done before the next request, and motion frames (a STOP) are not held back.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Self

import serial

from myarm_hil.driver.protocol import Frame, FrameParser, command_name
from myarm_hil.errors import ConnectionFailed, LinkTimeout, NotConnected

log = logging.getLogger(__name__)

# What a port that went away raises (a USB-serial adapter unplugged, a pty hung up): pyserial's
# SerialException, OSError from read/write/ioctl, and termios.error from flush (tcdrain) and
# reset_input_buffer (tcflush), which is no OSError.
try:
    import termios

    PORT_ERRORS: tuple[type[Exception], ...] = (serial.SerialException, OSError, termios.error)
except ImportError:  # not POSIX: pyserial raises only the first two there
    PORT_ERRORS = (serial.SerialException, OSError)
_OPEN_ERRORS: tuple[type[Exception], ...] = (*PORT_ERRORS, ValueError)  # ValueError: a bad URL

# A serial line over TCP (socket://, rfc2217://): a dead peer that sent no FIN (a cable pulled, a
# host powered off) is noticed within about KEEPIDLE + KEEPCNT·KEEPINTVL when idle, and within
# USER_TIMEOUT when a frame waits unacknowledged (both [s]); the kernel's defaults are hours.
TCP_KEEPIDLE_S = 2
TCP_KEEPINTVL_S = 1
TCP_KEEPCNT = 3
TCP_USER_TIMEOUT_S = 3.0


def tune_tcp_socket(sock: socket.socket) -> None:
    """Make a TCP socket fit for small request/reply frames (raises OSError).

    Nagle's algorithm off: a query written right after a fire-and-forget motion frame would
    otherwise wait for the peer's (delayed, ~40 ms) ACK of that frame — measured 62 ms per
    query instead of 21 ms, which overran a 20 Hz loop within ten ticks. Keepalive and a user
    timeout so a vanished peer becomes a port error instead of endless silence.
    """
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for name, value in (
        ("TCP_KEEPIDLE", TCP_KEEPIDLE_S),
        ("TCP_KEEPINTVL", TCP_KEEPINTVL_S),
        ("TCP_KEEPCNT", TCP_KEEPCNT),
        ("TCP_USER_TIMEOUT", round(TCP_USER_TIMEOUT_S * 1000)),  # in ms
    ):
        option = getattr(socket, name, None)  # Linux; others keep their defaults
        if option is not None:
            sock.setsockopt(socket.IPPROTO_TCP, option, value)


def _tcp_socket_of(port: Any) -> socket.socket | None:
    # pyserial's socket:// and rfc2217:// handlers keep their connection in ``_socket``.
    sock = getattr(port, "_socket", None)
    if isinstance(sock, socket.socket) and sock.family in (socket.AF_INET, socket.AF_INET6):
        return sock
    return None


def describe_port_error(exc: BaseException) -> str:
    """``exc`` in words: termios.error's bare ``(5, 'Input/output error')`` as an OSError's."""
    args = exc.args
    if not isinstance(exc, OSError) and len(args) == 2 and isinstance(args[0], int):
        return f"[Errno {args[0]}] {args[1]}"
    return str(exc) or type(exc).__name__


BAUD = 115200  # the myArm 300 Pi's base controller (not the 1 000 000 of other Elephant arms)


@dataclass
class LinkStats:
    """Counters for the bring-up report and the tests."""

    requests: int = 0
    sends: int = 0
    timeouts: int = 0
    retries: int = 0
    foreign_frames: int = 0  # frames that matched no pending request (late replies, ACKs)
    stale_bytes: int = 0  # bytes found waiting before a request and discarded
    round_trip_s: list[float] = field(default_factory=list)


class SerialLink:
    """A framed request/reply link to the arm's base controller.

    ``timeout`` [s] is the default wait for a reply (per command via ``timeouts``); ``retries``
    is how often a query is repeated after a timeout; after a timeout the link waits up to
    ``resync`` [s] for the late reply and then until the line has been silent for ``quiet`` [s],
    throwing away what came, before it sends anything else.
    """

    def __init__(
        self,
        url: str,
        *,
        baudrate: int = BAUD,
        timeout: float = 0.1,
        timeouts: dict[int, float] | None = None,
        retries: int = 2,
        quiet: float = 0.03,
        resync: float = 0.5,
        opener: Callable[..., Any] = serial.serial_for_url,
    ) -> None:
        self.url = url
        self.baudrate = baudrate
        self.timeout = timeout
        self.timeouts = dict(timeouts or {})
        self.retries = retries
        self.quiet = quiet
        self.resync = resync
        # After a late reply failed to show up within ``resync``: until when it may still come.
        self.late_ttl = 2.0
        self._suspect: dict[int, float] = {}
        # A request that timed out for good: (its command, its request bytes, wait until when).
        self._pending_resync: tuple[int, bytes, float] | None = None
        self._opener = opener
        self._port: Any = None
        self._parser = FrameParser()
        self._lock = threading.Lock()
        self.stats = LinkStats()

    # -- lifecycle
    def open(self) -> None:
        if self._port is not None:
            return
        try:
            port = self._opener(self.url, baudrate=self.baudrate, timeout=0.005, do_not_open=True)
            if not self.url.startswith(("socket://", "loop://", "spy://", "rfc2217://")):
                port.exclusive = True  # one owner: a second opener fails instead of interleaving
            port.rts = False  # as the vendor library: RTS high resets some controller boards
            port.open()
        except _OPEN_ERRORS as exc:
            if isinstance(exc, PermissionError) or getattr(exc, "errno", None) == errno.EACCES:
                raise ConnectionFailed(
                    f"cannot open {self.url}: permission denied: your user may not use the port; "
                    "add it to the dialout group (sudo usermod -aG dialout $USER) and log in again"
                ) from exc
            raise ConnectionFailed(f"cannot open {self.url}: {describe_port_error(exc)}") from exc
        sock = _tcp_socket_of(port)
        if sock is not None:
            try:
                tune_tcp_socket(sock)
            except OSError as exc:
                with contextlib.suppress(*PORT_ERRORS):
                    port.close()
                raise ConnectionFailed(
                    f"cannot set up {self.url}: socket options refused: {describe_port_error(exc)}"
                ) from exc
        self._port = port
        self._parser = FrameParser()

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except PORT_ERRORS as exc:
                log.warning("closing %s: %s", self.url, describe_port_error(exc))

    def reconnect(self) -> None:
        """Close and open again (after the link went away)."""
        self.close()
        self.open()

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -- I/O
    def send(self, data: bytes) -> None:
        """Write a frame without waiting for anything (motion; a later request drains any ACK)."""
        with self._lock:
            self._write(data)
            self.stats.sends += 1

    def request(
        self, data: bytes, cmd: int, *, timeout: float | None = None, retries: int | None = None
    ) -> Frame:
        """Write a query and return the reply frame whose command byte is ``cmd``."""
        wait = self.timeouts.get(cmd, self.timeout) if timeout is None else timeout
        tries = 1 + (self.retries if retries is None else retries)
        with self._lock:
            self._finish_resync()
            for attempt in range(tries):
                if attempt:
                    self.stats.retries += 1
                self._discard_input()
                t0 = time.monotonic()
                self._write(data)
                self.stats.requests += 1
                reply = self._await(cmd, t0 + wait, data)
                if reply is not None and self._suspect.get(cmd, 0.0) > time.monotonic():
                    reply = self._freshest(cmd, reply, data)
                if reply is not None:
                    self.stats.round_trip_s.append(time.monotonic() - t0)
                    if len(self.stats.round_trip_s) > 1000:
                        del self.stats.round_trip_s[:500]
                    return reply
                self.stats.timeouts += 1
                if attempt == tries - 1:
                    # Out of tries: say so now; the late reply is waited for before the next request.
                    self._pending_resync = (cmd, data, time.monotonic() + self.resync)
                    break
                self._resync(cmd, data, time.monotonic() + self.resync)
        raise LinkTimeout(
            f"{self.url}: no reply to {command_name(cmd)} within {wait * 1000:.0f} ms "
            f"({tries} {'try' if tries == 1 else 'tries'}): {self._silence_hint()}"
        )

    def _silence_hint(self) -> str:
        # The usual causes of a controller that never answers, on the wire we can see.
        if self.url.startswith(("socket://", "loop://")):
            return "is the arm powered, the server at the other end running?"
        return f"is the arm powered, the baud rate {self.baudrate}?"

    # -- internals (called with the lock held)
    def _resync(self, cmd: int, request: bytes, deadline: float) -> None:
        # The reply may still be coming. Until it does (or ``resync`` passes — the controller's
        # documented bound is 500 ms), no other request is sent, so it cannot be taken for the
        # answer to a later one.
        if self._await(cmd, deadline, request) is not None:
            self.stats.foreign_frames += 1
            self._suspect.pop(cmd, None)
        else:
            # Later than the controller's bound: it may yet arrive just before the answer to a
            # later request. Until ``late_ttl`` passes, each reply to this command is followed
            # by a short look for a second one (see _freshest).
            self._suspect[cmd] = time.monotonic() + self.late_ttl
        self._drain_until_quiet(self.quiet)

    def _finish_resync(self) -> None:
        pending, self._pending_resync = self._pending_resync, None
        if pending is not None:
            self._resync(*pending)

    def _need(self) -> Any:
        if self._port is None:
            raise NotConnected(f"{self.url}: link not open")
        return self._port

    def _gone(self, step: str, exc: BaseException) -> ConnectionFailed:
        return ConnectionFailed(
            f"{self.url}: {step} failed, the port went away (unplugged, or its other end "
            f"closed?): {describe_port_error(exc)}"
        )

    def _write(self, data: bytes) -> None:
        port = self._need()
        try:
            port.write(data)
        except PORT_ERRORS as exc:
            raise self._gone("write", exc) from exc
        try:
            port.flush()
        except PORT_ERRORS as exc:
            raise self._gone("flush", exc) from exc

    def _read_some(self) -> bytes:
        port = self._need()
        try:
            n = port.in_waiting
            data: bytes = port.read(n if n > 0 else 1)
        except PORT_ERRORS as exc:
            raise self._gone("read", exc) from exc
        return data

    def _discard_input(self) -> None:
        port = self._need()
        try:
            waiting = port.in_waiting
            if waiting:
                self.stats.stale_bytes += waiting
                port.reset_input_buffer()
        except PORT_ERRORS as exc:
            raise self._gone("discarding stale input", exc) from exc
        self.stats.stale_bytes += self._parser.pending
        self._parser.reset()

    def _await(self, cmd: int, deadline: float, request: bytes) -> Frame | None:
        echo_seen = False
        while time.monotonic() < deadline:
            for f in self._parser.feed(self._read_some()):
                if not echo_seen and f.encode() == request:
                    echo_seen = True  # our own request echoed back (a loopback or a relay)
                    continue
                if f.cmd == cmd:
                    return f
                self.stats.foreign_frames += 1
        return None

    def _freshest(self, cmd: int, first: Frame, request: bytes) -> Frame:
        # Two replies to one request mean the first was the straggler: keep the second.
        rtt = sorted(self.stats.round_trip_s)
        window = max(self.quiet, 1.5 * rtt[len(rtt) // 2]) if rtt else self.quiet
        second = self._await(cmd, time.monotonic() + window, request)
        if second is None:
            return first
        self.stats.foreign_frames += 1
        self._suspect.pop(cmd, None)
        return second

    def _drain_until_quiet(self, limit: float) -> None:
        # Throw away whatever still comes until the line has been silent for ``quiet`` seconds
        # (at most ``limit`` + ``quiet``).
        end = time.monotonic() + limit + self.quiet
        last = time.monotonic()
        while time.monotonic() < end and time.monotonic() - last < self.quiet:
            data = self._read_some()
            if data:
                last = time.monotonic()
                self.stats.stale_bytes += len(data)
        self.stats.stale_bytes += self._parser.pending
        self._parser.reset()
