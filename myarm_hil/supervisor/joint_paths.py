"""Joint paths that stay out of the table and the box: the straight joint path when it is valid,
otherwise one searched by OMPL (RRTConnect, then shortcut and smoothed) with this project's own
validity rules.

The rules, for every configuration along a path (:class:`PathRules`):

- joint limits: every joint at least ``plan_min_joint_margin`` inside its limits;
- geometry: the safety layer's own check (:func:`~myarm_hil.supervisor.safety.check_geometry`:
  links and tool above the table and out of the box with ``clearance``, tool in the workspace);
- singularity: cond(J) below ``cond_slow``, where the safety layer starts to slow the arm.

A start that breaks a rule may be left, as the safety layer lets the arm leave it: inside the
clearance without touching, farther out at every sample (:func:`~myarm_hil.supervisor.safety.
leaves_clearance`); inside the joint margin, farther in; at cond(J) ≥ ``cond_slow``, lower at
every sample. The goal must keep every rule.

A path is checked densely (:func:`path_problem`): between two samples no body point travels
more than the clearance or, farther from the obstacles, than its slack to them (a bound from
each joint's lever arm, :func:`lever_arms`), so no point comes nearer than half a clearance to
what it must clear; cond(J) is sampled at least every degree of joint travel. A searched path
keeps a second clearance from the table and the box (shortcuts run along the obstacles, and
the arm tracks its reference within ``plan_max_position_error``), and its result is checked
densely again under the rules above.

OMPL is an optional extra (``pip install 'myarm-hil[plan]'``): without it the straight path is
used when it is valid and any other case is refused saying so.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import PlanError
from myarm_hil.kinematics.arm import (
    ArmModel,
    chains,
    condition_number,
    jacobian_from_chains,
    jacobian_from_transforms,
    joint_margin,
    joint_transforms,
    lever_arms,
)
from myarm_hil.kinematics.lie import Array
from myarm_hil.supervisor.safety import (
    Limit,
    SafetyContext,
    body_clearance,
    body_clearance_batch,
    check_geometry,
    in_clearance,
    leaves_clearance,
)

# The search: OMPL's seed (plans are deterministic), how many configurations it may check, and a
# wall-clock cap [s] far above what that budget takes, so that the budget, not the clock, decides.
SEED = 17
CHECK_BUDGET = 20_000
TIME_CAP = 120.0
# Searches when the result fails the dense check, each checking its edges twice as finely.
_ATTEMPTS = 3
# The search checks its edges every this much joint travel [rad] (Euclidean) at first; the
# result is then checked densely (above).
_SEARCH_STEP = math.radians(1.0)
# The most joint travel [rad] between two samples of a checked path, for cond(J), which has no
# bound like the geometry's slack.
_COND_STEP = math.radians(1.0)
# A searched path's pieces [rad] (Euclidean joint travel): short enough that cutting the
# smoothed corners between them stays within the rules (checked).
_PIECE = math.radians(4.0)
# RRTConnect's longest edge [rad]: short edges spend the budget on exploring, not on checking.
_RANGE = 0.5
INSTALL_HINT = "pip install 'myarm-hil[plan]'"


@dataclass(frozen=True)
class JointPath:
    """A joint path [rad] through ``waypoints``, first ``q_a``, last ``q_b``: the straight path's
    two ends, or, when ``searched``, the searched path's points in pieces of one length."""

    waypoints: tuple[Array, ...]
    searched: bool = False


def have_ompl() -> bool:
    """True when OMPL's Python package can be imported."""
    return importlib.util.find_spec("ompl") is not None


