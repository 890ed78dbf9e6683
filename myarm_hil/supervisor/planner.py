"""The planner: scene → waypoints → IK → trajectories → dry run, refined until it passes.

1. The tool's rotation about its axis at the grasp and at the place is chosen among the cube's
   90° symmetries for the largest worst-joint margin over every waypoint.
2. ``insertion_depth = "auto"`` becomes the deepest depth whose place pose keeps
   ``insertion_margin`` of joint margin (the report's centred cube is out of reach, §8).
3. Every waypoint must have an IK solution inside the joint limits with the required margin
   and clear the table and the box; otherwise the plan is refused naming the waypoint and why.
4. Segments are screw segments between waypoints; durations are stretched so the nominal joint
   path never asks more than ``velocity_share`` of a joint's speed limit.
5. A dry run of the whole task with the real controller and safety layer on an internal
   simulator must stay inside every limit and within the tracking bound. A segment that fails
   is replaced by a path through FK samples of the joint-space path between its end IK
   solutions (still screw pieces in SE(3)), with more samples each round; a segment that asks
   too much speed or acceleration is slowed down.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from myarm_hil import task
from myarm_hil.backend import SimClock
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import PlanError, UnreachableError
from myarm_hil.kinematics.arm import (
    ArmModel,
    IKResult,
    condition_number,
    fk,
    ik,
    joint_margin,
    joint_transforms,
    space_jacobian,
)
from myarm_hil.kinematics.lie import Array, exp6, inv_T, log6
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan, Waypoint
from myarm_hil.supervisor.records import RunResult
from myarm_hil.supervisor.safety import (
    Limit,
    SafetyContext,
    body_clearance,
    check_geometry,
    in_clearance,
    leaves_clearance,
)
from myarm_hil.supervisor.scene import TaskPoses, centred_depth, task_poses
from myarm_hil.supervisor.trajectory import Segment, Trajectory, peak_rate
from myarm_hil.task import STEP_NAMES, WAYPOINTS, step, steps_of

log = logging.getLogger(__name__)

YAWS = (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)
_GRASP_SIDE = ("hover", "pregrasp", "grasp", "lift")
# Solved from the place outward (the insertion's ends on one branch; the place is the tightest).
_PLACE_SIDE = ("place", "semi_final", "depart", "retreat")
_PLACE_SEED = {"place": "", "semi_final": "place", "depart": "semi_final", "retreat": "place"}
# Which motion state plays which segments, in order (segment = the waypoint it ends at).
PHASES: dict[State, tuple[str, ...]] = {State(phase): steps_of(phase) for phase in task.PHASES}
_MAX_ROUNDS = 10
# Segments inside the hole's channel: their tool path must stay the straight line.
_STRAIGHT = tuple(s.name for s in task.STEPS if s.in_channel)


@dataclass(frozen=True)
class _Chain:
    ok: bool
    q: dict[str, Array]
    margin: float
    failed: str = ""
    reason: str = ""


# One radian of joint margin is worth this many metres of clearance from the table and box.
_CLEARANCE_WEIGHT = 10.0
# A joint margin (or weighted clearance) beyond this earns nothing more [rad].
_ENOUGH_MARGIN = math.radians(12.0)
# Cost per radian of distance from the previous waypoint's configuration.
_SEED_COST = 0.05


@dataclass
class _Planning:
    """One planning call: the geometry checks and its IK results per pose (the same place
    pose recurs for every yaw pair that differs by a whole turn about the insertion axis)."""

    safety: SafetyContext
    cache: dict[tuple[bytes, float, bool], IKResult] = field(default_factory=dict)


def _solve(pc: _Planning, T: Array, seed: Array, margin: float, *, thorough: bool = False) -> IKResult:
    """IK near ``seed`` that keeps ``margin`` of joint margin.

    Candidates start from the seed and from home, each also with the last joint turned by
    90° steps (the tool's own axis: a new tool yaw is best taken there, not spread over every
    vertical joint). Each is moved along the self-motion to maximise min(joint margin,
    clearance·w) — elbow off the box as well as off the limits — and the best score, less a
    cost per radian from the seed (configuration consistency), wins.
    """
    ctx = pc.safety
    model = ctx.model

    def score(q: Array) -> float:
        m = float(np.min(np.minimum(q - model.q_min, model.q_max - q)))
        clear = _CLEARANCE_WEIGHT * body_clearance(ctx, joint_transforms(model, q))
        # Past a comfortable margin, staying near the seed matters more than more margin.
        return min(m, clear, _ENOUGH_MARGIN)

    key = (T.round(9).tobytes(), round(margin, 9), thorough)
    cached = pc.cache.get(key)
    if cached is not None:
        return cached
    starts = []
    for k in range(4):
        q = seed.copy()
        q[-1] = (q[-1] + k * 0.5 * math.pi + math.pi) % (2.0 * math.pi) - math.pi
        starts.append(np.clip(q, model.q_min, model.q_max))
    # Newton from every start; only the most promising converged one walks its self-motion.
    found: list[tuple[float, Array]] = []
    for q0 in starts:
        r = ik(model, T, [q0], restarts=0, optimize_margin=False, max_iterations=50)
        if r.ok:
            found.append((score(r.q) - _SEED_COST * float(np.linalg.norm(r.q - seed)), r.q))
    found.sort(key=lambda x: -x[0])
    result: IKResult | None = None
    for _, q in found[:2]:
        r = ik(model, T, [q], restarts=0, min_margin=margin, score=score, max_iterations=10)
        if r.ok and (result is None or score(r.q) > score(result.q)):
            result = r
    if result is None:
        # No start worked. Scanning yaws and depths, a quick "no" is enough; for the final
        # answer search wider, for a solution or the clearest reason why not.
        restarts = 24 if thorough else 0
        result = ik(model, T, [seed], restarts=restarts, min_margin=margin, score=score, max_iterations=50)
    pc.cache[key] = result
    return result


def _chain(
    pc: _Planning,
    poses: TaskPoses,
    names: tuple[str, ...],
    seed: Array,
    margins: dict[str, float],
    *,
    seeds: dict[str, str] | None = None,
    thorough: bool = False,
) -> _Chain:
    """IK of the named waypoints in order, each seeded from the one before (or from the
    waypoint ``seeds`` names)."""
    seeds = seeds or {}
    qs: dict[str, Array] = {}
    worst = math.inf
    for name in names:
        start = qs[seeds[name]] if seeds.get(name) else seed
        r = _solve(pc, poses.tool[name], start, margins.get(name, 0.0), thorough=thorough)
        if not r.ok:
            return _Chain(False, qs, -math.inf, name, r.reason)
        qs[name] = r.q
        worst = min(worst, r.margin)
        seed = r.q
    return _Chain(True, qs, worst)


def _fmt_pose(T: Array) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in T[:3, 3]) + ")"


def choose_poses(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> tuple[TaskPoses, dict[str, Array], list[str]]:
    """Pick the yaws and the insertion depth; return the poses, their IK solutions and notes."""
    notes: list[str] = []
    pc = _Planning(SafetyContext.build(model, scene, cfg))
    need = cfg.plan_min_joint_margin
    margins = dict.fromkeys(WAYPOINTS, need)
    margins["place"] = scene.insertion_margin
    depth0 = scene.insertion_depth if scene.insertion_depth is not None else scene.min_insertion_depth
    grasp_yaws = YAWS if scene.grasp_yaw is None else (scene.grasp_yaw,)
    place_yaws = YAWS if scene.place_yaw is None else (scene.place_yaw,)

    def scan(
        thorough: bool,
    ) -> tuple[tuple[float, float, float, dict[str, Array]] | None, str, str]:
        best: tuple[float, float, float, dict[str, Array]] | None = None
        failure: tuple[int, str, str] = (-1, "", "")
        for gy in grasp_yaws:
            poses = task_poses(scene, gy, 0.0, depth0)
            g = _chain(pc, poses, _GRASP_SIDE, model.home_q, margins, thorough=thorough)
            if not g.ok:
                where = f"tool at {_fmt_pose(poses.tool[g.failed])}: {g.reason}"
                failure = max(failure, (_GRASP_SIDE.index(g.failed), g.failed, where))
                continue
            for py in place_yaws:
                poses = task_poses(scene, gy, py, depth0)
                p = _chain(
                    pc,
                    poses,
                    _PLACE_SIDE,
                    g.q["lift"],
                    margins,
                    seeds=_PLACE_SEED,
                    thorough=thorough,
                )
                if not p.ok:
                    where = (
                        f"tool at {_fmt_pose(poses.tool[p.failed])} (insertion depth "
                        f"{depth0 * 1000:.1f} mm): {p.reason}"
                    )
                    failure = max(failure, (4 + _PLACE_SIDE.index(p.failed), p.failed, where))
                    continue
                score = min(g.margin, p.margin)
                if best is None or score > best[0] + 1e-9:
                    best = (score, gy, py, {**g.q, **p.q})
        return best, failure[1], failure[2]

    best, _, _ = scan(False)
    if best is None:
        best, name, reason = scan(True)
        if best is None:
            tried = "every tool yaw" if len(grasp_yaws) * len(place_yaws) > 1 else "the configured yaws"
            raise UnreachableError(name, f"{reason} (tried {tried})")
    score, gy, py, qs = best
    notes.append(
        f"tool yaw {math.degrees(gy):.0f}° at the grasp and cube turn {math.degrees(py):.0f}° at the place: "
        f"the largest worst-waypoint joint margin of the cube's 90° symmetries "
        f"({math.degrees(score):.1f}° at insertion depth {depth0 * 1000:.1f} mm)"
    )
    depth = depth0
    if scene.insertion_depth is None:
        depth, q_place = _deepest(pc, scene, gy, py, qs["place"], depth0, scene.insertion_margin)
        qs["place"] = q_place
        centred = centred_depth(scene)
        # The rest of the place side again, from the deeper place (one branch for the insertion).
        poses = task_poses(scene, gy, py, depth)
        for name in _PLACE_SIDE[1:]:
            r = _solve(pc, poses.tool[name], qs[_PLACE_SEED[name]], need, thorough=True)
            if not r.ok:
                raise UnreachableError(name, f"tool at {_fmt_pose(poses.tool[name])}: {r.reason}")
            qs[name] = r.q
        if depth < centred - 1e-6:
            notes.append(
                f"insertion depth {depth * 1000:.1f} mm (centred would be {centred * 1000:.1f} mm): "
                f"deeper leaves less than {math.degrees(scene.insertion_margin):.1f}° of joint margin "
                f"({_worst_joint_text(model, scene, gy, py, depth + 1e-3, q_place)} "
                f"at {depth * 1000 + 1:.1f} mm)"
            )
    poses = task_poses(scene, gy, py, depth)
    return poses, qs, notes


def _worst_joint_text(
    model: ArmModel, scene: SceneConfig, gy: float, py: float, depth: float, seed: Array
) -> str:
    r = ik(model, task_poses(scene, gy, py, depth).tool["place"], [seed], restarts=4)
    if r.ok:
        i = int(np.argmin(np.minimum(r.q - model.q_min, model.q_max - r.q)))
        return f"J{i + 1} {math.degrees(r.margin):.1f}° from its limit"
    return r.reason


def _deepest(
    pc: _Planning,
    scene: SceneConfig,
    gy: float,
    py: float,
    seed: Array,
    lo: float,
    margin: float,
) -> tuple[float, Array]:
    """Bisection on the insertion depth: the deepest place pose with ``margin`` of joint margin."""
    r_lo = _solve(pc, task_poses(scene, gy, py, lo).tool["place"], seed, margin)
    if not r_lo.ok:
        raise UnreachableError(
            "place",
            f"at the minimum insertion depth {lo * 1000:.1f} mm: {r_lo.reason}",
        )
    hi = centred_depth(scene)
    r_hi = _solve(pc, task_poses(scene, gy, py, hi).tool["place"], r_lo.q, margin)
    if r_hi.ok:
        return hi, r_hi.q
    best_q = r_lo.q
    for _ in range(9):
        mid = 0.5 * (lo + hi)
        r = _solve(pc, task_poses(scene, gy, py, mid).tool["place"], best_q, margin)
        if r.ok:
            lo, best_q = mid, r.q
        else:
            hi = mid
    depth = math.floor(lo * 1e4) / 1e4  # report whole tenths of a millimetre
    r = _solve(pc, task_poses(scene, gy, py, depth).tool["place"], best_q, margin)
    return (depth, r.q) if r.ok else (lo, best_q)


def _joint_path_segment(
    model: ArmModel, name: str, q_a: Array, q_b: Array, pieces: int, duration: float, scaling: str
) -> Segment:
    qs = tuple(q_a + (q_b - q_a) * (k / pieces) for k in range(pieces + 1))
    return Segment(name, tuple(fk(model, q) for q in qs), qs, duration, scaling)


def _cartesian_segment(
    model: ArmModel,
    name: str,
    seg: Segment,
    pieces: int,
    min_margin: float,
) -> Segment:
    """The same straight screw path as ``seg`` (a two-pose segment), cut into ``pieces``, with
    each cut's joints solved by IK from the previous cut's (continuation; the self-motion then
    climbs away from the nearest limit, locally): the tool stays on its line (in the hole's
    channel) and the joints stay on the start's branch. The end's joints may differ from the
    waypoint's own solution, which may lie on another branch (see :func:`_rechain`)."""
    T_a, T_b = seg.poses[0], seg.poses[-1]
    X = log6(inv_T(T_a) @ T_b)
    poses = [T_a @ exp6(X * (k / pieces)) for k in range(pieces + 1)]
    qs = [seg.q_path[0]]
    for k, T in enumerate(poses[1:], start=1):
        r = ik(model, T, (qs[-1],), restarts=0, min_margin=min_margin)
        if not r.ok:
            raise PlanError(
                name, f"no IK along the straight path at {100 * k / pieces:.0f} % ({r.status.value})"
            )
        qs.append(r.q)
    return Segment(name, tuple(poses), tuple(qs), seg.duration, seg.scaling)


