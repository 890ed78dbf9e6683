"""Tests for myarm_hil.supervisor.fsm: the task states, the transition table and the log."""

from __future__ import annotations

import dataclasses

import pytest

from myarm_hil.errors import ArmError, InvalidTransition
from myarm_hil.supervisor.fsm import (
    ACTIONS,
    ACTIVE_STATES,
    IN_CHANNEL_STATES,
    MOTION_STATES,
    PROGRAM,
    TRANSITIONS,
    Event,
    Grip,
    Play,
    State,
    TaskFSM,
    Transition,
)
from myarm_hil.task import PHASES

HAPPY_PATH: list[tuple[Event, State]] = [
    (Event.START, State.APPROACH),
    (Event.MOTION_DONE, State.GRASP),
    (Event.GRASPED, State.TRANSPORT),
    (Event.MOTION_DONE, State.INSERT),
    (Event.MOTION_DONE, State.RELEASE),
    (Event.RELEASED, State.RETREAT),
    (Event.MOTION_DONE, State.RETURN),
    (Event.MOTION_DONE, State.DONE),
]

ORDER = [State.IDLE, *(target for _, target in HAPPY_PATH)]


def _fsm_in(state: State) -> TaskFSM:
    """A machine driven along the happy path (or to fault / stopped) until it is in ``state``."""
    fsm = TaskFSM()
    if state is State.FAULT:
        fsm.fire(Event.FAULT, 0.0)
        return fsm
    if state is State.STOPPED:
        fsm.fire(Event.STOP, 0.0)
        return fsm
    if state is State.MOVE:
        fsm.fire(Event.MOVE, 0.0)
        return fsm
    t = 0.0
    for event, target in HAPPY_PATH:
        if fsm.state is state:
            break
        t += 1.0
        fsm.fire(event, t)
        assert fsm.state is target
    assert fsm.state is state
    return fsm


def test_starts_idle_with_an_empty_log() -> None:
    fsm = TaskFSM()
    assert fsm.state is State.IDLE
    assert fsm.log == []
    assert fsm.visited == [State.IDLE]


def test_machines_do_not_share_logs() -> None:
    a, b = TaskFSM(), TaskFSM()
    a.fire(Event.START, 0.0)
    assert b.log == []
    assert b.state is State.IDLE


def test_happy_path_visits_every_state_in_order() -> None:
    fsm = TaskFSM()
    times = [0.0, 4.0, 5.5, 13.5, 15.5, 16.5, 18.5, 23.5]
    for (event, target), t in zip(HAPPY_PATH, times, strict=True):
        source = fsm.state
        assert fsm.accepts(event)
        tr = fsm.fire(event, t, detail=f"{event.value} at {t}")
        assert tr == Transition(t, source, event, target, f"{event.value} at {t}")
        assert fsm.state is target
    assert fsm.state is State.DONE
    assert fsm.visited == ORDER
    assert [s.value for s in fsm.visited] == [
        "idle",
        "approach",
        "grasp",
        "transport",
        "insert",
        "release",
        "retreat",
        "return",
        "done",
    ]
    # The log: one entry per transition, chained, with the times given.
    assert [tr.t for tr in fsm.log] == times
    assert [tr.event for tr in fsm.log] == [e for e, _ in HAPPY_PATH]
    for prev, nxt in zip(fsm.log[:-1], fsm.log[1:], strict=True):
        assert prev.target is nxt.source
    assert fsm.log[0].source is State.IDLE
    assert fsm.log[-1].target is State.DONE


def test_a_single_move_is_idle_move_done_and_not_a_task_step() -> None:
    fsm = TaskFSM()
    fsm.fire(Event.MOVE, 0.0, "home")
    assert fsm.state is State.MOVE
    # A move is not part of the task: none of the task's events apply to it.
    for event in (Event.START, Event.GRASPED, Event.RELEASED, Event.MOVE):
        assert not fsm.accepts(event)
    fsm.fire(Event.MOTION_DONE, 4.0)
    assert fsm.visited == [State.IDLE, State.MOVE, State.DONE]
    # No task state starts a move.
    for s in ACTIVE_STATES:
        assert not TaskFSM(state=s).accepts(Event.MOVE)


def test_transitions_are_frozen_records() -> None:
    tr = TaskFSM().fire(Event.START, 1.25)
    assert tr.detail == ""
    with pytest.raises(dataclasses.FrozenInstanceError):
        tr.t = 2.0  # type: ignore[misc]


def test_visited_includes_repeated_states() -> None:
    fsm = TaskFSM()
    fsm.fire(Event.START, 0.0)
    fsm.fire(Event.FAULT, 1.0, "servo fault")
    fsm.fire(Event.RESET, 2.0)
    fsm.fire(Event.START, 3.0)
    assert fsm.visited == [State.IDLE, State.APPROACH, State.FAULT, State.IDLE, State.APPROACH]
    assert fsm.log[1].detail == "servo fault"


