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

The search is batched (:func:`~myarm_hil.kinematics.ik.ik_batch`): every yaw candidate's pose of
one waypoint level, with all its starts, in one Newton run, their best solutions widened in one
walk; the depth search tries a grid of depths per batch. The search on the way to a refusal
(more restarts, the rule's reason) stays one pose at a time.
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import UnreachableError
from myarm_hil.kinematics.arm import ArmModel, joint_transforms
from myarm_hil.kinematics.ik import (
    FIRST_GUESS,
    IKBatch,
    IKResult,
    IKStatus,
    ik,
    ik_batch,
    reach_check,
    surely_in_reach,
    widen_margin_batch,
)
from myarm_hil.kinematics.lie import Array
from myarm_hil.supervisor.safety import SafetyContext, body_clearance, body_clearance_batch
from myarm_hil.supervisor.scene import TaskPoses, centred_depth, insertion_axis, task_poses
from myarm_hil.task import WAYPOINTS, seed_of, step

YAWS = (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)

# One radian of joint margin is worth this many metres of clearance from the table and box.
_CLEARANCE_WEIGHT = 10.0
# A joint margin (or weighted clearance) beyond this earns nothing more [rad].
_ENOUGH_MARGIN = math.radians(12.0)
# Cost per radian of distance from the previous waypoint's configuration.
_SEED_COST = 0.05
# Newton steps from each start of the batched search (see _solve_new).
_START_STEPS = 12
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
    poses: dict[tuple[float, float, float], TaskPoses] = field(default_factory=dict)

    def task_poses(self, scene: SceneConfig, gy: float, py: float, depth: float) -> TaskPoses:
        """:func:`task_poses`, once per (yaws, depth) of the call (the scan's grasp side and the
        depth search meet those of the place side again)."""
        key = (gy, py, depth)
        if key not in self.poses:
            self.poses[key] = task_poses(scene, gy, py, depth)
        return self.poses[key]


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


def _pose_key(T: Array) -> bytes:
    """The IK cache's key of the pose T: rounded to 1e-9, with −0.0 made 0.0 (the same pose
    reached by two yaw pairs a whole turn apart differs in the sign of its zeros)."""
    return (T.round(9) + 0.0).tobytes()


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

    key = (_pose_key(T), round(margin, 9), thorough)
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


# The last joint's turns of the starts (the tool's own axis), as _solve adds them.
_TURNS = np.array([k * 0.5 * math.pi for k in range(4)])


def _scores(ctx: SafetyContext, Q: Array, C: Array) -> Array:
    """:func:`_solve`'s score of configurations Q (m, n) with joint-major chains C
    (n + 2, m, 4, 4): min(joint margin, clearance·w, enough), every row at once."""
    model = ctx.model
    margin = np.minimum(Q - model.q_min, model.q_max - Q).min(axis=1)
    clear = _CLEARANCE_WEIGHT * body_clearance_batch(ctx, C[:-1].transpose(1, 0, 2, 3))
    out: Array = np.minimum(np.minimum(margin, clear), _ENOUGH_MARGIN)
    return out


@dataclass(frozen=True, eq=False)
class _Widened:
    """A converged solution after its self-motion walk: q, joint margin [rad], score, errors."""

    q: Array
    margin: float
    score: float
    position_error: float
    rotation_error: float


def _solve_batch(pc: _Planning, Ts: list[Array], seeds: list[Array], margins: list[float]) -> list[IKResult]:
    """:func:`_solve` (not thorough) of every (T, seed, margin) at once, through the same cache:
    a pose already solved, or met earlier in the list, is not solved again."""
    keys = [(_pose_key(T), round(m, 9), False) for T, m in zip(Ts, margins, strict=True)]
    todo: dict[tuple[bytes, float, bool], int] = {}
    for i, key in enumerate(keys):
        if key not in pc.cache and key not in todo:
            todo[key] = i
    if todo:
        new = list(todo.values())
        solved = _solve_new(pc, [Ts[i] for i in new], [seeds[i] for i in new], [margins[i] for i in new])
        pc.cache.update(zip(todo, solved, strict=True))
    return [pc.cache[key] for key in keys]


def _solve_new(pc: _Planning, Ts: list[Array], seeds: list[Array], margins: list[float]) -> list[IKResult]:
    """:func:`_solve`'s search for every target at once, with the same candidates and choices.

    Newton runs (``_START_STEPS``) from each target's four starts and :data:`FIRST_GUESS` (the
    retry each of ``_solve``'s ik calls makes) in one batch; the two best converged by score less
    the seed cost walk their self-motion in one batch, then, for the targets whose choice needs
    them, the solutions its fallbacks would widen (from FIRST_GUESS when it converged within the
    10 steps of the widening call's retry; from the seed, start 0) in a second; then each
    target's choice in ``_solve``'s order.
    """
    ctx = pc.safety
    model = ctx.model
    n = model.n
    out: list[IKResult | None] = [None] * len(Ts)
    live = []
    inside = surely_in_reach(model, np.array(Ts)).tolist()
    for i, T in enumerate(Ts):
        far = "" if inside[i] else reach_check(model, T)
        if far:
            home = np.clip(model.home_q, model.q_min, model.q_max)
            out[i] = IKResult(IKStatus.OUT_OF_REACH, home, math.inf, math.inf, -math.inf, 0, 0, far)
        else:
            live.append(i)
    if not live:
        return [r for r in out if r is not None]
    S = np.array([seeds[i] for i in live])
    fg = n == FIRST_GUESS.size
    k = 5 if fg else 4  # rows per target: the four starts, then FIRST_GUESS
    starts = np.repeat(S[:, None, :], k, axis=1)
    starts[:, :4, -1] = (S[:, -1:] + _TURNS + math.pi) % (2.0 * math.pi) - math.pi
    if fg:
        starts[:, 4] = FIRST_GUESS
    starts = np.clip(starts, model.q_min, model.q_max)
    T_rows = np.repeat(np.array([Ts[i] for i in live]), k, axis=0)
    # 12 Newton steps: the batch runs as long as its slowest row, and the rows that do not
    # converge creep (pressed against a limit) to the end. Of the starts that converge on the
    # tests' scenes 99.4 % take 2–11 and none more than 17; those few late ones never made a
    # choice (the same candidates and solutions as with 25, which cost a fifth more, 50 still more).
    res = ik_batch(model, T_rows, starts.reshape(-1, n), max_iterations=_START_STEPS)
    conv = res.converged
    value = np.full(len(conv), -math.inf)
    c = np.flatnonzero(conv)
    if c.size:
        seed_cost = _SEED_COST * np.sqrt(((res.q[c] - np.repeat(S, k, axis=0)[c]) ** 2).sum(axis=1))
        value[c] = _scores(ctx, res.q[c], res.chains[:, c]) - seed_cost
    # What _solve would widen, per target: its two best, then its fallbacks' solutions.
    plans: list[tuple[list[int], int | None, list[int]]] = []
    for j in range(len(live)):
        base = j * k
        fg_row = base + 4 if fg and conv[base + 4] else None
        found = [base + s if conv[base + s] else fg_row for s in range(4)]
        top = sorted((r for r in found if r is not None), key=lambda r: -value[r])[:2]
        retry = fg_row if fg_row is not None and res.iterations[fg_row] < 10 else None
        fallback = [r for r in (base if conv[base] else None, fg_row) if r is not None]
        plans.append((top, retry, fallback))
    widened: dict[int, _Widened] = {}  # Newton row → its solution moved along the self-motion
    # The two best first; _choose looks at the retry only for a best row short of the margin and
    # at the fallbacks only when no best row keeps it, so those walk (in a second batch) only then.
    _widen(ctx, T_rows, res, [r for top, _, _ in plans for r in top], widened)
    later: list[int] = []
    for j, (top, retry, fallback) in enumerate(plans):
        keep = [widened[r].margin >= margins[live[j]] for r in top]
        if not all(keep) or not top:
            later.extend(r for r in (retry, *(fallback if not any(keep) else ())) if r is not None)
    _widen(ctx, T_rows, res, later, widened)
    for j, i in enumerate(live):
        top, retry, fallback = plans[j]
        out[i] = _choose(model, res, widened, top, retry, fallback, margins[i], j * k, k)
    return [r for r in out if r is not None]


def _widen(
    ctx: SafetyContext, T_rows: Array, res: IKBatch, rows: list[int], out: dict[int, _Widened]
) -> None:
    """The Newton solutions res.q[r] of ``rows`` not yet in ``out`` walked along their
    self-motion in one batch (:func:`widen_margin_batch`, to :func:`_scores`), into ``out``."""
    walk = list(dict.fromkeys(r for r in rows if r not in out))
    if not walk:
        return
    model = ctx.model
    x = np.array(walk)
    start = IKBatch(
        res.q[x],
        res.converged[x],
        res.iterations[x],
        res.position_error[x],
        res.rotation_error[x],
        res.chains[:, x],
    )
    w = widen_margin_batch(
        model, T_rows[x], start.q, lambda Q, C: _scores(ctx, Q, C), ceiling=_ENOUGH_MARGIN, start=start
    )
    sc = _scores(ctx, w.q, w.chains).tolist()
    jm = np.minimum(w.q - model.q_min, model.q_max - w.q).min(axis=1).tolist()
    ep, er = w.position_error.tolist(), w.rotation_error.tolist()
    for i, r in enumerate(walk):
        out[r] = _Widened(w.q[i], jm[i], sc[i], ep[i], er[i])


def _choose(
    model: ArmModel,
    res: IKBatch,
    widened: dict[int, _Widened],
    top: list[int],
    retry: int | None,
    fallback: list[int],
    margin: float,
    base: int,
    k: int,
) -> IKResult:
    """One target's result from its widened rows, as :func:`_solve` picks it: of the two best,
    each or else its FIRST_GUESS retry, the best score that keeps ``margin``; failing that, the
    seed's (start 0's) or FIRST_GUESS's solution that keeps it; else why not."""

    def keeps(r: int | None) -> bool:
        return r is not None and widened[r].margin >= margin

    def score(r: int) -> float:
        return widened[r].score

    best: int | None = None
    for r in top:
        pick = r if keeps(r) else retry if keeps(retry) else None
        if pick is not None and (best is None or score(pick) > score(best)):
            best = pick
    if best is None:
        best = next((r for r in fallback if keeps(r)), None)
    iterations = int(res.iterations[base : base + k].sum())
    if best is not None:
        w = widened[best]
        return IKResult(IKStatus.CONVERGED, w.q, w.position_error, w.rotation_error, w.margin, k, iterations)
    if fallback:  # converged, short of the margin: the best score of the fallback's solutions
        w = widened[max(fallback, key=score)]
        why = f"best joint margin {math.degrees(w.margin):.2f}° < required {math.degrees(margin):.2f}°"
        return IKResult(
            IKStatus.MARGIN, w.q, w.position_error, w.rotation_error, w.margin, k, iterations, why
        )
    miss = res.position_error[base : base + k] + res.rotation_error[base : base + k]
    r = base + int(np.argmin(miss))
    q = res.q[r]
    ep, er = float(res.position_error[r]), float(res.rotation_error[r])
    why = f"no solution inside the joint limits from the seeded starts (closest: {ep * 1000:.1f} mm away)"
    jm = float(np.min(np.minimum(q - model.q_min, model.q_max - q)))
    return IKResult(IKStatus.NOT_CONVERGED, q, ep, er, jm, k, iterations, why)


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


def _waves(names: tuple[str, ...]) -> list[tuple[str, ...]]:
    """``names`` in groups, each waypoint in the group after its seed's (one batch per group):
    the place side's semi_final and retreat both start from the place."""
    level: dict[str, int] = {}
    for name in names:
        level[name] = level.get(seed_of(name), -1) + 1
    return [tuple(n for n in names if level[n] == k) for k in range(max(level.values(), default=-1) + 1)]


def _chains(
    pc: _Planning,
    poses: list[TaskPoses],
    names: tuple[str, ...],
    solved: list[dict[str, Array]],
    margins: dict[str, float],
    *,
    thorough: bool,
) -> list[_Chain]:
    """:func:`_chain` of every ``poses[i]`` from ``solved[i]``. Thorough (on the way to a refusal):
    one after the other. Otherwise in waves (:func:`_waves`), each wave's waypoints of every
    chain in one batch; a chain's failure is its first in the order of ``names``, as
    :func:`_chain` stops there (a waypoint after it in that order may have been solved too)."""
    if thorough:
        return [_chain(pc, p, names, s, margins, thorough=True) for p, s in zip(poses, solved, strict=True)]
    done: list[dict[str, IKResult]] = [{} for _ in poses]
    seeds: dict[tuple[int, str], Array] = {}
    for wave in _waves(names):
        todo = []
        for i, name in itertools.product(range(len(poses)), wave):
            rs_i = done[i]
            if any(not r.ok and names.index(f) < names.index(name) for f, r in rs_i.items()):
                continue  # this chain failed before it
            s = seed_of(name)
            seed = rs_i[s].q if s in rs_i else solved[i].get(s)
            if seed is not None and (s not in rs_i or rs_i[s].ok):
                todo.append((i, name, seed))
        Ts = [poses[i].tool[name] for i, name, _ in todo]
        rs = _solve_batch(pc, Ts, [seed for _, _, seed in todo], [margins[name] for _, name, _ in todo])
        for (i, name, seed), r in zip(todo, rs, strict=True):
            done[i][name] = r
            seeds[i, name] = seed
    out = []
    for i, rs_i in enumerate(done):
        first = next((n for n in names if n in rs_i and not rs_i[n].ok), "")
        kept = {
            n: r.q for n, r in rs_i.items() if r.ok and (not first or names.index(n) < names.index(first))
        }
        if first:
            r = rs_i[first]
            out.append(_Chain(False, kept, -math.inf, first, (poses[i].tool[first], seeds[i, first], r)))
        else:
            out.append(_Chain(True, kept, min((r.margin for r in rs_i.values()), default=math.inf)))
    return out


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
    order with why. The grasp side of every grasp yaw is solved first, then the place side of
    every pair whose grasp side holds (:func:`_chains`: in batches unless ``thorough``)."""
    home = {"home": pc.safety.model.home_q}
    g_poses = [pc.task_poses(scene, gy, 0.0, depth) for gy in yaws[0]]
    grasp = _chains(pc, g_poses, GRASP_SIDE, [home] * len(g_poses), margins, thorough=thorough)
    pairs = [(g, gy, py) for g, gy in zip(grasp, yaws[0], strict=True) if g.ok for py in yaws[1]]
    p_poses = [pc.task_poses(scene, gy, py, depth) for _, gy, py in pairs]
    p_solved = [g.q for g, _, _ in pairs]
    place = iter(_chains(pc, p_poses, PLACE_SIDE, p_solved, margins, thorough=thorough))
    found: list[Candidate] = []
    failure: tuple[tuple[int, bool, float], _Chain, str] | None = None  # the furthest, the closest
    for g, gy in zip(grasp, yaws[0], strict=True):  # in scan order: the first of equal failures
        if not g.ok:
            rank = _failure_rank(GRASP_SIDE.index(g.failed), g)
            if failure is None or rank > failure[0]:
                failure = (rank, g, "")
            continue
        for py in yaws[1]:
            p = next(place)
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
    # The wider search's count and closest miss (it started from the planner's closest).
    return f"joint limits: {(wide if wide.status is IKStatus.NOT_CONVERGED else r).reason}"


def _worst_joint(model: ArmModel, q: Array) -> str:
    m = np.minimum(q - model.q_min, model.q_max - q)
    i = int(np.argmin(m))
    return f"J{i + 1} at {math.degrees(q[i]):.1f}°, {math.degrees(m[i]):.2f}° from its limit"


class PoseSearch:
    """The waypoint choice for one planning call: the ranked candidates (:meth:`candidates`) and,
    for the one tried, its poses at the insertion depth (:meth:`resolve`). IK results are cached
    across both (the same pose recurs among candidates)."""

    def __init__(
        self, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, *, resolution: float = 0.0
    ) -> None:
        """``resolution`` [rad]: the backend's position step (:attr:`Dynamics.resolution`). The
        place keeps that much more than ``insertion_margin``: on such a backend the arm holds a
        waypoint to a step either side, and the place is the search's edge."""
        self.pc = _Planning(SafetyContext.build(model, scene, cfg))
        self.scene = scene
        self.margins = dict.fromkeys(WAYPOINTS, cfg.plan_min_joint_margin)
        self.place_margin = scene.insertion_margin + resolution
        self.margins["place"] = self.place_margin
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
            depth = _deepen(self.pc, self.scene, gy, py, qs, self.depth0, notes, self.place_margin)
        return self.pc.task_poses(self.scene, gy, py, depth), qs, notes


def _deepen(
    pc: _Planning,
    scene: SceneConfig,
    gy: float,
    py: float,
    qs: dict[str, Array],
    depth0: float,
    notes: list[str],
    place_margin: float,
) -> float:
    """The automatic insertion depth [m] from ``depth0`` on, the place keeping ``place_margin``
    [rad]: the place side's solutions in ``qs`` are replaced by those at that depth, and a note
    says why it is not centred."""
    depth, q_place, failed = _deepest(pc, scene, gy, py, qs["place"], depth0, place_margin)
    qs["place"] = q_place
    # The rest of the place side again, from the deeper place (one branch for the insertion);
    # from a waypoint the quick search missed on, the thorough one before a refusal.
    poses = pc.task_poses(scene, gy, py, depth)
    margin = pc.safety.cfg.plan_min_joint_margin
    rest = PLACE_SIDE[1:]
    chain = _chains(pc, [poses], rest, [qs], dict.fromkeys(rest, margin), thorough=False)[0]
    qs.update(chain.q)
    for name in rest[rest.index(chain.failed) :] if not chain.ok else ():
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
        # The search's first depth past the margin says what gives out there (no solve of its own).
        at = (
            ""
            if failed is None
            else f" ({_limit_text(pc.safety.model, failed[1])} at {failed[0] * 1000:.1f} mm)"
        )
        notes.append(
            f"insertion depth {depth * 1000:.1f} mm (centred would be {centred * 1000:.1f} mm): "
            f"deeper leaves less than {_degrees(place_margin, scene.insertion_margin)} of joint margin{at}"
        )
    return depth


def _degrees(margin: float, asked: float) -> str:
    """A margin [rad] as the notes print it: one decimal, two where a backend's step was added
    to the one asked for (2.01°, not 2.0°)."""
    return f"{math.degrees(margin):.1f}°" if margin == asked else f"{math.degrees(margin):.2f}°"


def _limit_text(model: ArmModel, r: IKResult) -> str:
    """The joint nearest its limit in a solution short of the margin, or why there is none."""
    if r.status is not IKStatus.MARGIN:
        return r.reason
    margins = np.minimum(r.q - model.q_min, model.q_max - r.q)
    i = int(np.argmin(margins))
    return f"J{i + 1} {math.degrees(float(margins[i])):.2f}° from its limit"


# Depths per batch of the insertion-depth search: the 40 mm of the default scene to whole tenths
# of a millimetre in two batches (a bisection takes eleven solves one after the other).
_DEPTH_GRID = 8


def _deepest(
    pc: _Planning,
    scene: SceneConfig,
    gy: float,
    py: float,
    seed: Array,
    lo: float,
    margin: float,
) -> tuple[float, Array, tuple[float, IKResult] | None]:
    """The deepest place pose with ``margin`` of joint margin, from ``lo`` [m] (which must keep
    it) to the centred depth: ``_DEPTH_GRID`` depths in one batch, then as many inside the
    bracket where the margin was lost (:func:`_next_depths`), until it holds no whole tenth of a
    millimetre (as the notes print depths). Each grid is seeded from the solution at its shallow
    end; the depth kept is the last before the first that fails. Returns that depth, its place
    solution, and the shallowest depth that failed with its solve (None: none did).

    Each batch also solves the waypoints :func:`_deepen` solves next from the place (those
    seeded from it, at the plan's margin), at the bracket's shallow end from its solution: when
    the batch keeps that depth (the last one does, unless it moves the depth) they are in the
    cache, and the rest of the place side needs no batch of its own for them."""
    T_lo = pc.task_poses(scene, gy, py, lo).tool["place"]
    r_lo = _solve_batch(pc, [T_lo], [seed], [margin])[0]
    if not r_lo.ok:
        why = _rule_reason(pc.safety.model, T_lo, seed, margin, r_lo)
        raise UnreachableError("place", f"at the minimum insertion depth {lo * 1000:.1f} mm: {why}")
    hi = centred_depth(scene)
    axis = insertion_axis(scene)
    depth, q, m_depth = lo, r_lo.q, r_lo.margin
    fail, m_fail = math.inf, math.nan  # the shallowest depth known to fail, and its margin
    failed: tuple[float, IKResult] | None = None  # that depth and its solve
    grid = [*_tenths(lo, lo + (hi - lo) * (_DEPTH_GRID - 1) / _DEPTH_GRID, _DEPTH_GRID - 1), hi]
    after = [n for n in PLACE_SIDE if seed_of(n) == "place"]
    while grid:
        Ts = []
        for d in grid:  # the place pose moves along the insertion axis with the depth
            T = T_lo.copy()
            T[:3, 3] += axis * (d - lo)
            Ts.append(T)
        at = pc.task_poses(scene, gy, py, depth).tool
        Ts += [at[n] for n in after]
        margins = [margin] * len(grid) + [pc.safety.cfg.plan_min_joint_margin] * len(after)
        found = _solve_batch(pc, Ts, [q] * len(Ts), margins)[: len(grid)]
        for d, r in zip(grid, found, strict=True):
            if not r.ok:
                fail, m_fail = d, r.margin if r.status is IKStatus.MARGIN else math.nan
                failed = (d, r)
                break
            depth, q, m_depth = d, r.q, r.margin
        if depth >= hi:
            break
        grid = _next_depths(depth, min(fail, hi), m_depth, m_fail, margin)
    return depth, q, failed


def _next_depths(lo: float, hi: float, m_lo: float, m_hi: float, margin: float) -> list[float]:
    """The next grid of the depth search in (lo, hi) [m], lo keeping ``margin`` with m_lo and hi
    short of it with m_hi (NaN: not known): the ``_DEPTH_GRID`` whole tenths of a millimetre
    around the depth where the margin, taken as linear in the depth between them, reaches
    ``margin`` (it changes smoothly: the bracket then holds no tenth after one batch, where the
    even spread takes two); without m_hi, :func:`_tenths`' even spread."""
    if not m_lo >= margin > m_hi:
        return _tenths(lo, hi, _DEPTH_GRID)
    every = _tenths(lo, hi, 10**6)
    cross = lo + (m_lo - margin) / (m_lo - m_hi) * (hi - lo)
    start = bisect.bisect(every, cross) - _DEPTH_GRID // 2
    start = max(0, min(start, len(every) - _DEPTH_GRID))
    return every[start : start + _DEPTH_GRID]


def _tenths(lo: float, hi: float, count: int) -> list[float]:
    """Up to ``count`` whole tenths of a millimetre [m] in (lo, hi), spread evenly (hi itself
    when it is one and more lie between)."""
    first = math.floor(lo * 1e4 + 1e-6) + 1
    last = math.ceil(hi * 1e4 - 1e-6) - 1
    between = last - first + 1
    if between <= count:
        return [i / 1e4 for i in range(first, last + 1)]
    return [(first - 1 + (j + 1) * (between + 1) // (count + 1)) / 1e4 for j in range(count)]
