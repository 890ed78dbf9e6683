"""Remote monitor (``myarm-hil monitor``): watch one or every robot on a Zenoh network.

Subscribes to ``myarm/<id>/state``, ``/event`` and ``/alive`` (heartbeat and liveliness) for one
robot or all (``*``), keeps the latest state per robot, and reports a supervisor as lost when
its heartbeat stops for ``lost_after`` seconds or its liveliness token disappears — well under
the 10 s Zenoh lease — and as ``down`` when it said it was stopping (a clean shutdown). A robot
whose heartbeat goes on but whose state has stopped (or says ``stale``: its arm does not answer)
is ``STALE``; a state ``seq`` that goes back is a ``RESTARTED`` supervisor.

Nothing on the network is trusted: every payload is bounded in size and depth and every field
the monitor (or a listener) relies on is checked before it is kept; anything else is counted as
a bad message, reported once per status cycle, and otherwise ignored. Zenoh callbacks only
record; :meth:`Monitor.poll` turns that into lines.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import math
import re
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from myarm_hil.errors import ArmError

log = logging.getLogger(__name__)

RATE_WINDOW = 3.0  # the status line's rate counts the states of the last this many seconds [s]
# A state this much older than the recent state period (and at least STALE_MIN_S) is stale.
STALE_PERIODS = 5.0
STALE_MIN_S = 1.0  # [s]
# serve's messages are a few kB (a fault event with its tick log a few tens): far below these.
MAX_MESSAGE_BYTES = 1 << 20
MAX_DEPTH = 16  # container nesting; the state schema needs 3
# Modes and fault codes are printed on every status line: short plain words only (no escape
# sequences, no unpaired surrogates a terminal's encoder would choke on).
_WORD = re.compile(r"[A-Za-z0-9_.:-]{1,64}")
_MAX_JOINTS = 64


@dataclass
class RobotView:
    """What the monitor knows of one robot."""

    robot_id: str
    state: dict[str, Any] = field(default_factory=dict)
    last_beat: float = -math.inf
    last_state: float = -math.inf
    states_seen: int = 0
    first_state: float = math.nan
    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))
    lost: bool = False
    alive: bool = True
    down: bool = False  # stopped cleanly: silence is expected, not a loss
    token_gone: float = math.nan  # when the liveliness token went (a loss unless "down" follows)
    last_seq: int | None = None
    stale: bool = False  # the heartbeat goes on, the state has stopped
    events_seen: int = 0
    beats_seen: int = 0
    bad: int = 0  # messages rejected, in all
    bad_new: int = 0  # ... since the last status cycle
    bad_reason: str = ""  # why the latest one was

    def state_period(self) -> float | None:
        """The median interval of the recent states [s] (None before two)."""
        n = len(self.arrivals)
        recent = [self.arrivals[i] for i in range(max(0, n - 21), n)]  # deque: cheap at its ends
        if n < 2:
            return None
        return statistics.median(b - a for a, b in itertools.pairwise(recent))

    def rate(self, now: float) -> float:
        """States per second over the last :data:`RATE_WINDOW` (0 once they stop)."""
        while self.arrivals and self.arrivals[0] <= now - RATE_WINDOW:
            self.arrivals.popleft()
        n = len(self.arrivals)
        if self.first_state > now - RATE_WINDOW:
            # Watched for less than the window: the first state opens the span, it is not in it.
            span, n = now - self.first_state, n - 1
        else:
            span = RATE_WINDOW
        return n / span if n > 0 and span > 0 else 0.0


class Monitor:
    """Watches robots on an open session; ``out`` receives every line it reports."""

    def __init__(
        self,
        session: Any,
        robot_id: str | None = None,
        *,
        lost_after: float = 0.3,
        stale_min: float = STALE_MIN_S,
        out: Callable[[str], None] = lambda _line: None,
        clock: Callable[[], float] = time.monotonic,
        listeners: Sequence[Callable[[str, str, dict[str, Any]], None]] = (),
    ) -> None:
        self.session = session
        self.robot_id = robot_id
        self.lost_after = lost_after
        self.stale_min = stale_min
        self.out = out
        self.clock = clock  # arrivals and poll() share it (tests drive it by hand)
        self.robots: dict[str, RobotView] = {}
        # Called from Zenoh's threads with (robot id, "state" | "event", message): the Rerun view.
        # Given here, they see the first message: one appended after this returns can miss those
        # that arrive before (a recording that never saw the state the status line printed).
        self.listeners: list[Callable[[str, str, dict[str, Any]], None]] = list(listeners)
        self._lock = threading.Lock()
        self._lines: list[str] = []
        who = robot_id or "*"
        self._subs = [
            session.declare_subscriber(f"myarm/{who}/state", self._on_state),
            session.declare_subscriber(f"myarm/{who}/event", self._on_event),
            session.declare_subscriber(f"myarm/{who}/alive", self._on_beat),
            session.liveliness().declare_subscriber(f"myarm/{who}/alive", self._on_token, history=True),
            # serve declares this token as it stops cleanly, before its alive token goes: both
            # are declarations, which Zenoh keeps in order (a put may be overtaken by them).
            session.liveliness().declare_subscriber(f"myarm/{who}/event", self._on_down_token),
        ]

    @staticmethod
    def _robot_of(key: object) -> str:
        parts = str(key).split("/")
        return _printable(parts[1] if len(parts) > 2 else str(key))

    def _reject(self, rid: str, reason: str) -> None:
        # With the lock held. Reported at the next status cycle, in one line per robot.
        view = self._view(rid)
        view.bad += 1
        view.bad_new += 1
        view.bad_reason = reason

    def _view(self, rid: str) -> RobotView:
        view = self.robots.get(rid)
        if view is None:
            view = self.robots[rid] = RobotView(rid)
        return view

    def _on_state(self, sample: Any) -> None:
        rid = self._robot_of(sample.key_expr)
        msg, why = _decode(sample)
        if msg is not None:
            why = _state_problem(msg)
        now = self.clock()
        if msg is None or why:
            with self._lock:
                self._reject(rid, f"state: {why}")
            return
        # The listeners first: a state the status line shows has been seen by every listener.
        for listener in self.listeners:
            listener(rid, "state", msg)
        with self._lock:
            view = self._view(rid)
            seq = msg["seq"]
            if view.last_seq is not None and seq < view.last_seq:
                self._lines.append(f"{rid} RESTARTED (seq {seq} after {view.last_seq})")
            if view.stale and not msg.get("stale"):
                view.stale = False
                self._lines.append(f"{rid} state resumed after {now - view.last_state:.1f} s")
            elif not view.stale and msg.get("stale"):
                view.stale = True
                self._lines.append(f"{rid} STALE (the arm does not answer)")
            view.last_seq = seq
            view.state = msg
            view.last_state = now
            view.states_seen += 1
            view.arrivals.append(now)
            if math.isnan(view.first_state):
                view.first_state = now

    def _on_event(self, sample: Any) -> None:
        rid = self._robot_of(sample.key_expr)
        msg, why = _decode(sample)
        if msg is not None:
            why = _event_problem(msg)
        with self._lock:
            if msg is None or why:
                self._reject(rid, f"event: {why}")
                return
            self._view(rid).events_seen += 1
            # The text as it came (the JSON serve wrote), minus anything a terminal would obey.
            self._lines.append(f"{rid} event {_printable(sample.payload.to_bytes().decode('utf-8'))}")
            if msg["kind"] == "service":
                if msg.get("status") == "down":
                    self._mark_down(rid)
                elif msg.get("status") == "up":
                    self._mark_up(rid)
        for listener in self.listeners:
            listener(rid, "event", msg)

    def _mark_down(self, rid: str) -> None:
        view = self._view(rid)
        if not view.down:
            view.down = True
            self._lines.append(f"{rid} down")

    def _mark_up(self, rid: str) -> None:
        view = self._view(rid)
        if view.down:
            view.down = False
            view.lost = False
            self._lines.append(f"{rid} up")

    def _on_down_token(self, sample: Any) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._mark_down(self._robot_of(sample.key_expr))

    def _on_beat(self, sample: Any) -> None:
        rid = self._robot_of(sample.key_expr)
        msg, why = _decode(sample)
        if msg is not None:
            why = _beat_problem(msg)
        now = self.clock()
        with self._lock:
            if msg is None or why:
                self._reject(rid, f"heartbeat: {why}")  # and no sign of life
                return
            view = self._view(rid)
            view.beats_seen += 1
            view.last_beat = now
            if view.lost:
                view.lost = False
                self._lines.append(f"{view.robot_id} back")

    def _on_token(self, sample: Any) -> None:
        import zenoh

        rid = self._robot_of(sample.key_expr)
        with self._lock:
            view = self._view(rid)
            view.alive = sample.kind == zenoh.SampleKind.PUT
            if view.alive:
                view.token_gone = math.nan
                self._mark_up(rid)  # a new session of a robot that went down
            elif not view.lost and not view.down:
                # Not LOST yet: a clean shutdown's "down" is sent before the token goes, but the
                # token's end may overtake it (seen when the session closes at once). poll()
                # decides after lost_after.
                view.token_gone = self.clock()

    def poll(self, *, status: bool = False) -> None:
        """Report what happened since the last call (and, with ``status``, one line per robot)."""
        now = self.clock()
        with self._lock:
            for view in self.robots.values():
                if view.lost or view.down:
                    continue
                if now - view.token_gone >= self.lost_after:  # NaN (token present): False
                    view.lost = True
                    view.token_gone = math.nan
                    self._lines.append(f"{view.robot_id} LOST (liveliness token gone)")
                    continue
                if view.last_beat > -math.inf and now - view.last_beat > self.lost_after:
                    view.lost = True
                    self._lines.append(
                        f"{view.robot_id} LOST (no heartbeat for {now - view.last_beat:.2f} s)"
                    )
                    continue
                age = now - view.last_state
                if view.states_seen and not view.stale and age > self._stale_after(view):
                    view.stale = True
                    self._lines.append(f"{view.robot_id} STALE (no state for {age:.1f} s)")
            if status:
                for view in self.robots.values():
                    if view.bad_new:
                        what = "a bad message" if view.bad_new == 1 else f"{view.bad_new} bad messages"
                        self._lines.append(f"{view.robot_id} {what} ({view.bad_reason}; {view.bad} in all)")
                        view.bad_new = 0
                # Nothing to say of a robot until its first state (no "mode=?" placeholders).
                for view in self.robots.values():
                    if view.states_seen:
                        self._lines.append(self._status_line(view, now))
            lines, self._lines = self._lines, []
        for line in lines:
            self.out(line)

    def _stale_after(self, view: RobotView) -> float:
        """How old a robot's latest state may be before it is stale [s]."""
        period = view.state_period()
        return max(self.stale_min, STALE_PERIODS * period) if period is not None else self.stale_min

    @property
    def seen(self) -> bool:
        """Whether any robot's state has arrived."""
        with self._lock:
            return any(view.states_seen for view in self.robots.values())

    def _status_line(self, view: RobotView, now: float) -> str:
        # Every field used here was checked on arrival (_state_problem).
        st = view.state
        fault = st.get("fault")
        age = now - view.last_state
        if view.down:
            flag = "down "
        elif view.lost:
            flag = "LOST "
        elif view.stale and age > self._stale_after(view):
            flag = f"STALE (no state for {age:.1f} s) "
        elif view.stale:
            flag = "STALE (the arm does not answer) "  # serve says so in the state itself
        else:
            flag = ""
        mode = str(st["mode"]) + (" (paused)" if st.get("paused") else "")
        bad = f" bad={view.bad}" if view.bad else ""
        return (
            f"{view.robot_id} {flag}mode={mode} seq={st['seq']} rate={view.rate(now):.1f}Hz "
            f"margin={_margin_text(st.get('joint_margin'))} fault={fault['code'] if fault else 'none'}{bad}"
        )

    def send(self, robot_id: str, command: str, payload: str = "{}", timeout: float = 5.0) -> dict[str, Any]:
        """Send a command; the reply as a dict (error replies included).

        The payload carries ``timeout_s`` (unless it has its own): a command still queued when
        this client has given up is answered ``expired`` by the service, not run late."""
        try:
            body_in = json.loads(payload)
        except ValueError:
            body_in = None  # sent as it is: the service answers bad_payload
        if isinstance(body_in, dict) and "timeout_s" not in body_in:
            payload = json.dumps({**body_in, "timeout_s": timeout})
        replies = list(self.session.get(f"myarm/{robot_id}/cmd/{command}", payload=payload, timeout=timeout))
        if not replies:
            raise ArmError(f"no reply from myarm/{robot_id} to {command!r} within {timeout} s")
        r = replies[0]
        body = (r.ok if r.ok is not None else r.err).payload.to_string()
        try:
            return dict(json.loads(body))
        except ValueError:
            return {"ok": False, "error": "no_reply", "message": body}

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):  # gone with the session already
                sub.undeclare()


