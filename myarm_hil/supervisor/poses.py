"""The planner's waypoint choice: IK seeding, the tool-yaw scan and the insertion-depth search.

1. The tool's rotation about its axis at the grasp and the cube's turn at the place range over
   the cube's 90° symmetries; the feasible pairs are ranked by their worst-joint margin over
   every waypoint (:meth:`PoseSearch.candidates`), and the planner tries them in that order.
2. ``insertion_depth = "auto"`` becomes the deepest depth whose place pose keeps
   ``insertion_margin`` of joint margin (the cube centred in the hole is out of reach of the
   default robot file within its joint limits).
3. Every waypoint must have an IK solution inside the joint limits with the required margin;
   otherwise the plan is refused naming the waypoint and the rule it fails: reach, the joint
   limits, or the margin rule with the best margin found and its joint (:class:`UnreachableError`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import UnreachableError
from myarm_hil.kinematics.arm import ArmModel, joint_transforms
from myarm_hil.kinematics.ik import IKResult, IKStatus, ik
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
# Random restarts of the search that tells "outside the limits" from "inside, short of the
# margin" for a refusal's message (only on the way to a refusal).
_WIDE_RESTARTS = 80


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
    """A chain of waypoint solutions, or the waypoint that failed, its pose, seed and IK result."""

    ok: bool
    q: dict[str, Array]
    margin: float
    failed: str = ""
    failure: tuple[Array, Array, IKResult] | None = None


@dataclass
class _Planning:
    """One planning call: the geometry checks and its IK results per pose (the same place
    pose recurs for every yaw pair that differs by a whole turn about the insertion axis)."""

    safety: SafetyContext
    cache: dict[tuple[bytes, float, bool], IKResult] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Candidate:
    """One feasible choice at the first insertion depth: the yaws [rad], the worst waypoint
    margin [rad] that ranks it (the margin rule's measure), and its IK solutions."""

    grasp_yaw: float
    place_yaw: float
    margin: float
    q: dict[str, Array]

    @property
    def label(self) -> str:
        return f"grasp {math.degrees(self.grasp_yaw):.0f}°, place {math.degrees(self.place_yaw):.0f}°"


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
        seed = qs[seed_of(name)] if seed_of(name) in qs else solved[seed_of(name)]
        r = _solve(pc, poses.tool[name], seed, margins[name], thorough=thorough)
        if not r.ok:
            return _Chain(False, qs, -math.inf, name, (poses.tool[name], seed, r))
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
) -> tuple[list[Candidate], str, str]:
    """Every (grasp yaw, place yaw) pair at insertion depth ``depth`` [m]: the feasible ones, best
    margin first (ties in scan order), and the waypoint that failed furthest along the solving
    order with why."""
    home = {"home": pc.safety.model.home_q}
    found: list[Candidate] = []
    failure: tuple[tuple[int, bool, float], _Chain, str] | None = None  # the furthest, the closest
    for gy in yaws[0]:
        poses = task_poses(scene, gy, 0.0, depth)
        g = _chain(pc, poses, GRASP_SIDE, home, margins, thorough=thorough)
        if not g.ok:
            rank = _failure_rank(GRASP_SIDE.index(g.failed), g)
            if failure is None or rank > failure[0]:
                failure = (rank, g, "")
            continue
        for py in yaws[1]:
            poses = task_poses(scene, gy, py, depth)
            p = _chain(pc, poses, PLACE_SIDE, g.q, margins, thorough=thorough)
            if not p.ok:
                rank = _failure_rank(len(GRASP_SIDE) + PLACE_SIDE.index(p.failed), p)
                if failure is None or rank > failure[0]:
                    failure = (rank, p, f" (insertion depth {depth * 1000:.1f} mm)")
                continue
            found.append(Candidate(gy, py, min(g.margin, p.margin), {**g.q, **p.q}))
    found.sort(key=lambda c: -round(c.margin, 9))
    if failure is None or failure[1].failure is None:
        return found, "", ""
    T, seed, r = failure[1].failure
    why = _rule_reason(pc.safety.model, T, seed, margins[failure[1].failed], r) if thorough else r.reason
    return found, failure[1].failed, f"tool at {_fmt_pose(T)}{failure[2]}: {why}"


def _failure_rank(index: int, chain: _Chain) -> tuple[int, bool, float]:
    """Failures compare by how far along the solving order they got, then by how close their IK
    came: converged short of the margin before not converged, then by the margin."""
    assert chain.failure is not None
    r = chain.failure[2]
    return index, r.status is IKStatus.MARGIN, r.margin if math.isfinite(r.margin) else -math.inf


