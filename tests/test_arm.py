"""Tests for myarm_hil.kinematics.arm: PoE forward kinematics, space Jacobian, link points, IK.

Both robot files are exercised: the report's model (the default) and the vendor URDF's.
References: modern_robotics (FKinSpace, JacobianSpace) and finite differences of FK.
"""

from __future__ import annotations

import dataclasses
import math

import modern_robotics as mr
import numpy as np
import pytest

from myarm_hil.config import DATA_DIR, load_robot
from myarm_hil.errors import KinematicsError
from myarm_hil.kinematics import (
    ArmModel,
    IKStatus,
    condition_number,
    fk,
    fk_jacobian,
    ik,
    joint_margin,
    link_points,
    space_jacobian,
)
from myarm_hil.kinematics.arm import (
    dls_solve,
    fk_jacobian_chain,
    fk_jacobian_fk,
    fk_plain,
    joint_transforms,
    joint_transforms_plain,
    space_jacobian_plain,
)
from myarm_hil.kinematics.ik import reach_check
from myarm_hil.kinematics.lie import adjoint, exp6, inv_T, log6, make_T, pose_error, rot_x

SEED = 7
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z down, x along +x_s (the task's grasp convention)
GRASP = make_T(TOOL_DOWN, np.array([0.175, 0.025, 0.030]))
HOVER_REPORT = make_T(TOOL_DOWN, np.array([0.175, -0.005, 0.280]))
# Tool pointing straight up, low and close to the base: the wrist centre is 0.23 m from the
# shoulder (inside the 0.243 m reach), but reaching it needs J2 and J6 beyond their limits.
UP_LOW = make_T(np.eye(3), np.array([0.10, 0.0, 0.10]))


@pytest.fixture(scope="module")
def report() -> ArmModel:
    return load_robot()


@pytest.fixture(scope="module")
def vendor() -> ArmModel:
    return load_robot(DATA_DIR / "robot-vendor-urdf.toml")


@pytest.fixture(scope="module", params=["report", "vendor"])
def model(request: pytest.FixtureRequest) -> ArmModel:
    m = request.getfixturevalue(request.param)
    assert isinstance(m, ArmModel)
    return m


def _random_qs(model: ArmModel, n: int, seed: int = SEED) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(model.q_min, model.q_max) for _ in range(n)]


def _wide_limits(model: ArmModel) -> ArmModel:
    """The same arm with every joint free over ±2π (a fresh model, not dataclasses.replace)."""
    return ArmModel(
        name=model.name + "-wide",
        screw_axes=model.screw_axes.copy(),
        M=model.M.copy(),
        q_min=np.full(model.n, -2 * math.pi),
        q_max=np.full(model.n, 2 * math.pi),
        dq_max=model.dq_max.copy(),
        home_q=model.home_q.copy(),
        joint_names=model.joint_names,
        chain=model.chain,
    )


# ------------------------------------------------------------------------------ model


def test_models_have_seven_joints(model: ArmModel) -> None:
    assert model.n == 7
    assert model.screw_axes.shape == (6, 7)
    np.testing.assert_allclose(model.q_mid, 0.5 * (model.q_min + model.q_max), atol=0)
    assert np.all(model.q_min < model.home_q)
    assert np.all(model.home_q < model.q_max)


# ------------------------------------------------------------------------------ FK


def test_fk_at_zero_is_M(model: ArmModel) -> None:
    np.testing.assert_allclose(fk(model, np.zeros(7)), model.M, atol=1e-15)


def test_fk_matches_modern_robotics(model: ArmModel) -> None:
    for q in _random_qs(model, 25):
        T = fk(model, q)
        np.testing.assert_allclose(T, mr.FKinSpace(model.M, model.screw_axes, q), atol=1e-12)
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-13)
        np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


def test_fk_is_the_product_of_exponentials(model: ArmModel) -> None:
    q = _random_qs(model, 1, seed=3)[0]
    T = np.eye(4)
    for i in range(7):
        T = T @ exp6(model.screw_axes[:, i] * q[i])
    np.testing.assert_allclose(fk(model, q), T @ model.M, atol=1e-13)


def test_fk_accepts_lists(report: ArmModel) -> None:
    q = [0.1, 0.2, 0.3, -0.4, 0.5, 0.6, 0.7]
    np.testing.assert_array_equal(fk(report, q), fk(report, np.array(q)))  # type: ignore[arg-type]


