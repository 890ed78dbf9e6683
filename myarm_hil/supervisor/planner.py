"""The planner: scene → waypoints → IK → trajectories → dry run, refined until it passes.

1. The waypoints' poses and IK solutions: the tool yaws, the insertion depth, the margins
   (:mod:`~myarm_hil.supervisor.poses`).
2. Every waypoint must also clear the table and the box; otherwise the plan is refused naming
   the waypoint and why.
3. Segments are screw segments between waypoints, stretched to the plan's joint speed bound
   (:mod:`~myarm_hil.supervisor.segments`).
4. A dry run of the whole task with the real controller and safety layer must stay inside every
   limit and within the tracking bound; failing segments are mended until it does
   (:mod:`~myarm_hil.supervisor.dry_run`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from myarm_hil import task
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import PlanError
from myarm_hil.kinematics.arm import (
    ArmModel,
    condition_number,
    fk,
    joint_margin,
    joint_transforms,
    space_jacobian,
)
from myarm_hil.kinematics.lie import Array
from myarm_hil.supervisor.dry_run import BackendFactory, refine, sim_backend
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.plan import Plan, Waypoint
from myarm_hil.supervisor.poses import choose_poses
from myarm_hil.supervisor.safety import SafetyContext, check_geometry
from myarm_hil.supervisor.segments import move_segment, task_segments
from myarm_hil.supervisor.trajectory import Segment, Trajectory
from myarm_hil.task import WAYPOINTS, step, steps_of

# Which motion state plays which segments, in order (segment = the waypoint it ends at).
PHASES: dict[State, tuple[str, ...]] = {State(phase): steps_of(phase) for phase in task.PHASES}


def _waypoint(model: ArmModel, name: str, T: Array, q: Array) -> Waypoint:
    return Waypoint(
        name, T, q, float(np.min(joint_margin(model, q))), condition_number(space_jacobian(model, q))
    )


def make_plan(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    q_start: Array | None = None,
    *,
    dry_run: bool = True,
    progress: Callable[[str], None] | None = None,
    backend_factory: BackendFactory = sim_backend,
) -> Plan:
    """Plan the task from ``q_start`` [rad] (default: home), dry-running it on the backend that
    ``backend_factory`` builds; raises PlanError / UnreachableError naming the waypoint and why."""
    q_start = model.home_q.copy() if q_start is None else np.asarray(q_start, dtype=np.float64)
    say = progress or (lambda _m: None)
    poses, qs, notes = choose_poses(model, scene, cfg)
    ctx = SafetyContext.build(model, scene, cfg)
    waypoints = []
    for name in WAYPOINTS:
        q = qs[name]
        held = poses.T_ee_cube if step(name).held else None
        problem = check_geometry(ctx, joint_transforms(model, q), held, step(name).in_channel)
        if problem is not None:
            raise PlanError(name, problem[1])
        waypoints.append(_waypoint(model, name, poses.tool[name], q))
    home = _waypoint(model, "home", fk(model, model.home_q), model.home_q.copy())
    say("waypoints solved: " + ", ".join(f"{w.name} {math.degrees(w.margin):.1f}°" for w in waypoints))
    segments = task_segments(model, scene, cfg, q_start, poses, qs)

    def build(segs: dict[str, Segment]) -> Plan:
        phases = {st: Trajectory(tuple(segs[n] for n in names if n in segs)) for st, names in PHASES.items()}
        return Plan(phases, (home, *waypoints), poses, q_start, cfg.rate_hz, tuple(notes))

    if not dry_run:
        return build(segments)
    return refine(model, scene, cfg, segments, build, notes, say, backend_factory)


def make_move_plan(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    q_start: Array,
    q_goal: Array,
    *,
    name: str = "home",
    dry_run: bool = True,
    progress: Callable[[str], None] | None = None,
    backend_factory: BackendFactory = sim_backend,
) -> Plan:
    """Plan one motion outside the task, from ``q_start`` to ``q_goal`` [rad] along a joint-space
    path (traced as screw pieces, like the task's home and return segments): to home, around the
    table and the box when the straight path is blocked; to any other goal, the straight path
    (:func:`~myarm_hil.supervisor.segments.move_segment`).

    Refused with PlanError when the goal leaves the planning joint margin or the path sweeps a
    link, the tool or the gripper into the table or the box; the dry run on ``backend_factory``'s
    backend then checks tracking, speed and the safety layer as for the task. The segment's
    nominal duration is the scene's for ``name`` (the home step's when the scene has none).
    """
    q_start = np.asarray(q_start, dtype=np.float64)
    q_goal = np.asarray(q_goal, dtype=np.float64)
    nominal = scene.durations.get(name, scene.durations["home"])
    segments = {name: move_segment(model, scene, cfg, name, q_start, q_goal, nominal)}
    goal = _waypoint(model, name, fk(model, q_goal), q_goal.copy())
    notes: list[str] = []

    def build(segs: dict[str, Segment]) -> Plan:
        return Plan(
            {State.MOVE: Trajectory((segs[name],))}, (goal,), None, q_start, cfg.rate_hz, tuple(notes)
        )

    if not dry_run:
        return build(segments)
    return refine(model, scene, cfg, segments, build, notes, progress or (lambda _m: None), backend_factory)
