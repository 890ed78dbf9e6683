"""The supervisor as a service (``myarm-hil serve``): holds the arm, publishes, obeys commands.

Commands are Zenoh queries on ``myarm/<id>/cmd/<name>`` with an optional JSON object payload;
each gets one reply, ``{"ok": true, ...}`` or an error reply ``{"ok": false, "error": <code>,
"message": ...}``, with ``rx`` and ``n`` (the order it came in and was answered in). The Zenoh
callback only sorts the query: ``estop`` and ``stop`` into a lane answered first (at the next
tick), the others into a lane bounded in count and bytes (beyond it: ``busy`` at once); the
service loop answers between ticks, so a command burst never blocks the control loop. A command
that waited longer than its client's ``timeout_s`` (payload; default 2 s) is answered
``expired`` and not run; estop always runs and says how long it waited. Payloads are bounded
(64 KiB, 16 deep); a key not of the form ``myarm/<id>/cmd/<name>`` is an ``unknown_command``.

- ``start``: plan from the measured position and run the task; ``home``: plan and run one
  joint-space motion to the model's home configuration (outside the task);
- ``pause`` / ``resume``: decelerate along the path and hold there / carry on from there;
- ``stop``: a controlled stop (decelerate along the path, then hold); ``estop``: hold now and
  latch a fault; ``reset``: clear a fault and hold the measured position (after a link,
  power, overrun or tracking fault it reconnects the backend first);
- ``gripper`` {"action": "open" | "close"}: only while no motion runs;
- ``status``: mode, pause, fault, the last result.

Error codes: ``bad_payload``, ``unknown_command``, ``busy`` (a motion is running or being
planned, or the queue is full), ``faulted`` (reset first), ``not_running``, ``already_paused``,
``not_paused``, ``expired``, ``backend`` (the arm failed: a latched fault), ``internal``.

A lost arm is a latched ``backend`` fault, never an exit: state goes on as the last reading
marked ``stale``. A small journal (``$XDG_STATE_HOME/myarm-hil/<id>.json``) records the motion
running and the last result, so a restart reports an interrupted task.

Each event is also one line on this module's logger (start-up, every command and its answer,
every mode change, every fault with its code, shutdown): under systemd, the journal tells the
story.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from myarm_hil.app.telemetry import Telemetry, state_dict, tick_summary
from myarm_hil.backend import Backend, Clock, JointState, SimClock
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import ArmError
from myarm_hil.kinematics.arm import ArmModel, fk, joint_margin
from myarm_hil.supervisor.fsm import Transition
from myarm_hil.supervisor.loop import GRIPPER_CLOSED, GRIPPER_OPEN, Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_move_plan, make_plan
from myarm_hil.supervisor.records import TickRecord

log = logging.getLogger(__name__)

COMMANDS = ("start", "pause", "resume", "stop", "estop", "reset", "home", "gripper", "status")
GRIPPER_ACTIONS = {"open": GRIPPER_OPEN, "close": GRIPPER_CLOSED}
_IDLE_PERIOD = 0.1  # state rate while no task runs [s]
_QUERIES_PER_TICK = 20
# The queue of commands, bounded: beyond it a command gets `busy` at once from Zenoh's thread.
_URGENT = ("estop", "stop")  # acted on first, at the next tick, whatever else waits
_QUEUE_MAX = 256  # commands waiting [count]
_QUEUE_BYTES = 1024 * 1024  # their payloads together [bytes]
_URGENT_MAX = 64  # estops and stops waiting (more are the same request again)
# A command older than this when its turn comes is answered `expired`, not run (estop is always
# run): a client has given up by then (a payload's "timeout_s" says when it does).
MAX_AGE = 2.0  # [s]
# Faults after which reset reconnects the backend before holding.
_RECONNECT_ON = ("backend", "overrun", "tracking")
_AT_HOME = 2e-3  # no joint farther than this from home: already there [rad]
_LOGGED_PAYLOAD = 200  # a command's payload in the log is cut to this many characters
# A command is a small JSON object: anything bigger or deeper is refused unread (bad_payload).
MAX_PAYLOAD = 64 * 1024  # [bytes]
MAX_DEPTH = 16  # bracket nesting


class Service:
    """One robot's service loop. ``run()`` returns when ``shutdown()`` is called."""

    def __init__(
        self,
        backend: Backend,
        model: ArmModel,
        scene: SceneConfig,
        cfg: SupervisorConfig,
        session: Any,
        robot_id: str,
        *,
        clock: Clock,
        describe: str = "",
        journal: Path | None = None,
    ) -> None:
        self.backend = backend
        self.model = model
        self.scene = scene
        self.cfg = cfg
        self.clock = clock
        self.telemetry = Telemetry(session, robot_id)
        self.describe = describe  # where it runs, for the start-up line (backend, endpoints)
        self._mode = "idle"
        self._stop_reason = ""
        self.fault: dict[str, str] | None = None
        self.last_result: dict[str, object] | None = None
        # What ran and how it ended, kept across restarts (a task cut short says so).
        self.journal = journal if journal is not None else default_journal(robot_id)
        self._read_journal()
        self._lock = threading.Lock()  # the lanes and counters, shared with Zenoh's thread
        self._urgent: deque[_Pending] = deque()
        self._normal: deque[_Pending] = deque()
        self._normal_bytes = 0
        self._received = 0  # queries that reached the callback (each reply's "rx")
        self._answered = 0  # queries the loop answered (each reply's "n")
        self._refused_busy = 0  # refused since last said in the log
        self._wake = threading.Event()  # an urgent command wakes the idle loop
        self._shutdown = threading.Event()
        self._supervisor: Supervisor | None = None
        self._last_state: JointState | None = None  # the last reading, for state while the arm is away
        # Told of every plan about to run (serve's Rerun view draws its waypoints and path).
        self.plan_listeners: list[Callable[[Plan], None]] = []
        self._queryable = session.declare_queryable(f"{self.telemetry.prefix}/cmd/**", self._on_query)

    @property
    def mode(self) -> str:
        return self._mode

    @mode.setter
    def mode(self, mode: str) -> None:
        self._set_mode(mode)

    def _set_mode(self, mode: str, detail: str = "") -> None:
        if mode != self._mode:
            log.info("mode %s -> %s%s", self._mode, mode, f" ({detail})" if detail else "")
            self._mode = mode

    # -- lifecycle
    def shutdown(self, reason: str = "") -> None:
        """Ask the loop to hold the arm and return (thread- and signal-safe); ``reason`` (e.g.
        ``SIGTERM``) goes into the last log line."""
        self._stop_reason = reason
        self._shutdown.set()
        self._wake.set()
        sup = self._supervisor
        if sup is not None:
            sup.request_stop()

    def close(self) -> None:
        self._queryable.undeclare()
        self.telemetry.close()

    def run(self) -> None:
        if not self._hold():
            self._latch("backend", "the arm does not answer a hold at start-up")
        where = f" ({self.describe})" if self.describe else ""
        last = self.last_result
        said = f", last result {last['result']}" if last else ""
        log.info("up: %s%s, mode %s%s", self.telemetry.prefix, where, self.mode, said)
        self.telemetry.event("service", status="up", mode=self.mode, last_result=last)
        while not self._shutdown.is_set():
            self._answer_queries()
            if self._job is not None and self._planner is None:
                self._start_planning(self._job)
            planner = self._planner
            if planner is not None and not planner.is_alive():
                self._planner = None
                self._job = None
                if self._plan_error:
                    self._latch("plan", self._plan_error)
                elif self._planned is not None and self.fault is None and not self._cancel:
                    self._run_task(self._planned)
                else:
                    self.mode = "fault" if self.fault else "idle"
                continue
            self._publish_idle()
            self._wake.wait(_IDLE_PERIOD)
            self._wake.clear()
            if isinstance(self.clock, SimClock):
                # Simulated time passes while idle too (the gripper moves, readings stay fresh).
                self.clock.sleep_until(self.clock.now() + _IDLE_PERIOD)
        held = "arm held" if self._hold() else "the hold failed"
        log.info("down: %s, mode %s, %s", self._stop_reason or "shutdown", self.mode, held)
        self.telemetry.announce_down(mode=self.mode)

    _job: str | None = None  # "task" or "home": asked for, being planned
    _stamp: dict[str, int] = {}  # noqa: RUF012  (replaced per answer, never mutated)
    _item: _Pending
    _cancel = False
    _planner: threading.Thread | None = None
    _planned: Plan | None = None
    _plan_error = ""

    # -- commands
    def _on_query(self, query: Any) -> None:
        """Zenoh's thread: sort the query into its lane, or refuse it at once when the lane is
        full (the loop never sees a flood; memory stays bounded)."""
        try:
            key = str(query.key_expr)
            name = _command_name(key)
            size = len(query.payload) if query.payload is not None else 0
            with self._lock:
                self._received += 1
                urgent = name in _URGENT
                item = _Pending(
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

    def _next_query(self) -> _Pending | None:
        with self._lock:
            if self._urgent:
                return self._urgent.popleft()
            if self._normal:
                item = self._normal.popleft()
                self._normal_bytes -= item.size
                return item
            if self._refused_busy:
                log.info("queue drained (%d commands were refused busy)", self._refused_busy)
                self._refused_busy = 0
            return None

    def _answer_queries(self, limit: int | None = None) -> None:
        """Answer waiting commands, urgent ones first (checked before each of the others); at
        most ``limit`` of the others."""
        answered = 0
        while limit is None or answered < limit:
            item = self._next_query()
            if item is None:
                return
            self._answer(item)
            answered += 0 if item.urgent else 1

    def _answer(self, item: _Pending) -> None:
        """Answer one query; whatever it carries, the service goes on (the last guard below)."""
        query = item.query
        with self._lock:
            self._answered += 1
            # In every reply: the order the query came in and the order it was answered in.
            self._stamp = {"rx": item.rx, "n": self._answered}
        self._item = item
        key = str(query.key_expr)
        name = _command_name(key)
        try:
            self._obey(query, key, name)
        except Exception as exc:  # a bug must cost one reply, never the service and its arm
            log.exception("command %s: internal error", name or key)
            with contextlib.suppress(Exception):
                self._error(query, name or key, name or key, "internal", f"{type(exc).__name__}: {exc}")
        finally:
            # Zenoh ends the query (its client stops waiting) when the query object goes: now,
            # not when the next one replaces it here.
            del self._item
            with contextlib.suppress(Exception):
                query.drop()

    def _obey(self, query: Any, key: str, name: str | None) -> None:
        shown = name if name is not None else key
        said = shown  # the command as the log shows it: its name, and its payload when it has one
        try:
            args, text = _parse_payload(query.payload)
            if text:
                said = f"{shown} {' '.join(text.split())[:_LOGGED_PAYLOAD]}"
            timeout = _client_timeout(args)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            self._error(query, said, shown, "bad_payload", f"{shown}: {exc}")
            return
        waited = time.monotonic() - self._item.t_rx
        if name != "estop" and waited > timeout:  # its client has given up: not run late
            self._error(
                query, said, shown, "expired", f"{shown}: waited {waited:.3f} s (limit {timeout:g} s)"
            )
            return
        if name not in COMMANDS:
            what = f"{name!r} is not a command" if name else f"{key!r} is not myarm/<id>/cmd/<name>"
            self._error(query, said, shown, "unknown_command", f"{what}; known: {', '.join(COMMANDS)}")
            return
        try:
            reply = getattr(self, f"_cmd_{name}")(args)
        except _Refused as exc:
            self._error(query, said, name, exc.code, str(exc))
            return
        except ArmError as exc:  # the backend failed while obeying: a fault, and said so
            self._error(query, said, name, "backend", f"{name}: {exc}")
            self._latch("backend", str(exc))
            return
        # On our own concrete key (the query may have a wildcard robot id: each robot answers as
        # itself); it intersects the query, as Zenoh requires, since the query has this form.
        body = {"ok": True, "command": name, **reply, **self._stamp}
        query.reply(f"{self.telemetry.prefix}/cmd/{name}", json.dumps(body))
        log.info("command %s: ok%s", said, f", mode {reply['mode']}" if "mode" in reply else "")
        self.telemetry.event("command", command=name, ok=True)

    def _error(self, query: Any, said: str, name: str, code: str, message: str) -> None:
        # An error reply has no key: it suits any query, wildcards included.
        query.reply_err(json.dumps({"ok": False, "error": code, "message": message, **self._stamp}))
        log.info("command %s: %s (%s): %s", said, "failed" if code == "backend" else "refused", code, message)
        self.telemetry.event("command", command=name, ok=False, error=code)

    @property
    def paused(self) -> bool:
        sup = self._supervisor
        return sup is not None and sup.paused

    def _cmd_status(self, args: dict[str, object]) -> dict[str, object]:
        return {
            "mode": self.mode,
            "paused": self.paused,
            "fault": self.fault,
            "last_result": self.last_result,
        }

    def _idle_or_refuse(self, what: str) -> None:
        """Refuse a command that needs the arm to itself (no fault, nothing running)."""
        if self.fault is not None:
            raise _Refused("faulted", f"a fault is latched ({self.fault['code']}): send reset first")
        if self._supervisor is not None or self._job is not None:
            raise _Refused("busy", f"{what}: a motion is running or being planned (mode {self.mode})")

    def _running(self, what: str) -> Supervisor:
        sup = self._supervisor
        if sup is None:
            raise _Refused("not_running", f"{what}: no motion is running (mode {self.mode})")
        return sup

    def _cmd_start(self, args: dict[str, object]) -> dict[str, object]:
        self._idle_or_refuse("start")
        self._job, self._cancel = "task", False
        return {"mode": "planning"}

    def _cmd_home(self, args: dict[str, object]) -> dict[str, object]:
        self._idle_or_refuse("home")
        off = float(np.max(np.abs(self.backend.read().q - self.model.home_q)))
        if off < _AT_HOME:
            return {"mode": self.mode, "at_home": True}
        self._job, self._cancel = "home", False
        return {"mode": "planning", "at_home": False}

    def _cmd_pause(self, args: dict[str, object]) -> dict[str, object]:
        sup = self._running("pause")
        if sup.paused:
            raise _Refused("already_paused", f"already paused (mode {self.mode}): send resume")
        sup.pause()
        self.telemetry.event("paused", mode=self.mode)
        return {"mode": self.mode, "paused": True}

    def _cmd_resume(self, args: dict[str, object]) -> dict[str, object]:
        sup = self._running("resume")
        if not sup.paused:
            raise _Refused("not_paused", f"not paused (mode {self.mode})")
        sup.resume()
        self.telemetry.event("resumed", mode=self.mode)
        return {"mode": self.mode, "paused": False}

    def _cmd_gripper(self, args: dict[str, object]) -> dict[str, object]:
        action = args.get("action")
        if not isinstance(action, str) or action not in GRIPPER_ACTIONS:
            raise _Refused(
                "bad_payload", f'gripper: "action" must be "open" or "close", got {json.dumps(action)}'
            )
        self._idle_or_refuse("gripper")
        self.backend.set_gripper(GRIPPER_ACTIONS[action])
        return {"mode": self.mode, "action": action, "target": GRIPPER_ACTIONS[action]}

    def _cmd_stop(self, args: dict[str, object]) -> dict[str, object]:
        sup = self._supervisor
        if sup is None:
            self._cancel = self._job is not None  # a plan being made is thrown away
            self.backend.hold()
            return {"mode": self.mode}
        sup.request_stop()
        return {"mode": "stopping"}

    def _cmd_estop(self, args: dict[str, object]) -> dict[str, object]:
        # Latched whether or not the arm answers: a dead link must not turn estop into an error.
        held = self._hold()
        message = "emergency stop requested" + ("" if held else " (the hold failed: the arm does not answer)")
        self.fault = {"code": "estop", "message": message}
        log.warning("fault estop: %s", self.fault["message"])
        self.telemetry.fault = self.fault
        self._cancel = self._job is not None
        sup = self._supervisor
        if sup is not None:
            sup.request_stop(immediate=True)
        self.telemetry.event("fault", code="estop", message=self.fault["message"])
        item = self._item
        with self._lock:
            queued = len(self._normal)
        # When it was acted on, by the service's own clock and counters.
        return {
            "mode": "fault",
            "held": held,
            "t": self.clock.now(),
            "waited_s": time.monotonic() - item.t_rx,
            "queued_at_rx": item.queued_at_rx,
            "queued": queued,
            "n_at_rx": item.answered_at_rx,
            "answered_since_rx": self._stamp["n"] - 1 - item.answered_at_rx,
        }

    def _cmd_reset(self, args: dict[str, object]) -> dict[str, object]:
        if self._supervisor is not None:
            raise _Refused("busy", "a motion is running: stop it first")
        if self.fault is not None and self.fault["code"] in _RECONNECT_ON:
            # The link or the power went: connect again (the start-up probe powers the arm on).
            reconnect = getattr(self.backend, "reconnect", None)
            if reconnect is not None:
                reconnect()
            else:
                self.backend.close()
                self.backend.connect()
        # Re-enabled from where the arm is: hold the measured position.
        self.backend.hold()
        q = self.backend.read().q
        self.fault = None
        self.telemetry.fault = None
        self.mode = "idle"
        return {"mode": self.mode, "q": [float(x) for x in q]}

    # -- motions
    def _start_planning(self, job: str) -> None:
        # Planning takes seconds: a thread makes the plan while this loop keeps answering
        # commands and publishing (mode "planning").
        try:
            q_start = self.backend.read().q
        except ArmError as exc:
            self._job = None
            self._latch("backend", str(exc))
            return
        self.mode = "planning"
        self._planned = None

        def work() -> None:
            try:
                if job == "home":
                    self._planned = make_move_plan(
                        self.model, self.scene, self.cfg, q_start, self.model.home_q, name="home"
                    )
                else:
                    self._planned = make_plan(self.model, self.scene, self.cfg, q_start)
            except ArmError as exc:
                self._plan_error = str(exc)

        self._plan_error = ""
        self._planner = threading.Thread(target=work, name="planner", daemon=True)
        self._planner.start()

    def _run_task(self, plan: Plan) -> None:
        def between_ticks(rec: TickRecord) -> None:
            # No mode from rec: it is the state the tick began in, and on_transition has already
            # moved the mode on (setting it back here made each transition A -> B -> A -> B).
            # A burst of commands waits its turn: at most this many per tick keeps the rate.
            self._answer_queries(_QUERIES_PER_TICK)

        def on_transition(tr: Transition) -> None:
            self._set_mode(tr.target.value, tr.detail)
            self.telemetry.on_transition(tr)

        sup = Supervisor(
            self.backend,
            self.model,
            self.scene,
            self.cfg,
            plan,
            clock=self.clock,
            sinks=[self.telemetry.sink, between_ticks],
            on_transition=on_transition,
        )
        for listener in self.plan_listeners:
            listener(plan)
        self._supervisor = sup
        motion = "home" if plan.poses is None else "task"
        self._write_journal({"motion": motion, "started": time.time()})
        try:
            result = sup.run()
        finally:
            self._supervisor = None
        self.last_result = {
            "motion": motion,
            **{k: v for k, v in result.summary().items() if k in ("result", "fault", "ticks")},
            "ended": time.time(),
        }
        self._write_journal(None)
        if result.fault is not None and self.fault is None:
            self._latch(
                result.fault.code, result.fault.message, ticks=[tick_summary(r) for r in result.fault.log]
            )
        elif self.fault is None:
            self.mode = result.result
        else:
            self.mode = "fault"

    def _read_journal(self) -> None:
        try:
            entry = json.loads(self.journal.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return
        except (OSError, ValueError) as exc:  # a broken journal costs the history, not the service
            log.warning("journal %s unreadable: %s", self.journal, exc)
            return
        if not isinstance(entry, dict):
            return
        last, running = entry.get("last_result"), entry.get("running")
        self.last_result = last if isinstance(last, dict) else None
        if isinstance(running, dict):  # started and never ended: the service went down under it
            self.last_result = {**running, "result": "interrupted"}
            log.warning(
                "journal: the %s started at %s was interrupted", running.get("motion"), running.get("started")
            )
            self._write_journal(None)

    def _write_journal(self, running: dict[str, object] | None) -> None:
        """Atomically (a reader or a crash sees the old entry or the new, never half)."""
        entry = {"robot_id": self.telemetry.robot_id, "running": running, "last_result": self.last_result}
        tmp = self.journal.with_name(self.journal.name + ".tmp")
        try:
            self.journal.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(entry), encoding="utf-8")
            os.replace(tmp, self.journal)
        except OSError as exc:  # a read-only disk must not stop the arm's service
            log.warning("journal %s not written: %s", self.journal, exc)

    def _hold(self) -> bool:
        """Hold the arm; False (and logged) when the backend fails: a dead link is a fault to
        report, never a reason for the service to exit."""
        try:
            self.backend.hold()
        except ArmError as exc:
            log.error("hold failed: %s", exc)
            return False
        return True

    def _latch(self, code: str, message: str, ticks: list[dict[str, object]] | None = None) -> None:
        self._hold()
        self.fault = {"code": code, "message": message}
        log.warning("fault %s: %s", code, message)
        self.telemetry.fault = self.fault
        self.mode = "fault"
        # Like libfranka's ControlException: the last ticks before the fault go with it.
        self.telemetry.event("fault", code=code, message=message, log=ticks or [])

    def _publish_idle(self) -> None:
        try:
            st = self.backend.read()
            stale = False
            self._last_state = st
        except ArmError as exc:
            if self.fault is None:  # latched once; a dead link is not a new fault every 0.1 s
                self._latch("backend", str(exc))
            if self._last_state is None:
                return
            # The last reading, said to be old: a monitor sees the fault and no false liveness.
            st, stale = self._last_state, True
        self.telemetry.state_seq += 1
        msg = state_dict(
            self.telemetry.state_seq,
            self.clock.now(),
            self.mode,
            st,
            st.q,
            fk(self.model, st.q),
            status="held",
            reasons=[],
            cond=math.nan,
            fault=self.fault,
            margin=joint_margin(self.model, st.q),
            stale=stale,
        )
        self.telemetry.publish_state(msg)


def default_journal(robot_id: str) -> Path:
    """``$XDG_STATE_HOME/myarm-hil/<robot_id>.json`` (``~/.local/state`` without it)."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "myarm-hil" / f"{robot_id}.json"


@dataclass(frozen=True)
class _Pending:
    """A query waiting for the loop, with what the service knew when it came."""

    query: Any
    t_rx: float  # time.monotonic() at arrival [s]
    rx: int  # arrival order
    answered_at_rx: int  # the loop's answer count then
    queued_at_rx: int  # the other commands waiting then
    size: int  # payload [bytes]
    urgent: bool


def _client_timeout(args: dict[str, object]) -> float:
    """How long the client waits for its answer [s]: the payload's ``timeout_s``, else MAX_AGE."""
    value = args.get("timeout_s", MAX_AGE)
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
        raise ValueError(f'"timeout_s" must be a positive number of seconds, got {json.dumps(value)}')
    return float(value)


def _command_name(key: str) -> str | None:
    """The command a query's key names, ``myarm/<id>/cmd/<name>`` with a plain name; None for
    any other form (``cmd/x/status``, ``cmd/**``, ``myarm/**``), which no command answers."""
    parts = key.split("/")
    if len(parts) != 4 or parts[2] != "cmd" or any(c in parts[3] for c in "*$"):
        return None
    return parts[3]


def _parse_payload(payload: Any) -> tuple[dict[str, object], str]:
    """A query's payload as a JSON object (empty: ``{}``) and its text; ValueError when it is too
    big, too deep or not an object."""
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


class _Refused(ArmError):
    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)