def test_joint_transforms_are_partial_products(report: ArmModel) -> None:
    q = _random_qs(report, 1, seed=11)[0]
    P = joint_transforms(report, q)
    assert len(P) == 8
    np.testing.assert_array_equal(P[0], np.eye(4))
    for i in range(1, 8):
        expected = mr.FKinSpace(np.eye(4), report.screw_axes[:, :i], q[:i])
        np.testing.assert_allclose(P[i], expected, atol=1e-12)


def test_fk_at_home_report_model(report: ArmModel) -> None:
    T = fk(report, report.home_q)
    # TCP ≈ (0.120, 0, 0.144), tool z pointing down.
    np.testing.assert_allclose(T[:3, 3], [0.120, 0.0, 0.144], atol=5e-4)
    np.testing.assert_allclose(T[:3, 3], [0.11983, 0.0, 0.14402], atol=1e-5)
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-12)
    assert condition_number(space_jacobian(report, report.home_q)) == pytest.approx(26, abs=0.5)


def test_fk_at_home_vendor_model(vendor: ArmModel) -> None:
    T = fk(vendor, vendor.home_q)
    # The vendor's tool frame is R_z(π) at zero: tool down, x along +x_s at the observation pose.
    np.testing.assert_allclose(T[:3, 3], [0.126, 0.0, 0.144], atol=5e-4)
    np.testing.assert_allclose(T[:3, :3], TOOL_DOWN, atol=1e-12)
    assert 20 < condition_number(space_jacobian(vendor, vendor.home_q)) < 35


# ------------------------------------------------------------------------------ Jacobian


def test_space_jacobian_matches_modern_robotics(model: ArmModel) -> None:
    for q in _random_qs(model, 25):
        J = space_jacobian(model, q)
        assert J.shape == (6, 7)
        np.testing.assert_allclose(J, mr.JacobianSpace(model.screw_axes, q), atol=1e-12)


def test_space_jacobian_first_column_is_the_first_screw_axis(model: ArmModel) -> None:
    for q in _random_qs(model, 5):
        np.testing.assert_allclose(space_jacobian(model, q)[:, 0], model.screw_axes[:, 0], atol=0)
    np.testing.assert_allclose(space_jacobian(model, np.zeros(7)), model.screw_axes, atol=1e-15)


def test_space_jacobian_against_finite_differences(model: ArmModel) -> None:
    h = 1e-6
    for q in _random_qs(model, 8, seed=99):
        T = fk(model, q)
        T_inv = inv_T(T)
        J = space_jacobian(model, q)
        for i in range(7):
            e = np.zeros(7)
            e[i] = h
            plus = log6(fk(model, q + e) @ T_inv)
            minus = log6(fk(model, q - e) @ T_inv)
            np.testing.assert_allclose((plus - minus) / (2 * h), J[:, i], atol=1e-8)


def test_space_jacobian_maps_joint_velocity_to_the_space_twist(report: ArmModel) -> None:
    # V_s = J q̇: T(q + q̇ dt) ≈ e^[V_s dt] T(q)
    q = _random_qs(report, 1, seed=5)[0]
    dq = np.array([0.3, -0.2, 0.5, 0.1, -0.4, 0.2, 0.6])
    dt = 1e-7
    V = space_jacobian(report, q) @ dq
    np.testing.assert_allclose(fk(report, q + dq * dt), exp6(V * dt) @ fk(report, q), atol=1e-12)


def test_jacobian_at_zero_is_rank_three(model: ArmModel) -> None:
    J = space_jacobian(model, np.zeros(7))
    assert np.linalg.matrix_rank(J) == 3
    assert condition_number(J) == math.inf


def test_fk_jacobian_equals_fk_and_space_jacobian(model: ArmModel) -> None:
    for q in [*_random_qs(model, 10), model.home_q, np.zeros(7)]:
        T, J = fk_jacobian(model, q)
        np.testing.assert_array_equal(T, fk(model, q))
        np.testing.assert_array_equal(J, space_jacobian(model, q))


