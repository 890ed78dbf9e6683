"""The plan's segments: screw segments between waypoints, joint-space paths (straight, or
searched around the table and the box: :mod:`~myarm_hil.supervisor.joint_paths`) whose tool
reference is their FK, straight lines continued by IK, and their nominal durations.

A segment is named after the waypoint it ends at and starts where the one before ends. Durations
are stretched so that the nominal joint path never asks more than ``velocity_share`` of a joint's
speed limit (:meth:`SupervisorConfig.joint_speed_bound`).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import AlreadyThere, PlanError
from myarm_hil.kinematics.arm import ArmModel, fk, joint_margin, joint_transforms
from myarm_hil.kinematics.ik import ik
from myarm_hil.kinematics.lie import Array, exp6, inv_T, log6
from myarm_hil.supervisor.joint_paths import PathRules, joint_path, path_problem
from myarm_hil.supervisor.safety import Limit, SafetyContext, check_geometry, in_clearance, leaves_clearance
from myarm_hil.supervisor.scene import TaskPoses
from myarm_hil.supervisor.trajectory import JointSegment, PathSegment, Segment, peak_rate
from myarm_hil.task import STEP_NAMES, WAYPOINTS, step

# Pieces of a straight tool path continued by IK, in the hole's channel, before the dry run asks
# for more.
LINE_PIECES = 8
# Samples per piece of a spline checked against the path rules (the polyline through them is
# checked densely: the spline bulges from it by far less than a clearance between two).
_SPLINE_CHECK = 4


def joint_path_segment(
    model: ArmModel, name: str, q_a: Array, q_b: Array, duration: float, scaling: str
) -> JointSegment:
    """The straight joint-space path q_a → q_b [rad], its tool reference the path's FK."""
    return JointSegment(name, (q_a, q_b), duration, model, scaling)


def as_joint_path(model: ArmModel, cfg: SupervisorConfig, seg: Segment) -> JointSegment:
    """The straight joint-space path between ``seg``'s end solutions, for a screw path the joints
    cannot follow: as long as ``seg``, or longer where the plan's joint speed bound needs it."""
    q_a, q_b = seg.q_path[0], seg.q_path[-1]
    dur = nominal_duration(model, cfg, q_a, q_b, seg.duration)
    return joint_path_segment(model, seg.name, q_a, q_b, dur, seg.scaling)


def joint_space_segment(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    name: str,
    q_a: Array,
    q_b: Array,
    nominal: float,
    rules: PathRules | None = None,
) -> JointSegment:
    """The joint path q_a → q_b [rad] that stays out of the table and the box
    (:func:`~myarm_hil.supervisor.joint_paths.joint_path`: the straight one when it may, else a
    searched one, played as a C¹ spline through its points when the spline keeps the rules too,
    else as their polyline), lasting ``nominal`` [s] or longer where the plan's joint speed bound
    needs it. Raises PlanError as ``joint_path`` does."""
    rules = rules or PathRules.build(model, scene, cfg)
    path = joint_path(model, scene, cfg, q_a, q_b, name, rules=rules)
    if not path.searched:
        dur = nominal_duration(model, cfg, q_a, q_b, nominal)
        return joint_path_segment(model, name, q_a, q_b, dur, cfg.time_scaling)
    seg = JointSegment(name, path.waypoints, nominal, model, cfg.time_scaling)
    if path_problem(rules, tuple(seg.samples(_SPLINE_CHECK))) is not None:
        seg = JointSegment(name, path.waypoints, nominal, model, cfg.time_scaling, spline=False)
    need = peak_rate(cfg.time_scaling) * float(np.max(seg.path_speed() / cfg.joint_speed_bound(model.dq_max)))
    return seg.with_duration(max(nominal, math.ceil(need * 10.0) / 10.0))


