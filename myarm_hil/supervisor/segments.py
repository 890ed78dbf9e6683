"""The plan's segments: screw segments between waypoints, joint-space paths traced as screw
pieces, straight lines continued by IK, and their nominal durations.

A segment is named after the waypoint it ends at and starts where the one before ends. Durations
are stretched so that the nominal joint path never asks more than ``velocity_share`` of a joint's
speed limit (:meth:`SupervisorConfig.joint_speed_bound`).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import PlanError
from myarm_hil.kinematics.arm import ArmModel, fk
from myarm_hil.kinematics.ik import ik
from myarm_hil.kinematics.lie import Array, exp6, inv_T, log6
from myarm_hil.supervisor.scene import TaskPoses
from myarm_hil.supervisor.trajectory import Segment, peak_rate
from myarm_hil.task import STEP_NAMES, WAYPOINTS, step

# Screw pieces of a joint-space path before the dry run asks for more.
JOINT_PATH_PIECES = 8


def joint_path_segment(
    model: ArmModel, name: str, q_a: Array, q_b: Array, pieces: int, duration: float, scaling: str
) -> Segment:
    """The straight joint-space path q_a → q_b [rad] as ``pieces`` screw pieces through FK samples."""
    qs = tuple(q_a + (q_b - q_a) * (k / pieces) for k in range(pieces + 1))
    return Segment(name, tuple(fk(model, q) for q in qs), qs, duration, scaling)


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
    return Segment(seg.name, tuple(poses), tuple(qs), seg.duration, seg.scaling)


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
) -> dict[str, Segment]:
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
    segments: dict[str, Segment] = {}
    for a, name in itertools.pairwise(order):
        scaling = cfg.time_scaling
        dur = nominal_duration(model, cfg, q_of[a], q_of[name], scene.durations[name])
        if step(name).joint_space:
            # Joint-space paths: the start may be singular (q = 0), and home must come back on
            # the same branch (a screw motion home can end on another IK branch, J3 and J5 near 180°).
            if a == "start" and float(np.max(np.abs(q_start - model.home_q))) < 1e-3:
                continue
            segments[name] = joint_path_segment(
                model, name, q_of[a], q_of[name], JOINT_PATH_PIECES, dur, scaling
            )
        else:
            segments[name] = Segment(name, (T_of[a], T_of[name]), (q_of[a], q_of[name]), dur, scaling)
    return segments


def rechain(model: ArmModel, segments: dict[str, Segment], name: str) -> None:
    """The segment after ``name`` starts where ``name`` now ends (its joints may have moved)."""
    order = [n for n in STEP_NAMES if n in segments]
    i = order.index(name)
    if i + 1 >= len(order):
        return
    nxt = segments[order[i + 1]]
    q_end = segments[name].q_path[-1]
    if nxt.pieces > 1 or step(order[i + 1]).joint_space:
        segments[order[i + 1]] = joint_path_segment(
            model,
            nxt.name,
            q_end,
            nxt.q_path[-1],
            max(nxt.pieces, JOINT_PATH_PIECES),
            nxt.duration,
            nxt.scaling,
        )
    else:
        segments[order[i + 1]] = Segment(
            nxt.name, nxt.poses, (q_end, nxt.q_path[-1]), nxt.duration, nxt.scaling
        )