def _waypoint(model: ArmModel, name: str, T: Array, q: Array) -> Waypoint:
    return Waypoint(
        name, T, q, float(np.min(joint_margin(model, q))), condition_number(space_jacobian(model, q))
    )


def _nominal_duration(
    model: ArmModel, cfg: SupervisorConfig, q_a: Array, q_b: Array, nominal: float
) -> float:
    need = peak_rate(cfg.time_scaling) * float(
        np.max(np.abs(q_b - q_a) / cfg.joint_speed_bound(model.dq_max))
    )
    return max(nominal, math.ceil(need * 10.0) / 10.0)


def make_plan(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    q_start: Array | None = None,
    *,
    dry_run: bool = True,
    progress: Callable[[str], None] | None = None,
) -> Plan:
    """Plan the task from ``q_start`` (default: home); raises PlanError / UnreachableError."""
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

    # Each segment is named after the waypoint it ends at and starts where the one before ends.
    order = ["start", "home", *WAYPOINTS, "return"]
    q_of = {"start": q_start, "home": model.home_q, **qs, "return": model.home_q}
    T_of = {"start": fk(model, q_start), "home": home.T, **poses.tool, "return": home.T}
    segments: dict[str, Segment] = {}
    for a, name in itertools.pairwise(order):
        scaling = cfg.time_scaling
        dur = _nominal_duration(model, cfg, q_of[a], q_of[name], scene.durations[name])
        if step(name).joint_space:
            # Joint-space paths: the start may be singular (q = 0), and home must come back on
            # the same branch (the report's return ended with J3/J5 near 180°).
            if name == "home" and float(np.max(np.abs(q_start - model.home_q))) < 1e-3:
                continue
            segments[name] = _joint_path_segment(model, name, q_of[a], q_of[name], 8, dur, scaling)
        else:
            segments[name] = Segment(name, (T_of[a], T_of[name]), (q_of[a], q_of[name]), dur, scaling)

    def build(segs: dict[str, Segment]) -> Plan:
        phases = {st: Trajectory(tuple(segs[n] for n in names if n in segs)) for st, names in PHASES.items()}
        return Plan(phases, (home, *waypoints), poses, q_start, cfg.rate_hz, tuple(notes))

    if not dry_run:
        return build(segments)
    return _refine(model, scene, cfg, q_start, segments, build, notes, say)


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
) -> Plan:
    """Plan one motion outside the task, from ``q_start`` to ``q_goal`` along the joint-space
    path (traced as screw pieces, like the task's home and return segments).

    Refused with PlanError when the goal leaves the planning joint margin or the path sweeps a
    link, the tool or the gripper into the table or the box (checked every degree of joint
    travel); the dry run then checks tracking, speed and the safety layer as for the task.
    """
    q_start = np.asarray(q_start, dtype=np.float64)
    q_goal = np.asarray(q_goal, dtype=np.float64)
    margin = joint_margin(model, q_goal)
    if float(np.min(margin)) < cfg.plan_min_joint_margin:
        i = int(np.argmin(margin))
        raise PlanError(
            name,
            f"goal J{i + 1} = {math.degrees(q_goal[i]):.1f}° is {math.degrees(margin[i]):.2f}° from its "
            f"limit; the plan keeps {math.degrees(cfg.plan_min_joint_margin):.1f}°",
        )
    ctx = SafetyContext.build(model, scene, cfg)
    travel = float(np.max(np.abs(q_goal - q_start)))
    if travel < 1e-6:
        raise PlanError(name, "already there (no joint moves more than 1 µrad)")
    steps = max(1, math.ceil(math.degrees(travel)))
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
    dur = _nominal_duration(model, cfg, q_start, q_goal, scene.durations.get(name, scene.durations["home"]))
    segments = {name: _joint_path_segment(model, name, q_start, q_goal, 8, dur, cfg.time_scaling)}
    goal = _waypoint(model, name, fk(model, q_goal), q_goal.copy())
    notes: list[str] = []

    def build(segs: dict[str, Segment]) -> Plan:
        return Plan(
            {State.MOVE: Trajectory((segs[name],))}, (goal,), None, q_start, cfg.rate_hz, tuple(notes)
        )

    if not dry_run:
        return build(segments)
    return _refine(model, scene, cfg, q_start, segments, build, notes, progress or (lambda _m: None))


