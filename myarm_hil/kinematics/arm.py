"""The arm: Product-of-Exponentials model, forward kinematics, space Jacobian, link points, IK.

All functions are pure: they take an :class:`ArmModel` (immutable) and joint positions ``q``
[rad] and return new arrays. Poses are 4×4 homogeneous transforms in the space (base) frame {s}.
"""

from __future__ import annotations

import enum
import functools
import itertools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from myarm_hil.errors import KinematicsError
from myarm_hil.kinematics.lie import Array, adjoint, all_finite, exp6, hat3, inv_T, log6, pose_error


@dataclass(frozen=True, eq=False)
class ChainPoint:
    """A point of the arm's centre line, for collision checks.

    ``p0`` [m] is where it is at q = 0; it moves with the first ``joints`` joints.
    """

    name: str
    joints: int
    p0: Array


@dataclass(frozen=True, eq=False)
class ArmModel:
    """Immutable PoE model of a serial arm.

    Attributes:
        name: model name (from the robot file).
        screw_axes: (6, n) space-frame screw axes at q = 0, rows [ω; v].
        M: (4, 4) tool pose at q = 0.
        q_min, q_max: (n,) joint position limits [rad].
        dq_max: (n,) joint velocity limits [rad/s].
        home_q: (n,) the home configuration [rad] (well-conditioned, not q = 0).
        joint_names: n names, as on the wire / in URDF.
        chain: centre-line points, base to flange; the tool point (TCP) is appended by
            :func:`link_points`.
        link_radius: radius [m] of the links around the centre line.
        source: the file the model came from (for messages).
    """

    name: str
    screw_axes: Array
    M: Array
    q_min: Array
    q_max: Array
    dq_max: Array
    home_q: Array
    joint_names: tuple[str, ...]
    chain: tuple[ChainPoint, ...] = ()
    link_radius: float = 0.03
    source: str = "<memory>"
    _exp_cache: dict[str, object] = field(default_factory=dict, init=False, repr=False, compare=False)

    @functools.cached_property
    def n(self) -> int:
        """Number of joints."""
        return int(self.screw_axes.shape[1])

    @property
    def q_mid(self) -> Array:
        """Middle of each joint's range [rad]."""
        return 0.5 * (self.q_min + self.q_max)


def _check_q(model: ArmModel, q: Array) -> Array:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (model.n,):
        raise KinematicsError(f"q must have shape ({model.n},), got {q.shape}")
    if not all_finite(q):
        raise KinematicsError(f"q is not finite: {q!r}")
    return q


@dataclass(frozen=True, eq=False)
class _Tables:
    """Per-model constants of the fast path, computed once (FK runs every tick)."""

    # (n, 3, 12): row k of joint i is the flattened 3×4 block [R | t] of e^[S_i]θ multiplied by
    # coefficient k of (sin θ, cos θ, θ); ``constant`` is the rest. Rodrigues for unit-ω screws:
    # all n exponentials come out of one batched product.
    rodrigues: Array
    constant: Array  # (n, 3, 4)
    # (n, 2, 3): rows ω_i and v_i, so this @ R_{i−1}ᵀ gives both halves of Ad(P_{i−1}) S_i.
    axes_t: Array
    base: Array  # (n + 2, 4, 4): P_0 = I, the factors' bottom rows [0 0 0 1], and M last


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def _tables(model: ArmModel) -> _Tables | None:
    """The fast path's constants, or None when a screw has |ω| ≠ 1 (prismatic joints)."""
    if "tables" not in model._exp_cache:
        S = model.screw_axes
        n = model.n
        tables: _Tables | None = None
        if np.allclose(np.linalg.norm(S[:3], axis=0), 1.0):
            # e^[S]θ = [I + sinθ K + (1 − cosθ) K², θ v + (1 − cosθ) K v + (θ − sinθ) K² v]
            K = np.array([hat3(S[:3, i]) for i in range(n)])
            K2 = K @ K
            v = S[3:].T
            Kv = np.einsum("nij,nj->ni", K, v)
            K2v = np.einsum("nij,nj->ni", K2, v)
            block = np.zeros((n, 3, 3, 4))
            block[:, 0, :, :3], block[:, 0, :, 3] = K, -K2v  # · sin θ
            block[:, 1, :, :3], block[:, 1, :, 3] = -K2, -Kv  # · cos θ
            block[:, 2, :, 3] = v + K2v  # · θ
            constant = np.zeros((n, 3, 4))
            constant[:, :, :3] = np.eye(3) + K2
            constant[:, :, 3] = Kv
            base = np.zeros((n + 2, 4, 4))
            base[:, 3, 3] = 1.0
            base[0] = np.eye(4)
            base[-1] = model.M
            tables = _Tables(block.reshape(n, 3, 12), constant, np.stack([S[:3].T, v], axis=1), base)
        model._exp_cache["tables"] = tables
    return model._exp_cache["tables"]  # type: ignore[return-value]


