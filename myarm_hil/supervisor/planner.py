"""The planner: scene → candidates → waypoints → trajectories → dry run, the next candidate
when one fails, mended further only when every candidate has.

0. The start pose must itself be inside the planning joint margin and not touching the table or
   the box; otherwise the plan is refused naming the start and the joint or the object.
1. The candidates: every feasible (grasp yaw, place yaw) pair with its waypoints' IK solutions,
   best worst-waypoint margin first (:mod:`~myarm_hil.supervisor.poses`); each tried is taken to
   its insertion depth.
2. Every waypoint must also clear the table and the box; otherwise the candidate loses naming
   the waypoint and why.
3. Segments are screw segments between waypoints, stretched to the plan's joint speed bound
   (:mod:`~myarm_hil.supervisor.segments`).
4. A dry run of the whole task with the real controller and safety layer must stay inside every
   limit and within the tracking bound (:mod:`~myarm_hil.supervisor.dry_run`). A failing
   segment is mended once; failing again, the candidate loses and the next is tried. When all
   have lost, the first that reached a dry run is mended until it passes or cannot be mended.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from myarm_hil import task
from myarm_hil.backend import SimClock
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import PlanError, UnreachableError
from myarm_hil.kinematics.arm import (
    ArmModel,
    condition_number,
    fk,
    joint_margin,
    joint_transforms,
    space_jacobian,
)
from myarm_hil.kinematics.ik import ik
from myarm_hil.kinematics.lie import Array, inv_T, log6
from myarm_hil.supervisor.dry_run import BackendFactory, Build, refine, sim_backend
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.plan import CandidateReport, Plan, Waypoint
from myarm_hil.supervisor.poses import Candidate, PoseSearch
from myarm_hil.supervisor.safety import Limit, SafetyContext, check_geometry, in_clearance
from myarm_hil.supervisor.segments import (
    LINE_PIECES,
    cartesian_segment,
    move_segment,
    nominal_duration,
    task_segments,
)
from myarm_hil.supervisor.trajectory import PathSegment, Segment, Trajectory
from myarm_hil.task import STEP_NAMES, WAYPOINTS, step, steps_of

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
    ``backend_factory`` builds.

    The yaw candidates are tried best margin first, each dry run mending a failing segment once;
    only when every candidate has failed is the best one mended further. The plan's
    ``candidates`` say which won and why the others lost. Raises PlanError / UnreachableError
    naming the waypoint, segment or the start and the rule that failed.
    """
    q_start = model.home_q.copy() if q_start is None else np.asarray(q_start, dtype=np.float64)
    say = progress or (lambda _m: None)
    ctx = SafetyContext.build(model, scene, cfg)
    _check_start(ctx, q_start)
    # The backend's position step: the place keeps it beyond the margin (PoseSearch).
    resolution = backend_factory(model, SimClock(), q_start).dynamics.resolution if dry_run else 0.0
    search = PoseSearch(model, scene, cfg, resolution=resolution)
    n_pairs = len(search.yaws[0]) * len(search.yaws[1])
    say(f"solving the waypoints for {n_pairs} grasp/place yaw pair{'s' if n_pairs > 1 else ''}")
    found = search.candidates()
    say(
        f"{len(found)} feasible, best margin first: "
        + "; ".join(f"{c.label} {math.degrees(c.margin):.1f}°" for c in found)
    )
    plan, won, verdicts = _try_candidates(
        model, scene, cfg, ctx, q_start, search, found, say, backend_factory if dry_run else None
    )
    verdicts[won] = "chosen"
    cands = tuple(
        CandidateReport(c.grasp_yaw, c.place_yaw, c.margin, v) for c, v in zip(found, verdicts, strict=True)
    )
    return dataclasses.replace(plan, candidates=cands)