def _refine(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    q_start: Array,
    segments: dict[str, Segment],
    build: Callable[[dict[str, Segment]], Plan],
    notes: list[str],
    say: Callable[[str], None],
) -> Plan:
    """Dry-run the plan and mend its segments until it passes (see the module docstring, 5)."""
    nominal = {n: seg.duration for n, seg in segments.items()}
    plan = build(segments)
    refined: dict[str, int] = {}
    for round_ in range(_MAX_ROUNDS):
        clock = SimClock()
        sim = KinematicSim(model, clock=clock, q0=q_start, url="sim://dry-run")
        with sim:
            result = Supervisor(sim, model, scene, cfg, plan, clock=clock).run()
        verdicts = _judge(result, cfg)
        # Speed is judged on segments that track: a failing one asks for speed to catch up.
        slow = {n: min(f, 2.0) for n, f in verdicts.slow.items() if n in segments and n not in verdicts.bad}
        if not verdicts.bad and not slow and result.result == "done":
            say(
                f"dry run passed (round {round_ + 1}): peak {result.peak_position_error * 1000:.3f} mm, "
                f"{result.peak_rotation_error * 1000:.2f} mrad, min margin "
                f"{math.degrees(result.min_joint_margin):.1f}°"
            )
            for name, pieces in refined.items():
                notes.append(f"{name}: {pieces} screw pieces through FK samples of the joint-space path")
            for n, seg in segments.items():
                want = scene.durations.get(n, nominal[n])
                if seg.duration > want + 1e-9:
                    notes.append(f"{n}: stretched to {seg.duration:.1f} s (nominal {want:.1f} s)")
            return build(segments)
        for name, factor in slow.items():
            segments[name] = segments[name].with_duration(
                math.ceil(segments[name].duration * factor * 11.0) / 10.0
            )
        # Errors carry into the segments after the one that caused them: mend only failures
        # whose predecessor passed, then run again.
        for name, why in verdicts.first_failures():
            if name not in segments:
                raise PlanError(name, f"dry run: {why}")
            seg = segments[name]
            if seg.pieces >= cfg.plan_max_via_points:
                if seg.duration < 4.0 * scene.durations.get(name, nominal[name]):
                    segments[name] = seg.with_duration(seg.duration * 1.5)
                    say(
                        f"dry run round {round_ + 1}: {name}: {why}; slower ({segments[name].duration:.1f} s)"
                    )
                    continue
                raise PlanError(
                    name,
                    f"dry run: {why} even with {seg.pieces} intermediate waypoints and {seg.duration:.1f} s",
                )
            pieces = 8 if seg.pieces == 1 else 2 * seg.pieces
            if name in _STRAIGHT:
                # In the hole's channel the tool path must stay a line: mend the joints, not the
                # path (a joint-space path would swing the tool into the box walls).
                base = Segment(
                    name,
                    (seg.poses[0], seg.poses[-1]),
                    (seg.q_path[0], seg.q_path[-1]),
                    seg.duration,
                    seg.scaling,
                )
                say(f"dry run round {round_ + 1}: {name}: {why}; {pieces} IK-continued pieces of the line")
                segments[name] = _cartesian_segment(model, name, base, pieces, cfg.plan_min_joint_margin)
                _rechain(model, segments, name)
            else:
                say(f"dry run round {round_ + 1}: {name}: {why}; {pieces} screw pieces")
                segments[name] = _joint_path_segment(
                    model, name, seg.q_path[0], seg.q_path[-1], pieces, seg.duration, seg.scaling
                )
            refined[name] = pieces
        plan = build(segments)
    raise PlanError("dry run", f"still outside the bounds after {_MAX_ROUNDS} rounds")


