"""Remote monitor (``myarm-hil monitor``): watch one or every robot on a Zenoh network.

Subscribes to ``myarm/<id>/state``, ``/event`` and ``/alive`` (heartbeat and liveliness) for one
robot or all (``*``), keeps the latest state per robot, and reports a supervisor as lost when
its heartbeat stops for ``lost_after`` seconds or its liveliness token disappears — well under
the 10 s Zenoh lease — and as ``down`` when it said it was stopping (a clean shutdown). Zenoh
callbacks only record; :meth:`Monitor.poll` turns that into lines.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from myarm_hil.errors import ArmError

RATE_WINDOW = 3.0  # the status line's rate counts the states of the last this many seconds [s]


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
        out: Callable[[str], None] = lambda _line: None,
    ) -> None:
        self.session = session
        self.robot_id = robot_id
        self.lost_after = lost_after
        self.out = out
        self.robots: dict[str, RobotView] = {}
        # Called from Zenoh's threads with (robot id, "state" | "event", message): the Rerun view.
        self.listeners: list[Callable[[str, str, dict[str, Any]], None]] = []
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
        return parts[1] if len(parts) > 2 else str(key)

    def _view(self, rid: str) -> RobotView:
        view = self.robots.get(rid)
        if view is None:
            view = self.robots[rid] = RobotView(rid)
        return view

    def _on_state(self, sample: Any) -> None:
        try:
            msg = json.loads(sample.payload.to_string())
        except ValueError:
            return
        if not isinstance(msg, dict):
            return
        now = time.monotonic()
        with self._lock:
            view = self._view(self._robot_of(sample.key_expr))
            view.state = msg
            view.last_state = now
            view.states_seen += 1
            view.arrivals.append(now)
            if math.isnan(view.first_state):
                view.first_state = now
            rid = view.robot_id
        for listener in self.listeners:
            listener(rid, "state", msg)

    def _on_event(self, sample: Any) -> None:
        rid = self._robot_of(sample.key_expr)
        text = sample.payload.to_string()
        try:
            msg = json.loads(text)
        except ValueError:
            msg = None
        with self._lock:
            self._lines.append(f"{rid} event {text}")
            if isinstance(msg, dict) and msg.get("kind") == "service":
                if msg.get("status") == "down":
                    self._mark_down(rid)
                elif msg.get("status") == "up":
                    self._mark_up(rid)
        if isinstance(msg, dict):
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
        now = time.monotonic()
        with self._lock:
            view = self._view(self._robot_of(sample.key_expr))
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
                self._mark_up(rid)  # a new session of a robot that went down
            elif not view.lost and not view.down:
                view.lost = True
                self._lines.append(f"{rid} LOST (liveliness token gone)")

    def poll(self, *, status: bool = False) -> None:
        """Report what happened since the last call (and, with ``status``, one line per robot)."""
        now = time.monotonic()
        with self._lock:
            for view in self.robots.values():
                if view.lost or view.down:
                    continue
                if view.last_beat > -math.inf and now - view.last_beat > self.lost_after:
                    view.lost = True
                    self._lines.append(
                        f"{view.robot_id} LOST (no heartbeat for {now - view.last_beat:.2f} s)"
                    )
            if status:
                # Nothing to say of a robot until its first state (no "mode=?" placeholders).
                for view in self.robots.values():
                    if view.states_seen:
                        self._lines.append(self._status_line(view, now))
            lines, self._lines = self._lines, []
        for line in lines:
            self.out(line)

    @property
    def seen(self) -> bool:
        """Whether any robot's state has arrived."""
        with self._lock:
            return any(view.states_seen for view in self.robots.values())

    @staticmethod
    def _status_line(view: RobotView, now: float) -> str:
        st = view.state
        fault = st.get("fault")
        flag = "down " if view.down else "LOST " if view.lost else ""
        mode = str(st.get("mode", "?")) + (" (paused)" if st.get("paused") else "")
        return (
            f"{view.robot_id} {flag}mode={mode} seq={st.get('seq', '-')} rate={view.rate(now):.1f}Hz "
            f"margin={_margin_text(st.get('joint_margin'))} fault={fault['code'] if fault else 'none'}"
        )

    def send(self, robot_id: str, command: str, payload: str = "{}", timeout: float = 5.0) -> dict[str, Any]:
        """Send a command; the reply as a dict (error replies included)."""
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
    if not isinstance(margin, list) or not margin or not all(isinstance(x, (int, float)) for x in margin):
        return "?"
    i = min(range(len(margin)), key=lambda j: margin[j])
    return f"{math.degrees(margin[i]):.1f}°@J{i + 1}"
