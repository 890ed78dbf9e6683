"""The planner's search: varied scenes planned and run to done on sim:// (the yaw candidates tried
best margin first until one's dry run passes), the candidate report, and refusals that name the
rule, the number and, when it is the cause, the start pose."""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from myarm_hil.backend import SimClock
from myarm_hil.config import DATA_DIR, load_robot, load_scene, load_supervisor
from myarm_hil.config.scene import SceneConfig
from myarm_hil.errors import PlanError, UnreachableError
from myarm_hil.kinematics import ik
from myarm_hil.kinematics.lie import make_T, pose_error
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor import planner
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.scene import task_poses

pytestmark = pytest.mark.timeout(300)

MODEL = load_robot()
SCENE = load_scene()
CFG = load_supervisor()

HOLE = "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 45, 0]"
CUBE = "position = [0.175, 0.025, 0.025]\nrpy_deg = [0, 0, 0]"
BOX = "position = [0.10, 0.125, 0.10]\nsize = [0.20, 0.05, 0.20]\nrpy_deg = [0, 0, 0]"

# Each scene: the edits of the shipped scene file (old text → new text).
SCENES: dict[str, list[tuple[str, str]]] = {
    # A square hole: the sequential depth search put the place on the other wrist branch and the
    # best yaw pair did not track through depart; the batched one keeps the lift's branch.
    "hole-tilted-0deg": [(HOLE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 0, 0]")],
    "hole-tilted-90deg": [(HOLE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 90, 0]")],
    # Channels rolled out of the box's planes: up 5° (the depart waypoint's straight tool path
    # is not followed: it becomes a joint-space path), down 15°, and tilted 30° only.
    "hole-rolled-5deg-up": [(HOLE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [5, 45, 0]")],
    "hole-rolled-15deg-down": [(HOLE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [-15, 45, 0]")],
    "channel-tilted-30deg": [(HOLE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 30, 0]")],
    "cube-moved-and-turned": [(CUBE, "position = [0.19, -0.03, 0.025]\nrpy_deg = [0, 0, -35]")],
    "box-moved-and-turned": [
        (BOX, "position = [0.12, 0.125, 0.10]\nsize = [0.20, 0.05, 0.20]\nrpy_deg = [0, 0, 8]"),
        (HOLE, "position = [0.12, 0.125, 0.10]\nrpy_deg = [0, 45, 8]"),
    ],
}


def edited(tmp_path: Path, edits: list[tuple[str, str]]) -> SceneConfig:
    text = (DATA_DIR / "scene.toml").read_text()
    for old, new in edits:
        assert text.count(old) == 1, f"{old!r} must occur once in scene.toml"
        text = text.replace(old, new)
    p = tmp_path / "scene.toml"
    p.write_text(text)
    return load_scene(p)


def run_to_done(plan: Plan, scene: SceneConfig, q0: np.ndarray | None = None) -> None:
    """The promised figures: done, peak tracking ≤ 1 mm, cube ≤ 0.1 mm from its goal, 2° margin."""
    clock = SimClock()
    with KinematicSim(MODEL, clock=clock, q0=q0) as sim:
        res = Supervisor(sim, MODEL, scene, CFG, plan, clock=clock).run()
    assert res.result == "done", res.fault
    assert res.peak_position_error <= 1e-3
    ep, _ = pose_error(plan.task.T_s_cube_goal, res.T_s_cube_final)
    assert ep <= 1e-4
    assert res.min_joint_margin >= CFG.plan_min_joint_margin - math.radians(0.05)


def check_report(plan: Plan) -> int:
    """The candidates come best margin first; exactly one was chosen, those before it lost
    saying where and why, those after it were not tried. Returns the winner's index."""
    verdicts = [c.verdict for c in plan.candidates]
    assert verdicts.count("chosen") == 1
    won = verdicts.index("chosen")
    margins = [c.margin for c in plan.candidates]
    assert all(a >= b - 1e-9 for a, b in itertools.pairwise(margins))
    assert all(m >= CFG.plan_min_joint_margin - 1e-9 for m in margins)
    for lost in verdicts[:won]:
        assert ": " in lost and lost.split(":")[0] in {"depart", "hover", "lift", "return", "retreat"}, lost
    assert all(v == "not tried" for v in verdicts[won + 1 :])
    chosen = plan.candidates[won]
    assert (chosen.grasp_yaw, chosen.place_yaw) == (plan.task.grasp_yaw, plan.task.place_yaw)
    return won


@pytest.mark.parametrize("name", list(SCENES))
def test_varied_scenes_plan_and_run_to_done(tmp_path: Path, name: str) -> None:
    scene = edited(tmp_path, SCENES[name])
    said: list[str] = []
    plan = make_plan(MODEL, scene, CFG, progress=said.append)
    won = check_report(plan)
    # A line before the IK, then one on every candidate tried and one on every loss.
    assert said[0].startswith("solving the waypoints for 16 grasp/place yaw pairs")
    assert sum(m.startswith("candidate ") and "lost" not in m for m in said) == won + 1
    assert sum(" lost: " in m for m in said) == won
    run_to_done(plan, scene)


def test_a_channel_rolled_30deg_up_is_refused_at_depart_naming_the_part_and_the_table(tmp_path: Path) -> None:
    # Backed off 40 mm down the channel, the depart pose puts the wrist under the table top.
    scene = edited(tmp_path, [(HOLE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [30, 45, 0]")])
    with pytest.raises(PlanError) as info:
        make_plan(MODEL, scene, CFG)
    assert info.value.where == "depart"
    assert re.search(
        r"keep-out: link [\w-]+ -0\.\d{3} m above the table \(clearance 0\.003 m\)", info.value.reason
    )
    assert "every yaw candidate failed" in info.value.reason


def test_a_candidate_that_loses_hands_over_to_the_next(monkeypatch: pytest.MonkeyPatch) -> None:
    # The best pair losing (as its dry run did in the square hole before the batched search):
    # the next is tried, its notes say why it was, and the report names the loss.
    real = planner._candidate_plan

    def first_loses(*args: Any) -> Any:
        if args[7] == 0:  # rank
            raise PlanError("depart", "tracking: forced for the test")
        return real(*args)

    monkeypatch.setattr(planner, "_candidate_plan", first_loses)
    said: list[str] = []
    plan = make_plan(MODEL, SCENE, CFG, progress=said.append)
    assert check_report(plan) == 1
    assert plan.candidates[0].verdict == "depart: tracking: forced for the test"
    assert any("ranked 2" in n for n in plan.notes)
    assert sum(" lost: " in m for m in said) == 1
    run_to_done(plan, SCENE)


def test_the_default_scene_wins_with_its_first_candidate() -> None:
    plan = make_plan(MODEL, SCENE, CFG, dry_run=False)
    assert check_report(plan) == 0
    assert "the largest worst-waypoint joint margin" in plan.notes[0]


def test_a_start_pose_within_the_margin_is_named_as_the_problem() -> None:
    q0 = MODEL.home_q.copy()
    q0[2] = MODEL.q_max[2] - math.radians(1.4)
    with pytest.raises(PlanError) as exc:
        make_plan(MODEL, SCENE, CFG, q0)
    assert exc.value.where == "start"
    assert "the start pose is the problem: J3" in exc.value.reason
    assert "1.40° from its limit" in exc.value.reason and "keeps 2.0°" in exc.value.reason


def test_a_start_pose_in_the_table_is_named_as_the_problem() -> None:
    # The tool 5 mm above the table, deeper than the clearance (a stop can leave it only inside).
    r = ik(MODEL, make_T(np.diag([1.0, -1.0, -1.0]), np.array([0.15, 0.0, 0.005])), [MODEL.home_q])
    assert r.ok
    q0 = r.q
    with pytest.raises(PlanError) as exc:
        make_plan(MODEL, SCENE, CFG, q0)
    assert exc.value.where == "start"
    assert "the start pose is the problem: keep-out: " in exc.value.reason
    assert "table" in exc.value.reason


def test_a_place_short_of_the_margin_names_the_margin_rule_and_the_joint(tmp_path: Path) -> None:
    # 30 mm deep: inside the joint limits (the Newton runs from the planner's seeds do not
    # converge there), but 0.73° from J4's limit where the place keeps 2°.
    bad = edited(tmp_path, [('insertion_depth = "auto"', "insertion_depth = 0.03")])
    with pytest.raises(UnreachableError) as exc:
        make_plan(MODEL, bad, CFG, dry_run=False)
    assert exc.value.where == "place"
    reason = exc.value.reason
    assert "no solution inside the joint limits" not in reason
    assert "the 2.0° joint margin rule: solutions inside the joint limits keep at most" in reason
    assert re.search(r"J4 at -?\d+\.\d°, 0\.\d\d° from its limit", reason), reason


def test_out_of_reach_names_the_reach_rule(tmp_path: Path) -> None:
    far = edited(tmp_path, [(CUBE, "position = [0.32, 0.0, 0.025]\nrpy_deg = [0, 0, 0]")])
    with pytest.raises(UnreachableError) as exc:
        make_plan(MODEL, far, CFG, dry_run=False)
    assert exc.value.where == "hover"
    assert "reach: wrist centre" in exc.value.reason and "reach is 0.243 m" in exc.value.reason


def test_a_place_outside_the_joint_limits_names_that_rule_after_the_wider_search(tmp_path: Path) -> None:
    # The box 20 mm nearer the base and 10 mm back: the place pose is in reach, but no
    # configuration inside the joint limits reaches it (none in 300 more restarts either).
    moved = edited(
        tmp_path,
        [
            (BOX, "position = [0.08, 0.135, 0.10]\nsize = [0.20, 0.05, 0.20]\nrpy_deg = [0, 0, 0]"),
            (HOLE, "position = [0.08, 0.135, 0.10]\nrpy_deg = [0, 45, 0]"),
        ],
    )
    with pytest.raises(UnreachableError) as exc:
        make_plan(MODEL, moved, CFG, dry_run=False)
    assert exc.value.where == "place"
    found = re.search(
        r"joint limits: no solution inside the joint limits after (\d+) attempts", exc.value.reason
    )
    assert found is not None and int(found.group(1)) > 80, exc.value.reason  # the wider search's count
    assert "tried every tool yaw" in exc.value.reason
    poses = task_poses(moved, 0.0, math.pi, moved.min_insertion_depth)
    assert not ik(MODEL, poses.tool["place"], [MODEL.home_q], restarts=300).ok
