"""The task's finite-state machine: states as an Enum, transitions as a table, events in.

idle → approach → grasp → transport → insert → release → retreat → return → done, with fault
(latched; only ``reset`` leaves it) and stopped reachable from every active state. A single
motion outside the task (``home``) is idle → move → done. The report's
states map onto these: approach + wait_grasp = approach; the grasp event = grasp;
post_grasp_motion + wait_release = transport + insert + release; return_home = retreat + return.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from myarm_hil.errors import InvalidTransition


class State(enum.Enum):
    IDLE = "idle"
    APPROACH = "approach"
    GRASP = "grasp"
    TRANSPORT = "transport"
    INSERT = "insert"
    RELEASE = "release"
    RETREAT = "retreat"
    RETURN = "return"
    MOVE = "move"
    DONE = "done"
    FAULT = "fault"
    STOPPED = "stopped"


class Event(enum.Enum):
    START = "start"
    MOVE = "move"
    MOTION_DONE = "motion_done"
    GRASPED = "grasped"
    RELEASED = "released"
    FAULT = "fault"
    STOP = "stop"
    RESET = "reset"


MOTION_STATES = (State.APPROACH, State.TRANSPORT, State.INSERT, State.RETREAT, State.RETURN, State.MOVE)
ACTIVE_STATES = (*MOTION_STATES, State.GRASP, State.RELEASE)

TRANSITIONS: dict[tuple[State, Event], State] = {
    (State.IDLE, Event.START): State.APPROACH,
    (State.APPROACH, Event.MOTION_DONE): State.GRASP,
    (State.GRASP, Event.GRASPED): State.TRANSPORT,
    (State.TRANSPORT, Event.MOTION_DONE): State.INSERT,
    (State.INSERT, Event.MOTION_DONE): State.RELEASE,
    (State.RELEASE, Event.RELEASED): State.RETREAT,
    (State.RETREAT, Event.MOTION_DONE): State.RETURN,
    (State.RETURN, Event.MOTION_DONE): State.DONE,
    (State.IDLE, Event.MOVE): State.MOVE,
    (State.MOVE, Event.MOTION_DONE): State.DONE,
    **{(s, Event.FAULT): State.FAULT for s in (*ACTIVE_STATES, State.IDLE)},
    **{(s, Event.STOP): State.STOPPED for s in (*ACTIVE_STATES, State.IDLE)},
    (State.FAULT, Event.RESET): State.IDLE,
    (State.STOPPED, Event.RESET): State.IDLE,
    (State.DONE, Event.RESET): State.IDLE,
}


@dataclass(frozen=True)
class Transition:
    """One logged transition: at time t [s], ``event`` took ``source`` to ``target``."""

    t: float
    source: State
    event: Event
    target: State
    detail: str = ""


@dataclass
class TaskFSM:
    """Holds the current state and the log of transitions."""

    state: State = State.IDLE
    log: list[Transition] = field(default_factory=list)

    def accepts(self, event: Event) -> bool:
        return (self.state, event) in TRANSITIONS

    def fire(self, event: Event, t: float, detail: str = "") -> Transition:
        """Apply ``event``; raises InvalidTransition when the state does not accept it."""
        target = TRANSITIONS.get((self.state, event))
        if target is None:
            raise InvalidTransition(self.state.value, event.value)
        tr = Transition(t, self.state, event, target, detail)
        self.state = target
        self.log.append(tr)
        return tr

    @property
    def visited(self) -> list[State]:
        """States in the order visited, starting with the initial one."""
        if not self.log:
            return [self.state]
        return [self.log[0].source, *(tr.target for tr in self.log)]