def cartesian_segment(model: ArmModel, seg: Segment, pieces: int, min_margin: float) -> Segment:
    """The same straight screw path as ``seg``'s ends, cut into ``pieces``, with each cut's joints
    solved by IK from the previous cut's (continuation; the self-motion then climbs away from the
    nearest limit, locally): the tool stays on its line (in the hole's channel) and the joints stay
    on the start's branch. The end's joints may differ from the waypoint's own solution, which may
    lie on another branch (see :func:`rechain`). Raises PlanError where IK fails along the line."""
    T_a, T_b = seg.poses[0], seg.poses[-1]
    X = log6(inv_T(T_a) @ T_b)
    poses = [T_a @ exp6(X * (k / pieces)) for k in range(pieces + 1)]
    qs = [seg.q_path[0]]
    for k, T in enumerate(poses[1:], start=1):
        r = ik(model, T, (qs[-1],), restarts=0, min_margin=min_margin)
        if not r.ok:
            raise PlanError(
                seg.name, f"no IK along the straight path at {100 * k / pieces:.0f} % ({r.status.value})"
            )
        qs.append(r.q)
    return Segment(seg.name, tuple(poses), tuple(qs), seg.duration, seg.scaling, line=True)


def nominal_duration(model: ArmModel, cfg: SupervisorConfig, q_a: Array, q_b: Array, nominal: float) -> float:
    """``nominal`` [s], or longer (whole tenths of a second) where the straight joint path q_a → q_b
    would ask more than the plan's joint speed bound at the time scaling's peak."""
    need = peak_rate(cfg.time_scaling) * float(
        np.max(np.abs(q_b - q_a) / cfg.joint_speed_bound(model.dq_max))
    )
    return max(nominal, math.ceil(need * 10.0) / 10.0)


def task_segments(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    q_start: Array,
    poses: TaskPoses,
    qs: dict[str, Array],
) -> dict[str, PathSegment]:
    """Every step's segment, from ``q_start`` through the waypoints' solutions ``qs`` and back
    home: joint-space steps as joint paths (none to home when the arm starts there), the others
    as one screw segment each."""
    T_home = fk(model, model.home_q)
    order = ["start", *STEP_NAMES]
    q_of = {"start": q_start, **qs}
    T_of = {"start": fk(model, q_start), **poses.tool}
    for name in STEP_NAMES:
        if name not in WAYPOINTS:  # the joint-space steps end at home
            q_of[name], T_of[name] = model.home_q, T_home
    segments: dict[str, PathSegment] = {}
    rules = PathRules.build(model, scene, cfg)
    for a, name in itertools.pairwise(order):
        scaling = cfg.time_scaling
        if step(name).joint_space:
            # Joint-space paths: the start may be singular (q = 0), and home must come back on
            # the same branch (a screw motion home can end on another IK branch, J3 and J5 near 180°).
            if a == "start" and float(np.max(np.abs(q_start - model.home_q))) < 1e-3:
                continue
            if a == "start":
                _check_start(rules, q_start)
            segments[name] = joint_space_segment(
                model, scene, cfg, name, q_of[a], q_of[name], scene.durations[name], rules
            )
        else:
            dur = nominal_duration(model, cfg, q_of[a], q_of[name], scene.durations[name])
            segments[name] = Segment(name, (T_of[a], T_of[name]), (q_of[a], q_of[name]), dur, scaling)
    return segments


