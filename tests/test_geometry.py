"""Tests for the channel geometry in myarm_hil.supervisor.scene: the channel's length along the
hole axis through the box, its entry and exit faces, the achieved insertion measured from a cube
pose, and the minimum depth enforced on it.

The lengths are computed by hand: a line through the centre of a box with half-extents h along
the unit direction d (box frame) leaves it at t = min_i h_i / |d_i|, so the channel is twice that
long; in one plane, through a box w thick at angle a to its normal, that is w / cos a.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from myarm_hil.backend import SimClock
from myarm_hil.config import SceneConfig, load_robot, load_supervisor
from myarm_hil.errors import PlanError
from myarm_hil.kinematics.lie import make_T, rot_x, rot_y, rot_z, rpy_to_R
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.records import RunResult
from myarm_hil.supervisor.scene import (
    DEPTH_TOLERANCE,
    centred_depth,
    channel,
    clear_depth,
    cube_in_hole,
    cube_points,
    insertion_shortfall,
    measure_insertion,
)

ANGLES_DEG = (5.0, 30.0, 45.0, 60.0, 85.0)
TURNS = {"x": rot_x, "z": rot_z}  # the default hole's axis is the box's y: turn it about x or z


def _angled(
    scene: SceneConfig, R_box: np.ndarray, R_tilt: np.ndarray, offset: np.ndarray | None = None
) -> SceneConfig:
    """The default scene with the box turned by R_box about its centre and the hole's frame the
    box's (hole axis = box y) tilted by R_tilt in the box frame, its centre ``offset`` (box frame)
    from the box centre. The default hole's 45° about y turns the square, not the axis."""
    c = scene.T_s_box[:3, 3]
    off = np.zeros(3) if offset is None else offset
    T_s_box = make_T(R_box, c)
    T_s_hole = make_T(R_box @ R_tilt @ rot_y(math.pi / 4), c + R_box @ off)
    return dataclasses.replace(scene, T_s_box=T_s_box, T_s_hole=T_s_hole)


def _hand_length(scene: SceneConfig, R_box: np.ndarray, R_tilt: np.ndarray) -> float:
    d = R_tilt @ np.array([0.0, 1.0, 0.0])  # the axis in the box frame
    half = 0.5 * scene.box_size
    return 2.0 * min(h / abs(x) for h, x in zip(half, d, strict=True) if abs(x) > 1e-12)


@pytest.mark.parametrize("about", sorted(TURNS))
@pytest.mark.parametrize("angle", ANGLES_DEG)
@pytest.mark.parametrize("box_turn", [0.0, 30.0])
def test_channel_length_through_the_box_centre(
    scene: SceneConfig, angle: float, about: str, box_turn: float
) -> None:
    R_box, R_tilt = rot_z(math.radians(box_turn)), TURNS[about](math.radians(angle))
    sc = _angled(scene, R_box, R_tilt)
    ch = channel(sc)
    expected = _hand_length(scene, R_box, R_tilt)
    assert ch.length == pytest.approx(expected, abs=1e-12)
    # Symmetric about the centre, the entry and exit on the axis line, entry in front.
    np.testing.assert_allclose(ch.midpoint, sc.T_s_hole[:3, 3], atol=1e-12)
    np.testing.assert_allclose(ch.exit - ch.entry, ch.length * ch.axis, atol=1e-12)
    # Both ends on the box surface: the largest box-frame coordinate over its half-extent is 1.
    for p in (ch.entry, ch.exit):
        local = R_box.T @ (p - sc.T_s_box[:3, 3])
        assert float(np.max(np.abs(local) / (0.5 * sc.box_size))) == pytest.approx(1.0, abs=1e-9)
    # The entry face's normal points into the box and is a box axis.
    assert float(ch.normal @ ch.axis) > 0.0
    assert float(np.max(np.abs(R_box.T @ ch.normal))) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("angle", ANGLES_DEG[:3])
def test_channel_length_in_one_plane_is_w_over_cos(scene: SceneConfig, angle: float) -> None:
    # The 0.05 m thick wall of the default box, the channel turned about z in the xy plane.
    a = math.radians(angle)
    ch = channel(_angled(scene, np.eye(3), rot_z(a)))
    assert ch.length == pytest.approx(0.05 / math.cos(a), abs=1e-12)


