"""The emulator's transports: pty and TCP links, and the one thread that serves them all.

A :class:`Link` is one byte stream to one client (a pty master, an accepted socket), with its
frame parser, its inbox of frames not yet run and its outgoing bytes. :class:`LinkLoop` runs
the select loop over every link and listening socket; what a frame means, and what its reply
is, it asks its owner (``answer`` and ``emit``). Like the real controller it is single-threaded
per link: a link's next frame is run only after its pending reply has gone.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from myarm_hil.driver.protocol import Frame, FrameParser
from myarm_hil.sim_backend.emulator.faults import Fault

log = logging.getLogger(__name__)

POLL = 0.01  # [s] longest select() wait: close() is noticed within this


@dataclass
class Reply:
    """A reply waiting to be sent: at ``due`` (``time.monotonic()`` [s]), frame ``cmd`` + ``data``,
    with the fault that hits it, if any."""

    due: float
    cmd: int
    data: bytes
    fault: Fault | None


class Link:
    """One byte stream to one client (a pty master or an accepted socket)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.parser = FrameParser()
        self.inbox: deque[Frame] = deque()
        self.out = bytearray()
        self.pending: Reply | None = None
        self.closed = False

    def fileno(self) -> int:
        raise NotImplementedError

    def recv(self) -> bytes | None:
        """Bytes read; ``b""`` at end of stream, ``None`` when nothing is there yet."""
        raise NotImplementedError

    def send(self, data: bytes) -> int:
        """Bytes written (0 when the stream is full); raises OSError when it failed."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class PtyLink(Link):
    """The master side of a pty; the emulator keeps the slave open too, so clients may come and go.

    Raises OSError when no pty can be opened.
    """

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


class SocketLink(Link):
    """An accepted TCP connection (Nagle off: replies are small and must not wait)."""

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


class TcpServer:
    """A listening socket serving one client at a time (the others wait in the backlog).

    Raises OSError when it cannot listen on ``host:port`` (0 = any free port).
    """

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
        self.client: SocketLink | None = None

    def fileno(self) -> int:
        return self.listener.fileno()

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        self.listener.close()


class LinkLoop:
    """The serving thread over every link and listening socket.

    Args:
        answer: runs one frame at ``time.monotonic()`` [s]; returns the reply to send, or ``None``.
        emit: sends a reply that is due (through :meth:`write`, or :meth:`drop` to cut the link).
    """

    def __init__(
        self, answer: Callable[[Frame, float], Reply | None], emit: Callable[[Link, Reply], None]
    ) -> None:
        self._answer = answer
        self._emit = emit
        self._lock = threading.Lock()
        self._links: list[Link] = []
        self._servers: list[TcpServer] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def add_pty(self) -> str:
        """Serve a new pseudo-terminal; returns the device path to open (raises OSError)."""
        link = PtyLink()
        with self._lock:
            self._links.append(link)
        self._start()
        return link.path

    def add_tcp(self, host: str, port: int) -> tuple[str, int]:
        """Listen on ``host:port``; returns the address bound (raises OSError)."""
        server = TcpServer(host, port)
        with self._lock:
            self._servers.append(server)
        self._start()
        return server.address

    def close(self) -> None:
        """Stop the thread and close every link and listening socket (idempotent)."""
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

    def write(self, link: Link, data: bytes) -> None:
        link.out += data
        self._flush(link)

    def drop(self, link: Link, why: str) -> None:
        """Close ``link``; its TCP server, if any, accepts the next client."""
        log.info("emulator: %s: %s", link.name, why)
        link.close()
        with self._lock:
            if link in self._links:
                self._links.remove(link)
            for server in self._servers:
                if server.client is link:
                    server.client = None

    def _start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._serve, name="myarm-emulator", daemon=True)
            self._thread.start()

    def _serve(self) -> None:
        try:
            while not self._stop.is_set():
                self._serve_once()
        except Exception:  # the thread must not die silently
            log.exception("emulator: serving thread failed")
            raise

    def _timeout(self, links: list[Link]) -> float:
        """How long select() may wait: until the first pending reply is due, 0 with frames queued."""
        now = time.monotonic()
        timeout = POLL
        for link in links:
            if link.pending is not None:
                timeout = min(timeout, max(0.0, link.pending.due - now))
            elif link.inbox:
                timeout = 0.0
        return timeout

    def _serve_once(self) -> None:
        with self._lock:
            links = [link for link in self._links if not link.closed]
            servers = list(self._servers)
        readers: list[Any] = [link for link in links if link.pending is None]
        readers += [s for s in servers if s.client is None]
        writers = [link for link in links if link.out]
        try:
            readable, writable, _ = select.select(readers, writers, [], self._timeout(links))
        except (OSError, ValueError):  # a descriptor closed under us (close() racing): retry
            if not self._stop.is_set():
                time.sleep(0.001)
            return
        for item in readable:
            if isinstance(item, TcpServer):
                self._accept(item)
            elif isinstance(item, Link):
                self._receive(item)
        for link in links:
            if not link.closed:
                self._pump(link)
        for link in writable:
            if isinstance(link, Link) and not link.closed:
                self._flush(link)

    def _receive(self, link: Link) -> None:
        data = link.recv()
        if data is None:
            return
        if not data:
            self.drop(link, "client closed the connection")
            return
        link.inbox.extend(link.parser.feed(data))

    def _accept(self, server: TcpServer) -> None:
        try:
            sock, addr = server.listener.accept()
        except BlockingIOError:
            return
        link = SocketLink(sock, f"tcp {addr[0]}:{addr[1]}")
        server.client = link
        with self._lock:
            self._links.append(link)
        log.info("emulator: client %s connected", link.name)

    def _pump(self, link: Link) -> None:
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
            link.pending = self._answer(link.inbox.popleft(), now)

    def _flush(self, link: Link) -> None:
        try:
            n = link.send(bytes(link.out))
        except OSError as exc:
            self.drop(link, f"write failed: {exc}")
            return
        del link.out[:n]
