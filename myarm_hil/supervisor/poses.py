"""The planner's waypoint choice: IK seeding, the tool-yaw scan and the insertion-depth search.

1. The tool's rotation about its axis at the grasp and the cube's turn at the place are chosen
   among the cube's 90° symmetries for the largest worst-joint margin over every waypoint.
2. ``insertion_depth = "auto"`` becomes the deepest depth whose place pose keeps
   ``insertion_margin`` of joint margin (the cube centred in the hole is out of reach of the
   default robot file within its joint limits).
3. Every waypoint must have an IK solution inside the joint limits with the required margin;
   otherwise the plan is refused naming the waypoint and why (:class:`UnreachableError`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import UnreachableError
from myarm_hil.kinematics.arm import ArmModel, joint_transforms
from myarm_hil.kinematics.ik import IKResult, ik
from myarm_hil.kinematics.lie import Array
from myarm_hil.supervisor.safety import SafetyContext, body_clearance
from myarm_hil.supervisor.scene import TaskPoses, centred_depth, task_poses
from myarm_hil.task import WAYPOINTS, seed_of, step

YAWS = (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)

# One radian of joint margin is worth this many metres of clearance from the table and box.
_CLEARANCE_WEIGHT = 10.0
# A joint margin (or weighted clearance) beyond this earns nothing more [rad].
_ENOUGH_MARGIN = math.radians(12.0)
# Cost per radian of distance from the previous waypoint's configuration.
_SEED_COST = 0.05


def _solving_order() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The waypoints in the order they are solved, each after the one that seeds it (depth first
    from home, in task order): those set from the cube (the grasp side: the grasp's yaw alone
    moves them), then those set from the hole (the place side, moved by the place's yaw too)."""
    order: list[str] = []

    def visit(name: str) -> None:
        for w in WAYPOINTS:
            if seed_of(w) == name:
                order.append(w)
                visit(w)

    visit("home")
    return (
        tuple(n for n in order if not step(n).by_hole),
        tuple(n for n in order if step(n).by_hole),
    )


GRASP_SIDE, PLACE_SIDE = _solving_order()


@dataclass(frozen=True)
class _Chain:
    ok: bool
    q: dict[str, Array]
    margin: float
    failed: str = ""
    reason: str = ""


@dataclass
class _Planning:
    """One planning call: the geometry checks and its IK results per pose (the same place
    pose recurs for every yaw pair that differs by a whole turn about the insertion axis)."""

    safety: SafetyContext
    cache: dict[tuple[bytes, float, bool], IKResult] = field(default_factory=dict)


@dataclass(frozen=True)
class _Best:
    """The scan's best choice: its worst waypoint margin [rad], the yaws [rad], the solutions."""

    score: float
    grasp_yaw: float
    place_yaw: float
    q: dict[str, Array]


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
    solved: dict[str, Array],
    margins: dict[str, float],
    *,
    thorough: bool = False,
) -> _Chain:
    """IK of the named waypoints in order, each seeded from its seed's solution (in ``solved``
    or solved before it in ``names``)."""
    qs: dict[str, Array] = {}
    worst = math.inf
    for name in names:
        seed = qs.get(seed_of(name))
        r = _solve(
            pc,
            poses.tool[name],
            solved[seed_of(name)] if seed is None else seed,
            margins[name],
            thorough=thorough,
        )
        if not r.ok:
            return _Chain(False, qs, -math.inf, name, r.reason)
        qs[name] = r.q
        worst = min(worst, r.margin)
    return _Chain(True, qs, worst)


def _fmt_pose(T: Array) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in T[:3, 3]) + ")"


