"""Tests for myarm_hil.kinematics.lie: so(3)/se(3) hat, exp, log, adjoint and helpers.

Reference values come from modern_robotics (Lynch & Park's library) and from closed forms.
"""

from __future__ import annotations

import math

import modern_robotics as mr
import numpy as np
import pytest

from myarm_hil.errors import ArmError, KinematicsError
from myarm_hil.kinematics.lie import (
    adjoint,
    check_finite,
    exp3,
    exp6,
    exp6_basis,
    exp6_coefficients,
    hat3,
    hat6,
    inv_T,
    log3,
    log6,
    log6_error,
    make_T,
    orthonormalize,
    pose_error,
    quaternion_to_R,
    quaternion_xyzw,
    rot_x,
    rot_y,
    rot_z,
    rotation_angle,
    rpy_to_R,
    vee3,
    vee6,
)

SEED = 20240611
PI = math.pi

SMALL_ANGLES = [0.0, 1e-12, 1e-9, 1e-6, 1e-4, 1e-3]
NEAR_PI_ANGLES = [PI - 1e-3, PI - 1e-4, PI - 1e-6, PI - 1e-9]
AXES = {
    "x": np.array([1.0, 0.0, 0.0]),
    "y": np.array([0.0, 1.0, 0.0]),
    "z": np.array([0.0, 0.0, 1.0]),
    "-y": np.array([0.0, -1.0, 0.0]),
    "123": np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0),
    "skew": np.array([-0.3, 0.5, -0.81]) / np.linalg.norm([-0.3, 0.5, -0.81]),
    "diag": np.array([1.0, -1.0, 1.0]) / math.sqrt(3.0),
}


def _rng() -> np.random.Generator:
    return np.random.default_rng(SEED)


def _unit(rng: np.random.Generator) -> np.ndarray:
    w = rng.normal(size=3)
    return w / np.linalg.norm(w)


def _random_phis(n: int, max_angle: float = PI - 1e-2) -> list[np.ndarray]:
    rng = _rng()
    return [_unit(rng) * rng.uniform(0.0, max_angle) for _ in range(n)]


def _random_twists(n: int, max_angle: float = PI - 1e-2) -> list[np.ndarray]:
    rng = _rng()
    out = []
    for _ in range(n):
        w = _unit(rng) * rng.uniform(0.0, max_angle)
        v = rng.uniform(-1.0, 1.0, size=3)
        out.append(np.concatenate([w, v]))
    return out


def _random_T(rng: np.random.Generator) -> np.ndarray:
    return make_T(exp3(_unit(rng) * rng.uniform(0.0, PI)), rng.uniform(-1.0, 1.0, size=3))


def _assert_rotation(R: np.ndarray, atol: float = 1e-12) -> None:
    assert R.shape == (3, 3)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=atol)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=atol)


# ------------------------------------------------------------------------------ hat / vee


def test_hat3_is_the_cross_product_matrix() -> None:
    rng = _rng()
    for _ in range(20):
        w, x = rng.normal(size=3), rng.normal(size=3)
        W = hat3(w)
        np.testing.assert_allclose(W @ x, np.cross(w, x), atol=1e-14)
        np.testing.assert_array_equal(W, -W.T)
        np.testing.assert_allclose(W, mr.VecToso3(w), atol=0)


def test_hat3_accepts_integer_input_and_returns_floats() -> None:
    W = hat3(np.array([1, 2, 3]))
    assert W.dtype == np.float64
    np.testing.assert_array_equal(W, [[0.0, -3.0, 2.0], [3.0, 0.0, -1.0], [-2.0, 1.0, 0.0]])


def test_vee3_inverts_hat3() -> None:
    rng = _rng()
    for _ in range(20):
        w = rng.normal(size=3)
        np.testing.assert_allclose(vee3(hat3(w)), w, atol=1e-15)
        np.testing.assert_allclose(vee3(hat3(w)), mr.so3ToVec(hat3(w)), atol=1e-15)
    W = hat3(rng.normal(size=3))
    np.testing.assert_allclose(hat3(vee3(W)), W, atol=1e-15)


def test_vee3_ignores_the_symmetric_part() -> None:
    rng = _rng()
    w = rng.normal(size=3)
    A = rng.normal(size=(3, 3))
    np.testing.assert_allclose(vee3(hat3(w) + (A + A.T)), w, atol=1e-14)