def test_fk_jacobian_at_a_second_configuration_is_one_batched_pass_of_both(model: ArmModel) -> None:
    """The loop's pair: T at the measured q, J half a step ahead, from one batched chain."""
    qs = [*_random_qs(model, 10), model.home_q, np.zeros(7)]
    for q, q_J in zip(qs, qs[1:] + qs[:1], strict=True):
        T, J = fk_jacobian(model, q, q_J)
        np.testing.assert_allclose(T, fk_plain(model, q), atol=1e-14)
        np.testing.assert_allclose(
            J, space_jacobian_plain(model, joint_transforms_plain(model, q_J)), atol=1e-14
        )
    with pytest.raises(KinematicsError, match="shape"):
        fk_jacobian(model, model.home_q, np.zeros(6))
    with pytest.raises(KinematicsError, match="finite"):
        fk_jacobian(model, model.home_q, np.full(7, np.nan))


def test_fk_jacobian_fk_is_the_pair_and_a_third_pose_in_one_pass(model: ArmModel) -> None:
    """The loop's triple when its reference is a joint path's FK."""
    qs = [*_random_qs(model, 10), model.home_q, np.zeros(7)]
    for q, q_J, q_f in zip(qs, qs[1:] + qs[:1], qs[2:] + qs[:2], strict=True):
        T, J, T_f = fk_jacobian_fk(model, q, q_J, q_f)
        np.testing.assert_allclose(T, fk_plain(model, q), atol=1e-14)
        np.testing.assert_allclose(
            J, space_jacobian_plain(model, joint_transforms_plain(model, q_J)), atol=1e-14
        )
        np.testing.assert_allclose(T_f, fk_plain(model, q_f), atol=1e-14)
    with pytest.raises(KinematicsError, match="finite"):
        fk_jacobian_fk(model, model.home_q, model.home_q, np.full(7, np.inf))


def test_fk_jacobian_chain_gives_the_chain_at_q_with_the_jacobian_and_the_reference(
    model: ArmModel,
) -> None:
    """The loop's tick: the partial products and T at q, J at the midpoint (else at q) and the
    joint path's FK when asked, in every combination of the optional rows."""
    qs = [*_random_qs(model, 6), model.home_q, np.zeros(7)]
    for q, q_J, q_f in zip(qs, qs[1:] + qs[:1], qs[2:] + qs[:2], strict=True):
        for qj in (None, q_J):
            for qf in (None, q_f):
                C, J, T_f = fk_jacobian_chain(model, q, qj, qf)
                plain = joint_transforms_plain(model, q)
                assert C.shape == (model.n + 2, 4, 4)
                np.testing.assert_allclose(C[:-1], plain, atol=1e-14)
                np.testing.assert_allclose(C[-1], fk_plain(model, q), atol=1e-14)
                at = q if qj is None else qj
                np.testing.assert_allclose(
                    J, space_jacobian_plain(model, joint_transforms_plain(model, at)), atol=1e-14
                )
                if qf is None:
                    assert T_f is None
                else:
                    assert T_f is not None
                    np.testing.assert_allclose(T_f, fk_plain(model, qf), atol=1e-14)
    with pytest.raises(KinematicsError, match="shape"):
        fk_jacobian_chain(model, model.home_q, np.zeros(6))
    with pytest.raises(KinematicsError, match="finite"):
        fk_jacobian_chain(model, np.full(7, np.nan))


def test_condition_number(report: ArmModel) -> None:
    J = space_jacobian(report, report.home_q)
    assert condition_number(J) == pytest.approx(np.linalg.cond(J), rel=1e-12)
    assert condition_number(np.eye(6)) == 1.0
    assert condition_number(np.diag([1.0, 2.0, 4.0])) == pytest.approx(4.0)


def test_dls_solve(report: ArmModel) -> None:
    J = space_jacobian(report, report.home_q)
    V = np.array([0.1, -0.2, 0.05, 0.01, 0.02, -0.03])
    # λ = 0 on a full-rank 6×7 Jacobian: the minimum-norm exact solution J⁺V.
    dq0 = dls_solve(J, V, 0.0)
    np.testing.assert_allclose(dq0, np.linalg.pinv(J) @ V, atol=1e-12)
    np.testing.assert_allclose(J @ dq0, V, atol=1e-12)
    lam = 0.05
    dq = dls_solve(J, V, lam)
    np.testing.assert_allclose(dq, J.T @ np.linalg.inv(J @ J.T + lam**2 * np.eye(6)) @ V, atol=1e-12)
    assert np.linalg.norm(dq) < np.linalg.norm(dq0)  # damping shortens the step


