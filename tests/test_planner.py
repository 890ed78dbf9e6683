"""The planner: derived waypoints, yaw / depth choice, refusals with reasons, the dry run."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

from myarm_hil.backend import Backend, Clock, SimClock
from myarm_hil.config import DATA_DIR, load_robot, load_scene, load_supervisor
from myarm_hil.errors import PlanError, UnreachableError
from myarm_hil.kinematics import ArmModel, fk, ik, joint_margin
from myarm_hil.kinematics.lie import pose_error
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.dry_run import refine, sim_backend
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.poses import GRASP_SIDE, PLACE_SIDE, Candidate, PoseSearch
from myarm_hil.supervisor.scene import TaskPoses, centred_depth, task_poses
from myarm_hil.supervisor.trajectory import JointSegment, PathSegment, Trajectory, peak_rate
from myarm_hil.task import WAYPOINTS

pytestmark = pytest.mark.timeout(240)

MODEL = load_robot()
SCENE = load_scene()
CFG = load_supervisor()


def scene_file(tmp_path: Path, old: str, new: str, base: str = "scene.toml") -> Path:
    text = (DATA_DIR / base).read_text()
    assert text.count(old) == 1, f"{old!r} must occur once in {base}"
    p = tmp_path / "scene.toml"
    p.write_text(text.replace(old, new))
    return p


def run(plan: Plan, model=MODEL, scene=SCENE, cfg=CFG, q0=None):  # type: ignore[no-untyped-def]
    clock = SimClock()
    sim = KinematicSim(model, clock=clock, q0=q0)
    with sim:
        return Supervisor(sim, model, scene, cfg, plan, clock=clock).run()


@pytest.fixture(scope="module")
def plan() -> Plan:
    return make_plan(MODEL, SCENE, CFG)


def test_waypoints_are_derived_from_the_scene(plan: Plan) -> None:
    names = [w.name for w in plan.waypoints]
    assert names == ["home", *WAYPOINTS]
    poses = task_poses(SCENE, plan.poses.grasp_yaw, plan.poses.place_yaw, plan.poses.depth)
    for w in plan.waypoints[1:]:
        np.testing.assert_allclose(w.T, poses.tool[w.name], atol=1e-12)
    grasp, lift = plan.waypoint("grasp").T, plan.waypoint("lift").T
    np.testing.assert_allclose(lift[:3, 3] - grasp[:3, 3], [0, 0, SCENE.lift], atol=1e-12)
    # The tool pose at the place follows from the cube goal and the grasp: T_cube_goal · T_ee_cube⁻¹.
    T_cube = plan.waypoint("place").T @ plan.poses.T_ee_cube
    np.testing.assert_allclose(T_cube, plan.poses.T_s_cube_goal, atol=1e-12)


def test_every_waypoint_has_an_ik_solution_with_margin(plan: Plan) -> None:
    for w in plan.waypoints:
        ep, er = pose_error(w.T, fk(MODEL, w.q))
        assert ep < 1e-6 and er < 1e-6, w.name
        need = SCENE.insertion_margin if w.name == "place" else CFG.plan_min_joint_margin
        assert float(np.min(joint_margin(MODEL, w.q))) >= need - 1e-9, w.name
        assert w.cond < CFG.cond_slow, w.name
    assert plan.waypoint("home").cond == pytest.approx(25.9, abs=0.1)


def test_auto_depth_is_the_deepest_with_the_margin_and_says_why_not_centred(plan: Plan) -> None:
    depth = plan.poses.depth
    assert SCENE.min_insertion_depth <= depth < centred_depth(SCENE)
    # Cube centre at least as deep as the report's (y = 0.085).
    assert plan.poses.T_s_cube_goal[1, 3] >= 0.085
    assert plan.waypoint("place").margin >= SCENE.insertion_margin - 1e-9
    note = " ".join(plan.notes)
    assert "centred would be 50.0 mm" in note
    # It names the joint that gives out at the first depth the search found past the margin.
    past = re.search(r"\(J(\d) (\d+\.\d\d)° from its limit at (\d+\.\d) mm\)", note)
    assert past is not None, note
    assert math.radians(float(past.group(2))) < SCENE.insertion_margin
    assert depth * 1000 < float(past.group(3)) <= depth * 1000 + 0.2
    # 2 mm deeper is not reachable with the required margin.
    deeper = dataclasses.replace(
        SCENE, insertion_depth=depth + 0.002, grasp_yaw=plan.poses.grasp_yaw, place_yaw=plan.poses.place_yaw
    )
    with pytest.raises(UnreachableError) as exc:
        make_plan(MODEL, deeper, CFG, dry_run=False)
    assert exc.value.where == "place"


def test_yaw_choice_maximises_the_margin(plan: Plan) -> None:
    best = min(w.margin for w in plan.waypoints if w.name != "place")
    other = dataclasses.replace(
        SCENE,
        insertion_depth=plan.poses.depth,
        grasp_yaw=(plan.poses.grasp_yaw + math.pi) % (2 * math.pi),
    )
    try:
        alt = make_plan(MODEL, other, CFG, dry_run=False)
    except PlanError:
        return  # the other yaw is not even feasible
    assert min(w.margin for w in alt.waypoints if w.name != "place") <= best + math.radians(0.5)


def test_centred_goal_is_refused_naming_the_place(tmp_path: Path) -> None:
    bad = load_scene(scene_file(tmp_path, 'insertion_depth = "auto"', "insertion_depth = 0.05"))
    with pytest.raises(UnreachableError) as exc:
        make_plan(MODEL, bad, CFG, dry_run=False)
    assert exc.value.where == "place"
    assert "joint" in exc.value.reason or "limits" in exc.value.reason


def test_report_hover_is_refused_with_the_reach(tmp_path: Path) -> None:
    # The report's hover, 0.28 m above the table: 0.25 above the grasp TCP.
    bad = load_scene(scene_file(tmp_path, "hover_height = 0.12", "hover_height = 0.25"))
    with pytest.raises(UnreachableError) as exc:
        make_plan(MODEL, bad, CFG, dry_run=False)
    assert exc.value.where == "hover"
    assert "reach is 0.243 m" in exc.value.reason
    assert str(exc.value).startswith("hover: ")


def test_vendor_model_refuses_the_default_scene_and_runs_its_own() -> None:
    vendor = load_robot(DATA_DIR / "robot-vendor-urdf.toml")
    with pytest.raises(UnreachableError) as exc:
        make_plan(vendor, SCENE, CFG, dry_run=False)
    assert exc.value.where == "place"
    scene_v = load_scene(DATA_DIR / "scene-vendor.toml")
    plan_v = make_plan(vendor, scene_v, CFG)
    res = run(plan_v, model=vendor, scene=scene_v)
    assert res.result == "done"
    assert res.peak_position_error <= 1e-3 and res.peak_rotation_error <= 1e-2
    ep, er = pose_error(res.T_s_cube_goal, res.T_s_cube_final)
    assert ep <= 1e-4 and er <= 1e-3
    assert res.min_joint_margin > 0


@pytest.mark.parametrize(
    ("old", "new"),
    [
        (
            "position = [0.175, 0.025, 0.025]\nrpy_deg = [0, 0, 0]",
            "position = [0.16, -0.05, 0.025]\nrpy_deg = [0, 0, 25]",
        ),
        ("rpy_deg = [0, 45, 0]", "rpy_deg = [0, 20, 0]"),
    ],
    ids=["cube-moved-and-turned", "hole-tilted-20deg"],
)
def test_other_scenes_work_by_editing_only_the_scene_file(tmp_path: Path, old: str, new: str) -> None:
    scene = load_scene(scene_file(tmp_path, old, new))
    plan = make_plan(MODEL, scene, CFG)
    res = run(plan, scene=scene)
    assert res.result == "done", res.fault
    assert res.peak_position_error <= 1e-3 and res.peak_rotation_error <= 1e-2
    ep, er = pose_error(plan.poses.T_s_cube_goal, res.T_s_cube_final)
    assert ep <= 1e-4 and er <= 1e-3
    assert res.min_joint_margin > 0


def test_unreachable_cube_is_refused(tmp_path: Path) -> None:
    scene = load_scene(
        scene_file(tmp_path, "position = [0.175, 0.025, 0.025]", "position = [0.32, 0.0, 0.025]")
    )
    with pytest.raises(UnreachableError) as exc:
        make_plan(MODEL, scene, CFG)
    assert exc.value.where == "hover"
    assert "from the shoulder" in exc.value.reason


def test_durations_are_stretched_to_the_velocity_share(tmp_path: Path) -> None:
    fast = load_scene(scene_file(tmp_path, "hover = 4.0", "hover = 0.5"))
    plan = make_plan(MODEL, fast, CFG)
    seg = next(s for s in plan.phases[State.APPROACH].segments if s.name == "hover")
    dq = np.abs(seg.q_path[-1] - seg.q_path[0])
    need = peak_rate(CFG.time_scaling) * float(np.max(dq / (CFG.velocity_share * MODEL.dq_max)))
    assert seg.duration >= need - 1e-9 > 0.5
    assert any(n.startswith("hover: stretched") for n in plan.notes)
    res = run(plan, scene=fast)
    assert res.result == "done"
    assert res.max_joint_speed <= CFG.velocity_share * float(np.max(MODEL.dq_max)) + 1e-6


def test_start_from_the_singular_zero_pose() -> None:
    q0 = np.zeros(MODEL.n)
    plan = make_plan(MODEL, SCENE, CFG, q0)
    first = plan.phases[State.APPROACH].segments[0]
    assert first.name == "home"
    np.testing.assert_allclose(first.end, fk(MODEL, MODEL.home_q), atol=1e-12)
    res = run(plan, q0=q0)
    assert res.result == "done"
    assert res.peak_position_error <= 1e-3 and res.peak_rotation_error <= 1e-2
    assert res.min_joint_margin > 0


def test_return_home_ends_on_the_home_configuration(plan: Plan) -> None:
    clock = SimClock()
    sim = KinematicSim(MODEL, clock=clock)
    with sim:
        res = Supervisor(sim, MODEL, SCENE, CFG, plan, clock=clock).run()
        q_end = sim.read().q
    assert res.result == "done"
    # Same configuration as home, not merely the same pose (the report ended with J3/J5 at 180°).
    assert float(np.max(np.abs(q_end - MODEL.home_q))) < math.radians(0.5)


@pytest.mark.timeout(120)
def test_a_mended_segment_in_the_hole_stays_on_its_line(monkeypatch: pytest.MonkeyPatch) -> None:
    # The retreat waypoint's IK solution on the other wrist branch (J5, J7 turned by 180°, J6
    # mirrored: the same pose; the sequential pose search gave such a one for the soak's seventh
    # cube): the straight retreat does not track, and mending it through the joint-space path
    # swung the tool into the box. Mended along its line with IK continuation, it stays in the
    # channel and the task completes.
    real = PoseSearch.resolve

    def flipped(
        self: PoseSearch, c: Candidate, rank: int
    ) -> tuple[TaskPoses, dict[str, np.ndarray], list[str]]:
        poses, qs, notes = real(self, c, rank)
        q = qs["retreat"]
        seed = (q + np.array([0.0, 0.0, 0.0, 0.0, math.pi, -2.0 * q[5], math.pi]) + math.pi) % (2 * math.pi)
        r = ik(
            MODEL, poses.tool["retreat"], [seed - math.pi], restarts=0, min_margin=CFG.plan_min_joint_margin
        )
        assert r.ok and abs(r.q[4] - q[4]) > math.radians(150)  # the other branch
        return poses, {**qs, "retreat": r.q}, notes

    monkeypatch.setattr(PoseSearch, "resolve", flipped)
    p = make_plan(MODEL, SCENE, CFG)
    retreat = p.phases[State.RETREAT].segments[0]
    assert retreat.pieces > 1  # it was mended
    a, b = retreat.poses[0][:3, 3], retreat.poses[-1][:3, 3]
    axis = (b - a) / np.linalg.norm(b - a)
    for pose in retreat.poses:
        off = pose[:3, 3] - a
        assert np.linalg.norm(off - axis * float(off @ axis)) < 1e-9  # on the line
    # The next segment starts where the mended one ends.
    ret = p.phases[State.RETURN].segments[0]
    np.testing.assert_allclose(ret.q_path[0], retreat.q_path[-1])
    result = run(p)
    assert result.result == "done", result.fault
    assert result.peak_position_error < 1e-3


def test_waypoints_are_solved_out_from_home_then_out_from_the_place() -> None:
    # The task table's seeds: by the cube in task order, then the place first, its ends from it.
    assert GRASP_SIDE == ("hover", "pregrasp", "grasp", "lift")
    assert PLACE_SIDE == ("place", "semi_final", "depart", "retreat")


def test_the_dry_run_plays_on_the_backend_the_factory_builds() -> None:
    starts: list[np.ndarray] = []

    def factory(model: ArmModel, clock: Clock, q0: np.ndarray) -> Backend:
        starts.append(q0.copy())
        return sim_backend(model, clock, q0)

    q0 = MODEL.home_q + np.radians([5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    plan = make_plan(MODEL, SCENE, CFG, q0, backend_factory=factory)
    assert starts and all(np.array_equal(q, q0) for q in starts)
    np.testing.assert_array_equal(plan.q_start, q0)


@pytest.mark.timeout(180)
def test_a_smooth_plan_at_a_high_rate_is_taken_from_its_20_hz_dry_run_and_holds_there() -> None:
    # Every reference of the default plan is continuous in velocity (screw segments, joint-space
    # paths): the 20 Hz dry run's verdict carries to 500 Hz, and the run there bears it out.
    fast = dataclasses.replace(CFG, rate_hz=500.0)
    said: list[str] = []
    plan = make_plan(MODEL, SCENE, fast, progress=said.append)
    passed = [m for m in said if m.startswith("dry run passed")]
    assert len(passed) == 1 and passed[0].startswith("dry run passed at 20 Hz (round 1)")
    assert not any("confirming" in m for m in said)
    assert any("its verdict holds at 500 Hz" in n for n in plan.notes)
    assert plan.rate_hz == 500.0
    res = run(plan, cfg=fast)
    assert res.result == "done", res.fault
    assert res.safety_interventions == {}
    assert res.peak_position_error <= CFG.plan_max_position_error
    assert res.min_joint_margin >= CFG.plan_min_joint_margin - 1e-6


@pytest.mark.parametrize("spline", [True, False])
def test_a_plan_with_a_step_in_its_reference_velocity_is_confirmed_at_its_own_rate(spline: bool) -> None:
    # A joint-space move around home with corners: as a spline its velocity is continuous and the
    # 20 Hz rounds decide; as the polyline it steps at every corner, and is dry-run at 100 Hz too.
    corners = np.radians(
        [[0, 0, 0, 0, 0, 0, 0], [10, 5, 0, 5, 0, 5, 0], [0, 10, 5, 0, 5, 0, 5], [-5, 5, 0, 5, 0, 0, 0]]
    )
    qs = tuple(MODEL.home_q + c for c in corners)
    fast = dataclasses.replace(CFG, rate_hz=100.0)
    segments: dict[str, PathSegment] = {"move": JointSegment("move", qs, 6.0, MODEL, spline=spline)}
    notes: list[str] = []

    def build(segs: dict[str, PathSegment]) -> Plan:
        return Plan({State.MOVE: Trajectory((segs["move"],))}, (), None, qs[0], fast.rate_hz, tuple(notes))

    said: list[str] = []
    plan = refine(MODEL, SCENE, fast, segments, build, notes, said.append, sim_backend)
    confirmed = any(m.endswith("confirming at 100 Hz") for m in said)
    assert confirmed is not spline
    assert said[-1].startswith("dry run passed at 20 Hz" if spline else "dry run passed (round")
    assert any("its verdict holds at 100 Hz" in n for n in plan.notes) is spline
