"""How commands reach the service loop: Zenoh's thread sorts each query into a lane, the loop
takes them in turn; and what a query's key and payload may be.

``estop`` and ``stop`` go into a lane taken first (at the next tick); the others into a lane
bounded in count and bytes, beyond which a query is answered ``busy`` at once from Zenoh's
thread, so a flood never reaches the loop and memory stays bounded. Payloads are small JSON
objects (64 KiB, 16 deep at most); a key not of the form ``myarm/<id>/cmd/<name>`` names no
command.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

URGENT = ("estop", "stop")  # acted on first, at the next tick, whatever else waits
_QUEUE_MAX = 256  # commands waiting [count]
_QUEUE_BYTES = 1024 * 1024  # their payloads together [bytes]
_URGENT_MAX = 64  # estops and stops waiting (more are the same request again)
# A command older than this when its turn comes is answered `expired`, not run (estop is always
# run): a client has given up by then (a payload's "timeout_s" says when it does).
MAX_AGE = 2.0  # [s]
# A command is a small JSON object: anything bigger or deeper is refused unread (bad_payload).
MAX_PAYLOAD = 64 * 1024  # [bytes]
MAX_DEPTH = 16  # bracket nesting


@dataclass(frozen=True)
class Pending:
    """A query waiting for the loop, with what the service knew when it came."""

    query: Any
    t_rx: float  # time.monotonic() at arrival [s]
    rx: int  # arrival order
    answered_at_rx: int  # the loop's answer count then
    queued_at_rx: int  # the other commands waiting then
    size: int  # payload [bytes]
    urgent: bool


@dataclass(frozen=True)
class Answering:
    """The query the loop is answering, and its place ``n`` in the order of answers."""

    item: Pending
    n: int

    @property
    def stamp(self) -> dict[str, int]:
        """In every reply: the order the query came in and the order it was answered in."""
        return {"rx": self.item.rx, "n": self.n}


class CommandQueue:
    """The two lanes and their counters, shared by Zenoh's thread (:meth:`offer`) and the
    service loop (:meth:`take`); ``wake`` is set when an urgent command arrives."""

    def __init__(self, wake: threading.Event) -> None:
        self._wake = wake
        self._lock = threading.Lock()
        self._urgent: deque[Pending] = deque()
        self._normal: deque[Pending] = deque()
        self._normal_bytes = 0
        self._received = 0  # queries that reached the callback (each reply's "rx")
        self._answered = 0  # queries the loop took (each reply's "n")
        self._refused_busy = 0  # refused since last said in the log

    def offer(self, query: Any) -> None:
        """Zenoh's thread: sort the query into its lane, or refuse it at once when the lane is
        full (the loop never sees a flood; memory stays bounded)."""
        try:
            name = command_name(str(query.key_expr))
            size = len(query.payload) if query.payload is not None else 0
            with self._lock:
                self._received += 1
                urgent = name in URGENT
                item = Pending(
                    query, time.monotonic(), self._received, self._answered, len(self._normal), size, urgent
                )
                if urgent and len(self._urgent) < _URGENT_MAX:
                    self._urgent.append(item)
                    self._wake.set()
                    return
                full = len(self._normal) >= _QUEUE_MAX or self._normal_bytes + size > _QUEUE_BYTES
                if not full:
                    self._normal.append(item)
                    self._normal_bytes += size
                    return
                self._refused_busy += 1
                first = self._refused_busy == 1
                waiting = len(self._normal)
            if first:  # one line per overflow, not one per refused query
                log.warning("queue full (%d commands waiting): refusing with busy", waiting)
            body = {"ok": False, "error": "busy", "message": f"{waiting} commands are waiting: try later"}
            query.reply_err(json.dumps({**body, "rx": item.rx}))
            query.drop()  # the client's get ends now
        except Exception:  # never into Zenoh's thread
            log.exception("query callback")

    def take(self) -> Answering | None:
        """The next query to answer, urgent ones first, numbered in the order of answers; None
        when none waits."""
        with self._lock:
            if self._urgent:
                item = self._urgent.popleft()
            elif self._normal:
                item = self._normal.popleft()
                self._normal_bytes -= item.size
            else:
                if self._refused_busy:
                    log.info("queue drained (%d commands were refused busy)", self._refused_busy)
                    self._refused_busy = 0
                return None
            self._answered += 1
            return Answering(item, self._answered)

    def waiting(self) -> int:
        """Commands in the normal lane now."""
        with self._lock:
            return len(self._normal)


def client_timeout(args: dict[str, object]) -> float:
    """How long the client waits for its answer [s]: the payload's ``timeout_s``, else MAX_AGE;
    ValueError when it is not a positive number."""
    value = args.get("timeout_s", MAX_AGE)
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
        raise ValueError(f'"timeout_s" must be a positive number of seconds, got {json.dumps(value)}')
    return float(value)


def command_name(key: str) -> str | None:
    """The command a query's key names, ``myarm/<id>/cmd/<name>`` with a plain name; None for
    any other form (``cmd/x/status``, ``cmd/**``, ``myarm/**``), which no command answers."""
    parts = key.split("/")
    if len(parts) != 4 or parts[2] != "cmd" or any(c in parts[3] for c in "*$"):
        return None
    return parts[3]


def parse_payload(payload: Any) -> tuple[dict[str, object], str]:
    """A query's payload as a JSON object (empty: ``{}``) and its text; ValueError when it is too
    big, too deep or not an object (UnicodeDecodeError, RecursionError for what json refuses)."""
    data = payload.to_bytes() if payload is not None else b""
    if len(data) > MAX_PAYLOAD:
        raise ValueError(f"the payload has {len(data)} bytes (at most {MAX_PAYLOAD})")
    text = data.decode("utf-8").strip()
    if text in ("", "{}"):
        return {}, ""
    args = json.loads(text)  # too deep for json's recursion: RecursionError, a bad payload too
    if not isinstance(args, dict):
        raise ValueError("the payload must be a JSON object")
    if _depth(args) > MAX_DEPTH:  # deep values would recurse again later (logs, replies)
        raise ValueError(f"the payload nests deeper than {MAX_DEPTH}")
    return args, text


def _depth(value: object) -> int:
    """How deep containers nest in a parsed JSON value (iteratively: no recursion to exhaust)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            if depth <= MAX_DEPTH:
                stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict) else item))
    return deepest
