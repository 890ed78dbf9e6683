"""Inverse kinematics: damped Newton–Raphson on the pose error, from the caller's seeds and then
random restarts, keeping only solutions inside the joint limits with the required margin.

:func:`ik_batch` runs the same Newton steps on many (target, seed) rows at once and
:func:`widen_margin_batch` the self-motion walk on many solutions: a numpy call costs a few µs
whatever its size, so the planner's pose search solves a whole waypoint level per batch.

Pure functions over an :class:`~myarm_hil.kinematics.arm.ArmModel`; poses are 4×4 transforms in
the space frame {s}, joint positions in radians.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from myarm_hil.errors import KinematicsError
from myarm_hil.kinematics.arm import (
    ArmModel,
    _chains,
    checked_q,
    dls_solve,
    fk,
    fk_jacobian,
    jacobian_from_chains,
    joint_margin,
    space_jacobian,
)
from myarm_hil.kinematics.lie import Array, all_finite, inv_T, log6, log6_parts, pose_error


class IKStatus(enum.Enum):
    """Why an IK call ended."""

    CONVERGED = "converged"
    NOT_CONVERGED = "did not converge"
    OUT_OF_REACH = "out of reach"
    MARGIN = "converged only closer to a joint limit than the required margin"


@dataclass(frozen=True, eq=False)
class IKResult:
    """Outcome of :func:`ik`. ``ok`` is True only for a solution inside the limits with margin.

    ``q`` is the best configuration found (the solution, or the closest attempt), ``reason`` a
    readable sentence when not ok.
    """

    status: IKStatus
    q: Array
    position_error: float
    rotation_error: float
    margin: float
    attempts: int
    iterations: int
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.status is IKStatus.CONVERGED


# An elbow-bent pose, (0, 30, 0, −90, 0, 30, 0)°, the course exercise this project started from
# seeded its IK with: tried after the caller's seeds.
FIRST_GUESS = np.radians([0.0, 30.0, 0.0, -90.0, 0.0, 30.0, 0.0])


def _wrist_reach(model: ArmModel) -> tuple[Array, Array, float] | None:
    """(shoulder centre, wrist centre in the tool frame, reach [m]) of a spherical-shoulder /
    spherical-wrist arm (chain points named shoulder, elbow and wrist); None for another arm."""
    named = {c.name: c for c in model.chain}
    if not {"shoulder", "elbow", "wrist"} <= named.keys():
        return None
    sh, el, wr = (named[k].p0 for k in ("shoulder", "elbow", "wrist"))
    reach = float(np.linalg.norm(el - sh) + np.linalg.norm(wr - el))
    return sh, (inv_T(model.M) @ np.append(wr, 1.0))[:3], reach


def reach_check(model: ArmModel, T_s_ee: Array) -> str:
    """For a spherical-shoulder / spherical-wrist arm (chain points named shoulder, elbow and
    wrist), '' when the wrist centre of T_s_ee is within reach, else a sentence saying how far.
    """
    arm = _wrist_reach(model)
    if arm is None:
        return ""
    sh, wrist_in_tool, reach = arm
    p_wrist = (T_s_ee @ np.append(wrist_in_tool, 1.0))[:3]
    d = float(np.linalg.norm(p_wrist - sh))
    if d > reach + 1e-9:
        return f"wrist centre {d:.3f} m from the shoulder, reach is {reach:.3f} m"
    return ""


def surely_in_reach(model: ArmModel, T_s_ee: Array) -> NDArray[np.bool_]:
    """For poses T_s_ee (m, 4, 4), all at once: True where :func:`reach_check` says '' with room
    to spare (the wrist centre 1 µm or more inside the reach, beyond any rounding of this
    batched product); the others must be asked one by one."""
    arm = _wrist_reach(model)
    if arm is None:
        return np.ones(len(T_s_ee), dtype=bool)
    sh, wrist_in_tool, reach = arm
    d = T_s_ee[:, :3, :3] @ wrist_in_tool + T_s_ee[:, :3, 3] - sh
    out: NDArray[np.bool_] = np.sqrt((d * d).sum(axis=1)) < reach - 1e-6
    return out


def ik(
    model: ArmModel,
    T_target: Array,
    seeds: Iterable[Array] = (),
    *,
    tol_position: float = 1e-7,
    tol_rotation: float = 1e-7,
    max_iterations: int = 120,
    restarts: int = 80,
    min_margin: float = 0.0,
    optimize_margin: bool = True,
    score: Callable[[Array], float] | None = None,
    min_score: float = -math.inf,
    rng_seed: int = 0,
) -> IKResult:
    """Newton–Raphson IK on SE(3): V = log(T_target T(q)⁻¹), q ← clip(q + J⁺ V).

    Tries the given seeds, then :data:`FIRST_GUESS`, then ``restarts`` deterministic random
    configurations inside the limits. A solution counts only inside the joint limits with at
    least ``min_margin`` [rad] (and, with ``score``, ``score(q) ≥ min_score``). With
    ``optimize_margin`` the converged solution is moved along the self-motion (null space) to
    maximise ``score`` — by default the worst joint margin — keeping the pose.
    """
    value = score if score is not None else (lambda x: float(np.min(joint_margin(model, x))))
    T_target = _rigid(T_target)
    far = reach_check(model, T_target)
    if far:
        return IKResult(
            IKStatus.OUT_OF_REACH,
            np.clip(model.home_q, model.q_min, model.q_max),
            math.inf,
            math.inf,
            -math.inf,
            0,
            0,
            far,
        )
    total_iterations = 0
    best: tuple[float, Array, float, float] | None = None  # (score, q, pos err, rot err)
    best_fail: tuple[float, Array, float, float] | None = None  # (score, q, ...)
    attempts = 0
    for seed in _seeds(model, seeds, restarts, rng_seed):
        attempts += 1
        q, it, converged = _newton(model, T_target, seed, tol_position, tol_rotation, max_iterations)
        total_iterations += it
        if not converged:
            ep, er = pose_error(T_target, fk(model, q))
            miss = ep + er
            if best is None or miss < best[0]:
                best = (miss, q, ep, er)
            continue
        if optimize_margin:
            q = _widen_margin(model, T_target, q, tol_position, tol_rotation, value)
        ep, er = pose_error(T_target, fk(model, q))
        margin = float(np.min(joint_margin(model, q)))
        v = value(q)
        if margin >= min_margin and v >= min_score:
            return IKResult(IKStatus.CONVERGED, q, ep, er, margin, attempts, total_iterations)
        if best_fail is None or v > best_fail[0]:
            best_fail = (v, q, ep, er)
    if best_fail is not None:
        return _short_of_margin(model, best_fail, min_margin, min_score, attempts, total_iterations)
    if best is None:
        raise KinematicsError("ik: no seeds and no restarts: nothing to try")
    _, q, ep, er = best
    why = (
        f"no solution inside the joint limits after {attempts} attempts "
        f"(closest: {ep * 1000:.1f} mm, {math.degrees(er):.1f}° away)"
    )
    margin = float(np.min(joint_margin(model, q)))
    return IKResult(IKStatus.NOT_CONVERGED, q, ep, er, margin, attempts, total_iterations, why)


def _seeds(model: ArmModel, seeds: Iterable[Array], restarts: int, rng_seed: int) -> Iterator[Array]:
    """The caller's seeds, :data:`FIRST_GUESS`, then ``restarts`` deterministic random
    configurations inside the limits."""
    given = [checked_q(model, s) for s in seeds]  # all checked before the first is tried
    yield from given
    if model.n == FIRST_GUESS.size:
        yield FIRST_GUESS.copy()
    rng = np.random.default_rng(rng_seed)
    for _ in range(restarts):
        yield rng.uniform(model.q_min, model.q_max)


def _rigid(T_target: Array) -> Array:
    """``T_target`` as a float array, checked to be a finite rigid transform (KinematicsError)."""
    T_target = np.asarray(T_target, dtype=np.float64)
    if T_target.shape != (4, 4) or not all_finite(T_target):
        raise KinematicsError("T_target must be a finite 4×4 transform")
    R = T_target[:3, :3]
    if (
        float(abs(R.T @ R - np.eye(3)).max()) > 1e-6
        or np.linalg.det(R) < 0.0
        or T_target[3].tolist() != [0.0, 0.0, 0.0, 1.0]
    ):
        raise KinematicsError(
            "T_target is not a rigid transform (RᵀR ≠ I, det R < 0 or bottom row ≠ [0 0 0 1]); "
            "re-orthonormalise rounded rotations first"
        )
    return T_target


def _short_of_margin(
    model: ArmModel,
    best_fail: tuple[float, Array, float, float],
    min_margin: float,
    min_score: float,
    attempts: int,
    iterations: int,
) -> IKResult:
    """The result when solutions converged but none had the margin (or the caller's score)."""
    v, q, ep, er = best_fail
    margin = float(np.min(joint_margin(model, q)))
    why = (
        f"best joint margin {math.degrees(margin):.2f}° < required "
        f"{math.degrees(min_margin):.2f}° ({_worst_joint(model, q)})"
        if margin < min_margin
        else f"every solution fails the caller's check (best score {v:.4f} < {min_score:.4f})"
    )
    return IKResult(IKStatus.MARGIN, q, ep, er, margin, attempts, iterations, why)


def _worst_joint(model: ArmModel, q: Array) -> str:
    i = int(np.argmin(joint_margin(model, q)))
    return f"J{i + 1} at {math.degrees(q[i]):.1f}°"


# A Newton run whose error has not improved by 0.1 % in this many steps is stuck (pressed
# against a joint limit, or circling a local minimum): the next seed does better than more steps.
_STALL_STEPS = 10


def _newton(
    model: ArmModel,
    T_target: Array,
    seed: Array,
    tol_p: float,
    tol_r: float,
    max_iterations: int,
) -> tuple[Array, int, bool]:
    lo, hi = model.q_min, model.q_max
    q = np.minimum(np.maximum(seed, lo), hi)
    p_target = T_target[:3, 3]
    best, stalled = math.inf, 0
    for it in range(max_iterations):
        T, J = fk_jacobian(model, q)
        V = log6(T_target @ inv_T(T))
        # The space-frame twist's v is not the TCP position error; check that error directly.
        er = math.hypot(*V[:3].tolist())
        ep = math.hypot(*(p_target - T[:3, 3]).tolist())
        if er < tol_r and ep < tol_p:
            return q, it, True
        if ep + er < 0.999 * best:
            best, stalled = ep + er, 0
        else:
            stalled += 1
            if stalled >= _STALL_STEPS:
                return q, it + 1, False
        dq = dls_solve(J, V, 1e-4)  # λ only regularises: Newton needs the full step
        step = float(abs(dq).max())
        if step > 0.5:
            dq *= 0.5 / step
        q = np.minimum(np.maximum(q + dq, lo), hi)
    return q, max_iterations, False


_SELF_MOTION_COST = 0.05


def _widen_margin(
    model: ArmModel,
    T_target: Array,
    q: Array,
    tol_p: float,
    tol_r: float,
    score: Callable[[Array], float],
) -> Array:
    """Line search along the self-motion (the null space of J) for the best ``score``, less
    ``_SELF_MOTION_COST`` per radian moved.

    For a 7-joint arm on a 6-D task the self-motion is one curve; walk it both ways from q,
    re-projecting onto the pose with a few Newton steps, doubling the step while the score
    improves and halving it when it does not.
    """
    q0 = q

    def value(x: Array) -> float:
        # Stay near the Newton solution (near the seed): the self-motion is a loop on which the
        # joints swing far (the elbow's swivel); a small cost per radian keeps the branch.
        return score(x) - _SELF_MOTION_COST * float(np.linalg.norm(x - q0))

    best_q, best = q, value(q)
    for sign in (1.0, -1.0):
        qc, h = best_q, 0.1
        while h > 0.01:
            J = space_jacobian(model, qc)
            _, sig, Vt = np.linalg.svd(J)
            if sig[-1] < 1e-6 or Vt.shape[0] <= sig.size:
                return best_q
            n = Vt[-1] * sign
            # Keep the walking direction consistent along the curve.
            if float(n @ (qc - q)) < 0.0 and not np.allclose(qc, q):
                n = -n
            q_try = np.clip(qc + n * h, model.q_min, model.q_max)
            q_try, _, ok = _newton(model, T_target, q_try, tol_p, tol_r, 20)
            v = value(q_try) if ok else -math.inf
            if v > best + 1e-9:
                qc, best_q, best = q_try, q_try, v
                h = min(2.0 * h, 0.2)
            else:
                h *= 0.5
    return best_q


# ----------------------------------------------------------------------------- batched solves
#
# A numpy call costs a few µs whatever its size, so one Newton step of one seed is almost all
# overhead; these run the same steps on many rows (targets, seeds) at once, and drop each row
# when it ends so that the cost follows the rows still running.

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
# Joint-major partial products of m configurations, as arm.chains gives them: (n + 2, m, 4, 4).
BatchScore = Callable[[Array, Array], Array]


@dataclass(frozen=True, eq=False)
class IKBatch:
    """Outcome of :func:`ik_batch`, one entry per row: the configuration reached ``q`` (m, n),
    whether it converged, the Newton steps taken, its position [m] and rotation [rad] errors,
    and its joint-major partial products ``chains`` (n + 2, m, 4, 4), as
    :func:`~myarm_hil.kinematics.arm.chains` gives them (for scoring without another FK pass)."""

    q: Array
    converged: BoolArray
    iterations: IntArray
    position_error: Array
    rotation_error: Array
    chains: Array


def ik_batch(
    model: ArmModel,
    T_targets: Array,
    seeds: Array,
    *,
    tol_position: float = 1e-7,
    tol_rotation: float = 1e-7,
    max_iterations: int = 120,
    check: bool = True,
) -> IKBatch:
    """One damped Newton run per row, all rows at once: row i from ``seeds[i]`` (m, n) toward
    ``T_targets[i]`` (m, 4, 4). The step rule of :func:`ik`'s attempts (V = log(T_target T⁻¹),
    the TCP position error checked directly, DLS with λ = 1e-4, the step capped at 0.5 rad,
    clipped to the joint limits, a row stalls after ``_STALL_STEPS`` steps without 0.1 %
    improvement), without restarts, margin rule or widening: each row's result is that of the
    single-row run from the same seed. ``check=False`` skips the input checks, for float arrays
    of rigid transforms and finite seeds the caller made itself (a loop of many small batches)."""
    if not check:
        return _newton_batch(model, T_targets, seeds, tol_position, tol_rotation, max_iterations)
    T = np.asarray(T_targets, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.isfinite(T).all():
        raise KinematicsError(f"T_targets must be finite (m, 4, 4) transforms, got shape {T.shape}")
    R = T[:, :3, :3]
    if len(T) and (
        float(abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max()) > 1e-6
        or float(np.linalg.det(R).min()) < 0.0
        or (T[:, 3] != [0.0, 0.0, 0.0, 1.0]).any()
    ):
        raise KinematicsError("T_targets holds a transform that is not rigid (see ik)")
    Q = np.asarray(seeds, dtype=np.float64)
    if Q.shape != (len(T), model.n) or not np.isfinite(Q).all():
        raise KinematicsError(f"seeds must be finite, shape ({len(T)}, {model.n}), got {Q.shape}")
    return _newton_batch(model, T, Q, tol_position, tol_rotation, max_iterations)


def _newton_batch(
    model: ArmModel,
    T_targets: Array,
    seeds: Array,
    tol_p: float,
    tol_r: float,
    max_iterations: int,
) -> IKBatch:
    """:func:`ik_batch` without its input checks."""
    lo, hi = model.q_min, model.q_max
    m, n = seeds.shape
    q_out = np.minimum(np.maximum(seeds, lo), hi)
    C_out = np.empty((n + 2, m, 4, 4))
    converged = np.zeros(m, dtype=bool)
    iterations = np.full(m, max_iterations, dtype=np.int64)
    e_pos = np.full(m, math.inf)
    e_rot = np.full(m, math.inf)
    rows = np.arange(m)  # the rows still running, and their state below
    q = q_out
    R_t, p_t = T_targets[:, :3, :3], T_targets[:, :3, 3]
    best = np.full(m, math.inf)
    stalled = np.zeros(m, dtype=np.int64)
    for it in range(max_iterations):
        C = _chains(model, q)
        V, ep, er = _pose_errors(C[-1], R_t, p_t)
        done = (er < tol_r) & (ep < tol_p)
        e = ep + er
        improved = e < 0.999 * best
        best = np.where(improved, e, best)
        stalled = np.where(improved, 0, stalled + 1)
        end = done | (stalled >= _STALL_STEPS)
        if np.count_nonzero(end):
            f = rows[end]
            q_out[f], C_out[:, f], converged[f] = q[end], C[:, end], done[end]
            iterations[f], e_pos[f], e_rot[f] = it + 1 - done[end], ep[end], er[end]  # stalled: it + 1
            keep = ~end
            rows, q, C, V = rows[keep], q[keep], C[:, keep], V[keep]
            R_t, p_t, best, stalled = R_t[keep], p_t[keep], best[keep], stalled[keep]
            if not rows.size:
                break
        J = jacobian_from_chains(model, C)
        dq = _dls_rows(J, V, 1e-8)  # λ only regularises: Newton needs the full step
        step = abs(dq).max(axis=1)
        if step.max() > 0.5:  # capped at 0.5 rad (a factor of exactly 1 for every other row)
            dq *= (0.5 / np.maximum(step, 0.5))[:, None]
        q = np.minimum(np.maximum(q + dq, lo), hi)
    if rows.size:  # out of iterations: the last step's q, as the single-row run returns it
        C = _chains(model, q)
        _, ep, er = _pose_errors(C[-1], R_t, p_t)
        q_out[rows], C_out[:, rows], e_pos[rows], e_rot[rows] = q, C, ep, er
    return IKBatch(q_out, converged, iterations, e_pos, e_rot, C_out)


def _pose_errors(T: Array, R_t: Array, p_t: Array) -> tuple[Array, Array, Array]:
    """For poses T (m, 4, 4) and targets (R_t, p_t): the space twist V = log(T_t T⁻¹) (m, 6),
    the TCP position error [m] and the rotation error |ω| [rad]."""
    R, p = T[:, :3, :3], T[:, :3, 3]
    R_e = R_t @ R.transpose(0, 2, 1)
    d = p_t - p
    # T_t T⁻¹ = [R_e, p_t − R_e p]
    V = log6_parts(R_e, p_t - np.einsum("mij,mj->mi", R_e, p))
    return V, np.sqrt(np.einsum("mi,mi->m", d, d)), np.sqrt(np.einsum("mi,mi->m", V[:, :3], V[:, :3]))


def _dls_rows(J: Array, V: Array, lam2: float) -> Array:
    """Jᵀ (J Jᵀ + λ² I)⁻¹ V for stacked J (m, 6, n) and V (m, 6): :func:`dls_solve` per row."""
    Jt = J.transpose(0, 2, 1)
    A = J @ np.ascontiguousarray(Jt)
    A += lam2 * _EYE6
    x = np.linalg.solve(A, V[:, :, None])
    out: Array = (Jt @ x)[:, :, 0]
    return out


_EYE6 = np.eye(6)

# Newton steps back onto the pose from a step along the self-motion: the projections converge in
# 1–2 (the step is at most 0.2 rad along the curve's tangent), so a row still off after 6 is a
# failed step; the batch runs as long as its slowest row (20, the single-row walk's, cost a
# whole walk step's worth of Newton steps for one row that never converged).
_WALK_STEPS = 6
# The walk's step sizes after 0, 1, … failed steps from one point (h ≤ 0.2: five at most).
_LADDER = 0.5 ** np.arange(5.0)


def widen_margin_batch(
    model: ArmModel,
    T_targets: Array,
    Q: Array,
    score: BatchScore,
    *,
    tol_position: float = 1e-7,
    tol_rotation: float = 1e-7,
    ceiling: float = math.inf,
    start: IKBatch | None = None,
) -> IKBatch:
    """:func:`_widen_margin` for every row at once: each converged solution Q[i] (m, n) of
    T_targets[i] moved along its self-motion to the best ``score`` less ``_SELF_MOTION_COST``
    per radian moved. ``score(Q, C)`` scores configurations Q (k, n) given their joint-major
    chains C (n + 2, k, 4, 4) (the Newton runs have them). Returns the moved solutions with
    their errors and chains (``iterations``: the walk's steps).

    For a 7-joint arm on a 6-D task the self-motion is one curve; both ways of it are walked at
    once (two rows per solution), re-projecting onto the pose with a few Newton steps, doubling
    the step while the value improves and halving it when not; a walk that moved starts once
    more from its best with a fresh step (the sequential walk's second pass). The better of the
    two ways wins; an arm with no redundancy, or a row at a singularity, keeps its Q. So does a
    row whose score is already ``ceiling``, a value no configuration's score exceeds: moving can
    only cost (the walk would try its four shrinking steps and keep Q). ``start``, the Newton
    run that gave Q (``start.q`` is Q), saves computing Q's chains and errors again.
    """
    m, n = Q.shape
    if start is not None:
        C0, ep0, er0 = start.chains, start.position_error, start.rotation_error
    else:
        C0 = _chains(model, Q)
        _, ep0, er0 = _pose_errors(C0[-1], T_targets[:, :3, :3], T_targets[:, :3, 3])
    steps = np.zeros(2 * m, dtype=np.int64)
    if n <= 6 or m == 0:
        return IKBatch(Q.copy(), np.ones(m, dtype=bool), steps[:m], ep0, er0, C0)
    d0 = _null_directions(jacobian_from_chains(model, C0))
    origin = np.concatenate((np.arange(m), np.arange(m)))
    q0 = Q[origin]
    T_w = T_targets[origin]
    direction = np.concatenate((d0, -d0))
    s0 = score(Q, C0)
    best = s0[origin]
    best_q, qc = q0.copy(), q0.copy()
    best_C, best_ep, best_er = C0[:, origin], ep0[origin], er0[origin]
    h = np.full(2 * m, 0.1)
    restarted = np.zeros(2 * m, dtype=bool)
    moved = np.zeros(2 * m, dtype=bool)
    alive: BoolArray = np.asarray(np.isfinite(direction).all(axis=1) & (s0 < ceiling)[origin])
    while np.count_nonzero(alive):
        a = np.flatnonzero(alive)
        # A failed step only halves h, so the steps a row would try from qc until one is better
        # (h, h/2, … while above 0.01) are all known now: try its whole ladder in one batch.
        ladder = h[a][:, None] * _LADDER
        tried = ladder > 0.01
        tried[:, 0] = True
        r, j = np.nonzero(tried)
        hr = ladder[r, j]
        q_try = np.minimum(np.maximum(qc[a[r]] + direction[a[r]] * hr[:, None], model.q_min), model.q_max)
        res = _newton_batch(model, T_w[a[r]], q_try, tol_position, tol_rotation, _WALK_STEPS)
        v = np.full(r.size, -math.inf)
        ok = res.converged
        if np.count_nonzero(ok):
            dist = np.sqrt(((res.q[ok] - q0[a[r[ok]]]) ** 2).sum(axis=1))
            v[ok] = score(res.q[ok], res.chains[:, ok]) - _SELF_MOTION_COST * dist
        better = np.zeros(tried.shape, dtype=bool)
        better[r, j] = v > best[a[r]] + 1e-9
        win = better.any(axis=1)
        first = better.argmax(axis=1)  # the step the sequential walk takes: the first better one
        steps[a] += np.where(win, first + 1, tried.sum(axis=1))
        if np.count_nonzero(win):
            b = a[win]
            t = np.flatnonzero(better[r, j] & (j == first[r]))  # the winning trial of each row
            qc[b] = best_q[b] = res.q[t]
            best[b] = v[t]
            best_C[:, b] = res.chains[:, t]
            best_ep[b], best_er[b] = res.position_error[t], res.rotation_error[t]
            moved[b] = True
            # The curve's direction at the new point: the last one projected onto J's null space.
            direction[b] = _project_null(jacobian_from_chains(model, res.chains[:, t]), direction[b])
            h[b] = np.minimum(2.0 * ladder[win, first[win]], 0.2)
        ended = a[~win]
        again = ended[moved[ended] & ~restarted[ended]]
        h[again], restarted[again] = 0.1, True
        alive[ended] = False
        alive[again] = True
    pick = np.where(best[m:] > best[:m], np.arange(m, 2 * m), np.arange(m))
    converged = np.ones(m, dtype=bool)
    return IKBatch(
        best_q[pick], converged, steps[:m] + steps[m:], best_ep[pick], best_er[pick], best_C[:, pick]
    )


def _null_directions(J: Array) -> Array:
    """A unit vector (m, n) spanning the null space of each J (m, 6, n) (n = 7: one curve), its
    largest component positive; NaN rows where J is singular (σ_min ≲ 1e-6: more than one)."""
    # N = I − Jᵀ (J Jᵀ)⁻¹ J projects onto the null space; for a 1-D one N = u uᵀ, so its column
    # of largest diagonal entry is u scaled (no SVD: ~30 µs per 6×7 matrix).
    Jt = J.transpose(0, 2, 1)
    A = J @ np.ascontiguousarray(Jt)
    A += 1e-12 * _EYE6
    N = np.eye(J.shape[2]) - Jt @ np.linalg.solve(A, J)
    diag = np.einsum("mii->mi", N)
    k = diag.argmax(axis=1)
    u = N[np.arange(len(N)), :, k]
    u /= np.sqrt(diag[np.arange(len(N)), k])[:, None]
    u[diag.sum(axis=1) > 1.5] = math.nan
    return u


def _project_null(J: Array, d: Array) -> Array:
    """d (m, n) projected onto the null space of each J (m, 6, n), normalised: the walking
    direction carried along the self-motion curve."""
    u = d - _dls_rows(J, np.einsum("mij,mj->mi", J, d), 1e-12)
    out: Array = u / np.sqrt((u * u).sum(axis=1))[:, None]
    return out