def joint_transforms_plain(model: ArmModel, q: Array) -> list[Array]:
    """The textbook definition: P_i = e^[S1]q1 ··· e^[Si]qi, one exp6 and one product at a time.

    The reference for :func:`joint_transforms` (tests compare the two) and the path for screws
    it does not cover.
    """
    q = _check_q(model, q)
    out = [np.eye(4)]
    for i in range(model.n):
        out.append(out[-1] @ exp6(model.screw_axes[:, i] * q[i]))
    return out


def _exponentials(tab: _Tables, qT: Array) -> Array:
    """The [R | t] blocks (n, m, 3, 4) of e^[S_i]q for the joint-major angles qT (n, m)."""
    n, m = qT.shape
    coef = np.empty((n, m, 3))
    coef[:, :, 0] = np.sin(qT)
    coef[:, :, 1] = np.cos(qT)
    coef[:, :, 2] = qT
    return (coef @ tab.rodrigues).reshape(n, m, 3, 4) + tab.constant[:, None]


def _chains(model: ArmModel, Q: Array) -> Array:
    """(n + 2, m, 4, 4) for the m configurations Q (m, n): per configuration, P_0 = I, the partial
    products P_1 … P_n, and T_s_ee = P_n M last. Joint-major, so that the prefix products slice
    the leading axis: m chains cost about the numpy calls of one."""
    tab = _tables(model)
    if tab is None:
        plains = [joint_transforms_plain(model, q) for q in Q]
        return np.array([[*plain, plain[-1] @ model.M] for plain in plains]).transpose(1, 0, 2, 3)
    m, n = Q.shape
    P = np.repeat(tab.base[:, None], m, axis=1)
    X = P[1:]  # the factors e^[S_1]q_1 … e^[S_n]q_n, M
    X[:n, :, :3, :] = _exponentials(tab, Q.T)
    _prefix_products(X)
    return P


def _prefix_products(X: Array) -> None:
    """X_i ← X_0 ··· X_i in place along the leading axis, in log2(len) batched steps
    (Hillis–Steele): after the step with stride d, X_i holds the product of the factors
    i − 2d + 1 … i. The right side is evaluated first, so the overlap is safe."""
    d = 1
    while d < len(X):
        X[d:] = X[:-d] @ X[d:]
        d *= 2


def _chain(model: ArmModel, q: Array) -> Array:
    """(n + 2, 4, 4): P_0 = I, the partial products P_1 … P_n, and T_s_ee = P_n M last."""
    q = _check_q(model, q)
    tab = _tables(model)
    if tab is None:
        plain = joint_transforms_plain(model, q)
        return np.array([*plain, plain[-1] @ model.M])
    n = model.n
    P = tab.base.copy()
    X = P[1:]
    X[:n, :3, :] = _exponentials(tab, q[:, None]).reshape(n, 3, 4)
    _prefix_products(X)
    return P


def joint_transforms(model: ArmModel, q: Array) -> Array:
    """Partial products P_i = e^[S1]q1 ··· e^[Si]qi for i = 0..n (P_0 = I), shape (n + 1, 4, 4)."""
    return _chain(model, q)[:-1]