def test_hat6_vee6_round_trip_and_layout() -> None:
    rng = _rng()
    for _ in range(20):
        V = rng.normal(size=6)
        X = hat6(V)
        assert X.shape == (4, 4)
        np.testing.assert_allclose(X[:3, :3], hat3(V[:3]), atol=0)
        np.testing.assert_allclose(X[:3, 3], V[3:], atol=0)
        np.testing.assert_array_equal(X[3], np.zeros(4))
        np.testing.assert_allclose(X, mr.VecTose3(V), atol=0)
        np.testing.assert_allclose(vee6(X), V, atol=1e-15)
        np.testing.assert_allclose(vee6(X), mr.se3ToVec(X), atol=1e-15)
    X = hat6(rng.normal(size=6))
    np.testing.assert_allclose(hat6(vee6(X)), X, atol=1e-15)


# ------------------------------------------------------------------------------ exp3 / log3


def test_exp3_gives_rotations_and_matches_modern_robotics() -> None:
    for phi in _random_phis(30, max_angle=3 * PI):
        R = exp3(phi)
        _assert_rotation(R)
        np.testing.assert_allclose(R, mr.MatrixExp3(mr.VecToso3(phi)), atol=1e-13)


def test_exp3_of_zero_is_identity() -> None:
    np.testing.assert_array_equal(exp3(np.zeros(3)), np.eye(3))


@pytest.mark.parametrize("theta", [1e-12, 1e-9, 1e-6, 1e-4 * (1 - 1e-9), 1e-4, 1e-3])
@pytest.mark.parametrize("axis", list(AXES), ids=str)
def test_exp3_near_zero_matches_the_series(theta: float, axis: str) -> None:
    w = AXES[axis]
    K = hat3(w)
    t2 = theta * theta
    # e^[w]θ = I + (θ − θ³/6 + θ⁵/120)[w] + (θ²/2 − θ⁴/24 + θ⁶/720)[w]²; the series is exact here.
    series = (
        np.eye(3)
        + (theta - theta * t2 / 6 + theta * t2 * t2 / 120) * K
        + (t2 / 2 - t2 * t2 / 24 + t2**3 / 720) * (K @ K)
    )
    R = exp3(w * theta)
    np.testing.assert_allclose(R, series, atol=1e-16, rtol=0)
    _assert_rotation(R, atol=1e-15)


def test_exp3_is_continuous_across_the_series_switch() -> None:
    w = AXES["123"]
    below, above = exp3(w * 1e-4 * (1 - 1e-12)), exp3(w * 1e-4 * (1 + 1e-12))
    np.testing.assert_allclose(below, above, atol=1e-15)