def _try_candidates(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    ctx: SafetyContext,
    q_start: Array,
    search: PoseSearch,
    found: list[Candidate],
    say: Callable[[str], None],
    backend_factory: BackendFactory | None,
) -> tuple[Plan, int, list[str]]:
    """The first candidate in ``found`` whose plan passes its dry run (none: no dry run) with
    each segment mended once; when all fail, the first that reached a dry run mended in full.
    Returns the plan, the winner's index and every candidate's verdict ("not tried" after the
    winner); raises PlanError / UnreachableError with how each candidate failed."""
    verdicts = ["not tried"] * len(found)
    first: tuple[int, dict[str, PathSegment], Build, list[str]] | None = None
    last_error: PlanError | None = None
    for i, c in enumerate(found):
        say(f"candidate {i + 1}/{len(found)} ({c.label}, margin {math.degrees(c.margin):.1f}°)")
        try:
            segments, build, notes = _candidate_plan(model, scene, cfg, ctx, q_start, search, c, i, say)
            if first is None:
                first = (i, dict(segments), build, notes)  # build reads these notes
            if backend_factory is None:
                return build(segments), i, verdicts
            # The way from the start to home is the same for every candidate: mended in full.
            once = frozenset(segments) - {STEP_NAMES[0]}
            plan = refine(model, scene, cfg, segments, build, notes, say, backend_factory, mend_once=once)
            return plan, i, verdicts
        except PlanError as exc:
            verdicts[i] = str(exc)
            last_error = exc
            say(f"candidate {i + 1}/{len(found)} ({c.label}) lost: {exc}")
    if first is None or backend_factory is None:
        assert last_error is not None  # every candidate failed before its dry run
        raise _refusal(last_error, found, verdicts)
    i, segments, build, notes = first
    say(f"every candidate failed its dry run: mending candidate {i + 1} ({found[i].label}) further")
    try:
        return refine(model, scene, cfg, segments, build, notes, say, backend_factory), i, verdicts
    except PlanError as exc:
        raise _refusal(exc, found, verdicts) from None


def _refusal(exc: PlanError, found: list[Candidate], verdicts: list[str]) -> PlanError:
    """The last failure, with how each other candidate failed when there were several."""
    if len(found) == 1:
        return exc
    others = "; ".join(f"{c.label}: {v}" for c, v in zip(found, verdicts, strict=True))
    kind = UnreachableError if isinstance(exc, UnreachableError) else PlanError
    return kind(exc.where, f"{exc.reason} (every yaw candidate failed: {others})")


def _candidate_plan(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    ctx: SafetyContext,
    q_start: Array,
    search: PoseSearch,
    c: Candidate,
    rank: int,
    say: Callable[[str], None],
) -> tuple[dict[str, PathSegment], Build, list[str]]:
    """Candidate ``c``'s waypoints (checked against the table and the box) and segments, and
    how to build its plan from them. Raises PlanError / UnreachableError naming the waypoint."""
    poses, qs, notes = search.resolve(c, rank)
    waypoints = []
    for name in WAYPOINTS:
        q = qs[name]
        held = poses.T_ee_cube if step(name).held else None
        problem = check_geometry(ctx, joint_transforms(model, q), held, step(name).in_channel)
        if problem is not None:
            raise PlanError(name, f"keep-out: {problem[1]}")
        waypoints.append(_waypoint(model, name, poses.tool[name], q))
    home = _waypoint(model, "home", fk(model, model.home_q), model.home_q.copy())
    say("waypoints solved: " + ", ".join(f"{w.name} {math.degrees(w.margin):.1f}°" for w in waypoints))
    segments = task_segments(model, scene, cfg, q_start, poses, qs)

    def build(segs: dict[str, PathSegment]) -> Plan:
        phases = {st: Trajectory(tuple(segs[n] for n in names if n in segs)) for st, names in PHASES.items()}
        return Plan(phases, (home, *waypoints), poses, q_start, cfg.rate_hz, tuple(notes))

    return segments, build, notes


def _check_start(ctx: SafetyContext, q_start: Array) -> None:
    """Refuse (PlanError at "start") a start pose that is itself the problem: closer to a joint
    limit than the plan's margin, or touching the table or the box (inside the clearance only,
    the way home may leave it)."""
    model, cfg = ctx.model, ctx.cfg
    margin = joint_margin(model, q_start)
    if float(np.min(margin)) < cfg.plan_min_joint_margin:
        j = int(np.argmin(margin))
        raise PlanError(
            "start",
            f"the start pose is the problem: J{j + 1} = {math.degrees(q_start[j]):.1f}° is "
            f"{math.degrees(margin[j]):.2f}° from its limit, the plan keeps "
            f"{math.degrees(cfg.plan_min_joint_margin):.1f}° (move the joint away from its limit first)",
        )
    P = joint_transforms(model, q_start)
    problem = check_geometry(ctx, P, None, False)
    if problem is not None and not (problem[0] in (Limit.TABLE, Limit.KEEP_OUT) and in_clearance(ctx, P)):
        raise PlanError("start", f"the start pose is the problem: keep-out: {problem[1]}")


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
    path (its tool reference the path's FK, like the task's home and return segments): to home, around the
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
    seg = move_segment(model, scene, cfg, name, q_start, q_goal, nominal)
    return _one_motion(model, scene, cfg, q_start, seg, dry_run, progress, backend_factory)