def test_channel_at_85_degrees_leaves_by_the_side_faces(scene: SceneConfig) -> None:
    # 0.025 · tan 85° > 0.10: the line leaves through the box's x faces, 0.20 apart.
    a = math.radians(85.0)
    ch = channel(_angled(scene, np.eye(3), rot_z(a)))
    assert ch.length == pytest.approx(0.20 / math.sin(a), abs=1e-12)
    np.testing.assert_allclose(np.abs(ch.normal), [1.0, 0.0, 0.0], atol=1e-12)


def test_channel_off_the_box_centre(scene: SceneConfig) -> None:
    # Hole centre 0.08 m along x from the box centre, axis 60° off y about z: the line enters by
    # the front face (y = −0.025, box frame) and leaves by the x face at +0.10.
    a = math.radians(60.0)
    sc = _angled(scene, np.eye(3), rot_z(-a), offset=np.array([0.08, 0.0, 0.0]))
    ch = channel(sc)
    d = np.array([math.sin(a), math.cos(a), 0.0])
    t_in, t_out = -0.025 / d[1], 0.02 / d[0]
    assert ch.length == pytest.approx(t_out - t_in, abs=1e-12)
    np.testing.assert_allclose(ch.entry, sc.T_s_hole[:3, 3] + t_in * d, atol=1e-12)
    np.testing.assert_allclose(ch.exit, sc.T_s_hole[:3, 3] + t_out * d, atol=1e-12)
    assert centred_depth(sc) == pytest.approx(0.5 * (t_out - t_in) + 0.025, abs=1e-12)


@pytest.mark.parametrize("offset", [(0.5, 0.0, 0.0), (0.0, 0.05, 0.0)])
def test_a_hole_centre_outside_the_box_is_refused(
    scene: SceneConfig, offset: tuple[float, float, float]
) -> None:
    # Off to the side (the line misses the box) or behind it on the axis (the line crosses it).
    sc = _angled(scene, np.eye(3), np.eye(3), offset=np.array(offset))
    with pytest.raises(PlanError, match=r"^hole: its centre .* m is outside the box"):
        channel(sc)


def test_the_default_channel(scene: SceneConfig) -> None:
    ch = channel(scene)
    assert ch.length == pytest.approx(0.05, abs=1e-15)
    np.testing.assert_allclose(ch.entry, [0.10, 0.10, 0.10], atol=1e-15)
    np.testing.assert_allclose(ch.exit, [0.10, 0.15, 0.10], atol=1e-15)


# ------------------------------------------------------------------------- the achieved insertion


@pytest.mark.parametrize("about", sorted(TURNS))
@pytest.mark.parametrize("angle", (0.0, *ANGLES_DEG))
@pytest.mark.parametrize("depth", [-0.01, 0.003, 0.0231, 0.049, 0.2])
def test_measured_depth_of_a_cube_placed_at_a_depth(
    scene: SceneConfig, angle: float, about: str, depth: float
) -> None:
    sc = _angled(scene, rot_z(0.3), TURNS[about](math.radians(angle)))
    for yaw in (0.0, math.pi / 2):
        T = cube_in_hole(sc, depth, yaw)
        got = measure_insertion(sc, T)
        assert got.depth == pytest.approx(depth, abs=1e-12)
        # By hand: the cube centre's distance past the entry point along the axis, plus half the cube.
        ch = channel(sc)
        assert float((T[:3, 3] - ch.entry) @ ch.axis) + 0.025 == pytest.approx(depth, abs=1e-12)
        assert got.in_channel == (0.0 < depth <= ch.length)


def test_the_issue_5_degree_case(scene: SceneConfig) -> None:
    # The channel 5° below horizontal: the box's extent projected on the axis made the entry face
    # 8.4 mm nearer than the line's; the cube 3.4 mm past the face is short of the 10 mm minimum.
    sc = _angled(scene, np.eye(3), rot_x(math.radians(-5.0)))
    got = measure_insertion(sc, cube_in_hole(sc, 0.0034, 0.0))
    assert got.depth == pytest.approx(0.0034, abs=1e-12)
    assert insertion_shortfall(sc, got) == "insertion depth 3.4 mm, below min_insertion_depth 10.0 mm"
    assert insertion_shortfall(sc, measure_insertion(sc, cube_in_hole(sc, 0.0119, 0.0))) is None


def test_the_minimum_with_its_tolerance(scene: SceneConfig) -> None:
    lo = scene.min_insertion_depth
    ok = measure_insertion(scene, cube_in_hole(scene, lo - 0.5 * DEPTH_TOLERANCE, 0.0))
    assert insertion_shortfall(scene, ok) is None
    short = measure_insertion(scene, cube_in_hole(scene, lo - 2 * DEPTH_TOLERANCE, 0.0))
    assert insertion_shortfall(scene, short) == "insertion depth 9.8 mm, below min_insertion_depth 10.0 mm"