# ------------------------------------------------------------------------------ link points


def test_link_points_run_from_shoulder_to_tcp(model: ArmModel) -> None:
    shoulder = next(c for c in model.chain if c.name == "shoulder")
    for q in [*_random_qs(model, 5), model.home_q, np.zeros(7)]:
        pts = link_points(model, q)
        assert pts.shape == (1 + 4 * len(model.chain), 3)
        # The shoulder lies on J1's axis: it does not move.
        np.testing.assert_allclose(pts[0], shoulder.p0, atol=1e-15)
        np.testing.assert_allclose(pts[-1], fk(model, q)[:3, 3], atol=1e-15)


def test_link_points_samples_and_chain_points(report: ArmModel) -> None:
    q = _random_qs(report, 1, seed=21)[0]
    corners = link_points(report, q, samples_per_link=1)
    assert corners.shape == (5, 3)  # shoulder, elbow, wrist, flange, TCP
    fine = link_points(report, q, samples_per_link=4)
    np.testing.assert_allclose(fine[::4], corners, atol=1e-15)
    # Intermediate samples lie on the straight segments.
    np.testing.assert_allclose(fine[2], 0.5 * (corners[0] + corners[1]), atol=1e-15)
    # Each chain point moves with its first `joints` joints.
    for k, c in enumerate(report.chain):
        P = mr.FKinSpace(np.eye(4), report.screw_axes[:, : c.joints], q[: c.joints])
        np.testing.assert_allclose(corners[k], (P @ np.append(c.p0, 1.0))[:3], atol=1e-12)


def test_link_points_keep_link_lengths(report: ArmModel) -> None:
    expected = [0.1155, 0.12783, 0.06598, math.hypot(0.075, 0.008)]
    for q in _random_qs(report, 5):
        corners = link_points(report, q, samples_per_link=1)
        lengths = np.linalg.norm(np.diff(corners, axis=0), axis=1)
        np.testing.assert_allclose(lengths, expected, atol=1e-12)


# ------------------------------------------------------------------------------ joint margin


def test_joint_margin(report: ArmModel) -> None:
    half = 0.5 * (report.q_max - report.q_min)
    np.testing.assert_allclose(joint_margin(report, report.q_mid), half, atol=1e-15)
    np.testing.assert_allclose(joint_margin(report, report.q_min), np.zeros(7), atol=0)
    np.testing.assert_allclose(joint_margin(report, report.q_max), np.zeros(7), atol=0)
    home = joint_margin(report, report.home_q)
    # J4 at −90° is 23° from −113°; J6 at −90° is 25° from −115°; J1 at 0 is 160° from ±160°.
    np.testing.assert_allclose(np.degrees(home[[0, 3, 5]]), [160.0, 23.0, 25.0], atol=1e-9)
    outside = report.q_max.copy()
    outside[2] += 0.1
    m = joint_margin(report, outside)
    assert m[2] == pytest.approx(-0.1)
    assert m.shape == (7,)


def test_joint_margin_rejects_wrong_shape(report: ArmModel) -> None:
    with pytest.raises(KinematicsError):
        joint_margin(report, np.array([0.0]))


# ------------------------------------------------------------------------------ IK


def test_ik_converges_for_the_grasp_pose(report: ArmModel) -> None:
    r = ik(report, GRASP)
    assert r.ok
    assert r.status is IKStatus.CONVERGED
    assert r.reason == ""
    assert r.q.shape == (7,)
    assert np.all(r.q >= report.q_min)
    assert np.all(r.q <= report.q_max)
    ep, er = pose_error(GRASP, fk(report, r.q))
    assert ep < 1e-6
    assert er < 1e-6
    np.testing.assert_allclose(fk(report, r.q), GRASP, atol=1e-6)
    assert r.position_error == pytest.approx(ep, abs=1e-12)
    assert r.rotation_error == pytest.approx(er, abs=1e-12)
    assert r.margin == pytest.approx(float(np.min(joint_margin(report, r.q))))
    assert r.margin > 0.0
    assert r.attempts >= 1
    assert r.iterations >= 1


def test_ik_is_deterministic(report: ArmModel) -> None:
    a, b = ik(report, GRASP), ik(report, GRASP)
    np.testing.assert_array_equal(a.q, b.q)
    assert (a.status, a.attempts, a.iterations) == (b.status, b.attempts, b.iterations)