def _margin_text(margin: object) -> str:
    """The tightest joint's distance to its limit, e.g. ``8.9°@J4`` (``?`` when not known)."""
    if not isinstance(margin, list) or not margin or not all(_finite(x) for x in margin):
        return "?"
    i = min(range(len(margin)), key=lambda j: margin[j])
    return f"{math.degrees(margin[i]):.1f}°@J{i + 1}"


def _printable(text: str) -> str:
    """``text`` with every character a terminal would act on (escapes, CR, ...) spelled out."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text)


def _decode(sample: Any) -> tuple[dict[str, Any] | None, str]:
    """The JSON object a sample carries, or None and why not."""
    try:
        data = bytes(sample.payload.to_bytes())
    except Exception:  # zenoh's own error types: a payload it cannot hand over
        return None, "unreadable payload"
    if len(data) > MAX_MESSAGE_BYTES:
        return None, f"{len(data)} bytes (at most {MAX_MESSAGE_BYTES})"
    try:
        msg = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        return None, "not UTF-8"
    except RecursionError:  # json recurses per bracket
        return None, f"nested deeper than {MAX_DEPTH}"
    except ValueError:
        return None, "not JSON"
    if not isinstance(msg, dict):
        return None, "not a JSON object"
    if _too_deep(msg):
        return None, f"nested deeper than {MAX_DEPTH}"
    return msg, ""


def _too_deep(value: object) -> bool:
    # Iteratively: a listener or a str() of the message must not recurse into it either.
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            if depth > MAX_DEPTH:
                return True
            stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict) else item))
    return False


def _finite(x: object) -> bool:
    """A JSON number (not a bool) that is finite as a float (10**400 is not)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _seq_problem(msg: dict[str, Any]) -> str:
    seq = msg.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        return "seq is not a non-negative integer"
    return ""