@pytest.mark.parametrize("state", [*ACTIVE_STATES, State.IDLE])
def test_fault_from_every_active_state(state: State) -> None:
    fsm = _fsm_in(state)
    n = len(fsm.log)
    assert fsm.accepts(Event.FAULT)
    tr = fsm.fire(Event.FAULT, 99.0, "safety: keep_out")
    assert fsm.state is State.FAULT
    assert (tr.source, tr.target, tr.t) == (state, State.FAULT, 99.0)
    assert len(fsm.log) == n + 1
    assert fsm.visited[-2:] == [state, State.FAULT]


@pytest.mark.parametrize("state", [*ACTIVE_STATES, State.IDLE])
def test_stop_from_every_active_state(state: State) -> None:
    fsm = _fsm_in(state)
    tr = fsm.fire(Event.STOP, 50.0)
    assert fsm.state is State.STOPPED
    assert tr.source is state


@pytest.mark.parametrize("state", [State.FAULT, State.STOPPED, State.DONE])
def test_reset_returns_to_idle(state: State) -> None:
    fsm = _fsm_in(state)
    tr = fsm.fire(Event.RESET, 100.0)
    assert fsm.state is State.IDLE
    assert tr.source is state
    # And the task can start again.
    again = fsm.fire(Event.START, 101.0)
    assert again.target is State.APPROACH
    assert fsm.visited[-3:] == [state, State.IDLE, State.APPROACH]


def test_fault_latches() -> None:
    fsm = _fsm_in(State.FAULT)
    for event in Event:
        if event is Event.RESET:
            continue
        assert not fsm.accepts(event)
        with pytest.raises(InvalidTransition):
            fsm.fire(event, 1.0)
        assert fsm.state is State.FAULT


@pytest.mark.parametrize("state", [*ACTIVE_STATES, State.IDLE])
def test_reset_is_refused_while_active(state: State) -> None:
    fsm = _fsm_in(state)
    assert not fsm.accepts(Event.RESET)
    with pytest.raises(InvalidTransition):
        fsm.fire(Event.RESET, 1.0)
    assert fsm.state is state


@pytest.mark.parametrize(
    ("state", "event"),
    [
        (State.IDLE, Event.MOTION_DONE),
        (State.IDLE, Event.GRASPED),
        (State.APPROACH, Event.START),
        (State.APPROACH, Event.GRASPED),
        (State.GRASP, Event.MOTION_DONE),
        (State.TRANSPORT, Event.RELEASED),
        (State.RELEASE, Event.MOTION_DONE),
        (State.RETURN, Event.RELEASED),
        (State.DONE, Event.START),
        (State.DONE, Event.FAULT),
        (State.DONE, Event.STOP),
        (State.STOPPED, Event.START),
        (State.STOPPED, Event.FAULT),
    ],
)
def test_invalid_event_raises_and_leaves_the_state(state: State, event: Event) -> None:
    fsm = _fsm_in(state)
    log_before = list(fsm.log)
    assert not fsm.accepts(event)
    with pytest.raises(InvalidTransition) as info:
        fsm.fire(event, 7.0)
    assert isinstance(info.value, ArmError)
    assert info.value.state == state.value
    assert info.value.event == event.value
    assert state.value in str(info.value)
    assert event.value in str(info.value)
    assert fsm.state is state
    assert fsm.log == log_before


def test_accepts_matches_the_table() -> None:
    for state in State:
        for event in Event:
            fsm = TaskFSM(state=state)
            assert fsm.accepts(event) == ((state, event) in TRANSITIONS)


def test_table_shape() -> None:
    # Every state is reachable and every non-terminal state has a way out.
    targets = set(TRANSITIONS.values())
    assert set(State) - {State.IDLE} <= targets
    sources = {s for s, _ in TRANSITIONS}
    assert sources == set(State)
    # The motion states finish on MOTION_DONE; the gripper states on their own events.
    for s in MOTION_STATES:
        assert (s, Event.MOTION_DONE) in TRANSITIONS
    assert (State.GRASP, Event.MOTION_DONE) not in TRANSITIONS
    assert (State.RELEASE, Event.MOTION_DONE) not in TRANSITIONS
    assert set(ACTIVE_STATES) == {*MOTION_STATES, State.GRASP, State.RELEASE}


def test_the_program_plays_the_task_tables_phases_in_order() -> None:
    played = [s.value for s, action in PROGRAM if isinstance(action, Play)]
    assert played == list(PHASES)
    # Each action's done event is the one that leaves its state along the happy path.
    for (s, action), (event, target) in zip(PROGRAM, HAPPY_PATH[1:], strict=True):
        assert action.done is event
        assert TRANSITIONS[(s, event)] is target
    grips = {s: a for s, a in ACTIONS.items() if isinstance(a, Grip)}
    assert set(grips) == {State.GRASP, State.RELEASE}
    assert grips[State.GRASP].attach and not grips[State.RELEASE].attach
    assert grips[State.RELEASE].settle and not grips[State.GRASP].settle


def test_the_tool_may_be_in_the_channel_while_inserting_releasing_and_retreating() -> None:
    assert {State.INSERT, State.RELEASE, State.RETREAT} == IN_CHANNEL_STATES