def _rule_reason(model: ArmModel, T: Array, seed: Array, margin: float, r: IKResult) -> str:
    """Why no solution with ``margin`` [rad] exists at T, naming the rule and its number: reach,
    the joint limits, or the margin rule with the best margin found inside the limits and the
    joint that sets it. A wider search (more restarts, for the largest margin alone) tells the
    last two apart."""
    if r.status is IKStatus.OUT_OF_REACH:
        return f"reach: {r.reason}"
    rule = f"the {math.degrees(margin):.1f}° joint margin rule"
    wide = ik(model, T, [seed, r.q], restarts=_WIDE_RESTARTS, min_margin=margin)
    if wide.ok:  # more restarts than the planner's own search found one: say so, not "none"
        return (
            f"the planner's seeded search found no solution with {math.degrees(margin):.1f}° of joint "
            f"margin, a wider one keeps {math.degrees(wide.margin):.2f}° ({_worst_joint(model, wide.q)})"
        )
    found = [x for x in (wide, r) if x.status is IKStatus.MARGIN]
    if found:
        best = max(found, key=lambda x: x.margin)
        return (
            f"{rule}: solutions inside the joint limits keep at most {math.degrees(best.margin):.2f}° "
            f"({_worst_joint(model, best.q)})"
        )
    return f"joint limits: {r.reason}"


def _worst_joint(model: ArmModel, q: Array) -> str:
    m = np.minimum(q - model.q_min, model.q_max - q)
    i = int(np.argmin(m))
    return f"J{i + 1} at {math.degrees(q[i]):.1f}°, {math.degrees(m[i]):.2f}° from its limit"


class PoseSearch:
    """The waypoint choice for one planning call: the ranked candidates (:meth:`candidates`) and,
    for the one tried, its poses at the insertion depth (:meth:`resolve`). IK results are cached
    across both (the same pose recurs among candidates)."""

    def __init__(self, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> None:
        self.pc = _Planning(SafetyContext.build(model, scene, cfg))
        self.scene = scene
        self.margins = dict.fromkeys(WAYPOINTS, cfg.plan_min_joint_margin)
        self.margins["place"] = scene.insertion_margin
        self.depth0 = (
            scene.insertion_depth if scene.insertion_depth is not None else scene.min_insertion_depth
        )
        self.yaws = (
            YAWS if scene.grasp_yaw is None else (scene.grasp_yaw,),
            YAWS if scene.place_yaw is None else (scene.place_yaw,),
        )

    def candidates(self) -> list[Candidate]:
        """Every feasible yaw pair at the first depth, largest worst-waypoint margin first.

        Raises UnreachableError naming the waypoint that failed furthest along the solving order
        and the rule it failed (reach, the joint limits, or the margin rule with the best margin
        found and its joint)."""
        found, _, _ = _scan(self.pc, self.scene, self.margins, self.depth0, self.yaws, thorough=False)
        if found:
            return found
        found, name, reason = _scan(self.pc, self.scene, self.margins, self.depth0, self.yaws, thorough=True)
        if not found:
            tried = "every tool yaw" if len(self.yaws[0]) * len(self.yaws[1]) > 1 else "the configured yaws"
            raise UnreachableError(name, f"{reason} (tried {tried})")
        return found

    def resolve(self, c: Candidate, rank: int) -> tuple[TaskPoses, dict[str, Array], list[str]]:
        """The poses, IK solutions and notes of candidate ``c`` (``rank`` 0 = the best margin), at
        the automatic insertion depth when the scene asks for it. Raises UnreachableError."""
        gy, py, qs = c.grasp_yaw, c.place_yaw, dict(c.q)
        why = (
            "the largest worst-waypoint joint margin of the cube's 90° symmetries"
            if rank == 0
            else f"the candidate ranked {rank + 1} by worst-waypoint joint margin (those before failed)"
        )
        notes = [
            f"tool yaw {math.degrees(gy):.0f}° at the grasp and cube turn {math.degrees(py):.0f}° at the "
            f"place: {why} ({math.degrees(c.margin):.1f}° at insertion depth {self.depth0 * 1000:.1f} mm)"
        ]
        depth = self.depth0
        if self.scene.insertion_depth is None:
            depth = _deepen(self.pc, self.scene, gy, py, qs, self.depth0, notes)
        return task_poses(self.scene, gy, py, depth), qs, notes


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
    margin = pc.safety.cfg.plan_min_joint_margin
    for name in PLACE_SIDE[1:]:
        T, seed = poses.tool[name], qs[seed_of(name)]
        r = _solve(pc, T, seed, margin, thorough=True)
        if not r.ok:
            why = _rule_reason(pc.safety.model, T, seed, margin, r)
            raise UnreachableError(
                name, f"tool at {_fmt_pose(T)} (insertion depth {depth * 1000:.1f} mm): {why}"
            )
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
    T_lo = task_poses(scene, gy, py, lo).tool["place"]
    r_lo = _solve(pc, T_lo, seed, margin)
    if not r_lo.ok:
        why = _rule_reason(pc.safety.model, T_lo, seed, margin, r_lo)
        raise UnreachableError("place", f"at the minimum insertion depth {lo * 1000:.1f} mm: {why}")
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