def _state_problem(msg: dict[str, Any]) -> str:
    """Why a state message cannot be shown ("" when it can): the fields the monitor uses."""
    if why := _seq_problem(msg):
        return why
    if not isinstance(msg.get("mode"), str) or not _WORD.fullmatch(msg["mode"]):
        return "mode is not a short word"
    fault = msg.get("fault")
    if fault is not None:
        if not isinstance(fault, dict):
            return "fault is neither null nor an object"
        if not isinstance(fault.get("code"), str) or not _WORD.fullmatch(fault["code"]):
            return "fault code is not a short word"
        if not isinstance(fault.get("message", ""), str):
            return "fault message is not a string"
    for flag in ("paused", "stale"):
        if not isinstance(msg.get(flag, False), bool):
            return f"{flag} is not true or false"
    margin = msg.get("joint_margin", [])
    if not isinstance(margin, list) or len(margin) > _MAX_JOINTS or not all(_finite(x) for x in margin):
        return "joint_margin is not a list of finite numbers"
    return ""


def _event_problem(msg: dict[str, Any]) -> str:
    if why := _seq_problem(msg):
        return why
    if not isinstance(msg.get("kind"), str) or not _WORD.fullmatch(msg["kind"]):
        return "kind is not a short word"
    return ""


def _beat_problem(msg: dict[str, Any]) -> str:
    if why := _seq_problem(msg):
        return why
    if "t" in msg and not _finite(msg["t"]):
        return "t is not a finite number"
    return ""
