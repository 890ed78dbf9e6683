"""Inverse kinematics: damped Newton–Raphson on the pose error, from the caller's seeds and then
random restarts, keeping only solutions inside the joint limits with the required margin.

Pure functions over an :class:`~myarm_hil.kinematics.arm.ArmModel`; poses are 4×4 transforms in
the space frame {s}, joint positions in radians.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from myarm_hil.errors import KinematicsError
from myarm_hil.kinematics.arm import (
    ArmModel,
    checked_q,
    dls_solve,
    fk,
    fk_jacobian,
    joint_margin,
    space_jacobian,
)
from myarm_hil.kinematics.lie import Array, all_finite, inv_T, log6, pose_error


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


def reach_check(model: ArmModel, T_s_ee: Array) -> str:
    """For a spherical-shoulder / spherical-wrist arm (chain points named shoulder, elbow and
    wrist), '' when the wrist centre of T_s_ee is within reach, else a sentence saying how far.
    """
    named = {c.name: c for c in model.chain}
    if not {"shoulder", "elbow", "wrist"} <= named.keys():
        return ""
    sh, el, wr = (named[k].p0 for k in ("shoulder", "elbow", "wrist"))
    reach = float(np.linalg.norm(el - sh) + np.linalg.norm(wr - el))
    wrist_in_tool = (inv_T(model.M) @ np.append(wr, 1.0))[:3]
    p_wrist = (T_s_ee @ np.append(wrist_in_tool, 1.0))[:3]
    d = float(np.linalg.norm(p_wrist - sh))
    if d > reach + 1e-9:
        return f"wrist centre {d:.3f} m from the shoulder, reach is {reach:.3f} m"
    return ""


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
