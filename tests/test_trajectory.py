"""Tests for myarm_hil.supervisor.trajectory: time scalings, screw segments, holds, trajectories.

References: the closed-form scalings checked against finite differences of s(t); segment poses
checked against T_a · exp(log(T_a⁻¹ T_b) · s) from :mod:`myarm_hil.kinematics.lie`; the closed-form
spatial twist checked against the central difference log(T(t+h) T(t−h)⁻¹) / 2h.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from myarm_hil.errors import PlanError
from myarm_hil.kinematics import ArmModel, fk
from myarm_hil.kinematics.lie import exp6, inv_T, log6, make_T, rot_x, rot_y, rot_z
from myarm_hil.supervisor.trajectory import (
    SCALINGS,
    Hold,
    JointSegment,
    Segment,
    Trajectory,
    peak_rate,
    time_scaling,
)

H = 1e-6  # finite-difference step [s]


def _pose_a() -> np.ndarray:
    return make_T(rot_z(0.3) @ rot_x(math.pi), np.array([0.15, -0.05, 0.12]))


def _pose_b() -> np.ndarray:
    # A large rotation plus a translation: a clearly curved screw path, not a straight line.
    return make_T(rot_y(0.9) @ rot_z(-0.7) @ rot_x(2.5), np.array([0.05, 0.12, 0.22]))


def _two_pose_segment(scaling: str = "quintic", duration: float = 2.0) -> Segment:
    qa = np.linspace(-0.3, 0.3, 7)
    qb = np.linspace(0.5, -0.2, 7)
    return Segment("ab", (_pose_a(), _pose_b()), (qa, qb), duration, scaling)


def _s_inverse(kind: str, s_target: float, T: float) -> float:
    """The time at which the (monotonic) scaling reaches s_target, by bisection."""
    lo, hi = 0.0, T
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if time_scaling(kind, mid, T)[0] < s_target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _differenced_twist(sample_T: Callable[[float], np.ndarray], t: float, h: float = H) -> np.ndarray:
    """Spatial twist from the central difference log6(T(t+h) T(t−h)⁻¹) / 2h."""
    return log6(sample_T(t + h) @ inv_T(sample_T(t - h))) / (2.0 * h)


# --------------------------------------------------------------------------- time scaling


@pytest.mark.parametrize("kind", SCALINGS)
@pytest.mark.parametrize("T", [0.5, 2.0, 7.3])
def test_scaling_end_values_and_midpoint(kind: str, T: float) -> None:
    assert time_scaling(kind, 0.0, T) == (0.0, 0.0, 0.0)
    assert time_scaling(kind, T, T) == (1.0, 0.0, 0.0)
    s, _, sdd = time_scaling(kind, 0.5 * T, T)
    assert s == pytest.approx(0.5, abs=1e-15)
    # Both scalings are symmetric: the acceleration changes sign at the midpoint.
    assert sdd == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("kind", SCALINGS)
def test_scaling_is_monotonic_and_in_unit_interval(kind: str) -> None:
    T = 3.0
    ts = np.linspace(0.0, T, 601)
    s = np.array([time_scaling(kind, t, T)[0] for t in ts])
    sd = np.array([time_scaling(kind, t, T)[1] for t in ts])
    assert np.all(np.diff(s) > 0.0)
    assert np.all(sd >= 0.0)
    assert s.min() >= 0.0
    assert s.max() <= 1.0


@pytest.mark.parametrize("kind", SCALINGS)
@pytest.mark.parametrize("T", [0.8, 2.5])
def test_scaling_rates_match_finite_differences(kind: str, T: float) -> None:
    h = 1e-6
    for t in np.linspace(0.05, 0.95, 13) * T:
        s, sd, sdd = time_scaling(kind, t, T)
        sp, sdp, _ = time_scaling(kind, t + h, T)
        sm, sdm, _ = time_scaling(kind, t - h, T)
        assert sd == pytest.approx((sp - sm) / (2 * h), rel=1e-6, abs=1e-8)
        assert sdd == pytest.approx((sdp - sdm) / (2 * h), rel=1e-5, abs=1e-6)
        # The second difference of s agrees too (independent of the closed-form ṡ).
        assert sdd == pytest.approx((sp - 2 * s + sm) / h**2, rel=1e-2, abs=2e-3)


@pytest.mark.parametrize("kind", SCALINGS)
def test_scaling_rest_to_rest(kind: str) -> None:
    T = 1.7
    for t in (0.0, T):
        _, sd, _ = time_scaling(kind, t, T)
        assert sd == 0.0
    # ṡ tends to zero at both ends (checked just inside the interval, where the closed form runs).
    eps = 1e-6 * T
    assert time_scaling(kind, eps, T)[1] == pytest.approx(0.0, abs=1e-5)
    assert time_scaling(kind, T - eps, T)[1] == pytest.approx(0.0, abs=1e-5)


def test_quintic_has_zero_acceleration_at_both_ends() -> None:
    T = 2.0
    eps = 1e-7
    assert time_scaling("quintic", eps, T)[2] == pytest.approx(0.0, abs=1e-5)
    assert time_scaling("quintic", T - eps, T)[2] == pytest.approx(0.0, abs=1e-5)


def test_cubic_acceleration_jumps_at_the_ends() -> None:
    # The cubic is only C¹: s̈ = ±6/T² at the ends (why the quintic is the default).
    T = 2.0
    eps = 1e-9
    assert time_scaling("cubic", eps, T)[2] == pytest.approx(6.0 / T**2, rel=1e-6)
    assert time_scaling("cubic", T - eps, T)[2] == pytest.approx(-6.0 / T**2, rel=1e-6)


@pytest.mark.parametrize("kind", SCALINGS)
def test_scaling_holds_outside_the_interval(kind: str) -> None:
    T = 1.5
    for t in (-10.0, -1e-9, -0.0):
        assert time_scaling(kind, t, T) == (0.0, 0.0, 0.0)
    for t in (T + 1e-9, T + 1.0, 1e6):
        assert time_scaling(kind, t, T) == (1.0, 0.0, 0.0)


@pytest.mark.parametrize("kind", SCALINGS)
@pytest.mark.parametrize("T", [0.4, 1.0, 6.0])
def test_peak_rate_is_the_numeric_maximum(kind: str, T: float) -> None:
    ts = np.linspace(0.0, T, 20001)
    numeric = max(time_scaling(kind, t, T)[1] for t in ts) * T
    assert peak_rate(kind) == pytest.approx(numeric, rel=1e-6)
    # The peak is at the midpoint.
    assert time_scaling(kind, 0.5 * T, T)[1] * T == pytest.approx(peak_rate(kind), rel=1e-12)


def test_peak_rate_values() -> None:
    assert peak_rate("cubic") == pytest.approx(1.5)
    assert peak_rate("quintic") == pytest.approx(1.875)


@pytest.mark.parametrize("T", [0.0, -1.0, -1e-12])
@pytest.mark.parametrize("kind", SCALINGS)
def test_scaling_rejects_non_positive_duration(kind: str, T: float) -> None:
    with pytest.raises(PlanError, match="duration"):
        time_scaling(kind, 0.5, T)


@pytest.mark.parametrize("kind", ["linear", "Quintic", ""])
def test_scaling_rejects_unknown_kind(kind: str) -> None:
    with pytest.raises(PlanError) as info:
        time_scaling(kind, 0.5, 1.0)
    assert "cubic" in str(info.value)
    assert "quintic" in str(info.value)


@pytest.mark.parametrize("t", [0.0, -1.0, 1.0, 5.0])
def test_scaling_rejects_unknown_kind_at_the_ends(t: float) -> None:
    with pytest.raises(PlanError):
        time_scaling("linear", t, 1.0)


def test_peak_rate_rejects_unknown_kind_with_plan_error() -> None:
    with pytest.raises(PlanError):
        peak_rate("linear")


# --------------------------------------------------------------------------- two-pose segment


@pytest.mark.parametrize("scaling", SCALINGS)
def test_segment_starts_and_ends_on_its_poses(scaling: str) -> None:
    seg = _two_pose_segment(scaling)
    r0 = seg.sample(0.0)
    r1 = seg.sample(seg.duration)
    np.testing.assert_allclose(r0.T_d, _pose_a(), atol=1e-12)
    np.testing.assert_allclose(r1.T_d, _pose_b(), atol=1e-12)
    np.testing.assert_allclose(r0.V_d, np.zeros(6), atol=1e-15)
    np.testing.assert_allclose(r1.V_d, np.zeros(6), atol=1e-15)
    assert r0.s == 0.0
    assert r1.s == 1.0
    assert seg.pieces == 1
    np.testing.assert_array_equal(seg.start, _pose_a())
    np.testing.assert_array_equal(seg.end, _pose_b())
    np.testing.assert_array_equal(seg.end_q, seg.q_path[-1])
    assert r0.segment == "ab"


def test_segment_clamps_outside_its_duration() -> None:
    seg = _two_pose_segment()
    np.testing.assert_allclose(seg.sample(-1.0).T_d, _pose_a(), atol=1e-12)
    np.testing.assert_allclose(seg.sample(seg.duration + 5.0).T_d, _pose_b(), atol=1e-12)
    np.testing.assert_array_equal(seg.sample(seg.duration + 5.0).V_d, np.zeros(6))
    np.testing.assert_array_equal(seg.sample(-1.0).dq_nom, np.zeros(7))


@pytest.mark.parametrize("scaling", SCALINGS)
def test_segment_follows_the_screw(scaling: str) -> None:
    seg = _two_pose_segment(scaling)
    Ta, Tb = _pose_a(), _pose_b()
    X = log6(inv_T(Ta) @ Tb)
    for t in np.linspace(0.0, seg.duration, 17):
        ref = seg.sample(float(t))
        s, sd, sdd = time_scaling(scaling, float(t), seg.duration)
        assert (ref.s, ref.sd, ref.sdd) == (s, sd, sdd)
        np.testing.assert_allclose(ref.T_d, Ta @ exp6(X * s), atol=1e-12)
        R = ref.T_d[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_segment_path_is_not_a_straight_line() -> None:
    # Guard for the test poses: the screw path's midpoint is off the chord between the ends.
    seg = _two_pose_segment()
    p_mid = seg.sample(0.5 * seg.duration).T_d[:3, 3]
    chord_mid = 0.5 * (_pose_a()[:3, 3] + _pose_b()[:3, 3])
    assert np.linalg.norm(p_mid - chord_mid) > 0.01


@pytest.mark.parametrize("scaling", SCALINGS)
def test_segment_twist_matches_differencing(scaling: str) -> None:
    seg = _two_pose_segment(scaling, duration=1.6)
    for t in (0.07, 0.3, 0.55, 0.8, 1.1, 1.45):
        V_num = _differenced_twist(lambda x: seg.sample(x).T_d, t)
        V = seg.sample(t).V_d
        np.testing.assert_allclose(V, V_num, atol=1e-6)
        assert np.linalg.norm(V) > 0.01  # a real motion, not a trivially zero comparison


def test_segment_twist_is_spatial_not_body() -> None:
    # V_d = Ṫ T⁻¹ (space frame); the body twist T⁻¹ Ṫ differs on this segment.
    seg = _two_pose_segment()
    t = 0.7
    ref = seg.sample(t)
    Tdot = (seg.sample(t + H).T_d - seg.sample(t - H).T_d) / (2 * H)
    spatial = Tdot @ inv_T(ref.T_d)
    body = inv_T(ref.T_d) @ Tdot
    V_s = np.concatenate([[spatial[2, 1], spatial[0, 2], spatial[1, 0]], spatial[:3, 3]])
    V_b = np.concatenate([[body[2, 1], body[0, 2], body[1, 0]], body[:3, 3]])
    np.testing.assert_allclose(ref.V_d, V_s, atol=1e-6)
    assert np.linalg.norm(ref.V_d - V_b) > 0.05


def test_segment_nominal_q_is_linear_in_s() -> None:
    seg = _two_pose_segment()
    qa, qb = seg.q_path
    for t in np.linspace(0.0, seg.duration, 11):
        ref = seg.sample(float(t))
        np.testing.assert_allclose(ref.q_nom, qa + (qb - qa) * ref.s, atol=1e-14)
        np.testing.assert_allclose(ref.dq_nom, (qb - qa) * ref.sd, atol=1e-14)
    t = 0.63
    dq_num = (seg.sample(t + H).q_nom - seg.sample(t - H).q_nom) / (2 * H)
    np.testing.assert_allclose(seg.sample(t).dq_nom, dq_num, atol=1e-7)


def test_segment_twist_scales_with_duration() -> None:
    fast = _two_pose_segment(duration=1.0)
    slow = fast.with_duration(4.0)
    assert slow.duration == 4.0
    assert slow.scaling == fast.scaling
    np.testing.assert_allclose(slow.sample(2.0).T_d, fast.sample(0.5).T_d, atol=1e-12)
    np.testing.assert_allclose(slow.sample(2.0).V_d, fast.sample(0.5).V_d / 4.0, atol=1e-12)


# --------------------------------------------------------------------------- multi-pose segment


def _joint_path_segment(model: ArmModel, n_poses: int = 6, duration: float = 3.0) -> Segment:
    qa = model.home_q.copy()
    qb = model.home_q + np.array([0.6, 0.3, -0.4, 0.5, 0.7, 0.4, -0.9])
    qs = tuple(qa + (qb - qa) * k / (n_poses - 1) for k in range(n_poses))
    poses = tuple(fk(model, q) for q in qs)
    return Segment("path", poses, qs, duration, "quintic")


def test_multi_pose_segment_passes_through_every_pose(model: ArmModel) -> None:
    seg = _joint_path_segment(model)
    m = seg.pieces
    assert m == 5
    for k, (pose, q) in enumerate(zip(seg.poses, seg.q_path, strict=True)):
        t = _s_inverse("quintic", k / m, seg.duration) if 0 < k < m else k / m * seg.duration
        ref = seg.sample(t)
        assert ref.s == pytest.approx(k / m, abs=1e-12)
        np.testing.assert_allclose(ref.T_d, pose, atol=1e-9)
        np.testing.assert_allclose(ref.q_nom, q, atol=1e-9)


def test_multi_pose_segment_is_continuous_across_pieces(model: ArmModel) -> None:
    seg = _joint_path_segment(model)
    m = seg.pieces
    for k in range(1, m):
        tk = _s_inverse("quintic", k / m, seg.duration)
        before = seg.sample(tk - 1e-7)
        after = seg.sample(tk + 1e-7)
        assert before.s < k / m < after.s
        np.testing.assert_allclose(before.T_d, after.T_d, atol=1e-6)
        np.testing.assert_allclose(before.q_nom, after.q_nom, atol=1e-6)
        # The speed does not stop at inner poses: the single scaling runs through them.
        assert np.linalg.norm(before.V_d) > 0.05
        assert np.linalg.norm(after.V_d) > 0.05


def test_multi_pose_segment_twist_matches_differencing_inside_pieces(model: ArmModel) -> None:
    seg = _joint_path_segment(model)
    m = seg.pieces
    for k in range(m):
        for frac in (0.25, 0.5, 0.8):
            t = _s_inverse("quintic", (k + frac) / m, seg.duration)
            V_num = _differenced_twist(lambda x: seg.sample(x).T_d, t)
            np.testing.assert_allclose(seg.sample(t).V_d, V_num, atol=1e-6)


def test_multi_pose_segment_follows_each_piece_screw(model: ArmModel) -> None:
    seg = _joint_path_segment(model)
    m = seg.pieces
    k, frac = 2, 0.4
    t = _s_inverse("quintic", (k + frac) / m, seg.duration)
    ref = seg.sample(t)
    u = ref.s * m - k
    X = log6(inv_T(seg.poses[k]) @ seg.poses[k + 1])
    np.testing.assert_allclose(ref.T_d, seg.poses[k] @ exp6(X * u), atol=1e-12)
    qa, qb = seg.q_path[k], seg.q_path[k + 1]
    np.testing.assert_allclose(ref.q_nom, qa + (qb - qa) * u, atol=1e-12)
    np.testing.assert_allclose(ref.dq_nom, (qb - qa) * ref.sd * m, atol=1e-12)


def test_multi_pose_segment_ends(model: ArmModel) -> None:
    seg = _joint_path_segment(model)
    np.testing.assert_allclose(seg.sample(0.0).T_d, seg.poses[0], atol=1e-12)
    np.testing.assert_allclose(seg.sample(seg.duration).T_d, seg.poses[-1], atol=1e-12)
    np.testing.assert_allclose(seg.sample(seg.duration).q_nom, seg.q_path[-1], atol=1e-12)
    np.testing.assert_array_equal(seg.sample(seg.duration).V_d, np.zeros(6))


# --------------------------------------------------------------------------- joint-space segment


def _corner_path(model: ArmModel) -> tuple[np.ndarray, ...]:
    """Five joint positions with a corner at each inner one (turns of 30–90° in joint space)."""
    steps = np.array(
        [
            [0.3, 0.2, 0.0, 0.1, 0.0, 0.2, 0.3],
            [0.0, 0.3, 0.2, -0.1, 0.3, 0.0, 0.2],
            [-0.3, 0.1, 0.2, 0.2, 0.1, -0.2, 0.1],
            [0.1, -0.2, 0.3, 0.0, -0.2, 0.1, 0.3],
        ]
    )
    return tuple(model.home_q + np.concatenate((np.zeros((1, 7)), np.cumsum(steps, axis=0))))


def test_straight_joint_segment_is_fk_of_the_joint_line(model: ArmModel) -> None:
    qa = model.home_q.copy()
    qb = model.home_q + np.array([0.6, 0.3, -0.4, 0.5, 0.7, 0.4, -0.9])
    seg = JointSegment("line", (qa, qb), 3.0, model)
    assert seg.pieces == 1 and seg.smooth
    for t in (0.0, 0.4, 1.1, 1.5, 2.7, 3.0):
        ref = seg.sample(t)
        np.testing.assert_allclose(ref.q_nom, qa + (qb - qa) * ref.s, atol=1e-12)
        np.testing.assert_allclose(ref.dq_nom, (qb - qa) * ref.sd, atol=1e-12)
        np.testing.assert_allclose(ref.T_d, fk(model, ref.q_nom), atol=1e-12)
    for t in (0.3, 1.5, 2.2):
        # V_d comes from a table of the twist per unit of s: within 1e-4 of the differenced pose.
        V_num = _differenced_twist(lambda x: seg.sample(x).T_d, t)
        assert np.linalg.norm(seg.sample(t).V_d - V_num) <= 1e-4 * np.linalg.norm(V_num)
        np.testing.assert_allclose(seg.twist(t), seg.sample(t).V_d, atol=1e-12)
    np.testing.assert_allclose(seg.end, fk(model, qb), atol=1e-12)
    np.testing.assert_array_equal(seg.end_q, qb)
    np.testing.assert_array_equal(seg.sample(3.0).V_d, np.zeros(6))


def test_spline_joint_segment_passes_every_point_with_a_continuous_velocity(model: ArmModel) -> None:
    qs = _corner_path(model)
    seg = JointSegment("spline", qs, 4.0, model)
    poly = JointSegment("poly", qs, 4.0, model, spline=False)
    assert seg.smooth and not poly.smooth
    m = seg.pieces
    for k, q in enumerate(qs):
        np.testing.assert_allclose(seg.at(k / m)[0], q, atol=1e-12)
        np.testing.assert_allclose(seg.sample(_s_inverse("quintic", k / m, 4.0)).T_d, fk(model, q), atol=1e-8)
    for k in range(1, m):
        e = 1e-9
        before, after = seg.at(k / m - e)[1], seg.at(k / m + e)[1]
        np.testing.assert_allclose(before, after, atol=1e-6)  # C¹ at the point
        jump = np.abs(poly.at(k / m - e)[1] - poly.at(k / m + e)[1]).max()
        assert jump > 0.5  # the polyline turns there: its joint velocity steps
    # The reference's twist is the differenced pose, across the points too (to the table's
    # interpolation: this path's corners are far sharper than a searched path's).
    for s_at in (0.1, 0.25, 0.5, 0.62, 0.75):
        t = _s_inverse("quintic", s_at, 4.0)
        V_num = _differenced_twist(lambda x: seg.sample(x).T_d, t)
        assert np.linalg.norm(seg.sample(t).V_d - V_num) <= 2e-3 * np.linalg.norm(V_num)


@pytest.mark.parametrize("spline", [True, False])
def test_joint_segment_takes_its_tool_reference_from_the_callers_fk(model: ArmModel, spline: bool) -> None:
    """The loop computes FK(fk_q(t)) in the batch of its own chains and passes it to sample:
    the reference is then the one sample makes alone."""
    seg = JointSegment("path", _corner_path(model), 4.0, model, spline=spline)
    traj = Trajectory(
        (Segment("screw", (fk(model, model.home_q), seg.start), (model.home_q, seg.q_path[0]), 1.0), seg)
    )
    assert traj.fk_q(0.5) is None  # a screw path: T_d in closed form
    for t in (0.0, 0.7, 1.9, 2.5, 3.3, 4.0):
        q = seg.fk_q(t)
        np.testing.assert_array_equal(q, seg.sample(t).q_nom)
        np.testing.assert_array_equal(traj.fk_q(1.0 + t), q)
        alone, given = seg.sample(t), traj.sample(1.0 + t, fk(model, q))
        np.testing.assert_array_equal(given.T_d, alone.T_d)
        np.testing.assert_array_equal(given.V_d, alone.V_d)
        np.testing.assert_array_equal(given.dq_nom, alone.dq_nom)


def test_joint_segment_path_speed_bounds_the_reference_speed(model: ArmModel) -> None:
    seg = JointSegment("spline", _corner_path(model), 4.0, model)
    bound = seg.path_speed() * peak_rate("quintic") / 4.0
    fastest = np.max([np.abs(seg.sample(t).dq_nom) for t in np.linspace(0.0, 4.0, 801)], axis=0)
    assert (fastest <= bound * (1.0 + 1e-3)).all()
    # On the straight path the bound is the peak itself (at mid-time).
    line = JointSegment("line", (model.home_q, model.home_q + 0.4), 2.0, model)
    peak = np.abs(line.sample(1.0).dq_nom)
    np.testing.assert_allclose(peak, line.path_speed() * peak_rate("quintic") / 2.0, rtol=1e-12)


def test_joint_segment_with_duration_keeps_its_curve(model: ArmModel) -> None:
    seg = JointSegment("poly", _corner_path(model), 4.0, model, "cubic", spline=False)
    slow = seg.with_duration(8.0)
    assert (slow.duration, slow.scaling, slow.spline) == (8.0, "cubic", False)
    np.testing.assert_allclose(slow.sample(4.0).T_d, seg.sample(2.0).T_d, atol=1e-12)


def test_joint_segment_refuses_a_bad_path(model: ArmModel) -> None:
    with pytest.raises(PlanError, match="≥ 2 joint positions"):
        JointSegment("one", (model.home_q,), 1.0, model)
    with pytest.raises(PlanError, match="duration must be positive"):
        JointSegment("zero", (model.home_q, model.home_q + 0.1), 0.0, model)


# --------------------------------------------------------------------------- invalid segments


def test_segment_with_one_pose_is_rejected() -> None:
    with pytest.raises(PlanError) as info:
        Segment("lonely", (_pose_a(),), (np.zeros(7),), 1.0)
    assert info.value.where == "lonely"


def test_segment_with_no_pose_is_rejected() -> None:
    with pytest.raises(PlanError):
        Segment("empty", (), (), 1.0)


@pytest.mark.parametrize("n_q", [1, 3])
def test_segment_with_mismatched_q_path_is_rejected(n_q: int) -> None:
    with pytest.raises(PlanError) as info:
        Segment("bad_q", (_pose_a(), _pose_b()), tuple(np.zeros(7) for _ in range(n_q)), 1.0)
    assert info.value.where == "bad_q"


@pytest.mark.parametrize("duration", [0.0, -1.0, math.nan])
def test_segment_with_non_positive_duration_is_rejected(duration: float) -> None:
    with pytest.raises(PlanError, match="duration") as info:
        Segment("short", (_pose_a(), _pose_b()), (np.zeros(7), np.ones(7)), duration)
    assert info.value.where == "short"


def test_with_duration_validates() -> None:
    with pytest.raises(PlanError):
        _two_pose_segment().with_duration(0.0)


# --------------------------------------------------------------------------- hold


def test_hold_stays_put() -> None:
    q = np.linspace(-0.5, 0.5, 7)
    hold = Hold("settle", _pose_b(), q, 1.5)
    assert hold.duration == 1.5
    np.testing.assert_array_equal(hold.end, _pose_b())
    np.testing.assert_array_equal(hold.end_q, q)
    for t in (-1.0, 0.0, 0.7, 1.5, 9.0):
        ref = hold.sample(t)
        np.testing.assert_array_equal(ref.T_d, _pose_b())
        np.testing.assert_array_equal(ref.V_d, np.zeros(6))
        np.testing.assert_array_equal(ref.q_nom, q)
        np.testing.assert_array_equal(ref.dq_nom, np.zeros(7))
        assert ref.segment == "settle"


# --------------------------------------------------------------------------- trajectory


def _three_part_trajectory() -> tuple[Trajectory, Segment, Hold, Segment]:
    a = _two_pose_segment(duration=2.0)
    hold = Hold("hold", _pose_b(), a.end_q, 1.0)
    T_c = make_T(rot_x(math.pi), np.array([0.2, 0.0, 0.1]))
    b = Segment("bc", (_pose_b(), T_c), (a.end_q, np.zeros(7)), 3.0, "cubic")
    return Trajectory((a, hold, b)), a, hold, b


def test_trajectory_duration_and_end() -> None:
    traj, _, _, b = _three_part_trajectory()
    assert traj.duration == pytest.approx(6.0)
    np.testing.assert_array_equal(traj.end, b.end)


@pytest.mark.parametrize(
    ("t", "index", "local"),
    [
        (-0.5, 0, -0.5),
        (0.0, 0, 0.0),
        (1.2, 0, 1.2),
        (2.0, 1, 0.0),
        (2.5, 1, 0.5),
        (3.0, 2, 0.0),
        (4.5, 2, 1.5),
        (6.0, 2, 3.0),
        (8.0, 2, 5.0),
    ],
)
def test_trajectory_locate(t: float, index: int, local: float) -> None:
    traj, *_ = _three_part_trajectory()
    i, u = traj.locate(t)
    assert i == index
    assert u == pytest.approx(local, abs=1e-12)


def test_trajectory_sample_delegates_to_the_playing_segment() -> None:
    traj, a, _, b = _three_part_trajectory()
    np.testing.assert_allclose(traj.sample(0.9).T_d, a.sample(0.9).T_d, atol=1e-14)
    np.testing.assert_allclose(traj.sample(0.9).V_d, a.sample(0.9).V_d, atol=1e-14)
    assert traj.sample(0.9).segment == "ab"
    assert traj.sample(2.4).segment == "hold"
    np.testing.assert_array_equal(traj.sample(2.4).V_d, np.zeros(6))
    np.testing.assert_allclose(traj.sample(4.1).T_d, b.sample(1.1).T_d, atol=1e-12)
    assert traj.sample(4.1).segment == "bc"


def test_trajectory_is_continuous_at_segment_boundaries() -> None:
    traj, *_ = _three_part_trajectory()
    for t_b in (2.0, 3.0):
        before, after = traj.sample(t_b - 1e-9), traj.sample(t_b + 1e-9)
        np.testing.assert_allclose(before.T_d, after.T_d, atol=1e-9)
        np.testing.assert_allclose(before.V_d, after.V_d, atol=1e-6)
        np.testing.assert_allclose(before.q_nom, after.q_nom, atol=1e-9)


def test_trajectory_past_the_end_holds_the_final_pose() -> None:
    traj, _, _, b = _three_part_trajectory()
    for t in (traj.duration, traj.duration + 0.01, traj.duration + 100.0):
        ref = traj.sample(t)
        np.testing.assert_allclose(ref.T_d, b.end, atol=1e-12)
        np.testing.assert_array_equal(ref.V_d, np.zeros(6))
        np.testing.assert_array_equal(ref.dq_nom, np.zeros(7))
        np.testing.assert_allclose(ref.q_nom, b.end_q, atol=1e-12)


def test_trajectory_ending_in_a_hold() -> None:
    a = _two_pose_segment(duration=1.0)
    traj = Trajectory((a, Hold("rest", a.end, a.end_q, 0.5)))
    ref = traj.sample(10.0)
    np.testing.assert_array_equal(ref.T_d, a.end)
    np.testing.assert_array_equal(ref.V_d, np.zeros(6))


def test_empty_trajectory_is_rejected() -> None:
    with pytest.raises(PlanError):
        Trajectory(())


def test_locate_finds_the_part_and_its_local_time() -> None:
    a = _two_pose_segment(duration=2.0)
    rest = Hold("rest", a.end, a.end_q, 0.5)
    traj = Trajectory((a, rest))
    assert [s.name for s in traj.segments] == ["ab", "rest"]
    assert traj.duration == pytest.approx(2.5)
    i, local = traj.locate(2.1)
    assert i == 1
    assert local == pytest.approx(0.1)


def test_segment_with_unknown_scaling_is_rejected_at_construction() -> None:
    with pytest.raises(PlanError):
        Segment("bad_scaling", (_pose_a(), _pose_b()), (np.zeros(7), np.ones(7)), 1.0, "linear")


@pytest.mark.parametrize("duration", [-1.0, math.nan])
def test_hold_with_negative_duration_is_rejected(duration: float) -> None:
    with pytest.raises(PlanError):
        Trajectory((Hold("bad", _pose_a(), np.zeros(7), duration), _two_pose_segment()))
