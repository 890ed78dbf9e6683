"""The plan a supervisor executes: one trajectory per motion state, plus what it was made from."""

from __future__ import annotations

from dataclasses import dataclass

from myarm_hil.errors import PlanError
from myarm_hil.kinematics.lie import Array
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.scene import TaskPoses
from myarm_hil.supervisor.trajectory import Trajectory


@dataclass(frozen=True, eq=False)
class Waypoint:
    """A named tool pose with its IK solution: q [rad], worst joint margin [rad], cond(J)."""

    name: str
    T: Array
    q: Array
    margin: float
    cond: float


@dataclass(frozen=True)
class CandidateReport:
    """One candidate of the yaw search: grasp yaw and place yaw [rad], its worst waypoint joint
    margin [rad] (its rank), and its verdict: "chosen", "not tried", or why it lost."""

    grasp_yaw: float
    place_yaw: float
    margin: float
    verdict: str


@dataclass(frozen=True, eq=False)
class Plan:
    """Validated task plan.

    phases: the trajectory of each motion state (approach, transport, insert, retreat, return;
    or a single ``move``); waypoints: the derived waypoints with their IK solutions; poses: the
    chosen yaws and depth and the cube's planned goal (None for a move, which leaves the cube
    alone); notes: what the planner decided and why (for the summary); candidates: the yaw
    search's candidates, best margin first, with their verdicts (empty for a move).
    """

    phases: dict[State, Trajectory]
    waypoints: tuple[Waypoint, ...]
    poses: TaskPoses | None
    q_start: Array
    rate_hz: float
    notes: tuple[str, ...] = ()
    candidates: tuple[CandidateReport, ...] = ()

    def waypoint(self, name: str) -> Waypoint:
        for w in self.waypoints:
            if w.name == name:
                return w
        raise KeyError(name)

    @property
    def task(self) -> TaskPoses:
        """The task's poses (a move plan has none)."""
        if self.poses is None:
            raise PlanError("plan", "a single-motion plan has no task poses")
        return self.poses

    @property
    def duration(self) -> float:
        """Total motion time [s] (holds for the gripper not included)."""
        return sum(t.duration for t in self.phases.values())