def _scan(
    pc: _Planning,
    scene: SceneConfig,
    margins: dict[str, float],
    depth: float,
    yaws: tuple[tuple[float, ...], tuple[float, ...]],
    *,
    thorough: bool,
) -> tuple[_Best | None, str, str]:
    """Every (grasp yaw, place yaw) pair at insertion depth ``depth`` [m]: the best, or None and
    the waypoint that failed furthest along the solving order with why."""
    home = {"home": pc.safety.model.home_q}
    best: _Best | None = None
    failure: tuple[int, str, str] = (-1, "", "")
    for gy in yaws[0]:
        poses = task_poses(scene, gy, 0.0, depth)
        g = _chain(pc, poses, GRASP_SIDE, home, margins, thorough=thorough)
        if not g.ok:
            where = f"tool at {_fmt_pose(poses.tool[g.failed])}: {g.reason}"
            failure = max(failure, (GRASP_SIDE.index(g.failed), g.failed, where))
            continue
        for py in yaws[1]:
            poses = task_poses(scene, gy, py, depth)
            p = _chain(pc, poses, PLACE_SIDE, g.q, margins, thorough=thorough)
            if not p.ok:
                where = (
                    f"tool at {_fmt_pose(poses.tool[p.failed])} (insertion depth "
                    f"{depth * 1000:.1f} mm): {p.reason}"
                )
                failure = max(failure, (len(GRASP_SIDE) + PLACE_SIDE.index(p.failed), p.failed, where))
                continue
            score = min(g.margin, p.margin)
            if best is None or score > best.score + 1e-9:
                best = _Best(score, gy, py, {**g.q, **p.q})
    return best, failure[1], failure[2]


def choose_poses(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> tuple[TaskPoses, dict[str, Array], list[str]]:
    """Pick the yaws and the insertion depth; return the poses, their IK solutions and notes.

    Raises UnreachableError naming the waypoint that has no solution with the required margin.
    """
    pc = _Planning(SafetyContext.build(model, scene, cfg))
    margins = dict.fromkeys(WAYPOINTS, cfg.plan_min_joint_margin)
    margins["place"] = scene.insertion_margin
    depth0 = scene.insertion_depth if scene.insertion_depth is not None else scene.min_insertion_depth
    grasp_yaws = YAWS if scene.grasp_yaw is None else (scene.grasp_yaw,)
    place_yaws = YAWS if scene.place_yaw is None else (scene.place_yaw,)
    best, _, _ = _scan(pc, scene, margins, depth0, (grasp_yaws, place_yaws), thorough=False)
    if best is None:
        best, name, reason = _scan(pc, scene, margins, depth0, (grasp_yaws, place_yaws), thorough=True)
        if best is None:
            tried = "every tool yaw" if len(grasp_yaws) * len(place_yaws) > 1 else "the configured yaws"
            raise UnreachableError(name, f"{reason} (tried {tried})")
    gy, py, qs = best.grasp_yaw, best.place_yaw, best.q
    notes = [
        f"tool yaw {math.degrees(gy):.0f}° at the grasp and cube turn {math.degrees(py):.0f}° at the place: "
        f"the largest worst-waypoint joint margin of the cube's 90° symmetries "
        f"({math.degrees(best.score):.1f}° at insertion depth {depth0 * 1000:.1f} mm)"
    ]
    depth = depth0
    if scene.insertion_depth is None:
        depth = _deepen(pc, scene, gy, py, qs, depth0, notes)
    return task_poses(scene, gy, py, depth), qs, notes


def _deepen(
    pc: _Planning,
    scene: SceneConfig,
    gy: float,
    py: float,
    qs: dict[str, Array],
    depth0: float,
    notes: list[str],
) -> float:
    """The automatic insertion depth [m] from ``depth0`` on: the place side's solutions in ``qs``
    are replaced by those at that depth, and a note says why it is not centred."""
    depth, q_place = _deepest(pc, scene, gy, py, qs["place"], depth0, scene.insertion_margin)
    qs["place"] = q_place
    # The rest of the place side again, from the deeper place (one branch for the insertion).
    poses = task_poses(scene, gy, py, depth)
    for name in PLACE_SIDE[1:]:
        r = _solve(
            pc, poses.tool[name], qs[seed_of(name)], pc.safety.cfg.plan_min_joint_margin, thorough=True
        )
        if not r.ok:
            raise UnreachableError(name, f"tool at {_fmt_pose(poses.tool[name])}: {r.reason}")
        qs[name] = r.q
    centred = centred_depth(scene)
    if depth < centred - 1e-6:
        notes.append(
            f"insertion depth {depth * 1000:.1f} mm (centred would be {centred * 1000:.1f} mm): "
            f"deeper leaves less than {math.degrees(scene.insertion_margin):.1f}° of joint margin "
            f"({_worst_joint_text(pc.safety.model, scene, gy, py, depth + 1e-3, q_place)} "
            f"at {depth * 1000 + 1:.1f} mm)"
        )
    return depth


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
    depth = math.floor(lo * 1e4) / 1e4  # whole tenths of a millimetre, as the notes print it
    r = _solve(pc, task_poses(scene, gy, py, depth).tool["place"], best_q, margin)
    return (depth, r.q) if r.ok else (lo, best_q)
