"""Tests for myarm_hil.supervisor.scene: task frames, waypoints and keep-out geometry.

The numbers are the default scene's (config/scene.toml): box x 0…0.20,
y 0.10…0.15, z 0…0.20; a 0.05 square hole through it along +y, tilted 45° about y; a 0.05 cube.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from myarm_hil.config import DEFAULT_SCENE, SceneConfig, load_scene
from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.lie import exp3, inv_T, make_T, rot_x, rot_y, rot_z
from myarm_hil.supervisor.scene import (
    box_distance,
    centred_depth,
    channel,
    cube_in_hole,
    cube_points,
    grasp_pose,
    in_box,
    in_channel,
    insertion_axis,
    task_poses,
)
from myarm_hil.task import WAYPOINTS

Y = np.array([0.0, 1.0, 0.0])
Z = np.array([0.0, 0.0, 1.0])
ENTRY_Y = 0.10  # the box's front face


def _world_points(T: np.ndarray, local: np.ndarray) -> np.ndarray:
    return np.asarray(local @ T[:3, :3].T + T[:3, 3])


def _cube_world(scene: SceneConfig, T_s_cube: np.ndarray) -> np.ndarray:
    return _world_points(T_s_cube, cube_points(scene.cube_size))


def _same_point_sets(a: np.ndarray, b: np.ndarray, tol: float = 1e-12) -> bool:
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return bool(np.all(d.min(axis=1) < tol) and np.all(d.min(axis=0) < tol))


# ------------------------------------------------------------------------- hole frames


def test_insertion_axis_is_plus_y(scene: SceneConfig) -> None:
    a = insertion_axis(scene)
    np.testing.assert_allclose(a, Y, atol=1e-15)
    assert np.linalg.norm(a) == pytest.approx(1.0)


def test_insertion_axis_follows_the_hole_frame(scene: SceneConfig) -> None:
    turned = dataclasses.replace(scene, T_s_hole=make_T(rot_z(math.pi / 2), scene.T_s_hole[:3, 3]))
    np.testing.assert_allclose(insertion_axis(turned), [-1.0, 0.0, 0.0], atol=1e-15)


def test_hole_half_length(scene: SceneConfig) -> None:
    assert 0.5 * channel(scene).length == pytest.approx(0.025, abs=1e-15)


def test_hole_half_length_of_a_turned_hole(scene: SceneConfig) -> None:
    # Along x the box is 0.20 thick.
    turned = dataclasses.replace(scene, T_s_hole=make_T(rot_z(-math.pi / 2), scene.T_s_hole[:3, 3]))
    assert 0.5 * channel(turned).length == pytest.approx(0.10, abs=1e-15)


def test_centred_depth(scene: SceneConfig) -> None:
    assert centred_depth(scene) == pytest.approx(0.05, abs=1e-15)


# ------------------------------------------------------------------------- cube in the hole


def test_cube_in_hole_at_the_reports_depth(scene: SceneConfig) -> None:
    T = cube_in_hole(scene, 0.01, 0.0)
    np.testing.assert_allclose(T[:3, 3], [0.10, 0.085, 0.10], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3], rot_y(math.pi / 4) @ rot_x(math.pi / 2), atol=1e-15)
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


def test_cube_centred_in_hole(scene: SceneConfig) -> None:
    T = cube_in_hole(scene, centred_depth(scene), 0.0)
    np.testing.assert_allclose(T[:3, 3], [0.10, 0.125, 0.10], atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], scene.T_s_hole[:3, 3], atol=1e-15)


@pytest.mark.parametrize("depth", [-0.02, -0.005, 0.0, 0.01, 0.03, 0.05])
def test_depth_is_the_leading_face_past_the_entry(scene: SceneConfig, depth: float) -> None:
    pts = _cube_world(scene, cube_in_hole(scene, depth, 0.0))
    assert np.max(pts[:, 1]) == pytest.approx(ENTRY_Y + depth, abs=1e-15)
    assert np.min(pts[:, 1]) == pytest.approx(ENTRY_Y + depth - scene.cube_size, abs=1e-15)


def test_cube_orientation_faces_the_insertion_axis(scene: SceneConfig) -> None:
    # One pair of the cube's faces is normal to the insertion axis (it slides in the square hole).
    R = cube_in_hole(scene, 0.01, 0.0)[:3, :3]
    dots = np.abs(R.T @ insertion_axis(scene))
    np.testing.assert_allclose(np.sort(dots), [0.0, 0.0, 1.0], atol=1e-15)


@pytest.mark.parametrize("yaw", [math.pi / 2, math.pi, -math.pi / 2, 0.3])
def test_place_yaw_turns_about_the_insertion_axis(scene: SceneConfig, yaw: float) -> None:
    T0 = cube_in_hole(scene, 0.01, 0.0)
    T1 = cube_in_hole(scene, 0.01, yaw)
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3], atol=1e-15)
    R_rel = T1[:3, :3] @ T0[:3, :3].T
    np.testing.assert_allclose(R_rel, exp3(insertion_axis(scene) * yaw), atol=1e-14)
    np.testing.assert_allclose(R_rel @ Y, Y, atol=1e-14)  # the axis itself is fixed


def test_quarter_turn_is_a_symmetry_of_the_cube(scene: SceneConfig) -> None:
    a = _cube_world(scene, cube_in_hole(scene, 0.01, 0.0))
    b = _cube_world(scene, cube_in_hole(scene, 0.01, math.pi / 2))
    assert _same_point_sets(a, b)
    c = _cube_world(scene, cube_in_hole(scene, 0.01, math.pi / 4))
    assert not _same_point_sets(a, c)


# ------------------------------------------------------------------------- waypoints


@pytest.fixture(scope="module", params=[(0.0, 0.0), (math.pi / 2, math.pi / 2), (math.pi, -math.pi / 2)])
def yaws(request: pytest.FixtureRequest) -> tuple[float, float]:
    gy, py = request.param
    return float(gy), float(py)


def test_task_poses_has_every_waypoint(scene: SceneConfig, yaws: tuple[float, float]) -> None:
    tp = task_poses(scene, *yaws, 0.01)
    assert tuple(tp.tool) == WAYPOINTS
    assert (tp.grasp_yaw, tp.place_yaw, tp.depth) == (*yaws, 0.01)
    for T in tp.tool.values():
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


def test_grasp_is_5mm_above_the_cube_tool_down(scene: SceneConfig, yaws: tuple[float, float]) -> None:
    T = task_poses(scene, *yaws, 0.01).tool["grasp"]
    np.testing.assert_allclose(T[:3, 3], scene.T_s_cube[:3, 3] + np.array([0.0, 0.0, 0.005]), atol=1e-15)
    np.testing.assert_allclose(T[:3, 2], -Z, atol=1e-15)
    np.testing.assert_allclose(T, grasp_pose(scene, yaws[0]), atol=0)


def test_grasp_yaw_turns_about_the_tool_axis(scene: SceneConfig) -> None:
    T0 = grasp_pose(scene, 0.0)
    T1 = grasp_pose(scene, math.pi / 2)
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3], atol=1e-15)
    np.testing.assert_allclose(T1[:3, :3], T0[:3, :3] @ rot_z(math.pi / 2), atol=1e-15)
    np.testing.assert_allclose(T1[:3, 2], T0[:3, 2], atol=1e-15)
    assert float(T1[:3, 0] @ T0[:3, 0]) == pytest.approx(0.0, abs=1e-15)


def test_t_ee_cube_is_consistent(scene: SceneConfig, yaws: tuple[float, float]) -> None:
    tp = task_poses(scene, *yaws, 0.01)
    np.testing.assert_allclose(tp.tool["grasp"] @ tp.T_ee_cube, scene.T_s_cube, atol=1e-15)
    np.testing.assert_allclose(tp.tool["place"] @ tp.T_ee_cube, tp.T_s_cube_goal, atol=1e-15)
    np.testing.assert_allclose(tp.tool["semi_final"] @ tp.T_ee_cube, tp.T_s_cube_semi, atol=1e-15)
    np.testing.assert_allclose(tp.T_ee_cube, inv_T(tp.tool["grasp"]) @ scene.T_s_cube, atol=1e-15)
    # Rigid: the grasp point is 5 mm from the cube centre.
    assert np.linalg.norm(tp.T_ee_cube[:3, 3]) == pytest.approx(0.005, abs=1e-15)


def test_cube_goal_is_cube_in_hole(scene: SceneConfig, yaws: tuple[float, float]) -> None:
    tp = task_poses(scene, *yaws, 0.02)
    np.testing.assert_allclose(tp.T_s_cube_goal, cube_in_hole(scene, 0.02, yaws[1]), atol=0)
    pts = _cube_world(scene, tp.T_s_cube_goal)
    assert np.max(pts[:, 1]) == pytest.approx(ENTRY_Y + 0.02, abs=1e-15)


def test_lift_hover_pregrasp_are_raised_in_world_z(scene: SceneConfig, yaws: tuple[float, float]) -> None:
    tp = task_poses(scene, *yaws, 0.01)
    grasp = tp.tool["grasp"]
    for name, height in (
        ("lift", scene.lift),
        ("hover", scene.hover_height),
        ("pregrasp", scene.pregrasp_height),
    ):
        T = tp.tool[name]
        np.testing.assert_allclose(T[:3, :3], grasp[:3, :3], atol=0)
        np.testing.assert_allclose(T[:3, 3] - grasp[:3, 3], height * Z, atol=1e-15)
    assert scene.lift == pytest.approx(0.12)


def test_semi_final_stands_off_the_entry_face(scene: SceneConfig, yaws: tuple[float, float]) -> None:
    tp = task_poses(scene, *yaws, 0.01)
    assert scene.semi_final_standoff == pytest.approx(0.005)
    pts = _cube_world(scene, tp.tool["semi_final"] @ tp.T_ee_cube)
    assert np.max(pts[:, 1]) == pytest.approx(ENTRY_Y - scene.semi_final_standoff, abs=1e-15)
    np.testing.assert_allclose(tp.T_s_cube_semi, cube_in_hole(scene, -scene.semi_final_standoff, yaws[1]))
    # Same orientation as the place, on the hole axis, in front of it.
    np.testing.assert_allclose(tp.T_s_cube_semi[:3, :3], tp.T_s_cube_goal[:3, :3], atol=0)
    np.testing.assert_allclose(tp.tool["semi_final"][:3, :3], tp.tool["place"][:3, :3], atol=1e-15)
    d = tp.tool["place"][:3, 3] - tp.tool["semi_final"][:3, 3]
    np.testing.assert_allclose(d, (0.01 + scene.semi_final_standoff) * Y, atol=1e-15)


def test_depart_backs_off_semi_final_along_minus_y(scene: SceneConfig, yaws: tuple[float, float]) -> None:
    tp = task_poses(scene, *yaws, 0.01)
    semi, depart = tp.tool["semi_final"], tp.tool["depart"]
    np.testing.assert_allclose(depart[:3, :3], semi[:3, :3], atol=0)
    np.testing.assert_allclose(depart[:3, 3] - semi[:3, 3], -scene.depart_distance * Y, atol=1e-15)
    assert scene.depart_distance == pytest.approx(0.04)


def test_retreat_backs_out_of_place_along_minus_y(scene: SceneConfig, yaws: tuple[float, float]) -> None:
    tp = task_poses(scene, *yaws, 0.01)
    place, retreat = tp.tool["place"], tp.tool["retreat"]
    np.testing.assert_allclose(retreat[:3, :3], place[:3, :3], atol=0)
    np.testing.assert_allclose(retreat[:3, 3] - place[:3, 3], -scene.retreat * Y, atol=1e-15)
    assert retreat[1, 3] < ENTRY_Y - 0.03  # clear of the box


def test_place_tool_points_along_the_insertion_axis(scene: SceneConfig) -> None:
    # The grasp has tool z down onto the cube top; at the place the cube's top faces -y, so the
    # tool pushes along +y, the insertion direction.
    tp = task_poses(scene, 0.0, 0.0, 0.01)
    np.testing.assert_allclose(tp.tool["place"][:3, 2], Y, atol=1e-15)
    np.testing.assert_allclose(tp.tool["place"][:3, 3], [0.10, 0.08, 0.10], atol=1e-15)


# ------------------------------------------------------------------------- cube points


@pytest.mark.parametrize(("per_edge", "count"), [(2, 8), (3, 26), (4, 56), (5, 98)])
def test_cube_points_lie_on_the_surface(per_edge: int, count: int) -> None:
    size = 0.05
    pts = cube_points(size, per_edge)
    assert pts.shape == (count, 3)
    np.testing.assert_allclose(np.max(np.abs(pts), axis=1), 0.5 * size, atol=1e-15)
    assert np.all(np.abs(pts) <= 0.5 * size + 1e-15)
    assert len({tuple(np.round(p, 12)) for p in pts}) == count
    # Every corner is included; the centroid is the cube's centre.
    for corner in itertools.product((-0.5 * size, 0.5 * size), repeat=3):
        assert np.min(np.linalg.norm(pts - np.array(corner), axis=1)) < 1e-15
    np.testing.assert_allclose(pts.mean(axis=0), np.zeros(3), atol=1e-15)


# ------------------------------------------------------------------------- box geometry


def test_box_distance(scene: SceneConfig) -> None:
    T, size = scene.T_s_box, scene.box_size
    pts = np.array(
        [
            [0.10, 0.125, 0.10],  # centre
            [0.01, 0.11, 0.19],  # inside, near a corner
            [0.10, 0.05, 0.10],  # 5 cm in front of the front face
            [0.10, 0.20, 0.10],  # 5 cm behind the back face
            [0.10, 0.125, 0.23],  # 3 cm above
            [-0.03, 0.06, 0.24],  # off a corner
            [0.20, 0.10, 0.0],  # on a corner
        ]
    )
    d = box_distance(T, size, pts)
    expected = [0.0, 0.0, 0.05, 0.05, 0.03, math.sqrt(0.03**2 + 0.04**2 + 0.04**2), 0.0]
    np.testing.assert_allclose(d, expected, atol=1e-15)


def test_box_distance_of_a_turned_box() -> None:
    T = make_T(rot_z(math.pi / 2), np.array([1.0, 0.0, 0.0]))
    size = np.array([0.4, 0.1, 0.2])  # 0.4 along the box's x, which is world y
    d = box_distance(T, size, np.array([[1.0, 0.3, 0.0], [1.2, 0.0, 0.0]]))
    np.testing.assert_allclose(d, [0.1, 0.15], atol=1e-15)


def test_in_box_with_inflation(scene: SceneConfig) -> None:
    T, size = scene.T_s_box, scene.box_size
    pts = np.array([[0.10, 0.125, 0.10], [0.10, 0.098, 0.10], [0.10, 0.09, 0.10], [0.30, 0.3, 0.3]])
    np.testing.assert_array_equal(in_box(T, size, pts, 0.0), [True, False, False, False])
    np.testing.assert_array_equal(in_box(T, size, pts, 0.003), [True, True, False, False])
    np.testing.assert_array_equal(in_box(T, size, pts, 0.011), [True, True, True, False])
    # One inflation per point.
    np.testing.assert_array_equal(
        in_box(T, size, pts, np.array([0.0, 0.001, 0.02, 0.1])), [True, False, True, False]
    )


def test_in_box_of_a_turned_box() -> None:
    T = make_T(rot_z(math.pi / 4), np.zeros(3))
    size = np.array([0.2, 0.02, 0.2])
    # Along the box's own x (world diagonal) the point is inside; along world x it is not.
    inside = np.array([[0.06, 0.06, 0.0], [0.085, 0.0, 0.0]])
    np.testing.assert_array_equal(in_box(T, size, inside, 0.0), [True, False])


# ------------------------------------------------------------------------- hole channel


def test_points_on_the_hole_axis_are_in_the_channel(scene: SceneConfig) -> None:
    ys = np.linspace(0.09, 0.16, 8)
    pts = np.column_stack([np.full(8, 0.10), ys, np.full(8, 0.10)])
    assert np.all(in_channel(scene, pts, 0.0))
    assert np.all(in_channel(scene, pts, 0.02))
    assert not np.any(in_channel(scene, pts, 0.03))  # a ball wider than the hole


def test_box_corners_are_not_in_the_channel(scene: SceneConfig) -> None:
    corners = np.array(list(itertools.product((0.0, 0.20), (0.10, 0.15), (0.0, 0.20))))
    assert not np.any(in_channel(scene, corners, 0.0))
    # The box's inside is mostly wall: its corners are in the box, not in the hole.
    assert np.all(in_box(scene.T_s_box, scene.box_size, corners, 1e-9))


def test_channel_is_a_square_tilted_45_degrees(scene: SceneConfig) -> None:
    c = scene.T_s_hole[:3, 3]
    x_hole = scene.T_s_hole[:3, 0]  # the hole's own x: (cos 45°, 0, −sin 45°)
    np.testing.assert_allclose(x_hole, [math.sqrt(0.5), 0.0, -math.sqrt(0.5)], atol=1e-15)
    half = 0.5 * scene.hole_size
    # 3.3 cm along world x is within the diamond (its half-diagonal is 3.5 cm, 3.7 with the
    # 1 mm tolerance), but 3.3 cm along the hole's own x is past the square's half size; 3.8 cm
    # straight up is past the diamond's top corner.
    x_world, z_world = np.array([1.0, 0.0, 0.0]), Z
    pts = np.array(
        [c + 0.033 * x_world, c + 0.033 * x_hole, c + (half - 0.001) * x_hole, c + 0.038 * z_world]
    )
    np.testing.assert_array_equal(in_channel(scene, pts, 0.0), [True, False, True, False])
    # A ball must fit entirely: radius shrinks the allowed square.
    np.testing.assert_array_equal(in_channel(scene, np.array([c + 0.02 * x_hole]), np.array([0.005])), [True])
    np.testing.assert_array_equal(
        in_channel(scene, np.array([c + 0.02 * x_hole]), np.array([0.008])), [False]
    )


def test_cube_in_the_hole_is_in_the_channel(scene: SceneConfig) -> None:
    for depth in (0.0, 0.01, centred_depth(scene)):
        for yaw in (0.0, math.pi / 2):
            pts = _cube_world(scene, cube_in_hole(scene, depth, yaw))
            assert np.all(in_channel(scene, pts, 0.0))
    # The same cube turned by 45° about the axis has corners in the walls.
    pts = _cube_world(scene, cube_in_hole(scene, 0.01, math.pi / 4))
    assert not np.all(in_channel(scene, pts, 0.0))


# ------------------------------------------------------------------------- overlapping objects


def _scene_with(tmp_path: Path, *edits: tuple[str, str]) -> Path:
    text = DEFAULT_SCENE.read_text(encoding="utf-8")
    for old, new in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = tmp_path / "scene.toml"
    path.write_text(text, encoding="utf-8")
    return path


CUBE_AT = "position = [0.175, 0.025, 0.025]"
BOX_AT = "position = [0.10, 0.125, 0.10]\nsize"
CUBE_RPY = "rpy_deg = [0, 0, 0]\n\n[box]"


@pytest.mark.parametrize(
    ("edits", "key", "allowed"),
    [
        # The cube 20 mm into the box's front face (y 0.10): its back face at y 0.12.
        (
            [(CUBE_AT, "position = [0.175, 0.095, 0.025]")],
            "cube.position",
            "the cube overlaps the box by 20.0 mm",
        ),
        # The cube turned 45° about z at the box's corner (x 0.20, y 0.10): along the cube's
        # face normal (1, −1, 0)/√2 they overlap by (0.20 − 0.10)/√2 − (0.21 − 0.08)/√2 + 0.025.
        (
            [(CUBE_AT, "position = [0.21, 0.08, 0.025]"), (CUBE_RPY, "rpy_deg = [0, 0, 45]\n\n[box]")],
            "cube.position",
            "the cube overlaps the box by 3.8 mm",
        ),
        (
            [(CUBE_AT, "position = [0.175, 0.025, 0.015]")],
            "cube.position",
            "the cube is 10.0 mm under the table",
        ),
        (
            [(BOX_AT, "position = [0.10, 0.125, 0.09]\nsize")],
            "box.position",
            "the box is 10.0 mm under the table",
        ),
        # The box turned 10° about x: its lower edge dips 0.025 sin 10° + 0.10 cos 10° − 0.10 under.
        (
            [
                (
                    "size = [0.20, 0.05, 0.20]\nrpy_deg = [0, 0, 0]",
                    "size = [0.20, 0.05, 0.20]\nrpy_deg = [10, 0, 0]",
                )
            ],
            "box.position",
            "the box is 2.8 mm under the table",
        ),
    ],
)
def test_the_loader_refuses_overlapping_objects(
    tmp_path: Path, edits: list[tuple[str, str]], key: str, allowed: str
) -> None:
    with pytest.raises(ConfigError) as info:
        load_scene(_scene_with(tmp_path, *edits))
    assert info.value.key == key
    assert info.value.allowed.startswith(allowed)
    assert "must not overlap" in info.value.allowed


def test_the_loader_accepts_a_turned_cube_clear_of_the_box_corner(tmp_path: Path) -> None:
    # Their extents along the box's axes overlap; along the cube's face normal (1, −1, 0)/√2 they
    # are (0.22 − 0.08)/√2 − 0.025 − (0.20 − 0.10)/√2 = 3.3 mm apart.
    edits = ((CUBE_AT, "position = [0.22, 0.08, 0.025]"), (CUBE_RPY, "rpy_deg = [0, 0, 45]\n\n[box]"))
    assert load_scene(_scene_with(tmp_path, *edits)).cube_size == pytest.approx(0.05)


def test_the_loader_accepts_touching_objects(tmp_path: Path) -> None:
    # The cube's back face on the box's front face (y 0.10), its bottom on the table.
    scene = load_scene(_scene_with(tmp_path, (CUBE_AT, "position = [0.175, 0.075, 0.025]")))
    np.testing.assert_allclose(scene.T_s_cube[:3, 3], [0.175, 0.075, 0.025])


def test_the_loader_refuses_a_hole_outside_the_box(tmp_path: Path) -> None:
    path = _scene_with(
        tmp_path,
        (
            "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 45, 0]",
            "position = [0.10, 0.20, 0.10]\nrpy_deg = [0, 45, 0]",
        ),
    )
    with pytest.raises(ConfigError) as info:
        load_scene(path)
    assert info.value.key == "hole.position"
    assert "inside the box" in info.value.allowed