@dataclass(frozen=True, eq=False)
class PathRules:
    """The validity rules of a joint path for one robot, scene and configuration (see the module
    docstring); ``ctx`` is the safety layer's, ``wide`` the same with a second clearance."""

    ctx: SafetyContext
    wide: SafetyContext
    step: float  # [m]: the most a body point travels between two checked samples
    lever: Array  # (n,) [m]: lever_arms

    @staticmethod
    def build(model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> PathRules:
        wide = dataclasses.replace(cfg, clearance=2.0 * cfg.clearance)
        return PathRules(
            SafetyContext.build(model, scene, cfg),
            SafetyContext.build(model, scene, wide),
            max(cfg.clearance, 1e-3),
            lever_arms(model),
        )

    @property
    def cfg(self) -> SupervisorConfig:
        return self.ctx.cfg

    def margin_problem(self, q: Array) -> str | None:
        """Which joint is inside the planning margin, and by how much; None when none is."""
        model, keep = self.ctx.model, self.cfg.plan_min_joint_margin
        margin = joint_margin(model, q)
        i = int(np.argmin(margin))
        if margin[i] >= keep:
            return None
        return (
            f"J{i + 1} = {math.degrees(q[i]):.1f}° is {math.degrees(margin[i]):.2f}° from its limit "
            f"(the plan keeps {math.degrees(keep):.1f}°)"
        )

    def cond(self, P: Array) -> float:
        return condition_number(jacobian_from_transforms(self.ctx.model, P))

    def clear(self, q: Array) -> bool:
        """True when ``q`` keeps every rule with the second clearance (a searched state)."""
        if self.margin_problem(q) is not None:
            return False
        P = joint_transforms(self.ctx.model, q)
        return check_geometry(self.wide, P, None, False) is None and self.cond(P) < self.cfg.cond_slow

    def samples(self, q_a: Array, q_b: Array) -> int:
        """How many pieces of ``step`` body travel the straight path q_a → q_b has."""
        travel = float(self.lever @ np.abs(q_b - q_a))
        return max(1, math.ceil(travel / self.step))


@dataclass
class _Leaving:
    """Which rules the path is still leaving from its start (see the module docstring)."""

    margin: float | None = None  # the last sample's smallest margin [rad] while inside
    cond: float | None = None
    P_in: Array | None = None  # the last sample's products while inside the clearance


def path_problem(rules: PathRules, waypoints: Sequence[Array]) -> tuple[int, float, str] | None:
    """The first sample of the joint path through ``waypoints`` that breaks a rule: (the piece,
    the fraction along it, why); None when the whole path keeps them.

    Samples are as far apart as the geometry allows: a body point that is ``slack`` [m] clear of
    the table, the box (with the clearance) and, for the tool, the workspace's walls cannot
    break them before it has travelled that far, so the next sample is taken after the larger
    of that and the clearance of travel (:meth:`PathRules.samples`); and at least every degree
    of joint travel, for cond(J)."""
    if _clear_throughout(rules, waypoints):
        return None
    leaving = _Leaving()
    first = True
    slack = 0.0
    for piece, (q_a, q_b) in enumerate(itertools.pairwise(waypoints)):
        dq = q_b - q_a
        travel, turn = float(rules.lever @ np.abs(dq)), float(np.max(np.abs(dq)))
        u = 0.0 if first else _advance(rules, travel, turn, slack)
        while True:
            u = min(u, 1.0)
            why, slack = _sample_problem(rules, q_a + dq * u, leaving, first)
            first = False
            if why is not None:
                return piece, u, why
            if u >= 1.0:
                break
            u += _advance(rules, travel, turn, slack)
    return None


def _clear_throughout(rules: PathRules, waypoints: Sequence[Array]) -> bool:
    """True when the path keeps every rule outright, checked in one batch on samples at most
    ``step`` of body travel and :data:`_COND_STEP` of joint travel apart (the spacing the walk of
    :func:`path_problem` takes where it has no slack): the walk's verdict, None, without its
    sample-by-sample loop. A sample on or near a rule answers False, and the walk then finds
    and names the problem (or sees the start leave it)."""
    ctx, cfg = rules.ctx, rules.cfg
    model = ctx.model
    rows = []
    for q_a, q_b in itertools.pairwise(waypoints):
        dq = q_b - q_a
        travel, turn = float(rules.lever @ np.abs(dq)), float(np.max(np.abs(dq)))
        k = max(1, math.ceil(travel / rules.step), math.ceil(turn / _COND_STEP))
        rows.append(q_a + dq * (np.arange(k) / k)[:, None])
    rows.append(np.asarray(waypoints[-1], dtype=np.float64)[None])
    Q = np.concatenate(rows)
    if float(np.minimum(Q - model.q_min, model.q_max - Q).min()) < cfg.plan_min_joint_margin + _NEAR:
        return False
    C = chains(model, Q)
    # Clear of the table and the box by more than the clearance (the safety layer's points and
    # radii), the tool inside the workspace, both with a micrometre to spare.
    if float(body_clearance_batch(ctx, C[:-1].transpose(1, 0, 2, 3)).min()) <= _NEAR:
        return False
    tcp = C[-1, :, :3, 3]
    if float(np.minimum(tcp - cfg.workspace_min, np.asarray(cfg.workspace_max) - tcp).min()) <= _NEAR:
        return False
    # cond² from the eigenvalues of J Jᵀ (a third of the batched SVD's cost): the smallest comes
    # to eps·cond² relative (below 1e-11 at cond_slow), far inside _NEAR; a row that rounds
    # past the bound, or to a negative or NaN smallest eigenvalue, answers False.
    J = jacobian_from_chains(model, C)
    lam = np.linalg.eigvalsh(J @ J.transpose(0, 2, 1))
    bound = (cfg.cond_slow * (1.0 - _NEAR)) ** 2
    return bool((lam[:, -1] < bound * lam[:, 0]).all())


# What "outright" means in _clear_throughout: this much [m, rad, or a relative cond] inside.
_NEAR = 1e-6


def _advance(rules: PathRules, travel: float, turn: float, slack: float) -> float:
    """The fraction of a piece (``travel`` [m] of body travel, ``turn`` [rad] of its largest
    joint travel) to the next sample, after one with ``slack`` [m]."""
    if turn == 0.0:
        return 1.0
    return min(max(rules.step, slack) / max(travel, 1e-12), _COND_STEP / turn)


def _sample_problem(rules: PathRules, q: Array, leaving: _Leaving, first: bool) -> tuple[str | None, float]:
    """Why the sample ``q`` breaks a rule, given what the path is still leaving (updated), and
    its slack [m] (0 while it is leaving the clearance)."""
    ctx, cfg = rules.ctx, rules.cfg
    why = rules.margin_problem(q)
    smallest = float(np.min(joint_margin(ctx.model, q)))
    if why is None:
        leaving.margin = None
    elif first or (leaving.margin is not None and smallest > leaving.margin):
        leaving.margin = smallest
    else:
        return why, 0.0
    P = joint_transforms(ctx.model, q)
    problem = check_geometry(ctx, P, None, False)
    slack = 0.0
    if problem is None:
        leaving.P_in = None
        slack = _slack(ctx, P)
    elif (first and problem[0] in (Limit.TABLE, Limit.KEEP_OUT) and in_clearance(ctx, P)) or (
        leaving.P_in is not None and leaves_clearance(ctx, leaving.P_in, P)
    ):
        leaving.P_in = P
    else:
        return problem[1], 0.0
    c = rules.cond(P)
    if c < cfg.cond_slow:
        leaving.cond = None
    elif first or (leaving.cond is not None and c < leaving.cond):
        leaving.cond = c
    else:
        return f"near a singularity: cond(J) = {c:.0f} ≥ cond_slow = {cfg.cond_slow:.0f}", 0.0
    return None, slack


def _slack(ctx: SafetyContext, P: Array) -> float:
    """How far [m] any body point may travel from the pose with partial products P before it
    can come within the clearance of the table or the box, or the tool reach the workspace's
    walls (each distance changes at most as fast as the points move)."""
    tcp = (P[-1] @ ctx.model.M)[:3, 3]
    cfg = ctx.cfg
    walls = float(min(np.min(tcp - cfg.workspace_min), np.min(np.asarray(cfg.workspace_max) - tcp)))
    return max(0.0, min(body_clearance(ctx, P), walls))


def joint_path(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    q_a: Array,
    q_b: Array,
    name: str,
    *,
    rules: PathRules | None = None,
    time_cap: float = TIME_CAP,
) -> JointPath:
    """A joint path from ``q_a`` to ``q_b`` [rad] that keeps the rules (module docstring): the
    straight one when it does, else one searched by OMPL.

    Raises PlanError naming ``name`` and the rule: when the goal breaks one; when the start
    breaks one it cannot leave (which joint, or which part and object); when no path is found
    (with the straight path's first failure); when OMPL is needed and not installed.
    """
    rules = rules or PathRules.build(model, scene, cfg)
    q_a, q_b = np.asarray(q_a, dtype=np.float64), np.asarray(q_b, dtype=np.float64)
    goal = _goal_problem(rules, q_b)
    if goal is not None:
        raise PlanError(name, f"the goal of the joint path to {name}: {goal}")
    straight = path_problem(rules, (q_a, q_b))
    if straight is None:
        return JointPath((q_a, q_b))
    _, at, why = straight
    where = f"the joint path to {name} at {100.0 * at:.0f} %: {why}"
    if at == 0.0:
        raise PlanError(name, f"the start cannot be left: {where}")
    wall = _singular_wall(rules, q_a, q_b)
    if wall is not None:
        raise PlanError(name, f"{where}; {wall}")
    if not have_ompl():
        raise PlanError(name, f"{where}; a path around needs OMPL: {INSTALL_HINT}")
    exit_q = _exit(rules, q_a, q_b, at)
    if exit_q is None:
        raise PlanError(name, f"the start cannot be left toward the goal: {where}")
    prefix = (q_a,) if np.array_equal(exit_q, q_a) else (q_a, exit_q)
    checks = 0
    step = _SEARCH_STEP
    for _ in range(_ATTEMPTS):
        found, used = _search(rules, exit_q, q_b, step, time_cap)
        checks += used
        if found is None:
            break
        waypoints = _even(np.array([*prefix, *found[1:]]))
        if path_problem(rules, waypoints) is None:
            return JointPath(waypoints, searched=True)
        step /= 2.0  # a sample between the search's checks broke a rule: check finer
    raise PlanError(
        name,
        f"no joint path found that keeps the rules (the straight one: {where}; the search "
        f"checked {checks} configurations)",
    )


def _even(corners: Array) -> tuple[Array, ...]:
    """The polyline through ``corners`` (m, n) resampled in pieces of one length, none longer than
    _PIECE: a segment plays its pieces in equal shares of its time, so equal pieces keep the
    joint speed from jumping between them. Its first and last points are the corners'."""
    keep = np.concatenate(([True], np.linalg.norm(np.diff(corners, axis=0), axis=1) > 1e-12))
    keep[-1] = True
    corners = corners[keep]
    lengths = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    at = np.concatenate(([0.0], np.cumsum(lengths)))
    pieces = max(1, math.ceil(at[-1] / _PIECE))
    s = np.linspace(0.0, at[-1], pieces + 1)
    out = np.array([np.interp(s, at, corners[:, i]) for i in range(corners.shape[1])]).T
    out[0], out[-1] = corners[0], corners[-1]
    return tuple(out)


def _singular_wall(rules: PathRules, q_a: Array, q_b: Array, probes: int = 8) -> str | None:
    """Why no path between ``q_a`` and ``q_b`` can stay below cond_slow, when one joint changes
    sign between them and the arm is singular wherever that joint is at zero (J is rank
    deficient at each of the straight path's ``probes`` + 1 samples with that joint set to zero:
    the elbow straight, for instance); None when no joint shows that."""
    model = rules.ctx.model
    for j in np.nonzero(q_a * q_b < 0.0)[0]:
        samples = [q_a + (q_b - q_a) * (k / probes) for k in range(probes + 1)]
        for q in samples:
            q[j] = 0.0
        if all(math.isinf(rules.cond(joint_transforms(model, q))) for q in samples):
            return (
                f"J{j + 1} goes from {math.degrees(q_a[j]):.1f}° to {math.degrees(q_b[j]):.1f}° and at "
                f"J{j + 1} = 0 the arm is singular (cond(J) infinite in every configuration tried): "
                f"no joint path between them stays below cond_slow = {rules.cfg.cond_slow:.0f}"
            )
    return None


def _goal_problem(rules: PathRules, q: Array) -> str | None:
    """Why the goal breaks a rule (it may not be left: the arm ends there)."""
    why = rules.margin_problem(q)
    if why is not None:
        return why
    P = joint_transforms(rules.ctx.model, q)
    problem = check_geometry(rules.ctx, P, None, False)
    if problem is not None:
        return problem[1]
    c = rules.cond(P)
    if c >= rules.cfg.cond_slow:
        return f"near a singularity: cond(J) = {c:.0f} ≥ cond_slow = {rules.cfg.cond_slow:.0f}"
    return None


def _exit(rules: PathRules, q_a: Array, q_b: Array, fails_at: float) -> Array | None:
    """The first sample of the straight path q_a → q_b, before ``fails_at`` (the fraction where
    it breaks a rule), that a search may start from; None when there is none."""
    steps = rules.samples(q_a, q_b)
    for k in range(steps + 1):
        if k / steps >= fails_at:
            return None
        q = q_a + (q_b - q_a) * (k / steps)
        if rules.clear(q):
            return q
    return None


@functools.cache
def _ompl() -> tuple[Any, Any, Any]:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    return ob, og, ou


def _search(
    rules: PathRules, q_a: Array, q_b: Array, step: float, time_cap: float
) -> tuple[list[Array] | None, int]:
    """RRTConnect from ``q_a`` to ``q_b`` (both :meth:`PathRules.clear`) inside the joint limits
    less the margin, edges checked every ``step`` [rad]; the path shortcut and smoothed, as its
    corners, or None; and how many configurations were checked."""
    ob, og, ou = _ompl()
    model, keep = rules.ctx.model, rules.cfg.plan_min_joint_margin
    n = model.n
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LogLevel.LOG_NONE)  # OMPL's console; what fails is said by PlanError
    try:
        ou.RNG.setSeed(SEED)
        space = ob.RealVectorStateSpace(n)
        bounds = ob.RealVectorBounds(n)
        for i in range(n):
            bounds.setLow(i, float(model.q_min[i] + keep))
            bounds.setHigh(i, float(model.q_max[i] - keep))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        checked = [0]

        def valid(state: Any) -> bool:
            checked[0] += 1
            return rules.clear(np.array([state[i] for i in range(n)]))

        ss.setStateValidityChecker(valid)
        si = ss.getSpaceInformation()
        si.setStateValidityCheckingResolution(step / space.getMaximumExtent())
        planner = og.RRTConnect(si)
        planner.setRange(_RANGE)
        ss.setPlanner(planner)
        start, goal = space.allocState(), space.allocState()
        for i in range(n):
            start[i], goal[i] = float(q_a[i]), float(q_b[i])
        ss.setStartAndGoalStates(start, goal)
        deadline = time.monotonic() + time_cap
        ss.solve(
            ob.PlannerTerminationCondition(lambda: checked[0] > CHECK_BUDGET or time.monotonic() > deadline)
        )
        if not ss.haveExactSolutionPath():
            return None, checked[0]
        path = ss.getSolutionPath()
        simplifier = og.PathSimplifier(si)
        simplifier.simplifyMax(path)
        simplifier.smoothBSpline(path, 3)
        corners = [np.array([path.getState(j)[i] for i in range(n)]) for j in range(path.getStateCount())]
        corners[0], corners[-1] = q_a.copy(), q_b.copy()
        ss.clear()
        return corners, checked[0]
    finally:
        ou.setLogLevel(level)