def test_ik_round_trips_fk_samples(model: ArmModel) -> None:
    rng = np.random.default_rng(SEED)
    # Sample well inside the limits so that a solution with margin exists.
    for _ in range(4):
        q0 = model.q_mid + 0.6 * rng.uniform(-1, 1, 7) * 0.5 * (model.q_max - model.q_min)
        T = fk(model, q0)
        r = ik(model, T)
        assert r.ok, r.reason
        assert np.all((r.q >= model.q_min) & (r.q <= model.q_max))
        np.testing.assert_allclose(fk(model, r.q), T, atol=1e-6)


def test_ik_uses_the_callers_seed_first(report: ArmModel) -> None:
    q0 = np.radians([10.0, 20.0, -30.0, -60.0, 15.0, -40.0, 25.0])
    r = ik(report, fk(report, q0), seeds=[q0], optimize_margin=False)
    assert r.ok
    assert r.attempts == 1
    np.testing.assert_allclose(r.q, q0, atol=1e-12)


def test_ik_widens_the_margin_along_the_self_motion(report: ArmModel) -> None:
    q0 = np.radians([10.0, 20.0, -30.0, -100.0, 15.0, -40.0, 25.0])
    T = fk(report, q0)
    plain = ik(report, T, seeds=[q0], optimize_margin=False)
    wide = ik(report, T, seeds=[q0], optimize_margin=True)
    assert plain.ok
    assert wide.ok
    assert wide.margin >= plain.margin
    np.testing.assert_allclose(fk(report, wide.q), T, atol=1e-6)


def test_ik_respects_min_margin(report: ArmModel) -> None:
    r = ik(report, GRASP, min_margin=0.2)
    assert r.ok
    assert r.margin >= 0.2
    assert float(np.min(joint_margin(report, r.q))) >= 0.2
    np.testing.assert_allclose(fk(report, r.q), GRASP, atol=1e-6)


def test_ik_reports_a_margin_it_cannot_keep(report: ArmModel) -> None:
    # The grasp pose keeps ~21° at best (J4 binds); 28.65° (0.5 rad) is not possible.
    r = ik(report, GRASP, min_margin=0.5, restarts=5)
    assert not r.ok
    assert r.status is IKStatus.MARGIN
    assert r.margin < 0.5
    assert "required 28.65°" in r.reason
    assert "(J" in r.reason
    # The closest attempt still reaches the pose.
    np.testing.assert_allclose(fk(report, r.q), GRASP, atol=1e-6)


def test_reach_check(report: ArmModel, vendor: ArmModel) -> None:
    assert reach_check(report, GRASP) == ""
    assert reach_check(report, UP_LOW) == ""
    msg = reach_check(report, HOVER_REPORT)
    assert "reach is 0.243 m" in msg
    assert "from the shoulder" in msg
    # The vendor's links are shorter.
    assert "reach is 0.236 m" in reach_check(vendor, HOVER_REPORT)


def test_ik_refuses_the_reports_hover_as_out_of_reach(report: ArmModel) -> None:
    r = ik(report, HOVER_REPORT)
    assert not r.ok
    assert r.status is IKStatus.OUT_OF_REACH
    assert "reach is 0.243 m" in r.reason
    assert r.attempts == 0
    assert np.all((r.q >= report.q_min) & (r.q <= report.q_max))
    assert r.position_error == math.inf


def test_ik_explains_a_pose_in_reach_but_outside_the_joint_limits(report: ArmModel) -> None:
    assert reach_check(report, UP_LOW) == ""
    r = ik(report, UP_LOW)
    assert not r.ok
    assert r.status is IKStatus.NOT_CONVERGED
    assert "joint limits" in r.reason
    assert "attempts" in r.reason
    assert np.all((r.q >= report.q_min) & (r.q <= report.q_max))
    assert r.position_error > 1e-3
    # Without the limits the same arm reaches it: the limits are what rule it out.
    wide = _wide_limits(report)
    free = ik(wide, UP_LOW)
    assert free.ok
    np.testing.assert_allclose(fk(wide, free.q), UP_LOW, atol=1e-6)
    assert np.any((free.q < report.q_min) | (free.q > report.q_max))


