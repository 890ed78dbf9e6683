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
  joint-space motion to the model's home configuration (outside the task); ``move``: plan and
  run one motion to a joint target or a tool pose (``{"q": [...]}``, ``{"q_deg": [...]}`` or
  ``{"pose": {"position": [...], "rpy_deg": [...]}, "path": "joint" | "line"}``, the forms of
  :mod:`myarm_hil.supervisor.targets`, planned and refused as the Python API's ``Arm.move``);
- ``pause`` / ``resume``: decelerate along the path and hold there / carry on from there;
- ``stop``: a controlled stop (decelerate along the path, then hold); ``estop``: hold now and
  latch a fault; ``reset``: clear a fault and hold the measured position (after a link,
  power, overrun or tracking fault it reconnects the backend first);
- ``gripper`` {"action": "open" | "close"}: only while no motion runs;
- ``status``: mode, pause, fault, the last result.

The service's own modes (idle, planning, running, done, stopped, fault) and the events between
them are a table in :mod:`myarm_hil.app.service_mode`; while a motion runs, the published
``mode`` is the task FSM's state.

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
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from myarm_hil.app.journal import Journal, default_journal
from myarm_hil.app.planning import PlanJob
from myarm_hil.app.queries import Answering, CommandQueue, client_timeout, command_name, parse_payload
from myarm_hil.app.service_mode import READY, ServiceEvent, ServiceMode, ServiceState
from myarm_hil.app.telemetry import Telemetry, state_dict, tick_summary
from myarm_hil.backend import Backend, Clock, JointState, SimClock
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import ArmError, InvalidTransition, SafetyViolation, TargetError
from myarm_hil.kinematics.arm import ArmModel, fk, joint_margin
from myarm_hil.supervisor.dry_run import model_backend
from myarm_hil.supervisor.fsm import Transition
from myarm_hil.supervisor.jog import JogCommand, Jogger, JogTick, parse_jog
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.records import Fault, TickRecord
from myarm_hil.supervisor.targets import JointTarget, parse_target, plan_motion
from myarm_hil.task import GRIPPER_CLOSED, GRIPPER_OPEN

log = logging.getLogger(__name__)

COMMANDS = ("start", "pause", "resume", "stop", "estop", "reset", "home", "move", "gripper", "status")
GRIPPER_ACTIONS = {"open": GRIPPER_OPEN, "close": GRIPPER_CLOSED}
_IDLE_PERIOD = 0.1  # state rate while no task runs [s]
_QUERIES_PER_TICK = 20
# Faults after which reset reconnects the backend before holding.
_RECONNECT_ON = ("backend", "overrun", "tracking")
_AT_HOME = 2e-3  # no joint farther than this from home: already there [rad]
_LOGGED_PAYLOAD = 200  # a command's payload in the log is cut to this many characters
_MAX_JOG_BYTES = 4096  # a jog message is a few numbers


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
        self.state = ServiceState()
        self._stop_reason = ""
        # What ran and how it ended, kept across restarts (a task cut short says so).
        self.journal = Journal(journal if journal is not None else default_journal(robot_id), robot_id)
        self.last_result: dict[str, object] | None = self.journal.recover()
        self._wake = threading.Event()  # an urgent command wakes the idle loop
        self.queue = CommandQueue(self._wake)
        # A plain flag, not an Event: the signal handler sets it on the loop's own thread, maybe
        # while the loop holds an Event's lock, and would then wait for itself for ever.
        self._shutting_down = False
        self._planning: PlanJob | None = None  # asked for, then being made, until taken up
        self._supervisor: Supervisor | None = None
        self._last_state: JointState | None = None  # the last reading, for state while the arm is away
        # Told of every plan about to run (serve's Rerun view draws its waypoints and path).
        self.plan_listeners: list[Callable[[Plan], None]] = []
        self._queryable = session.declare_queryable(f"{self.telemetry.prefix}/cmd/**", self.queue.offer)
        # Jogging: a stream of puts, the newest kept (a Zenoh thread writes, this loop reads).
        self._jog_lock = threading.Lock()
        self._jog_latest: JogCommand | None = None
        self._jog_bad = ""  # why the last bad jog message was refused, until said
        self._jog_refused_t = -math.inf  # when a refused jog was last said (once a second)
        self._jogger: Jogger | None = None
        # After a stop ended a jog, the stream that is still coming is not obeyed: jogging starts
        # again only once it has paused for a jog timeout (the keys let go).
        self._jog_stopped_t: float | None = None
        self._jog_sub = session.declare_subscriber(f"{self.telemetry.prefix}/jog", self._on_jog)

    @property
    def mode(self) -> str:
        """The ``mode`` the service publishes (:attr:`ServiceState.published`)."""
        return self.state.published

    @property
    def fault(self) -> Fault | None:
        return self.state.fault

    def _fire(
        self, event: ServiceEvent, detail: str = "", *, fault: Fault | None = None, task: str = ""
    ) -> None:
        before = self.mode
        self.state.fire(event, fault=fault, task=task)
        self._said_mode(before, detail)

    def _said_mode(self, before: str, detail: str = "") -> None:
        if self.mode != before:
            log.info("mode %s -> %s%s", before, self.mode, f" ({detail})" if detail else "")

    # -- lifecycle
    def shutdown(self, reason: str = "", *, in_signal_handler: bool = False) -> None:
        """Ask the loop to hold the arm and return; ``reason`` (e.g. ``SIGTERM``) goes into the
        last log line.

        From another thread the idle loop wakes at once. From a signal handler pass
        ``in_signal_handler``: the handler runs on the loop's thread, perhaps inside the wake
        event's lock, so it only sets plain flags and takes no lock; the loop sees them within one
        idle period, and a running task at its next tick."""
        self._stop_reason = reason
        self._shutting_down = True
        sup = self._supervisor
        if sup is not None:
            sup.request_stop()  # plain flags too
        jog = self._jogger
        if jog is not None:
            jog.stop()
        if not in_signal_handler:
            self._wake.set()

    def close(self) -> None:
        self._queryable.undeclare()
        self._jog_sub.undeclare()
        self.telemetry.close()

    def run(self) -> None:
        if not self._hold():
            self._latch(Fault("backend", "the arm does not answer a hold at start-up"))
        where = f" ({self.describe})" if self.describe else ""
        last = self.last_result
        said = f", last result {last['result']}" if last else ""
        log.info("up: %s%s, mode %s%s", self.telemetry.prefix, where, self.mode, said)
        self.telemetry.event("service", status="up", mode=self.mode, last_result=last)
        while not self._shutting_down:
            self._answer_queries()
            if self._take_up_plan() or self._take_up_jog():
                continue
            self._publish_idle()
            waited = time.monotonic()
            self._wake.wait(_IDLE_PERIOD)
            self._wake.clear()
            if isinstance(self.clock, SimClock):
                # Simulated time passes while idle too (the gripper moves, readings stay fresh),
                # as much as the wall clock did: a jog that woke the loop is not already old.
                waited = min(time.monotonic() - waited, _IDLE_PERIOD)
                self.clock.sleep_until(self.clock.now() + waited)
        held = "arm held" if self._hold() else "the hold failed"
        log.info("down: %s, mode %s, %s", self._stop_reason or "shutdown", self.mode, held)
        self.telemetry.announce_down(mode=self.mode)

    # -- commands
    def _answer_queries(self, limit: int | None = None) -> None:
        """Answer waiting commands, urgent ones first (checked before each of the others); at
        most ``limit`` of the others."""
        answered = 0
        while limit is None or answered < limit:
            ans = self.queue.take()
            if ans is None:
                return
            self._answer(ans)
            answered += 0 if ans.item.urgent else 1

    def _answer(self, ans: Answering) -> None:
        """Answer one query; whatever it carries, the service goes on (the last guard below)."""
        query = ans.item.query
        key = str(query.key_expr)
        name = command_name(key)
        try:
            self._obey(ans, key, name)
        except Exception as exc:  # a bug must cost one reply, never the service and its arm
            log.exception("command %s: internal error", name or key)
            with contextlib.suppress(Exception):
                self._error(ans, name or key, name or key, "internal", f"{type(exc).__name__}: {exc}")
        finally:
            # Zenoh ends the query (its client stops waiting) when the query object goes: now,
            # not when the loop next takes one.
            with contextlib.suppress(Exception):
                query.drop()

    def _obey(self, ans: Answering, key: str, name: str | None) -> None:
        query = ans.item.query
        shown = name if name is not None else key
        said = shown  # the command as the log shows it: its name, and its payload when it has one
        try:
            args, text = parse_payload(query.payload)
            if text:
                said = f"{shown} {' '.join(text.split())[:_LOGGED_PAYLOAD]}"
            timeout = client_timeout(args)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            self._error(ans, said, shown, "bad_payload", f"{shown}: {exc}")
            return
        waited = time.monotonic() - ans.item.t_rx
        if name != "estop" and waited > timeout:  # its client has given up: not run late
            self._error(ans, said, shown, "expired", f"{shown}: waited {waited:.3f} s (limit {timeout:g} s)")
            return
        if name not in COMMANDS:
            what = f"{name!r} is not a command" if name else f"{key!r} is not myarm/<id>/cmd/<name>"
            self._error(ans, said, shown, "unknown_command", f"{what}; known: {', '.join(COMMANDS)}")
            return
        try:
            reply = getattr(self, f"_cmd_{name}")(args, ans)
        except _Refused as exc:
            self._error(ans, said, name, exc.code, str(exc))
            return
        except InvalidTransition:
            raise  # the service's own table refused: a bug, answered internal
        except ArmError as exc:  # the backend failed while obeying: a fault, and said so
            self._error(ans, said, name, "backend", f"{name}: {exc}")
            self._latch(Fault("backend", str(exc)))
            return
        # On our own concrete key (the query may have a wildcard robot id: each robot answers as
        # itself); it intersects the query, as Zenoh requires, since the query has this form.
        body = {"ok": True, "command": name, **reply, **ans.stamp}
        query.reply(f"{self.telemetry.prefix}/cmd/{name}", json.dumps(body))
        log.info("command %s: ok%s", said, f", mode {reply['mode']}" if "mode" in reply else "")
        self.telemetry.event("command", command=name, ok=True)

    def _error(self, ans: Answering, said: str, name: str, code: str, message: str) -> None:
        # An error reply has no key: it suits any query, wildcards included.
        body = {"ok": False, "error": code, "message": message, **ans.stamp}
        ans.item.query.reply_err(json.dumps(body))
        log.info("command %s: %s (%s): %s", said, "failed" if code == "backend" else "refused", code, message)
        self.telemetry.event("command", command=name, ok=False, error=code)

    @property
    def paused(self) -> bool:
        sup = self._supervisor
        return sup is not None and sup.paused

    def _cmd_status(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        return {
            "mode": self.mode,
            "paused": self.paused,
            "fault": None if self.fault is None else self.fault.summary(),
            "last_result": self.last_result,
        }

    def _idle_or_refuse(self, what: str) -> None:
        """Refuse a command that needs the arm to itself (no fault, nothing running)."""
        if self.fault is not None:
            raise _Refused("faulted", f"a fault is latched ({self.fault.code}): send reset first")
        # A plan thrown away may still be in the making: its thread ends first.
        if self.state.mode not in READY or self._planning is not None:
            raise _Refused("busy", f"{what}: a motion is running or being planned (mode {self.mode})")

    def _running(self, what: str) -> Supervisor:
        sup = self._supervisor
        if sup is None:
            raise _Refused("not_running", f"{what}: no motion is running (mode {self.mode})")
        return sup

    def _cmd_start(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        self._idle_or_refuse("start")
        self._planning = PlanJob("task")
        return {"mode": "planning"}

    def _cmd_home(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        self._idle_or_refuse("home")
        off = float(np.max(np.abs(self.backend.read().q - self.model.home_q)))
        if off < _AT_HOME:
            return {"mode": self.mode, "at_home": True}
        self._planning = PlanJob("home")
        return {"mode": "planning", "at_home": False}

    def _cmd_move(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        try:
            target = parse_target(args, self.model)
        except TargetError as exc:
            raise _Refused("bad_payload", f"move: {exc}") from None
        self._idle_or_refuse("move")
        self._planning = PlanJob("move", target)
        return {"mode": "planning"}

    def _cmd_pause(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        sup = self._running("pause")
        if sup.paused:
            raise _Refused("already_paused", f"already paused (mode {self.mode}): send resume")
        sup.pause()
        self.telemetry.event("paused", mode=self.mode)
        return {"mode": self.mode, "paused": True}

    def _cmd_resume(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        sup = self._running("resume")
        if not sup.paused:
            raise _Refused("not_paused", f"not paused (mode {self.mode})")
        sup.resume()
        self.telemetry.event("resumed", mode=self.mode)
        return {"mode": self.mode, "paused": False}

    def _cmd_gripper(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        action = args.get("action")
        if not isinstance(action, str) or action not in GRIPPER_ACTIONS:
            raise _Refused(
                "bad_payload", f'gripper: "action" must be "open" or "close", got {json.dumps(action)}'
            )
        self._idle_or_refuse("gripper")
        self.backend.set_gripper(GRIPPER_ACTIONS[action])
        return {"mode": self.mode, "action": action, "target": GRIPPER_ACTIONS[action]}

    def _cmd_stop(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        jog = self._jogger
        if jog is not None:
            jog.stop()  # a ramp down at the acceleration bound, then hold
            with self._jog_lock:  # and the stream still coming is not obeyed (below)
                self._jog_stopped_t, self._jog_latest = self.clock.now(), None
            return {"mode": "stopping"}
        sup = self._supervisor
        if sup is None:
            if self._planning is not None:
                self._planning.cancelled = True  # a plan being made is thrown away
            self.backend.hold()
            return {"mode": self.mode}
        sup.request_stop()
        return {"mode": "stopping"}

    def _cmd_estop(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        # Latched whether or not the arm answers: a dead link must not turn estop into an error.
        held = self._hold()
        message = "emergency stop requested" + ("" if held else " (the hold failed: the arm does not answer)")
        self._enter_fault(Fault("estop", message))
        self.telemetry.event("fault", code="estop", message=message)
        item = ans.item
        # When it was acted on, by the service's own clock and counters.
        return {
            "mode": "fault",
            "held": held,
            "t": self.clock.now(),
            "waited_s": time.monotonic() - item.t_rx,
            "queued_at_rx": item.queued_at_rx,
            "queued": self.queue.waiting(),
            "n_at_rx": item.answered_at_rx,
            "answered_since_rx": ans.n - 1 - item.answered_at_rx,
        }

    def _cmd_reset(self, args: dict[str, object], ans: Answering) -> dict[str, object]:
        if (
            self._supervisor is not None
            or self._jogger is not None
            or self.state.mode is ServiceMode.PLANNING
        ):
            raise _Refused("busy", f"a motion is running or being planned (mode {self.mode}): stop it first")
        if self.fault is not None and self.fault.code in _RECONNECT_ON:
            # The link or the power went: connect again (the start-up probe powers the arm on).
            self.backend.reconnect()
        # Re-enabled from where the arm is: hold the measured position.
        self.backend.hold()
        q = self.backend.read().q
        self._fire(ServiceEvent.RESET)
        self.telemetry.fault = None
        return {"mode": self.mode, "q": [float(x) for x in q]}

    # -- motions
    def _take_up_plan(self) -> bool:
        """Start making the plan asked for, or take up the one made: run it, or drop it when a
        stop or a fault came first. True when a plan was taken up (the loop goes round again)."""
        job = self._planning
        if job is None:
            return False
        if not job.started:
            if job.cancelled:  # a stop or a fault came in the same batch of commands
                self._planning = None
            else:
                self._start_planning(job)
            return False
        if not job.finished:
            return False
        self._planning = None
        if job.cancelled or self.state.mode is not ServiceMode.PLANNING:
            if self.state.accepts(ServiceEvent.DROP):
                self._fire(ServiceEvent.DROP)
        elif job.error:
            self._latch(Fault("plan", job.error))
        else:
            assert job.plan is not None
            self._run_task(job.plan, job.motion)
        return True

    def _start_planning(self, job: PlanJob) -> None:
        # Planning takes seconds: a thread makes the plan while this loop keeps answering
        # commands and publishing (mode "planning").
        try:
            q_start = self.backend.read().q
        except ArmError as exc:
            self._planning = None
            self._latch(Fault("backend", str(exc)))
            return
        self._fire(ServiceEvent.PLAN)
        model, scene, cfg = self.model, self.scene, self.cfg
        # The dry run plays the backend's model: a plan that passes holds on this arm.
        factory = model_backend(self.backend.dynamics)
        if job.motion == "task":
            job.start(lambda: make_plan(model, scene, cfg, q_start, backend_factory=factory))
            return
        # home and move: one motion, planned as the Python API's move_j / move_l plan it.
        target = job.target if job.target is not None else JointTarget(model.home_q, "home")
        job.start(lambda: plan_motion(model, scene, cfg, q_start, target, backend_factory=factory))

    def _run_task(self, plan: Plan, motion: str) -> None:
        def between_ticks(rec: TickRecord) -> None:
            # No mode from rec: it is the state the tick began in, and on_transition has already
            # moved the mode on (setting it back here made each transition A -> B -> A -> B).
            # A burst of commands waits its turn: at most this many per tick keeps the rate.
            self._answer_queries(_QUERIES_PER_TICK)

        def on_transition(tr: Transition) -> None:
            if self.state.mode is ServiceMode.PLANNING:  # the motion's first transition
                self._fire(ServiceEvent.RUN, tr.detail, task=tr.target.value)
            else:
                before = self.mode
                self.state.follow(tr.target.value)
                self._said_mode(before, tr.detail)
            self.telemetry.on_transition(tr)
            if sup.fault is not None:  # the latched fault itself, with its last ticks
                self.telemetry.fault = sup.fault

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
        if self._shutting_down:  # asked for while the supervisor was being made: it missed it
            sup.request_stop()
        self.journal.write({"motion": motion, "started": time.time()}, self.last_result)
        try:
            result = sup.run()
        finally:
            self._supervisor = None
        self.last_result = {
            "motion": motion,
            **{k: v for k, v in result.summary().items() if k in ("result", "fault", "ticks")},
            "ended": time.time(),
        }
        self.journal.write(None, self.last_result)
        if self.state.mode is not ServiceMode.RUNNING:
            return  # a fault latched while it ran (estop): the mode is fault already
        if result.fault is not None:
            self._latch(result.fault)
        else:
            self._fire(ServiceEvent.DONE if result.result == "done" else ServiceEvent.STOPPED)

    # -- jogging
    def _on_jog(self, sample: Any) -> None:
        """A jog message (Zenoh's thread): checked, then the newest kept; a bad one is said once a
        second (a put has no reply)."""
        try:
            raw = bytes(sample.payload.to_bytes())
            if len(raw) > _MAX_JOG_BYTES:
                raise TargetError(f"jog: a message is at most {_MAX_JOG_BYTES} bytes, got {len(raw)}")
            obj = json.loads(raw.decode("utf-8"))
            if not isinstance(obj, dict):
                raise TargetError(f"jog: a message is a JSON object, got {type(obj).__name__}")
            cmd = parse_jog(obj, self.model.n, self.clock.now())
        except (TargetError, ValueError, UnicodeDecodeError, RecursionError) as exc:
            with self._jog_lock:
                self._jog_bad = str(exc)
            self._wake.set()
            return
        with self._jog_lock:
            if self._jog_stopped_t is not None:
                self._jog_stopped_t = cmd.t  # still streaming: the stop holds
                return
            self._jog_latest = cmd
            jog = self._jogger
        if jog is not None:
            jog.offer(cmd)
        else:
            self._wake.set()

    def _take_up_jog(self) -> bool:
        """Start a jog session when a fresh jog came in and the arm is free; say why not
        otherwise. True when a session ran (the loop goes round again)."""
        now = self.clock.now()
        with self._jog_lock:
            cmd, self._jog_latest = self._jog_latest, None
            bad, self._jog_bad = self._jog_bad, ""
            if self._jog_stopped_t is not None and now - self._jog_stopped_t > self.cfg.jog_timeout:
                self._jog_stopped_t = None  # the stream paused: the next one is obeyed
        if bad:
            self._jog_refused(now, "bad_payload", bad)
        if cmd is None or now - cmd.t > self.cfg.jog_timeout:
            return False
        if self.fault is not None:
            self._jog_refused(now, "faulted", f"a fault is latched ({self.fault.code}): send reset first")
            return False
        if self.state.mode not in READY or self._planning is not None:
            self._jog_refused(now, "busy", f"a motion is running or being planned (mode {self.mode})")
            return False
        self._run_jog(cmd)
        return True

    def _jog_refused(self, now: float, code: str, message: str) -> None:
        if now - self._jog_refused_t >= 1.0:
            self._jog_refused_t = now
            log.info("jog refused: %s: %s", code, message)
            self.telemetry.event("jog", status="refused", code=code, message=message, mode=self.mode)

    def _run_jog(self, first: JogCommand) -> None:
        held_before = [""]

        def publish(tick: JogTick) -> None:
            if tick.held != held_before[0]:
                held_before[0] = tick.held
                if tick.held:
                    log.info("jog held: %s: %s", tick.held, tick.message)
                    self.telemetry.event("jog", status="held", code=tick.held, message=tick.message)
            st = JointState(tick.q, tick.dq_read, tick.gripper, tick.t)
            self._last_state = st
            self.telemetry.state_seq += 1
            msg = state_dict(
                self.telemetry.state_seq,
                tick.t,
                self.mode,
                st,
                tick.q_target,
                tick.T_s_ee,
                status="held" if tick.held else "jogging",
                reasons=list(tick.reasons),
                cond=tick.cond,
                fault=self.fault,
                margin=joint_margin(self.model, tick.q),
            )
            self.telemetry.publish_state(msg)

        jog = Jogger(
            self.backend,
            self.model,
            self.scene,
            self.cfg,
            self.clock,
            sinks=[publish],
            between_ticks=lambda: self._answer_queries(_QUERIES_PER_TICK),
        )
        jog.offer(first)
        with self._jog_lock:
            self._jogger = jog
        if self._shutting_down:
            jog.stop()
        self._fire(ServiceEvent.JOG)
        self.telemetry.event("jog", status="started", mode=self.mode)
        try:
            result = jog.run()
        except SafetyViolation as exc:
            self._latch(Fault(exc.code, exc.message))
            return
        except ArmError as exc:
            self._latch(Fault("backend", str(exc)))
            return
        finally:
            with self._jog_lock:
                self._jogger = None
        if self.state.mode is not ServiceMode.JOGGING:
            return  # estop latched a fault while it ran
        if result.result == "stopped":
            with self._jog_lock:
                self._jog_stopped_t, self._jog_latest = self.clock.now(), None
        self._fire(ServiceEvent.JOG_END, result.result)
        self.telemetry.event(
            "jog",
            status=result.result,
            ticks=result.ticks,
            held_ticks=result.held_ticks,
            last_held=result.last_held,
            rest_after_s=result.rest_after,
            max_late_s=result.max_late,
            mode=self.mode,
        )

    def _hold(self) -> bool:
        """Hold the arm; False (and logged) when the backend fails: a dead link is a fault to
        report, never a reason for the service to exit."""
        try:
            self.backend.hold()
        except ArmError as exc:
            log.error("hold failed: %s", exc)
            return False
        return True

    def _latch(self, fault: Fault) -> None:
        """Hold the arm and latch ``fault`` (published with its last ticks)."""
        self._hold()
        self._enter_fault(fault)
        # Like libfranka's ControlException: the last ticks before the fault go with it.
        ticks = [tick_summary(r) for r in fault.log]
        self.telemetry.event("fault", code=fault.code, message=fault.message, log=ticks)

    def _enter_fault(self, fault: Fault) -> None:
        """Mode fault: a plan being made is thrown away, a running motion halts at its next tick."""
        log.warning("fault %s: %s", fault.code, fault.message)
        self._fire(ServiceEvent.FAULT, fault=fault)
        self.telemetry.fault = fault
        if self._planning is not None:
            self._planning.cancelled = True
        sup = self._supervisor
        if sup is not None:
            sup.request_stop(immediate=True)
        jog = self._jogger
        if jog is not None:
            jog.stop(immediate=True)

    def _publish_idle(self) -> None:
        try:
            st = self.backend.read()
            stale = False
            self._last_state = st
        except ArmError as exc:
            if self.fault is None:  # latched once; a dead link is not a new fault every 0.1 s
                self._latch(Fault("backend", str(exc)))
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


class _Refused(ArmError):
    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)
