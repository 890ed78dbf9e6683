"""so(3) / se(3): hat, exponential, logarithm, adjoint. Pure functions on numpy arrays.

Twists are ``[ω; v]`` (angular first). Exponential coordinates carry the angle: ``exp3(ω θ)``,
``exp6(S θ)``. Every function is numerically sound near θ = 0 (series expansions) and, for the
logarithms, near θ = π (axis from the symmetric part).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from myarm_hil.errors import KinematicsError

Array = NDArray[np.float64]

_SMALL = 1e-6
# Below this distance from π the antisymmetric part of R no longer fixes the axis well.
_NEAR_PI = 1e-3


def hat3(w: Array) -> Array:
    """[w]: the 3×3 skew matrix with [w] x = w × x."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=np.float64)


def vee3(W: Array) -> Array:
    """Inverse of :func:`hat3` (uses the antisymmetric part)."""
    return 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])


def hat6(V: Array) -> Array:
    """[V] ∈ se(3) for a twist V = [ω; v]."""
    out = np.zeros((4, 4))
    out[:3, :3] = hat3(V[:3])
    out[:3, 3] = V[3:]
    return out


def vee6(X: Array) -> Array:
    """Inverse of :func:`hat6`."""
    return np.concatenate([vee3(X[:3, :3]), X[:3, 3]])


def _exp_coeffs(theta: float) -> tuple[float, float, float]:
    """A = sinθ/θ, B = (1 − cosθ)/θ², C = (θ − sinθ)/θ³, by series near 0."""
    if theta < 1e-4:
        t2 = theta * theta
        return 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    s, c = math.sin(theta), math.cos(theta)
    return s / theta, (1.0 - c) / theta**2, (theta - s) / theta**3


def exp3(phi: Array) -> Array:
    """Rotation matrix e^[φ] for a rotation vector φ = ω θ (Rodrigues)."""
    theta = float(np.linalg.norm(phi))
    A, B, _ = _exp_coeffs(theta)
    K = hat3(phi)
    return np.eye(3) + A * K + B * (K @ K)


def log3(R: Array) -> Array:
    """Rotation vector φ = ω θ with e^[φ] = R and θ ∈ [0, π]."""
    skew = vee3(R)  # = sinθ ω
    s = float(np.linalg.norm(skew))
    c = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))
    theta = math.atan2(s, c)
    if theta < _SMALL:
        return skew * (1.0 + theta * theta / 6.0)
    if theta < math.pi - _NEAR_PI:
        return skew * (theta / s)
    # Near π: (R + Rᵀ)/2 − cosθ I = (1 − cosθ) ω ωᵀ; take its best-conditioned column.
    S = 0.5 * (R + R.T) - c * np.eye(3)
    i = int(np.argmax(np.diag(S)))
    w = S[:, i] / math.sqrt(max(S[i, i], 1e-300))
    w /= np.linalg.norm(w)
    if float(w @ skew) < 0.0:
        w = -w
    return w * theta


def exp6(V: Array) -> Array:
    """Homogeneous transform e^[V] for exponential coordinates V = [ω θ; v θ]."""
    phi = V[:3]
    theta = float(np.linalg.norm(phi))
    A, B, C = _exp_coeffs(theta)
    K = hat3(phi)
    K2 = K @ K
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + A * K + B * K2
    T[:3, 3] = (np.eye(3) + B * K + C * K2) @ V[3:]
    return T


def log6(T: Array) -> Array:
    """Exponential coordinates V = [ω θ; v θ] with e^[V] = T (θ ∈ [0, π])."""
    phi = log3(T[:3, :3])
    theta = float(np.linalg.norm(phi))
    K = hat3(phi)
    if theta < 1e-4:
        d = 1.0 / 12.0 + theta * theta / 720.0
    else:
        half = 0.5 * theta
        d = (1.0 - half * math.cos(half) / math.sin(half)) / (theta * theta)
    G_inv = np.eye(3) - 0.5 * K + d * (K @ K)
    return np.concatenate([phi, G_inv @ T[:3, 3]])


def adjoint(T: Array) -> Array:
    """Ad_T (6×6) mapping twists [ω; v] from the frame of T to the frame it is expressed in."""
    R = T[:3, :3]
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, 3:] = R
    out[3:, :3] = hat3(T[:3, 3]) @ R
    return out


def inv_T(T: Array) -> Array:
    """Inverse of a homogeneous transform, without a general matrix inverse."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def make_T(R: Array, p: Array) -> Array:
    """Homogeneous transform from a rotation and a translation [m]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def rot_x(a: float) -> Array:
    """Rotation by ``a`` [rad] about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> Array:
    """Rotation by ``a`` [rad] about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> Array:
    """Rotation by ``a`` [rad] about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_R(roll: float, pitch: float, yaw: float) -> Array:
    """R = R_z(yaw) · R_y(pitch) · R_x(roll) (fixed-axis x-y-z, as URDF's rpy) [rad]."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def orthonormalize(R: Array) -> Array:
    """The nearest rotation matrix to R (SVD), for rotations typed with rounded entries."""
    U, _, Vt = np.linalg.svd(R)
    out = U @ Vt
    if np.linalg.det(out) < 0.0:
        U[:, -1] = -U[:, -1]
        out = U @ Vt
    return np.asarray(out, dtype=np.float64)


def rotation_angle(R: Array) -> float:
    """Angle [rad] of a rotation matrix, in [0, π]."""
    return float(np.linalg.norm(log3(R)))


def pose_error(T_d: Array, T: Array) -> tuple[float, float]:
    """Tracking error of T against T_d: (‖p_d − p‖ [m], ‖log(R_d Rᵀ)‖ [rad])."""
    return (
        float(np.linalg.norm(T_d[:3, 3] - T[:3, 3])),
        rotation_angle(T_d[:3, :3] @ T[:3, :3].T),
    )


def check_finite(x: Array, what: str) -> None:
    """Raise KinematicsError when ``x`` holds NaN or inf."""
    if not np.all(np.isfinite(x)):
        raise KinematicsError(f"{what} is not finite: {x!r}")
