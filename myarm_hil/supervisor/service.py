"""The supervisor as a service (``myarm-hil serve``): holds the arm, publishes, obeys commands.

Commands are Zenoh queries on ``myarm/<id>/cmd/<name>`` with an optional JSON object payload;
each gets one reply, ``{"ok": true, ...}`` or an error reply ``{"ok": false, "error": <code>,
"message": ...}``. The Zenoh callback only enqueues the query; the service loop answers it
between ticks, so a command burst never blocks the control loop. Implemented so far:
``start`` (plan from the measured position and run the task), ``stop`` (hold, end the task as
stopped), ``estop`` (hold now and latch a fault), ``reset`` (clear a latched fault) and
``status``; any other name is answered ``unknown_command``.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
from typing import Any

import numpy as np

from myarm_hil.backend import Backend, Clock
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import ArmError
from myarm_hil.kinematics.arm import ArmModel, fk, joint_margin
from myarm_hil.supervisor.fsm import Transition
from myarm_hil.supervisor.loop import Supervisor, TickRecord
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.telemetry import Telemetry, state_dict

log = logging.getLogger(__name__)

COMMANDS = ("start", "stop", "estop", "reset", "status")
_IDLE_PERIOD = 0.1  # state rate while no task runs [s]
_QUERIES_PER_TICK = 20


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
    ) -> None:
        self.backend = backend
        self.model = model
        self.scene = scene
        self.cfg = cfg
        self.clock = clock
        self.telemetry = Telemetry(session, robot_id)
        self.mode = "idle"
        self.fault: dict[str, str] | None = None
        self.last_result: dict[str, object] | None = None
        self._queries: queue.Queue[Any] = queue.Queue()
        self._shutdown = threading.Event()
        self._supervisor: Supervisor | None = None
        self._queryable = session.declare_queryable(f"{self.telemetry.prefix}/cmd/**", self._queries.put)

    # -- lifecycle
    def shutdown(self) -> None:
        """Ask the loop to hold the arm and return (thread- and signal-safe)."""
        self._shutdown.set()
        sup = self._supervisor
        if sup is not None:
            sup.request_stop()

    def close(self) -> None:
        self._queryable.undeclare()
        self.telemetry.close()

    def run(self) -> None:
        self.backend.hold()
        self.telemetry.event("service", status="up", mode=self.mode)
        while not self._shutdown.is_set():
            self._answer_queries()
            if self._start_requested and self._planner is None:
                self._start_planning()
            planner = self._planner
            if planner is not None and not planner.is_alive():
                self._planner = None
                self._start_requested = False
                if self._plan_error:
                    self._latch("plan", self._plan_error)
                elif self._planned is not None and self.fault is None and not self._cancel:
                    self._run_task(self._planned)
                else:
                    self.mode = "fault" if self.fault else "idle"
                continue
            self._publish_idle()
            self._shutdown.wait(_IDLE_PERIOD)
        self.backend.hold()
        self.telemetry.event("service", status="down", mode=self.mode)

    _start_requested = False
    _cancel = False
    _planner: threading.Thread | None = None
    _planned: Plan | None = None
    _plan_error = ""

    # -- commands
    def _answer_queries(self, limit: int | None = None) -> None:
        answered = 0
        while limit is None or answered < limit:
            try:
                query = self._queries.get_nowait()
            except queue.Empty:
                return
            self._answer(query)
            answered += 1

    def _answer(self, query: Any) -> None:
        name = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            text = query.payload.to_string() if query.payload is not None else ""
            args = json.loads(text) if text.strip() else {}
            if not isinstance(args, dict):
                raise ValueError("the payload must be a JSON object")
        except (ValueError, UnicodeDecodeError) as exc:
            self._error(query, "bad_payload", f"{name}: {exc}")
            return
        if name not in COMMANDS:
            self._error(query, "unknown_command", f"{name!r} is not a command; known: {', '.join(COMMANDS)}")
            return
        try:
            reply = getattr(self, f"_cmd_{name}")(args)
        except _Refused as exc:
            self._error(query, exc.code, str(exc))
            return
        query.reply(query.key_expr, json.dumps({"ok": True, "command": name, **reply}))
        self.telemetry.event("command", command=name, ok=True)

    def _error(self, query: Any, code: str, message: str) -> None:
        query.reply_err(json.dumps({"ok": False, "error": code, "message": message}))
        self.telemetry.event("command", command=str(query.key_expr).rsplit("/", 1)[-1], ok=False, error=code)

    def _cmd_status(self, args: dict[str, object]) -> dict[str, object]:
        return {"mode": self.mode, "fault": self.fault, "last_result": self.last_result}

    def _cmd_start(self, args: dict[str, object]) -> dict[str, object]:
        if self.fault is not None:
            raise _Refused("faulted", f"a fault is latched ({self.fault['code']}): send reset first")
        if self._supervisor is not None or self._start_requested:
            raise _Refused("busy", f"the task is already running (mode {self.mode})")
        self._start_requested = True
        self._cancel = False
        return {"mode": "planning"}

    def _cmd_stop(self, args: dict[str, object]) -> dict[str, object]:
        sup = self._supervisor
        if sup is None:
            self._cancel = self._start_requested  # a plan being made is thrown away
            self.backend.hold()
            return {"mode": self.mode}
        sup.request_stop()
        return {"mode": "stopping"}

    def _cmd_estop(self, args: dict[str, object]) -> dict[str, object]:
        self.backend.hold()
        self.fault = {"code": "estop", "message": "emergency stop requested"}
        self.telemetry.fault = self.fault
        sup = self._supervisor
        if sup is not None:
            sup.request_stop()
        return {"mode": "fault"}

    def _cmd_reset(self, args: dict[str, object]) -> dict[str, object]:
        if self._supervisor is not None:
            raise _Refused("busy", "the task is running: stop it first")
        self.fault = None
        self.telemetry.fault = None
        self.mode = "idle"
        return {"mode": self.mode}

    # -- the task
    def _start_planning(self) -> None:
        # Planning takes seconds: a thread makes the plan while this loop keeps answering
        # commands and publishing (mode "planning").
        try:
            q_start = self.backend.read().q
        except ArmError as exc:
            self._start_requested = False
            self._latch("backend", str(exc))
            return
        self.mode = "planning"
        self._planned = None

        def work() -> None:
            try:
                self._planned = make_plan(self.model, self.scene, self.cfg, q_start)
            except ArmError as exc:
                self._plan_error = str(exc)

        self._plan_error = ""
        self._planner = threading.Thread(target=work, name="planner", daemon=True)
        self._planner.start()

    def _run_task(self, plan: Plan) -> None:
        def between_ticks(rec: TickRecord) -> None:
            self.mode = rec.state.value
            # A burst of commands waits its turn: at most this many per tick keeps the rate.
            self._answer_queries(_QUERIES_PER_TICK)

        def on_transition(tr: Transition) -> None:
            self.mode = tr.target.value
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
        self._supervisor = sup
        try:
            result = sup.run()
        finally:
            self._supervisor = None
        self.last_result = {k: v for k, v in result.summary().items() if k in ("result", "fault", "ticks")}
        if result.fault is not None and self.fault is None:
            self._latch(result.fault.code, result.fault.message)
        elif self.fault is None:
            self.mode = result.result
        else:
            self.mode = "fault"

    def _latch(self, code: str, message: str) -> None:
        self.backend.hold()
        self.fault = {"code": code, "message": message}
        self.telemetry.fault = self.fault
        self.mode = "fault"
        self.telemetry.event("fault", code=code, message=message)

    def _publish_idle(self) -> None:
        try:
            st = self.backend.read()
        except ArmError as exc:
            self._latch("backend", str(exc))
            return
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
        )
        msg["joint_margin_min"] = float(np.min(joint_margin(self.model, st.q)))
        self.telemetry.publish_state(msg)


class _Refused(ArmError):
    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)
