"""What a run leaves behind: one record per tick, the latched fault, the run's result and its
statistics. The loop writes these; the CLI, the service, telemetry, the viewer and the figures
read them (they import this module, not the loop).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from dataclasses import dataclass, field

from myarm_hil.backend import JointState
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array, pose_error
from myarm_hil.supervisor.controller import ControlOutput
from myarm_hil.supervisor.fsm import State, Transition
from myarm_hil.supervisor.safety import SafetyResult
from myarm_hil.supervisor.scene import Insertion
from myarm_hil.supervisor.trajectory import Reference

# Tick records a latched fault keeps.
FAULT_LOG_TICKS = 20
# RunStats skips a step whose 2-norm is below this share of the largest so far: a margin far
# above the norm's rounding, so the skipped step's largest component is below the largest too.
_BELOW = 1.0 - 1e-9


@dataclass(frozen=True, eq=False)
class TickRecord:
    """Everything one tick saw and did (what every sink receives)."""

    k: int
    t: float
    state: State
    measured: JointState
    T: Array
    reference: Reference
    control: ControlOutput
    sent: SafetyResult
    position_error: float
    rotation_error: float
    T_s_cube: Array
    attached: bool
    margin: Array  # each joint's distance to its nearer limit, measured [rad]
    speed: float  # playback speed of the reference (1 running, 0 paused) [-]
    paused: bool


Sink = Callable[[TickRecord], None]


@dataclass(frozen=True)
class Fault:
    """A latched fault: a stable code, a readable message and, like libfranka's
    ControlException, the last tick records before it (oldest first). The one shape of a run's
    fault: only the loop's latch makes one; the planner's dry run, the service and the CLI read it."""

    code: str
    message: str
    log: tuple[TickRecord, ...] = ()

    def summary(self) -> dict[str, object]:
        """The JSON form (``--json``, the service's answers and events)."""
        return {"code": self.code, "message": self.message, "last_ticks": len(self.log)}


@dataclass
class SegmentStats:
    """How one segment of the plan ran: the peaks the planner's dry run judges."""

    position_error: float = 0.0  # peak tracking error [m]
    rotation_error: float = 0.0  # peak [rad]
    min_margin: float = math.inf  # smallest distance of a sent target to a joint limit [rad]
    speed_share: float = 0.0  # largest commanded joint speed over that joint's limit [-]
    interventions: int = 0  # ticks the safety layer changed the command


@dataclass
class RunResult:
    """What a run did; :meth:`summary` gives the CLI's JSON fields."""

    result: str
    fault: Fault | None
    backend: str
    ticks: int
    rate_hz: float
    sim_time: float
    wall_time: float
    T_s_cube_final: Array
    T_s_cube_goal: Array
    peak_position_error: float
    peak_rotation_error: float
    min_joint_margin: float
    max_joint_speed: float
    transitions: list[Transition]
    safety_interventions: dict[str, int]
    segment_stats: dict[str, SegmentStats] = field(default_factory=dict)
    # Measured from the cube's final pose and the box's entry face; None for a move (no task).
    insertion: Insertion | None = None
    # The commanded joint acceleration and jerk, largest over the joints and the run (RunStats).
    max_joint_acceleration: float = 0.0  # [rad/s²]
    max_joint_jerk: float = 0.0  # [rad/s³]
    # How late the ticks began after their due times [s]: median, p99, max (0 in simulated time);
    # and the overruns, the ticks that began a period or more late (a period missed).
    start_late: tuple[float, float, float] = (0.0, 0.0, 0.0)
    overruns: int = 0

    @property
    def states(self) -> list[str]:
        if not self.transitions:
            return [State.IDLE.value]
        return [self.transitions[0].source.value, *(t.target.value for t in self.transitions)]

    def summary(self) -> dict[str, object]:
        ep, er = pose_error(self.T_s_cube_goal, self.T_s_cube_final)
        t_motion = self.transitions[0].t if self.transitions else 0.0
        return {
            "result": self.result,
            "fault": None if self.fault is None else self.fault.summary(),
            "backend": self.backend,
            "ticks": self.ticks,
            "rate_hz": self.rate_hz,
            "sim_time_s": round(self.sim_time, 6),
            "wall_time_s": round(self.wall_time, 3),
            "cube_position_error_m": ep,
            "cube_orientation_error_rad": er,
            "cube_final_position_m": [float(x) for x in self.T_s_cube_final[:3, 3]],
            "cube_goal_position_m": [float(x) for x in self.T_s_cube_goal[:3, 3]],
            "insertion_depth_m": None if self.insertion is None else self.insertion.depth,
            "cube_in_channel": None if self.insertion is None else self.insertion.in_channel,
            "peak_position_error_m": self.peak_position_error,
            "peak_orientation_error_rad": self.peak_rotation_error,
            "min_joint_margin_rad": self.min_joint_margin,
            "max_joint_speed_rad_s": self.max_joint_speed,
            "max_joint_acceleration_rad_s2": self.max_joint_acceleration,
            "max_joint_jerk_rad_s3": self.max_joint_jerk,
            "states": self.states,
            "events": [
                {
                    "t": round(tr.t - t_motion, 6),  # from the start of motion, as printed
                    "from": tr.source.value,
                    "event": tr.event.value,
                    "to": tr.target.value,
                    "detail": tr.detail,
                }
                for tr in self.transitions
            ],
            "safety_interventions": dict(self.safety_interventions),
            "tick_start_late_s": dict(zip(("median", "p99", "max"), self.start_late, strict=True)),
            "overruns": self.overruns,
        }


def start_lateness(late: list[float]) -> tuple[float, float, float]:
    """Median, 99th percentile (nearest rank) and max of the ticks' start lateness [s]."""
    if not late:
        return (0.0, 0.0, 0.0)
    ordered = sorted(late)
    n = len(ordered)
    return (ordered[n // 2], ordered[min(n - 1, math.ceil(0.99 * n) - 1)], ordered[-1])


@dataclass
class RunStats:
    """Run-wide and per-segment figures, accumulated tick by tick.

    ``max_acceleration`` [rad/s²] and ``max_jerk`` [rad/s³] are the largest, over the joints and
    the run, of the commanded velocities' (``rec.sent.dq``) first and second differences over
    the ticks' times (``rec.t``): a_k = (dq_k − dq_{k−1}) / (t_k − t_{k−1}), and the jerk
    (a_k − a_{k−1}) over the spacing of the two steps' midpoints, (t_k − t_{k−2}) / 2 (the tick
    spacing itself when the ticks are evenly spaced, as the loop's are).

    The run starts from rest: the command before the first is zero, one tick spacing before it
    (the loop's previous command starts at zero and the safety layer bounds the first step from
    it). So the first command's step from rest is an acceleration, and the first jerk is that of
    the three commands rest, dq_0, dq_1; nothing before the rest is assumed (no jerk of the step
    from rest alone). The spacing is the first two ticks', so both are counted at the second tick:
    a run of one tick has neither. A hold (the violation's record) commands zero, and its step
    counts like any other.
    """

    model: ArmModel
    peak_position: float = 0.0
    peak_rotation: float = 0.0
    min_margin: float = math.inf
    max_speed: float = 0.0
    max_acceleration: float = 0.0
    max_jerk: float = 0.0
    interventions: dict[str, int] = field(default_factory=dict)
    segments: dict[str, SegmentStats] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._q_min = self.model.q_min.tolist()
        self._q_max = self.model.q_max.tolist()
        self._dq_max = self.model.dq_max.tolist()
        # The last command [rad/s] and its tick's time [s]; the last step Δdq and its Δt.
        self._dq_last: list[float] = []
        self._t_last: float | None = None
        self._step_last: tuple[float, ...] | None = None
        self._h_last = 0.0

    def add(self, rec: TickRecord) -> None:
        # Python's min/max over tolist() with map and operator's C functions: for 7 numbers,
        # cheaper than numpy's reductions and than generator expressions (~25 k instructions a
        # tick against ~50 k).
        self.peak_position = max(self.peak_position, rec.position_error)
        self.peak_rotation = max(self.peak_rotation, rec.rotation_error)
        self.min_margin = min(self.min_margin, min(rec.margin.tolist()))
        self.max_speed = max(self.max_speed, max(map(abs, rec.measured.dq.tolist())))
        for reason in rec.sent.reasons:
            self.interventions[reason.value] = self.interventions.get(reason.value, 0) + 1
        st = self.segments.get(rec.reference.segment)
        if st is None:
            st = self.segments[rec.reference.segment] = SegmentStats()
        st.position_error = max(st.position_error, rec.position_error)
        st.rotation_error = max(st.rotation_error, rec.rotation_error)
        q_sent = rec.sent.q_target.tolist()
        st.min_margin = min(
            st.min_margin,
            min(map(operator.sub, q_sent, self._q_min)),
            min(map(operator.sub, self._q_max, q_sent)),
        )
        share = max(map(operator.truediv, map(abs, rec.control.dq.tolist()), self._dq_max))
        st.speed_share = max(st.speed_share, share)
        st.interventions += bool(rec.sent.reasons)
        self._commanded(rec.sent.dq.tolist(), rec.t)

    def _commanded(self, dq: list[float], t: float) -> None:
        """Acceleration and jerk of the command ``dq`` [rad/s] sent at ``t`` [s] (see the class),
        kept as steps Δdq over spacings Δt.

        A map over the joints costs ~5 k instructions, a 2-norm (``math.hypot``, ``math.dist``:
        one C call) ~1 k. The largest |component| is at most the 2-norm, so a step whose 2-norm
        is below the largest so far cannot raise it and its map is skipped (most ticks): the
        maxima are those of the plain maps, for ~12 k instructions a tick instead of ~23 k."""
        t_last, dq_last = self._t_last, self._dq_last
        self._t_last, self._dq_last = t, dq
        if t_last is None:
            return  # the first command: its step from rest is counted at the next tick
        h = t - t_last
        step = tuple(map(operator.sub, dq, dq_last))  # a tuple: math.dist takes it as it is
        step_last, h_last = self._step_last, self._h_last
        self._step_last, self._h_last = step, h
        if step_last is None:
            # The second tick: the first command's step from rest, over this tick spacing.
            step_last, h_last = tuple(dq_last), h
            self.max_acceleration = max(self.max_acceleration, max(map(abs, dq_last)) / h)
        if math.hypot(*step) > _BELOW * h * self.max_acceleration:
            self.max_acceleration = max(self.max_acceleration, max(map(abs, step)) / h)
        if abs(h - h_last) <= 1e-9 * h:
            # Evenly spaced (the loop's ticks, to rounding): the change of the step over h².
            if math.dist(step, step_last) > _BELOW * h * h * self.max_jerk:
                jerk = max(map(abs, map(operator.sub, step, step_last))) / (h * h)
                self.max_jerk = max(self.max_jerk, jerk)
        else:
            acc = map((1.0 / h).__mul__, step)
            acc_last = map((1.0 / h_last).__mul__, step_last)
            jerk = max(map(abs, map(operator.sub, acc, acc_last))) / (0.5 * (h + h_last))
            self.max_jerk = max(self.max_jerk, jerk)