def test_exp3_rodrigues_at_a_known_angle() -> None:
    # 90° about z maps x to y.
    np.testing.assert_allclose(exp3(np.array([0.0, 0.0, PI / 2])) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(exp3(np.array([PI / 3, 0.0, 0.0])), rot_x(PI / 3), atol=1e-15)


def test_log3_round_trip_on_random_rotations() -> None:
    for phi in _random_phis(50):
        R = exp3(phi)
        np.testing.assert_allclose(log3(R), phi, atol=1e-12)
        np.testing.assert_allclose(log3(R), mr.so3ToVec(mr.MatrixLog3(R)), atol=1e-10)


def test_log3_of_identity_is_zero() -> None:
    np.testing.assert_array_equal(log3(np.eye(3)), np.zeros(3))


@pytest.mark.parametrize("theta", SMALL_ANGLES)
@pytest.mark.parametrize("axis", list(AXES), ids=str)
def test_log3_round_trip_near_zero(theta: float, axis: str) -> None:
    phi = AXES[axis] * theta
    out = log3(exp3(phi))
    # Relative accuracy: the tiny rotation vector is recovered, not rounded to zero.
    np.testing.assert_allclose(out, phi, atol=1e-15 + 1e-9 * theta, rtol=0)


@pytest.mark.parametrize("theta", NEAR_PI_ANGLES)
@pytest.mark.parametrize("axis", list(AXES), ids=str)
def test_log3_round_trip_near_pi(theta: float, axis: str) -> None:
    phi = AXES[axis] * theta
    R = exp3(phi)
    out = log3(R)
    # Below π the logarithm is unique: same axis (not flipped), same angle.
    np.testing.assert_allclose(out, phi, atol=1e-9)
    assert np.linalg.norm(out) <= PI
    np.testing.assert_allclose(exp3(out), R, atol=1e-14)


@pytest.mark.parametrize("axis", list(AXES), ids=str)
def test_log3_at_exactly_pi(axis: str) -> None:
    w = AXES[axis]
    # Built exactly symmetric (2wwᵀ − I) and via exp3 (antisymmetric part ~1e-16, either sign).
    for R in (2.0 * np.outer(w, w) - np.eye(3), exp3(w * PI)):
        out = log3(R)
        assert np.linalg.norm(out) == pytest.approx(PI, abs=1e-12)
        # At π both ±w are logarithms; the axis must be one of them.
        err = min(np.abs(out - w * PI).max(), np.abs(out + w * PI).max())
        assert err < 1e-9
        np.testing.assert_allclose(exp3(out), R, atol=1e-14)


def test_log3_on_a_rotation_with_rounding_noise_stays_finite() -> None:
    # trace slightly above 3 / below −1 from rounding must not produce NaN.
    R = np.eye(3) * (1 + 1e-15)
    assert np.all(np.isfinite(log3(R)))
    R = np.diag([1.0, -1.0, -1.0]) * (1 + 1e-15)
    out = log3(R)
    assert np.all(np.isfinite(out))
    assert np.linalg.norm(out) == pytest.approx(PI, abs=1e-7)


def test_rotation_angle() -> None:
    for phi in _random_phis(20):
        assert rotation_angle(exp3(phi)) == pytest.approx(np.linalg.norm(phi), abs=1e-12)
    assert rotation_angle(np.diag([1.0, -1.0, -1.0])) == pytest.approx(PI, abs=1e-15)
    assert rotation_angle(np.eye(3)) == 0.0


# ------------------------------------------------------------------------------ exp6 / log6


def test_exp6_matches_modern_robotics() -> None:
    for V in _random_twists(30, max_angle=3 * PI):
        T = exp6(V)
        np.testing.assert_allclose(T, mr.MatrixExp6(mr.VecTose3(V)), atol=1e-12)
        _assert_rotation(T[:3, :3])
        np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


def test_exp6_of_a_screw_axis_times_angle_matches_modern_robotics() -> None:
    # A revolute screw S = [w; −w × q] through the point q, at angles beyond π as well.
    rng = _rng()
    for _ in range(10):
        w, q = _unit(rng), rng.uniform(-0.5, 0.5, size=3)
        S = np.concatenate([w, -np.cross(w, q)])
        for theta in (-4.0, -1.0, 0.3, 2.5, 5.0):
            T = exp6(S * theta)
            np.testing.assert_allclose(T, mr.MatrixExp6(mr.VecTose3(S * theta)), atol=1e-12)
            # The point q on the axis does not move.
            np.testing.assert_allclose(T @ np.append(q, 1.0), np.append(q, 1.0), atol=1e-12)


def test_exp6_pure_translation() -> None:
    v = np.array([0.1, -0.2, 0.3])
    T = exp6(np.concatenate([np.zeros(3), v]))
    np.testing.assert_array_equal(T, make_T(np.eye(3), v))
    np.testing.assert_allclose(log6(T), np.concatenate([np.zeros(3), v]), atol=0)


def test_log6_round_trip_on_random_transforms() -> None:
    for V in _random_twists(50):
        T = exp6(V)
        np.testing.assert_allclose(log6(T), V, atol=1e-11)


def test_log6_matches_modern_robotics() -> None:
    rng = _rng()
    for _ in range(30):
        T = make_T(exp3(_unit(rng) * rng.uniform(0.0, PI - 0.1)), rng.uniform(-1, 1, size=3))
        np.testing.assert_allclose(log6(T), mr.se3ToVec(mr.MatrixLog6(T)), atol=1e-10)


@pytest.mark.parametrize("theta", SMALL_ANGLES)
@pytest.mark.parametrize("axis", ["x", "123", "skew"])
def test_exp6_log6_round_trip_near_zero(theta: float, axis: str) -> None:
    V = np.concatenate([AXES[axis] * theta, [0.3, -0.2, 0.5]])
    T = exp6(V)
    _assert_rotation(T[:3, :3], atol=1e-15)
    np.testing.assert_allclose(log6(T), V, atol=1e-12)
    # The exponential series to third order; the rest is O(θ³).
    X = hat6(V)
    series = np.eye(4) + X + X @ X / 2 + X @ X @ X / 6
    np.testing.assert_allclose(T, series, atol=theta**3 + 1e-15, rtol=0)
    if theta > 1e-5:  # modern_robotics rounds rotations below 1e-6 rad to zero
        np.testing.assert_allclose(T, mr.MatrixExp6(mr.VecTose3(V)), atol=1e-12)


def test_exp6_is_continuous_across_the_series_switch() -> None:
    V = np.concatenate([AXES["skew"], [0.3, -0.2, 0.5]])
    below, above = exp6(V * 1e-4 * (1 - 1e-12)), exp6(V * 1e-4 * (1 + 1e-12))
    np.testing.assert_allclose(below, above, atol=1e-12)
    T = exp6(V * 1e-4)
    np.testing.assert_allclose(log6(below), log6(T), atol=1e-12)


@pytest.mark.parametrize("theta", NEAR_PI_ANGLES)
@pytest.mark.parametrize("axis", list(AXES), ids=str)
def test_exp6_log6_round_trip_near_pi(theta: float, axis: str) -> None:
    V = np.concatenate([AXES[axis] * theta, [0.3, -0.2, 0.5]])
    T = exp6(V)
    out = log6(T)
    np.testing.assert_allclose(out, V, atol=1e-8)
    np.testing.assert_allclose(exp6(out), T, atol=1e-13)


@pytest.mark.parametrize("axis", list(AXES), ids=str)
def test_log6_at_exactly_pi_is_a_logarithm(axis: str) -> None:
    V = np.concatenate([AXES[axis] * PI, [0.3, -0.2, 0.5]])
    T = exp6(V)
    out = log6(T)
    # At π the logarithm is not unique (±w); it must still be a logarithm of T.
    assert np.linalg.norm(out[:3]) == pytest.approx(PI, abs=1e-12)
    np.testing.assert_allclose(exp6(out), T, atol=1e-13)


def test_log6_of_angles_beyond_pi_returns_the_principal_logarithm() -> None:
    S = np.concatenate([AXES["123"], [0.1, 0.0, -0.2]])
    T = exp6(S * 4.0)
    out = log6(T)
    assert np.linalg.norm(out[:3]) == pytest.approx(2 * PI - 4.0, abs=1e-12)
    np.testing.assert_allclose(exp6(out), T, atol=1e-13)


def test_log6_error_is_log6_of_td_t_inverse_on_random_poses() -> None:
    rng = _rng()
    for _ in range(50):
        T_d, T = _random_T(rng), _random_T(rng)
        np.testing.assert_allclose(log6_error(T_d, T), log6(T_d @ inv_T(T)), atol=1e-12)


@pytest.mark.parametrize("theta", [*SMALL_ANGLES, 0.5, 2.0, *NEAR_PI_ANGLES])
@pytest.mark.parametrize("axis", list(AXES), ids=str)
def test_log6_error_near_zero_and_near_pi(theta: float, axis: str) -> None:
    # T_d = e^[V] T: the error is V itself, through both branches of the logarithm.
    T = _random_T(_rng())
    V = np.concatenate([AXES[axis] * theta, [0.3, -0.2, 0.5]])
    T_d = exp6(V) @ T
    out = log6_error(T_d, T)
    np.testing.assert_allclose(out, log6(T_d @ inv_T(T)), atol=1e-9 if theta > 3.0 else 1e-12)
    np.testing.assert_allclose(out, V, atol=1e-8 if theta > 3.0 else 1e-12)


@pytest.mark.parametrize("axis", list(AXES), ids=str)
def test_log6_error_at_exactly_pi_is_a_logarithm(axis: str) -> None:
    T = _random_T(_rng())
    T_d = exp6(np.concatenate([AXES[axis] * PI, [0.3, -0.2, 0.5]])) @ T
    out = log6_error(T_d, T)
    assert np.linalg.norm(out[:3]) == pytest.approx(PI, abs=1e-12)
    np.testing.assert_allclose(exp6(out) @ T, T_d, atol=1e-12)


def test_log6_error_of_identical_poses_is_zero() -> None:
    T = _random_T(_rng())
    np.testing.assert_allclose(log6_error(T, T), np.zeros(6), atol=1e-15)


# ------------------------------------------------------------------------------ adjoint


def test_adjoint_matches_modern_robotics() -> None:
    rng = _rng()
    for _ in range(20):
        T = _random_T(rng)
        np.testing.assert_allclose(adjoint(T), mr.Adjoint(T), atol=1e-15)


def test_adjoint_maps_twists_like_conjugation() -> None:
    # T [V] T⁻¹ = [Ad_T V]
    rng = _rng()
    for _ in range(20):
        T, V = _random_T(rng), rng.normal(size=6)
        np.testing.assert_allclose(T @ hat6(V) @ inv_T(T), hat6(adjoint(T) @ V), atol=1e-13)
        # ... and so T e^[V] T⁻¹ = e^[Ad_T V].
        np.testing.assert_allclose(T @ exp6(V) @ inv_T(T), exp6(adjoint(T) @ V), atol=1e-12)


def test_adjoint_is_a_group_homomorphism() -> None:
    rng = _rng()
    for _ in range(10):
        A, B = _random_T(rng), _random_T(rng)
        np.testing.assert_allclose(adjoint(A @ B), adjoint(A) @ adjoint(B), atol=1e-13)
        np.testing.assert_allclose(adjoint(inv_T(A)), np.linalg.inv(adjoint(A)), atol=1e-12)
    np.testing.assert_array_equal(adjoint(np.eye(4)), np.eye(6))


def test_adjoint_of_a_pure_translation() -> None:
    # A pure rotation [w; 0] about the origin seen from a frame shifted by p gains v = p × w.
    p = np.array([0.1, 0.2, 0.3])
    w = np.array([0.0, 0.0, 1.0])
    V = adjoint(make_T(np.eye(3), p)) @ np.concatenate([w, np.zeros(3)])
    np.testing.assert_allclose(V, np.concatenate([w, np.cross(p, w)]), atol=1e-16)


# ------------------------------------------------------------------------------ transforms


def test_inv_T() -> None:
    rng = _rng()
    for _ in range(20):
        T = _random_T(rng)
        Ti = inv_T(T)
        np.testing.assert_allclose(T @ Ti, np.eye(4), atol=1e-14)
        np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-14)
        np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-13)
        np.testing.assert_allclose(Ti, mr.TransInv(T), atol=1e-15)
        np.testing.assert_array_equal(Ti[3], [0.0, 0.0, 0.0, 1.0])