def fk(model: ArmModel, q: Array) -> Array:
    """Tool pose T_s_ee(q) = e^[S1]q1 ··· e^[Sn]qn · M."""
    T: Array = _chain(model, q)[-1]
    return T


def fk_plain(model: ArmModel, q: Array) -> Array:
    """:func:`fk` by the textbook product (the reference the fast path is tested against)."""
    return joint_transforms_plain(model, q)[-1] @ model.M


def jacobian_from_transforms(model: ArmModel, P: Array | Sequence[Array]) -> Array:
    """J_s from the partial products of :func:`joint_transforms` (saves a second FK pass)."""
    n = model.n
    P = np.asarray(P)
    tab = _tables(model)
    if tab is None:
        return space_jacobian_plain(model, P)
    # Row i of Jᵀ is [R ω; R v] of joint i, from (axesᵀ Rᵀ): one batched product whose (n, 2, 3)
    # result is already laid out as the (n, 6) rows.
    Jt = (tab.axes_t @ P[:n, :3, :3].transpose(0, 2, 1)).reshape(n, 6)
    # v_i = R v + p × (R ω); einsum with ε is the cheapest cross product for a few rows.
    Jt[:, 3:] += np.einsum("ijk,nj,nk->ni", _LEVI_CIVITA, P[:n, :3, 3], Jt[:, :3])
    return Jt.T


def space_jacobian_plain(model: ArmModel, P: Array | Sequence[Array]) -> Array:
    """The textbook J_s: column i = Ad(P_{i−1}) S_i (the reference for the fast path)."""
    return np.column_stack([adjoint(P[i]) @ model.screw_axes[:, i] for i in range(model.n)])


def space_jacobian(model: ArmModel, q: Array) -> Array:
    """Space Jacobian J_s(q) (6×n): column i = Ad(P_{i−1}) S_i, so V_s = J_s q̇."""
    return jacobian_from_transforms(model, joint_transforms(model, q))


def fk_jacobian(model: ArmModel, q: Array, q_jacobian: Array | None = None) -> tuple[Array, Array]:
    """(T_s_ee(q), J_s) in one pass: the control loop needs both every tick. J_s is taken at
    ``q_jacobian`` when given (the loop's midpoint law: the pose measured, J half a step ahead);
    both chains then come out of one batched evaluation."""
    if q_jacobian is None:
        P = _chain(model, q)
        return P[-1], jacobian_from_transforms(model, P)
    C = _chains(model, np.stack((_check_q(model, q), _check_q(model, q_jacobian))))
    return C[-1, 0], jacobian_from_transforms(model, C[:, 1])


def fk_batch(model: ArmModel, Q: Array) -> Array:
    """Tool poses (m, 4, 4) for m configurations Q (m, n) at once (vectorised over m).

    For sampling: workspace maps, reach studies, collision sweeps. Same maths as :func:`fk`.
    """
    Q = np.asarray(Q, dtype=np.float64)
    if Q.ndim != 2 or Q.shape[1] != model.n:
        raise KinematicsError(f"Q must have shape (m, {model.n}), got {Q.shape}")
    if not np.isfinite(Q).all():
        raise KinematicsError("Q is not finite")
    tab = _tables(model)
    if tab is None:
        return np.array([fk_plain(model, q) for q in Q]).reshape(-1, 4, 4)
    m, n = Q.shape
    blocks = _exponentials(tab, Q.T)  # joint-major: one (m, 3) @ (3, 12) product per joint
    R = blocks[0, :, :, :3]
    p = blocks[0, :, :, 3]
    for i in range(1, n):
        Ri, pi = blocks[i, :, :, :3], blocks[i, :, :, 3]
        p = p + (R @ pi[:, :, None])[:, :, 0]
        R = R @ Ri
    out = np.zeros((m, 4, 4))
    out[:, :3, :3] = R @ model.M[:3, :3]
    out[:, :3, 3] = (R @ model.M[:3, 3]) + p
    out[:, 3, 3] = 1.0
    return out


