"""The service's own state machine: what ``serve`` is doing, beside the task's FSM.

idle → planning (a ``start``, ``home`` or ``move`` was accepted and a thread makes its plan) →
running (a Supervisor holds the arm) → done or stopped (how the motion ended); planning → idle
when a ``stop`` throws the plan away; idle, done and stopped are ready for the next motion, or
for jogging (a jog stream moves the arm) → idle when the stream stops and the arm is at rest. fault
(latched, with its :class:`~myarm_hil.supervisor.records.Fault`) is reachable from every mode
and only ``reset`` leaves it, to idle. While running, the task's own FSM
(:mod:`myarm_hil.supervisor.fsm`, the Supervisor's) says where the motion is, and its state is
what the service publishes as ``mode``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from myarm_hil.errors import InvalidTransition
from myarm_hil.supervisor.records import Fault


class ServiceMode(enum.Enum):
    IDLE = "idle"
    PLANNING = "planning"
    RUNNING = "running"
    JOGGING = "jogging"
    DONE = "done"
    STOPPED = "stopped"
    FAULT = "fault"


class ServiceEvent(enum.Enum):
    PLAN = "plan"  # a start or home is being planned
    RUN = "run"  # its motion began (the task FSM left idle)
    DROP = "drop"  # the plan was thrown away (a stop while planning)
    DONE = "done"  # the motion ended done
    STOPPED = "stopped"  # the motion ended stopped
    FAULT = "fault"  # a fault latched: estop, the backend, the plan or the motion
    RESET = "reset"
    JOG = "jog"  # a jog stream began moving the arm
    JOG_END = "jog_end"  # the stream stopped (or a stop) and the arm is at rest


# Nothing runs and no fault is latched: a motion may start, the gripper may move.
READY = (ServiceMode.IDLE, ServiceMode.DONE, ServiceMode.STOPPED)

TRANSITIONS: dict[tuple[ServiceMode, ServiceEvent], ServiceMode] = {
    **{(m, ServiceEvent.PLAN): ServiceMode.PLANNING for m in READY},
    (ServiceMode.PLANNING, ServiceEvent.RUN): ServiceMode.RUNNING,
    (ServiceMode.PLANNING, ServiceEvent.DROP): ServiceMode.IDLE,
    (ServiceMode.RUNNING, ServiceEvent.DONE): ServiceMode.DONE,
    (ServiceMode.RUNNING, ServiceEvent.STOPPED): ServiceMode.STOPPED,
    **{(m, ServiceEvent.JOG): ServiceMode.JOGGING for m in READY},
    (ServiceMode.JOGGING, ServiceEvent.JOG_END): ServiceMode.IDLE,
    # Again from fault too: a second estop replaces the fault it latched.
    **{(m, ServiceEvent.FAULT): ServiceMode.FAULT for m in ServiceMode},
    **{(m, ServiceEvent.RESET): ServiceMode.IDLE for m in (*READY, ServiceMode.FAULT)},
}


@dataclass
class ServiceState:
    """The service's mode, the fault it latched (set in mode fault, and only there) and, while a
    motion runs, the task FSM's state."""

    mode: ServiceMode = ServiceMode.IDLE
    fault: Fault | None = None
    task: str = ""  # the running motion's task FSM state (mode running only)

    @property
    def published(self) -> str:
        """The ``mode`` of the service's state and replies: the task FSM's state while a motion
        runs (``approach`` … ``done``), else the service's own mode."""
        return self.task if self.mode is ServiceMode.RUNNING else self.mode.value

    def accepts(self, event: ServiceEvent) -> bool:
        return (self.mode, event) in TRANSITIONS

    def fire(self, event: ServiceEvent, *, fault: Fault | None = None, task: str = "") -> None:
        """Apply ``event``: ``fault`` with FAULT, the task FSM's first state with RUN. Raises
        InvalidTransition when the mode does not accept it, ValueError when ``fault`` is missing
        from FAULT or given with another event."""
        target = TRANSITIONS.get((self.mode, event))
        if target is None:
            raise InvalidTransition(self.mode.value, event.value)
        if (event is ServiceEvent.FAULT) != (fault is not None):
            raise ValueError(f"a fault goes with the {ServiceEvent.FAULT.value} event, and only with it")
        self.mode = target
        self.fault = fault
        self.task = task if target is ServiceMode.RUNNING else ""

    def follow(self, task: str) -> None:
        """The running motion's task FSM moved on to ``task``; ignored unless running (after a
        latched fault the motion halts on its own, and the mode stays fault)."""
        if self.mode is ServiceMode.RUNNING:
            self.task = task