# ------------------------------------------------------------------------------ bad input


BAD_Q = [
    pytest.param(np.zeros(6), id="short"),
    pytest.param(np.zeros(8), id="long"),
    pytest.param(np.zeros((7, 1)), id="column"),
    pytest.param(np.float64(0.0), id="scalar"),
    pytest.param(np.array([0, 0, math.nan, 0, 0, 0, 0]), id="nan"),
    pytest.param(np.array([0, 0, 0, 0, 0, math.inf, 0]), id="inf"),
]


@pytest.mark.parametrize("q", BAD_Q)
@pytest.mark.parametrize(
    "func",
    [fk, space_jacobian, fk_jacobian, link_points, joint_transforms],
    ids=lambda f: f.__name__,
)
def test_bad_q_raises_kinematics_error(report: ArmModel, func: object, q: np.ndarray) -> None:
    assert callable(func)
    with pytest.raises(KinematicsError, match="q"):
        func(report, q)


@pytest.mark.parametrize(
    "T",
    [
        pytest.param(np.eye(3), id="3x3"),
        pytest.param(np.eye(4)[:3], id="3x4"),
        pytest.param(np.full((4, 4), math.nan), id="nan"),
        pytest.param(make_T(np.eye(3), np.array([0.1, math.inf, 0.1])), id="inf"),
    ],
)
def test_ik_bad_target_raises_kinematics_error(report: ArmModel, T: np.ndarray) -> None:
    with pytest.raises(KinematicsError, match="T_target"):
        ik(report, T)


def test_ik_nan_seed_raises_kinematics_error(report: ArmModel) -> None:
    seed = np.zeros(7)
    seed[1] = math.nan
    with pytest.raises(KinematicsError):
        ik(report, GRASP, seeds=[seed])


@pytest.mark.parametrize("seed", [np.zeros(1), np.zeros(3)], ids=["len1", "len3"])
def test_ik_wrong_seed_shape_raises_kinematics_error(report: ArmModel, seed: np.ndarray) -> None:
    with pytest.raises(KinematicsError):
        ik(report, GRASP, seeds=[seed])


@pytest.mark.parametrize("which", ["rotation", "bottom_row"])
def test_ik_rejects_a_target_that_is_not_a_rigid_transform(report: ArmModel, which: str) -> None:
    T = GRASP.copy()
    if which == "rotation":
        # The course report's place rotation rounded to 3 digits, never re-orthonormalised.
        T[:3, :3] = np.array([[0.707, 0.707, 0.0], [0.0, 0.0, -1.0], [-0.707, 0.707, 0.0]])
    else:
        T[3, 3] = 2.0
    with pytest.raises(KinematicsError):
        ik(report, T, restarts=2)


def test_ik_with_no_attempts_does_not_assert(report: ArmModel) -> None:
    six = ArmModel(
        name="six",
        screw_axes=report.screw_axes[:, :6].copy(),
        M=report.M.copy(),
        q_min=report.q_min[:6].copy(),
        q_max=report.q_max[:6].copy(),
        dq_max=report.dq_max[:6].copy(),
        home_q=report.home_q[:6].copy(),
        joint_names=report.joint_names[:6],
    )
    T = fk(six, six.home_q)
    try:
        r = ik(six, T, restarts=0)
    except KinematicsError as exc:
        assert "restarts" in str(exc) or "seed" in str(exc)
        return
    assert not r.ok
    assert r.attempts == 0
    assert r.reason


def test_dataclasses_replace_gives_a_consistent_model(report: ArmModel) -> None:
    q = np.radians([10.0, 20.0, 30.0, -40.0, 50.0, 60.0, 70.0])
    fresh = load_robot()
    fk(fresh, q)  # fills the cache
    S2 = fresh.screw_axes.copy()
    S2[3, 1] = -0.2  # J2's axis 3 cm higher
    moved = dataclasses.replace(fresh, screw_axes=S2)
    np.testing.assert_allclose(fk(moved, q), mr.FKinSpace(moved.M, S2, q), atol=1e-12)