def test_a_cube_beside_the_channel_is_not_in_it(scene: SceneConfig) -> None:
    T = cube_in_hole(scene, 0.02, 0.0)
    T[:3, 3] += [0.005, 0.0, 0.0]  # 5 mm across the axis: into the channel's wall
    got = measure_insertion(scene, T)
    assert not got.in_channel
    assert (
        insertion_shortfall(scene, got)
        == "cube not in the hole's channel (leading face 20.0 mm past the entry face)"
    )


@pytest.mark.parametrize("about", sorted(TURNS))
@pytest.mark.parametrize("angle", (0.0, *ANGLES_DEG))
def test_clear_depth_leaves_the_gap_at_the_nearest_corner(
    scene: SceneConfig, angle: float, about: str
) -> None:
    sc = _angled(scene, rot_z(-0.2), TURNS[about](math.radians(angle)))
    ch = channel(sc)
    for yaw in (0.0, math.pi / 2):
        T = cube_in_hole(sc, clear_depth(sc, yaw, 0.005), yaw)
        corners = cube_points(sc.cube_size, per_edge=2) @ T[:3, :3].T + T[:3, 3]
        assert float(((corners - ch.entry) @ ch.normal).max()) == pytest.approx(-0.005, abs=1e-12)
    if angle == 0.0:
        assert clear_depth(sc, 0.0, 0.005) == pytest.approx(-0.005, abs=1e-12)


# ------------------------------------------------------------------------- runs on sim://

MODEL, CFG = load_robot(), load_supervisor()
# Hole tilts (roll, pitch, yaw of the hole frame [deg]) that plan today: rolled −5°, −30° and 3°
# (the channel that far off the box's face normal, downward or upward), and turned 5° about z.
# The planner refuses rolls of 5°, 30°, 45° up, turns of −5°, ±30°, 45°, 60°, 85° (out of reach, the
# joint limits, the wrist under the table, or the dry run's safety interventions): that is the
# planner's search, not this geometry.
PLANNED_TILTS = [(-5.0, 45.0, 0.0), (-30.0, 45.0, 0.0), (3.0, 45.0, 0.0), (0.0, 45.0, 5.0)]


def _run(scene: SceneConfig, plan: Plan) -> RunResult:
    clock = SimClock()
    with KinematicSim(MODEL, clock=clock) as sim:
        return Supervisor(sim, MODEL, scene, CFG, plan, clock=clock).run()


@pytest.mark.parametrize("rpy", PLANNED_TILTS)
def test_the_reported_depth_is_the_cube_s(scene: SceneConfig, rpy: tuple[float, float, float]) -> None:
    sc = dataclasses.replace(scene, T_s_hole=make_T(rpy_to_R(*np.radians(rpy)), scene.T_s_hole[:3, 3]))
    plan = make_plan(MODEL, sc, CFG)
    assert plan.poses is not None
    result = _run(sc, plan)
    summary = result.summary()
    assert summary["result"] == "done"
    assert summary["cube_in_channel"] is True
    # By hand from the cube's final pose: its centre past the entry point along the axis, plus
    # half the cube (it stays square to the axis within the tracking error).
    T = result.T_s_cube_final
    ch = channel(sc)
    by_hand = float((T[:3, 3] - ch.entry) @ ch.axis) + 0.5 * sc.cube_size
    assert summary["insertion_depth_m"] == pytest.approx(by_hand, abs=1e-4)
    assert summary["insertion_depth_m"] == pytest.approx(plan.poses.depth, abs=1e-4)
    assert summary["insertion_depth_m"] >= sc.min_insertion_depth - DEPTH_TOLERANCE


def test_a_run_short_of_the_minimum_is_not_done(scene: SceneConfig) -> None:
    plan = make_plan(MODEL, scene, CFG)
    assert plan.poses is not None
    # The same plan (23.1 mm deep) judged by a scene that asks for 30 mm: the release latches.
    deeper = dataclasses.replace(scene, min_insertion_depth=0.03)
    result = _run(deeper, plan)
    assert result.result == "fault"
    assert result.fault is not None and result.fault.code == "insertion"
    assert result.fault.message == "insertion depth 23.1 mm, below min_insertion_depth 30.0 mm"
    assert result.states[-2:] == ["release", "fault"]
    assert result.summary()["insertion_depth_m"] == pytest.approx(plan.poses.depth, abs=1e-4)
