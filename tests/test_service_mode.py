"""The service's own state machine (myarm_hil.app.service_mode): its table, its fault and what it
publishes as ``mode``. Pure: no Zenoh, no arm."""

from __future__ import annotations

import pytest

from myarm_hil.app.service_mode import READY, TRANSITIONS, ServiceEvent, ServiceMode, ServiceState
from myarm_hil.errors import InvalidTransition
from myarm_hil.supervisor.records import Fault

E = ServiceEvent
M = ServiceMode


def test_a_task_from_idle_to_done_publishes_the_task_states() -> None:
    st = ServiceState()
    assert (st.mode, st.published, st.fault) == (M.IDLE, "idle", None)
    st.fire(E.PLAN)
    assert st.published == "planning"
    st.fire(E.RUN, task="approach")
    assert (st.mode, st.published) == (M.RUNNING, "approach")
    for task in ("grasp", "transport", "done"):
        st.follow(task)
        assert st.published == task
    st.fire(E.DONE)
    assert (st.mode, st.published, st.task) == (M.DONE, "done", "")


def test_a_stop_ends_in_stopped_and_a_plan_thrown_away_in_idle() -> None:
    st = ServiceState()
    st.fire(E.PLAN)
    st.fire(E.RUN, task="approach")
    st.follow("stopped")
    st.fire(E.STOPPED)
    assert st.published == "stopped"
    st.fire(E.PLAN)
    st.fire(E.DROP)
    assert st.published == "idle"


@pytest.mark.parametrize("mode", list(ServiceMode))
def test_a_fault_latches_from_every_mode_and_only_reset_leaves_it(mode: ServiceMode) -> None:
    st = ServiceState(mode=mode, task="transport" if mode is M.RUNNING else "")
    fault = Fault("estop", "emergency stop requested")
    st.fire(E.FAULT, fault=fault)
    assert (st.mode, st.published, st.fault) == (M.FAULT, "fault", fault)
    st.follow("stopped")  # the halted motion's last transition: the mode stays fault
    assert st.published == "fault"
    for event in (E.PLAN, E.RUN, E.DROP, E.DONE, E.STOPPED):
        assert not st.accepts(event)
        with pytest.raises(InvalidTransition):
            st.fire(event)
    again = Fault("estop", "again")
    st.fire(E.FAULT, fault=again)
    assert st.fault is again
    st.fire(E.RESET)
    assert (st.mode, st.fault) == (M.IDLE, None)


def test_a_fault_goes_with_the_fault_event_only() -> None:
    st = ServiceState()
    with pytest.raises(ValueError):
        st.fire(E.FAULT)
    with pytest.raises(ValueError):
        st.fire(E.PLAN, fault=Fault("plan", "x"))
    assert st.mode is M.IDLE


def test_nothing_starts_or_resets_while_a_motion_is_planned_or_runs() -> None:
    for mode in (M.PLANNING, M.RUNNING):
        st = ServiceState(mode=mode)
        for event in (E.PLAN, E.RESET):
            with pytest.raises(InvalidTransition):
                st.fire(event)
        assert st.mode is mode


def test_the_table_reaches_every_mode_and_every_ready_mode_plans() -> None:
    assert set(TRANSITIONS.values()) == set(ServiceMode)
    assert all(TRANSITIONS[(m, E.PLAN)] is M.PLANNING for m in READY)
    assert {m for (m, e) in TRANSITIONS if e is E.PLAN} == set(READY)


def test_a_jog_starts_from_every_ready_mode_and_ends_in_idle() -> None:
    for mode in READY:
        st = ServiceState(mode=mode)
        st.fire(E.JOG)
        assert st.published == "jogging"
        for refused in (E.PLAN, E.RUN, E.DONE, E.RESET):
            assert not st.accepts(refused)
        st.fire(E.JOG_END)
        assert st.published == "idle"
    st = ServiceState()
    st.fire(E.JOG)
    st.fire(E.FAULT, fault=Fault("estop", "emergency stop requested"))
    assert st.mode is M.FAULT and not st.accepts(E.JOG)