def test_fk_of_a_rotated_copy_is_consistent(report: ArmModel) -> None:
    # A model built from scratch with a base rotated by R_x(0.3): FK = T_base · FK(q).
    base = make_T(rot_x(0.3), np.array([0.0, 0.0, 0.05]))
    moved = ArmModel(
        name="moved",
        screw_axes=adjoint(base) @ report.screw_axes,
        M=base @ report.M,
        q_min=report.q_min,
        q_max=report.q_max,
        dq_max=report.dq_max,
        home_q=report.home_q,
        joint_names=report.joint_names,
    )
    for q in _random_qs(report, 5):
        np.testing.assert_allclose(fk(moved, q), base @ fk(report, q), atol=1e-12)
        np.testing.assert_allclose(
            space_jacobian(moved, q), adjoint(base) @ space_jacobian(report, q), atol=1e-12
        )


# ------------------------------------------------------------------- fast paths vs plain


def test_fast_fk_and_jacobian_equal_the_textbook_products(model: ArmModel) -> None:

    for q in [*_random_qs(model, 50), np.zeros(model.n), model.q_min, model.q_max]:
        P_plain = joint_transforms_plain(model, q)
        np.testing.assert_allclose(joint_transforms(model, q), np.array(P_plain), atol=1e-14)
        np.testing.assert_allclose(fk(model, q), fk_plain(model, q), atol=1e-14)
        T, J = fk_jacobian(model, q)
        np.testing.assert_allclose(T, fk_plain(model, q), atol=1e-14)
        np.testing.assert_allclose(J, space_jacobian_plain(model, P_plain), atol=1e-14)
        np.testing.assert_allclose(space_jacobian(model, q), J, atol=0.0)


def test_batched_fk_equals_fk_one_by_one(model: ArmModel) -> None:
    from myarm_hil.kinematics.arm import fk_batch, fk_plain

    Q = np.array(_random_qs(model, 300))
    T = fk_batch(model, Q)
    assert T.shape == (300, 4, 4)
    for Ti, q in zip(T, Q, strict=True):
        np.testing.assert_allclose(Ti, fk_plain(model, q), atol=1e-14)
    assert fk_batch(model, Q[:0]).shape == (0, 4, 4)


@pytest.mark.parametrize(
    "Q",
    [
        pytest.param(np.zeros(7), id="one-q"),
        pytest.param(np.zeros((3, 6)), id="six-columns"),
        pytest.param(np.array([[0.0] * 6 + [math.nan]]), id="nan"),
    ],
)
def test_batched_fk_rejects_bad_input(report: ArmModel, Q: np.ndarray) -> None:
    from myarm_hil.kinematics.arm import fk_batch

    with pytest.raises(KinematicsError, match="Q"):
        fk_batch(report, Q)


def test_a_prismatic_joint_takes_the_plain_path_and_agrees_with_modern_robotics(report: ArmModel) -> None:
    from myarm_hil.kinematics.arm import fk_batch

    S = report.screw_axes.copy()
    S[:, 2] = [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # J3 slides along z
    slider = dataclasses.replace(report, name="slider", screw_axes=S, chain=())
    for q in _random_qs(slider, 10):
        T, J = fk_jacobian(slider, q)
        np.testing.assert_allclose(T, mr.FKinSpace(slider.M, S, q), atol=1e-12)
        np.testing.assert_allclose(J, mr.JacobianSpace(S, q), atol=1e-12)
        np.testing.assert_allclose(fk_batch(slider, q[None])[0], T, atol=1e-12)
        T2, J2 = fk_jacobian(slider, q, -q)
        np.testing.assert_allclose(T2, T, atol=1e-12)
        np.testing.assert_allclose(J2, mr.JacobianSpace(S, -q), atol=1e-12)


def test_newton_gives_up_a_stuck_seed_and_ik_still_solves_from_another(report: ArmModel) -> None:
    from myarm_hil.kinematics.ik import _newton

    # Seeded with every joint at a limit, on the far side of the target: the steps press against
    # the limits; the run stops well before its iteration budget instead of spending it.
    q_target = np.radians([120.0, 60.0, -100.0, -60.0, 120.0, 60.0, 0.0])
    T = fk(report, q_target)
    _q, iterations, converged = _newton(report, T, report.q_min.copy(), 1e-7, 1e-7, 500)
    assert not converged and iterations < 100, iterations  # measured: 42
    r = ik(report, T, [report.q_min.copy()], optimize_margin=False)
    assert r.ok
    ep, er = pose_error(T, fk(report, r.q))
    assert ep < 1e-7 and er < 1e-7