def _rechain(model: ArmModel, segments: dict[str, Segment], name: str) -> None:
    """The segment after ``name`` starts where ``name`` now ends (its joints may have moved)."""
    order = [n for n in STEP_NAMES if n in segments]
    i = order.index(name)
    if i + 1 >= len(order):
        return
    nxt = segments[order[i + 1]]
    q_end = segments[name].q_path[-1]
    if nxt.pieces > 1 or order[i + 1] in ("home", "return"):
        segments[order[i + 1]] = _joint_path_segment(
            model, nxt.name, q_end, nxt.q_path[-1], max(nxt.pieces, 8), nxt.duration, nxt.scaling
        )
    else:
        segments[order[i + 1]] = Segment(
            nxt.name, nxt.poses, (q_end, nxt.q_path[-1]), nxt.duration, nxt.scaling
        )


@dataclass
class _Verdicts:
    """Per-segment outcome of a dry run, in the order the segments ran."""

    order: list[str]
    bad: dict[str, str]
    slow: dict[str, float]

    def first_failures(self) -> list[tuple[str, str]]:
        out, previous_bad = [], False
        for name in self.order:
            if name in self.bad and not previous_bad:
                out.append((name, self.bad[name]))
            previous_bad = name in self.bad
        return out


def _judge(result: RunResult, cfg: SupervisorConfig) -> _Verdicts:
    bad: dict[str, str] = {}
    slow: dict[str, float] = {}
    for name, st in result.segment_stats.items():
        share = st.speed_share / cfg.velocity_share
        if share > 1.0:
            slow[name] = share
        if st.position_error > cfg.plan_max_position_error or st.rotation_error > cfg.plan_max_rotation_error:
            bad[name] = (
                f"tracking error {st.position_error * 1000:.2f} mm / {st.rotation_error * 1000:.1f} mrad"
            )
        elif st.min_margin < cfg.plan_min_joint_margin:
            bad[name] = f"joint margin {math.degrees(st.min_margin):.2f}°"
        elif st.interventions > 0:
            bad[name] = f"the safety layer changed {st.interventions} commands"
    order = list(result.segment_stats)
    if result.fault is not None and order:
        bad[order[-1]] = f"{result.fault.code}: {result.fault.message}"
    return _Verdicts(order, bad, slow)