def move_segment(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    name: str,
    q_start: Array,
    q_goal: Array,
    nominal: float,
) -> JointSegment:
    """One joint-space motion outside the task, ``q_start`` → ``q_goal`` [rad], lasting ``nominal``
    [s] or longer: the way home as :func:`joint_space_segment` (around the table and the box
    when the straight path is blocked, as a stop may leave the arm anywhere); a move to any other
    goal is the straight path the operator named, refused when it is blocked. Raises PlanError
    when the goal leaves the planning joint margin, for no motion at all, or when the path
    sweeps a link, the tool or the gripper into the table or the box."""
    margin = joint_margin(model, q_goal)
    if float(np.min(margin)) < cfg.plan_min_joint_margin:
        i = int(np.argmin(margin))
        raise PlanError(
            name,
            f"goal J{i + 1} = {math.degrees(q_goal[i]):.1f}° is {math.degrees(margin[i]):.2f}° from its "
            f"limit; the plan keeps {math.degrees(cfg.plan_min_joint_margin):.1f}°",
        )
    if float(np.max(np.abs(q_goal - q_start))) < 1e-6:
        raise AlreadyThere(name, "already there (no joint moves more than 1 µrad)")
    if np.array_equal(q_goal, model.home_q):
        return joint_space_segment(model, scene, cfg, name, q_start, q_goal, nominal)
    _check_straight_move(model, scene, cfg, q_start, q_goal, name)
    dur = nominal_duration(model, cfg, q_start, q_goal, nominal)
    return joint_path_segment(model, name, q_start, q_goal, dur, cfg.time_scaling)


def _check_straight_move(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, q_start: Array, q_goal: Array, name: str
) -> None:
    """Refuse (PlanError) a straight joint path that sweeps a link, the tool or the gripper into
    the table or the box (checked every degree of joint travel)."""
    ctx = SafetyContext.build(model, scene, cfg)
    steps = max(1, math.ceil(math.degrees(float(np.max(np.abs(q_goal - q_start))))))
    # A start inside the clearance of the table or the box, not touching (where a stop from
    # speed can leave the arm), is allowed if the path leaves it as the safety layer lets it:
    # farther out at every degree until it is clear.
    P_in = None  # the sample before, while the path is still inside the clearance
    for k in range(steps + 1):
        q = q_start + (q_goal - q_start) * (k / steps)
        P = joint_transforms(model, q)
        problem = check_geometry(ctx, P, None, False)
        if problem is not None:
            if k == 0:
                allowed = problem[0] in (Limit.TABLE, Limit.KEEP_OUT) and in_clearance(ctx, P)
            else:
                allowed = P_in is not None and leaves_clearance(ctx, P_in, P)
            if not allowed:
                raise PlanError(name, f"the joint path to {name} at {100.0 * k / steps:.0f} %: {problem[1]}")
        P_in = P if problem is not None else None


def _check_start(rules: PathRules, q_start: Array) -> None:
    """Refuse (PlanError naming the start and the joint) a task's start inside the planning
    joint margin: the whole run must keep it, and from there it cannot."""
    why = rules.margin_problem(q_start)
    if why is not None:
        raise PlanError("start", f"the start pose is inside the joint margin: {why}")


def rechain(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, segments: dict[str, PathSegment], name: str
) -> None:
    """The segment after ``name`` starts where ``name`` now ends (its joints may have moved): a
    joint-space path is planned again from there (around the table and the box if it must be),
    a line continued by IK is continued again, a screw segment keeps its tool path. Raises
    PlanError as those do."""
    order = [n for n in STEP_NAMES if n in segments]
    if name not in order:  # a motion outside the task: nothing after it
        return
    i = order.index(name)
    if i + 1 >= len(order):
        return
    nxt = segments[order[i + 1]]
    q_end = segments[name].q_path[-1]
    if isinstance(nxt, JointSegment) or step(nxt.name).joint_space:
        segments[nxt.name] = joint_space_segment(
            model, scene, cfg, nxt.name, q_end, nxt.q_path[-1], nxt.duration
        )
    elif nxt.line:
        ends = Segment(nxt.name, (nxt.start, nxt.end), (q_end, nxt.q_path[-1]), nxt.duration, nxt.scaling)
        segments[nxt.name] = cartesian_segment(model, ends, nxt.pieces, cfg.plan_min_joint_margin)
    else:
        segments[nxt.name] = Segment(nxt.name, nxt.poses, (q_end, nxt.q_path[-1]), nxt.duration, nxt.scaling)