def _one_motion(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    q_start: Array,
    seg: PathSegment,
    dry_run: bool,
    progress: Callable[[str], None] | None,
    backend_factory: BackendFactory,
    lines: frozenset[str] = frozenset(),
) -> Plan:
    """The plan of the one motion ``seg`` (the move state), from ``q_start`` to where ``seg``
    ends, dry-run and mended by :func:`~myarm_hil.supervisor.dry_run.refine` (``lines``: the
    segments whose tool path stays straight) unless ``dry_run`` is off."""
    name = seg.name
    q_end = seg.end_q
    goal = _waypoint(model, name, fk(model, q_end), q_end.copy())
    segments: dict[str, PathSegment] = {name: seg}
    notes: list[str] = []

    def build(segs: dict[str, PathSegment]) -> Plan:
        return Plan(
            {State.MOVE: Trajectory((segs[name],))}, (goal,), None, q_start, cfg.rate_hz, tuple(notes)
        )

    if not dry_run:
        return build(segments)
    say = progress or (lambda _m: None)
    return refine(model, scene, cfg, segments, build, notes, say, backend_factory, lines=lines)


def reach(model: ArmModel, cfg: SupervisorConfig, T_goal: Array, q_start: Array, name: str) -> Array:
    """The joints [rad] that put the tool at ``T_goal`` (4×4, the base frame), by IK seeded at
    ``q_start`` (then restarts), keeping the planning joint margin; UnreachableError naming
    ``name`` when there is none."""
    margin = cfg.plan_min_joint_margin
    r = ik(model, T_goal, (np.asarray(q_start, dtype=np.float64),), min_margin=margin)
    if not r.ok:
        raise UnreachableError(
            name,
            f"the goal pose has no IK solution that keeps {math.degrees(margin):.1f}° from the "
            f"joint limits ({r.status.value})",
        )
    return r.q


def make_line_plan(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    q_start: Array,
    T_goal: Array,
    *,
    name: str = "move_l",
    dry_run: bool = True,
    progress: Callable[[str], None] | None = None,
    backend_factory: BackendFactory = sim_backend,
) -> Plan:
    """Plan one straight tool motion outside the task, from FK(``q_start``) to ``T_goal`` (4×4,
    the base frame): the screw path between them, its joints continued by IK from the start
    (:data:`~myarm_hil.supervisor.segments.LINE_PIECES` cuts, more if the dry run asks; never a
    joint-space path, which would leave the line). The duration is the scene's for ``name`` (the
    home step's when it has none), or longer for the plan's joint speed bound.

    Raises UnreachableError when the goal has no IK solution on the start's branch within the
    planning joint margin, PlanError when IK cannot follow the line or the dry run on
    ``backend_factory``'s backend fails (tracking, speed, the safety layer: the table and the
    box)."""
    q_start = np.asarray(q_start, dtype=np.float64)
    T_goal = np.asarray(T_goal, dtype=np.float64)
    margin = cfg.plan_min_joint_margin
    # Reachable at all (any branch, with restarts), then followed from the start by continuation.
    q_goal = reach(model, cfg, T_goal, q_start, name)
    T_start = fk(model, q_start)
    X = log6(inv_T(T_start) @ T_goal)
    # Cuts of at most 1 cm of the tool's path (|v| of the body screw: the tool point's path
    # length) and 0.05 rad: each IK step starts close to its solution.
    pieces = max(
        LINE_PIECES,
        math.ceil(float(np.linalg.norm(X[3:])) / 0.01),
        math.ceil(float(np.linalg.norm(X[:3])) / 0.05),
    )
    nominal = scene.durations.get(name, scene.durations["home"])
    line = cartesian_segment(
        model, Segment(name, (T_start, T_goal), (q_start, q_goal), nominal, cfg.time_scaling), pieces, margin
    )
    duration = nominal_duration(model, cfg, q_start, line.q_path[-1], nominal)
    return _one_motion(
        model,
        scene,
        cfg,
        q_start,
        line.with_duration(duration),
        dry_run,
        progress,
        backend_factory,
        lines=frozenset({name}),
    )