def test_make_T() -> None:
    R, p = rot_z(0.3), np.array([1.0, 2.0, 3.0])
    T = make_T(R, p)
    np.testing.assert_array_equal(T[:3, :3], R)
    np.testing.assert_array_equal(T[:3, 3], p)
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(T, mr.RpToTrans(R, p), atol=0)


@pytest.mark.parametrize(("rot", "axis"), [(rot_x, AXES["x"]), (rot_y, AXES["y"]), (rot_z, AXES["z"])])
def test_elementary_rotations_match_exp3(rot: object, axis: np.ndarray) -> None:
    assert callable(rot)
    for a in (-2.0, -0.5, 0.0, 0.7, PI):
        R = rot(a)
        np.testing.assert_allclose(R, exp3(axis * a), atol=1e-15)
        _assert_rotation(R)


def test_elementary_rotations_explicitly() -> None:
    c, s = math.cos(0.4), math.sin(0.4)
    np.testing.assert_allclose(rot_x(0.4), [[1, 0, 0], [0, c, -s], [0, s, c]], atol=0)
    np.testing.assert_allclose(rot_y(0.4), [[c, 0, s], [0, 1, 0], [-s, 0, c]], atol=0)
    np.testing.assert_allclose(rot_z(0.4), [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=0)


def test_rpy_to_R_is_fixed_axis_xyz_like_urdf() -> None:
    rng = _rng()
    for _ in range(20):
        r, p, y = rng.uniform(-PI, PI, size=3)
        expected = (
            mr.MatrixExp3(mr.VecToso3([0, 0, y]))
            @ mr.MatrixExp3(mr.VecToso3([0, p, 0]))
            @ mr.MatrixExp3(mr.VecToso3([r, 0, 0]))
        )
        np.testing.assert_allclose(rpy_to_R(r, p, y), expected, atol=1e-14)


def test_rpy_to_R_known_values() -> None:
    h = PI / 2
    # roll 90°: y → z, z → −y
    np.testing.assert_allclose(rpy_to_R(h, 0, 0), [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)
    # pitch 90°: z → x, x → −z
    np.testing.assert_allclose(rpy_to_R(0, h, 0), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-15)
    # yaw 180°: the vendor tool frame at zero
    np.testing.assert_allclose(rpy_to_R(0, 0, PI), np.diag([-1.0, -1.0, 1.0]), atol=1e-15)
    # roll 90° then yaw 90° (about the fixed axes): x → y, y → z, z → x
    np.testing.assert_allclose(rpy_to_R(h, 0, h), [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    # The cube in the hole: R_y(45°)·R_x(90°) = rpy (90°, 45°, 0).
    np.testing.assert_allclose(rpy_to_R(h, PI / 4, 0), rot_y(PI / 4) @ rot_x(h), atol=1e-15)


# ------------------------------------------------------------------------------ orthonormalize


def test_orthonormalize_fixes_the_reports_rounded_place_rotation() -> None:
    # The report's place rotation R_y(45°)·R_x(90°) typed with 0.707 entries.
    R_typed = np.array([[0.707, 0.707, 0.0], [0.0, 0.0, -1.0], [-0.707, 0.707, 0.0]])
    assert abs(np.linalg.det(R_typed) - 1.0) > 1e-4  # not a rotation as typed
    R = orthonormalize(R_typed)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    # The typed matrix is the true one with its first two columns scaled: the nearest rotation
    # is the true rotation.
    np.testing.assert_allclose(R, rot_y(PI / 4) @ rot_x(PI / 2), atol=1e-14)


def test_orthonormalize_keeps_rotations_and_never_returns_a_reflection() -> None:
    rng = _rng()
    for phi in _random_phis(10):
        R = exp3(phi)
        np.testing.assert_allclose(orthonormalize(R), R, atol=1e-14)
        noisy = R + 1e-3 * rng.normal(size=(3, 3))
        out = orthonormalize(noisy)
        _assert_rotation(out, atol=1e-13)
        assert rotation_angle(out @ R.T) < 5e-3
    reflected = orthonormalize(np.diag([1.0, 1.0, -1.0]) @ rot_z(0.3))
    assert np.linalg.det(reflected) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(reflected.T @ reflected, np.eye(3), atol=1e-14)


# ------------------------------------------------------------------------------ pose_error


def test_pose_error_of_identical_poses_is_zero() -> None:
    T = make_T(rot_y(0.3), np.array([0.1, 0.2, 0.3]))
    ep, er = pose_error(T, T)
    assert ep == 0.0
    assert er == pytest.approx(0.0, abs=1e-15)


def test_pose_error_known_offsets() -> None:
    T_d = make_T(rot_z(0.2) @ rot_x(0.5), np.array([0.1, 0.2, 0.3]))
    R_off = exp3(AXES["123"] * 0.25)  # applied in the space frame
    T = make_T(R_off @ T_d[:3, :3], T_d[:3, 3] + np.array([0.003, -0.004, 0.0]))
    ep, er = pose_error(T_d, T)
    assert ep == pytest.approx(0.005, abs=1e-15)
    assert er == pytest.approx(0.25, abs=1e-12)
    assert isinstance(ep, float)
    assert isinstance(er, float)
    # Symmetric in its arguments.
    assert pose_error(T, T_d) == pytest.approx((ep, er), abs=1e-12)


def test_pose_error_of_a_half_turn() -> None:
    T_d = make_T(np.eye(3), np.zeros(3))
    T = make_T(rot_x(PI), np.zeros(3))
    assert pose_error(T_d, T) == pytest.approx((0.0, PI), abs=1e-12)


# ------------------------------------------------------------------------------ check_finite


def test_check_finite_accepts_finite_arrays() -> None:
    assert check_finite(np.array([0.0, 1e300, -1e-300]), "q") is None
    assert check_finite(np.eye(4), "T") is None


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_check_finite_raises_kinematics_error(bad: float) -> None:
    x = np.array([0.0, 1.0, bad])
    with pytest.raises(KinematicsError, match="twist V is not finite") as info:
        check_finite(x, "twist V")
    assert isinstance(info.value, ArmError)
    with pytest.raises(KinematicsError):
        check_finite(np.full((4, 4), bad), "T")


# ------------------------------------------------------------------------------ quaternions


def test_quaternion_of_known_rotations() -> None:
    np.testing.assert_allclose(quaternion_xyzw(np.eye(3)), [0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(
        quaternion_xyzw(rot_z(np.pi / 2)), [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12
    )
    np.testing.assert_allclose(quaternion_xyzw(rot_x(np.pi)), [1, 0, 0, 0], atol=1e-12)
    q = np.array(quaternion_xyzw(rpy_to_R(0.3, -1.2, 2.9)))
    assert np.linalg.norm(q) == pytest.approx(1.0) and q[3] >= 0.0


def _random_quaternions(n: int) -> list[np.ndarray]:
    rng = _rng()
    out = []
    for _ in range(n):
        q = rng.normal(size=4)
        out.append(q / np.linalg.norm(q))
    return out


def _half_turns() -> list[np.ndarray]:
    """Rotations by π (w = 0) and within 1e-9 … 1e-3 of it (w ≈ 0), about every kind of axis."""
    return [exp3(axis * angle) for axis in AXES.values() for angle in (PI, *NEAR_PI_ANGLES)]


def test_quaternion_round_trip_from_rotations() -> None:
    rotations = [exp3(phi) for phi in _random_phis(200, max_angle=PI)] + _half_turns()
    rotations += [exp3(AXES["skew"] * a) for a in SMALL_ANGLES]
    for R in rotations:
        q = quaternion_xyzw(R)
        assert len(q) == 4 and all(isinstance(x, float) for x in q)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12) and q[3] >= 0.0
        np.testing.assert_allclose(quaternion_to_R(q), R, atol=1e-12)


def test_quaternion_round_trip_from_quaternions() -> None:
    # q and −q are one rotation: the way back gives the one with w ≥ 0.
    for q in _random_quaternions(200):
        back = np.array(quaternion_xyzw(quaternion_to_R(q)))
        np.testing.assert_allclose(back, q if q[3] >= 0.0 else -q, atol=1e-12)


def test_quaternion_of_a_half_turn_is_its_axis() -> None:
    for axis in AXES.values():
        q = np.array(quaternion_xyzw(exp3(axis * PI)))
        assert q[3] == pytest.approx(0.0, abs=1e-12)
        # The axis up to its sign (a half turn about ω is one about −ω).
        np.testing.assert_allclose(abs(float(q[:3] @ axis)), 1.0, atol=1e-12)


def test_quaternion_to_R_is_a_rotation_and_matches_exp3() -> None:
    for q in _random_quaternions(50):
        R = quaternion_to_R(q)
        _assert_rotation(R, atol=1e-12)
        angle = 2.0 * math.atan2(float(np.linalg.norm(q[:3])), float(q[3]))
        axis = q[:3] / np.linalg.norm(q[:3])
        np.testing.assert_allclose(R, exp3(axis * angle), atol=1e-12)


def test_the_exponential_of_one_screw_from_its_basis_at_every_u() -> None:
    """Σ c_k(u) E_k is e^[X u] for rotations large and small, none at all, and pure rotations,
    from u = 0 to past 1 (a segment samples its one screw this way every tick)."""
    rng = np.random.default_rng(21)
    screws = [rng.normal(size=6) for _ in range(20)]
    screws += [np.r_[0.0, 0.0, 0.0, 0.1, -0.2, 0.05], np.r_[1e-9, -2e-9, 0.0, 0.1, 0.0, 0.0]]
    screws += [np.r_[0.0, 0.0, 3.0, 0.0, 0.0, 0.0], np.r_[rng.normal(size=3) * 1e-5, rng.normal(size=3)]]
    for X in screws:
        E = exp6_basis(X)
        rate = float(np.linalg.norm(X[:3]))
        for u in (0.0, 1e-7, 0.013, 0.5, 0.97, 1.0, 1.3):
            got = np.einsum("k,kij->ij", np.array(exp6_coefficients(rate, u)), E)
            np.testing.assert_allclose(got, exp6(X * u), atol=1e-14)
            np.testing.assert_array_equal(got[3], [0.0, 0.0, 0.0, 1.0])
