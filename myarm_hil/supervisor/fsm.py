"""The task's finite-state machine: states as an Enum, the task program as a table of each
state's action, the transitions derived from it, events in.

idle → approach → grasp → transport → insert → release → retreat → return → done, with fault
(latched; only ``reset`` leaves it) and stopped reachable from every active state. A single
motion outside the task (``home``) is idle → move → done.

Every active state has an action (:data:`ACTIONS`), which the loop runs on each tick in that
state: :class:`Play` plays the state's phase of the plan, :class:`Grip` holds the arm and works
the gripper. The event an action raises when it is done leads to the next state of the program.
"""

from __future__ import annotations

import enum
import itertools
from dataclasses import dataclass, field

from myarm_hil.errors import InvalidTransition
from myarm_hil.task import GRIPPER_CLOSED, GRIPPER_OPEN, step, steps_of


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


@dataclass(frozen=True)
class Play:
    """Play the state's phase of the plan (its trajectory); ``done`` when it has ended."""

    done: Event = Event.MOTION_DONE


@dataclass(frozen=True)
class Grip:
    """Hold the arm where the motion before ended (a reference called ``hold``), wait the settle
    time first when ``settle`` (on the reference clock), set the gripper to ``opening`` [0 closed …
    1 open] and wait until it is there; then ``done``. ``attach``: the gripper closes on the cube,
    which travels with it from then on (after the grasp point is checked against the cube); else
    it lets the cube go."""

    opening: float
    done: Event
    hold: str
    attach: bool
    settle: bool = False

    @property
    def reached(self) -> str:
        """How the gripper is once there, for messages."""
        return "closed" if self.attach else "open"


Action = Play | Grip

# The pick-and-place program: each state's action, in order; each state's done event leads to
# the next one, the last one's to done.
PROGRAM: tuple[tuple[State, Action], ...] = (
    (State.APPROACH, Play()),
    (State.GRASP, Grip(GRIPPER_CLOSED, Event.GRASPED, "grasping", attach=True)),
    (State.TRANSPORT, Play()),
    (State.INSERT, Play()),
    (State.RELEASE, Grip(GRIPPER_OPEN, Event.RELEASED, "releasing", attach=False, settle=True)),
    (State.RETREAT, Play()),
    (State.RETURN, Play()),
)
ACTIONS: dict[State, Action] = {**dict(PROGRAM), State.MOVE: Play()}
MOTION_STATES = tuple(s for s, a in ACTIONS.items() if isinstance(a, Play))
ACTIVE_STATES = (*MOTION_STATES, *(s for s, a in ACTIONS.items() if isinstance(a, Grip)))


def _in_channel() -> frozenset[State]:
    """The program's states in which the tool may be inside the hole's channel: those that play a
    step inside it, and those that hold where such a step ended."""
    inside: set[State] = set()
    for (before, _), (s, action) in itertools.pairwise(((State.IDLE, Play()), *PROGRAM)):
        if isinstance(action, Play):
            if any(step(n).in_channel for n in steps_of(s.value)):
                inside.add(s)
        elif step(steps_of(before.value)[-1]).in_channel:
            inside.add(s)
    return frozenset(inside)


# The safety layer lets the tool (and the held cube) through the hole's channel in these.
IN_CHANNEL_STATES = _in_channel()


def _transitions() -> dict[tuple[State, Event], State]:
    table = {(State.IDLE, Event.START): PROGRAM[0][0]}
    nexts = (*(s for s, _ in PROGRAM[1:]), State.DONE)
    for (s, action), target in zip(PROGRAM, nexts, strict=True):
        table[(s, action.done)] = target
    table[(State.IDLE, Event.MOVE)] = State.MOVE
    table[(State.MOVE, ACTIONS[State.MOVE].done)] = State.DONE
    for s in (*ACTIVE_STATES, State.IDLE):
        table[(s, Event.FAULT)] = State.FAULT
        table[(s, Event.STOP)] = State.STOPPED
    for s in (State.FAULT, State.STOPPED, State.DONE):
        table[(s, Event.RESET)] = State.IDLE
    return table


TRANSITIONS: dict[tuple[State, Event], State] = _transitions()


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
