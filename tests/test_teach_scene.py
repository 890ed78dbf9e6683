"""The scene from taught tool poses (myarm_hil.supervisor.teach) and the scene file's poses
written back (config.scene.with_poses): pure functions, no backend."""

from __future__ import annotations

import difflib
import math
from pathlib import Path

import numpy as np
import pytest

from myarm_hil.config import DATA_DIR, load_scene, with_poses
from myarm_hil.errors import ConfigError, PlanError, UnreachableError
from myarm_hil.kinematics.lie import R_to_rpy, make_T, rpy_to_R
from myarm_hil.supervisor.scene import channel, grasp_pose
from myarm_hil.supervisor.teach import (
    ENTRY,
    GRASP,
    T_cube_tool,
    taught_pose_at_fault,
    teach_scene,
    tool_at_entry,
)

BASE_TEXT = (DATA_DIR / "scene.toml").read_text()
CUBE = "position = [0.175, 0.025, 0.025]\nrpy_deg = [0, 0, 0]"
HOLE = "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 45, 0]"
# The varied scenes: (cube lines, hole lines); the hole centres at the box's mid-depth (y 0.125).
SCENES = {
    "default": (CUBE, HOLE),
    "cube-moved-and-turned": ("position = [0.19, -0.03, 0.025]\nrpy_deg = [0, 0, -35]", HOLE),
    "hole-rolled-15deg-down": (CUBE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [-15, 45, 0]"),
    "channel-tilted-30deg-moved": (
        "position = [0.16, 0.01, 0.025]\nrpy_deg = [0, 0, 20]",
        "position = [0.12, 0.125, 0.09]\nrpy_deg = [0, 30, 0]",
    ),
}


def scene_file(tmp_path: Path, cube: str, hole: str, name: str = "scene.toml") -> Path:
    path = tmp_path / name
    path.write_text(BASE_TEXT.replace(CUBE, cube).replace(HOLE, hole))
    return path


def test_rpy_comes_back_from_the_matrix() -> None:
    for rpy in ([0, 45, 0], [-15, 45, 0], [10, -20, 170], [0, 90, 30], [180, 0, 0]):
        R = rpy_to_R(*np.radians(rpy))
        np.testing.assert_allclose(rpy_to_R(*R_to_rpy(R)), R, atol=1e-12)


@pytest.mark.parametrize("name", list(SCENES))
@pytest.mark.parametrize(("grasp_yaw", "place_yaw"), [(0.0, math.pi), (math.pi / 2, 0.0)])
def test_the_taught_scene_is_the_scene_the_poses_came_from(
    tmp_path: Path, name: str, grasp_yaw: float, place_yaw: float
) -> None:
    truth = load_scene(scene_file(tmp_path, *SCENES[name]))
    base = load_scene(DATA_DIR / "scene.toml")
    taught = teach_scene(base, grasp_pose(truth, grasp_yaw), tool_at_entry(truth, grasp_yaw, place_yaw))
    got = taught.scene
    assert taught.notes == ()
    np.testing.assert_allclose(got.T_s_cube, truth.T_s_cube, atol=1e-9)  # the turn nearest the base's
    np.testing.assert_allclose(got.T_s_hole[:3, 3], truth.T_s_hole[:3, 3], atol=1e-9)
    ch_got, ch_truth = channel(got), channel(truth)
    np.testing.assert_allclose(ch_got.entry, ch_truth.entry, atol=1e-9)
    np.testing.assert_allclose(ch_got.axis, ch_truth.axis, atol=1e-9)
    # The same hole up to its square's turns about the axis (here the very one: nearest the base's).
    np.testing.assert_allclose(got.T_s_hole[:3, :3], truth.T_s_hole[:3, :3], atol=1e-9)
    # Written back into the base file and read again: the same poses.
    out = tmp_path / "taught.toml"
    out.write_text(with_poses(BASE_TEXT, str(out), {"cube": got.T_s_cube, "hole": got.T_s_hole}))
    again = load_scene(out)
    np.testing.assert_allclose(again.T_s_cube, got.T_s_cube, atol=2e-6)
    np.testing.assert_allclose(again.T_s_hole, got.T_s_hole, atol=2e-6)


def test_a_cube_taught_a_little_off_the_table_is_put_flat_on_it(tmp_path: Path) -> None:
    base = load_scene(DATA_DIR / "scene.toml")
    tilt = make_T(rpy_to_R(math.radians(2.0), 0.0, 0.0), np.array([0.0, 0.0, -0.0012]))
    T_cube = base.T_s_cube @ tilt  # 1.2 mm low and tilted 2°: a corner under the table
    grasp = T_cube @ T_cube_tool(base, 0.0)
    taught = teach_scene(base, grasp, tool_at_entry(base, 0.0, math.pi))
    np.testing.assert_allclose(taught.scene.T_s_cube, base.T_s_cube, atol=1e-9)
    (note,) = taught.notes
    assert note.startswith(f"{GRASP}: the cube put flat on the table (+1.2 mm in height, 2.0° of tilt")


def test_an_entry_whose_channel_misses_the_box_is_named() -> None:
    base = load_scene(DATA_DIR / "scene.toml")
    entry = tool_at_entry(base, 0.0, math.pi)
    entry[:3, 3] += [0.0, 0.0, 0.3]  # 30 cm above: the channel's line passes over the box
    with pytest.raises(PlanError, match=r"misses the box") as info:
        teach_scene(base, grasp_pose(base, 0.0), entry)
    assert info.value.where == ENTRY
    assert taught_pose_at_fault(info.value) == ENTRY


def test_the_taught_pose_at_fault_is_named_from_the_error() -> None:
    assert taught_pose_at_fault(ConfigError("x.toml", "cube.position", [0, 0, 0], "overlaps")) == GRASP
    assert taught_pose_at_fault(ConfigError("x.toml", "hole.position", [0, 0, 0], "outside")) == ENTRY
    assert taught_pose_at_fault(UnreachableError("grasp", "no IK solution")) == GRASP
    assert taught_pose_at_fault(UnreachableError("pregrasp", "no IK solution")) == GRASP
    assert taught_pose_at_fault(PlanError("place", "at the minimum depth")) == ENTRY
    assert taught_pose_at_fault(PlanError("semi_final", "keep-out")) == ENTRY
    assert "neither" in taught_pose_at_fault(PlanError("start", "the start pose is the problem"))
    assert "neither" in taught_pose_at_fault(PlanError("home", "blocked"))


def test_with_poses_keeps_everything_else_and_adds_a_missing_rotation(tmp_path: Path) -> None:
    text = BASE_TEXT.replace(
        "position = [0.175, 0.025, 0.025]\nrpy_deg = [0, 0, 0]",
        "position = [0.175, 0.025, 0.025]  # by ruler",
    )
    T = make_T(rpy_to_R(0.0, 0.0, math.radians(30.0)), np.array([0.2, 0.0, 0.025]))
    out = with_poses(text, "x.toml", {"cube": T})
    assert "position = [0.200000, 0.000000, 0.025000]  # by ruler\nrpy_deg = [0.0000, 0.0000, 30.0000]" in out
    diff = [d for d in difflib.ndiff(text.splitlines(), out.splitlines()) if d[:1] in "+-"]
    assert diff == [
        "- position = [0.175, 0.025, 0.025]  # by ruler",
        "+ position = [0.200000, 0.000000, 0.025000]  # by ruler",
        "+ rpy_deg = [0.0000, 0.0000, 30.0000]",
    ]
    with pytest.raises(ConfigError, match=r"x.toml: hole.position = .*write it on one line"):
        with_poses(
            BASE_TEXT.replace(
                "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 45",
                "position = [\n0.1, 0.1, 0.1]\nrpy_deg = [0, 45",
            ),
            "x.toml",
            {"hole": T},
        )