def link_points(model: ArmModel, q: Array, *, samples_per_link: int = 4) -> Array:
    """Points (k, 3) [m] along the arm's centre line at q, from the first chain point to the TCP.

    Each link between consecutive chain points is sampled ``samples_per_link`` times; with the
    link radius this is a capsule chain for workspace and keep-out checks.
    """
    P = joint_transforms(model, q)
    pts = [(P[c.joints] @ np.append(c.p0, 1.0))[:3] for c in model.chain]
    pts.append((P[-1] @ model.M)[:3, 3])
    out = [pts[0]]
    for a, b in itertools.pairwise(pts):
        for k in range(1, samples_per_link + 1):
            out.append(a + (b - a) * (k / samples_per_link))
    return np.array(out)


def joint_margin(model: ArmModel, q: Array) -> Array:
    """Per-joint distance [rad] to the nearest limit; negative outside the limits."""
    q = _check_q(model, q)
    return np.asarray(np.minimum(q - model.q_min, model.q_max - q), dtype=np.float64)


def condition_number(J: Array) -> float:
    """σ_max / σ_min of J (inf at a singularity)."""
    s = np.linalg.svd(J, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 1e-12 else math.inf


def dls_solve(J: Array, V: Array, lam: float) -> Array:
    """J⁺_DLS V with J⁺_DLS = Jᵀ (J Jᵀ + λ² I)⁻¹."""
    A = J @ J.T
    A.flat[:: A.shape[0] + 1] += lam * lam  # + λ² I, without building I (IK calls this per step)
    return np.asarray(J.T @ np.linalg.solve(A, V))


# ----------------------------------------------------------------------------------------- IK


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


# The report's first guess (0, 30, 0, −90, 0, 30, 0)°; used after the caller's seeds.
REPORT_FIRST_GUESS = np.radians([0.0, 30.0, 0.0, -90.0, 0.0, 30.0, 0.0])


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

    Tries the given seeds, then the report's first guess, then ``restarts`` deterministic random
    configurations inside the limits. A solution counts only inside the joint limits with at
    least ``min_margin`` [rad] (and, with ``score``, ``score(q) ≥ min_score``). With
    ``optimize_margin`` the converged solution is moved along the self-motion (null space) to
    maximise ``score`` — by default the worst joint margin — keeping the pose.
    """
    value = score if score is not None else (lambda x: float(np.min(joint_margin(model, x))))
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
    rng = np.random.default_rng(rng_seed)
    seed_list = [_check_q(model, s) for s in seeds]
    if model.n == REPORT_FIRST_GUESS.size:
        seed_list.append(REPORT_FIRST_GUESS.copy())
    total_iterations = 0
    best: tuple[float, Array, float, float] | None = None  # (score, q, pos err, rot err)
    best_fail: tuple[float, Array, float, float] | None = None  # (score, q, ...)
    attempts = 0
    n_tries = len(seed_list) + restarts
    for attempt in range(n_tries):
        seed = seed_list[attempt] if attempt < len(seed_list) else rng.uniform(model.q_min, model.q_max)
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
        v, q, ep, er = best_fail
        margin = float(np.min(joint_margin(model, q)))
        why = (
            f"best joint margin {math.degrees(margin):.2f}° < required "
            f"{math.degrees(min_margin):.2f}° ({_worst_joint(model, q)})"
            if margin < min_margin
            else f"every solution fails the caller's check (best score {v:.4f} < {min_score:.4f})"
        )
        return IKResult(IKStatus.MARGIN, q, ep, er, margin, attempts, total_iterations, why)
    if best is None:
        raise KinematicsError("ik: no seeds and no restarts: nothing to try")
    _, q, ep, er = best
    return IKResult(
        IKStatus.NOT_CONVERGED,
        q,
        ep,
        er,
        float(np.min(joint_margin(model, q))),
        attempts,
        total_iterations,
        f"no solution inside the joint limits after {attempts} attempts "
        f"(closest: {ep * 1000:.1f} mm, {math.degrees(er):.1f}° away)",
    )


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
