"""Joint paths around the table and the box (supervisor/joint_paths.py): the rules on hand-made
configurations, the lever-arm bound, starts whose straight path home crosses the box (planned
and run on sim://), starts that are refused, determinism, and the fallback without OMPL."""

from __future__ import annotations

import math

import numpy as np
import pytest

from myarm_hil.backend import SimClock
from myarm_hil.config import SceneConfig, SupervisorConfig, load_robot, load_scene, load_supervisor
from myarm_hil.errors import PlanError
from myarm_hil.kinematics.arm import ArmModel, joint_margin, joint_transforms, lever_arms
from myarm_hil.kinematics.ik import ik
from myarm_hil.kinematics.lie import make_T
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor import joint_paths
from myarm_hil.supervisor.joint_paths import PathRules, joint_path, path_problem
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.planner import make_move_plan, make_plan
from myarm_hil.supervisor.safety import SafetyContext, body_points, check_geometry

pytestmark = pytest.mark.timeout(600)
needs_ompl = pytest.mark.skipif(not joint_paths.have_ompl(), reason="OMPL is not installed (the plan extra)")


@pytest.fixture(scope="module")
def model() -> ArmModel:
    return load_robot()


@pytest.fixture(scope="module")
def scene() -> SceneConfig:
    return load_scene()


@pytest.fixture(scope="module")
def cfg() -> SupervisorConfig:
    return load_supervisor()


@pytest.fixture(scope="module")
def rules(model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> PathRules:
    return PathRules.build(model, scene, cfg)


def _turned(model: ArmModel, deg: float) -> np.ndarray:
    """Home turned about the base by ``deg``: the arm on the far side of the box (the box spans
    y 0.10…0.15 in front of home's tool)."""
    q = model.home_q.copy()
    q[0] = math.radians(deg)
    return q


def _far_side(model: ArmModel) -> np.ndarray:
    """The tool low behind the box's back face (y > 0.15), pointing down."""
    T = make_T(np.diag([1.0, -1.0, -1.0]), np.array([0.06, 0.21, 0.12]))
    r = ik(model, T, [_turned(model, 100.0)])
    assert r.ok
    return r.q


def _starts(model: ArmModel) -> list[np.ndarray]:
    return [_turned(model, 150.0), _far_side(model)]


def test_the_starts_are_free_and_their_straight_way_home_crosses_the_box(
    model: ArmModel, cfg: SupervisorConfig, rules: PathRules
) -> None:
    for q in _starts(model):
        assert float(np.min(joint_margin(model, q))) >= cfg.plan_min_joint_margin
        assert path_problem(rules, (q, q)) is None  # the start itself keeps every rule
        problem = path_problem(rules, (q, model.home_q))
        assert problem is not None and "inside the box" in problem[2], problem


def test_the_rules_on_hand_made_configurations(
    model: ArmModel, cfg: SupervisorConfig, rules: PathRules
) -> None:
    home = model.home_q
    assert rules.clear(home) and path_problem(rules, (home, home)) is None
    # inside the joint margin: the joint and how far, as the only problem
    q = home.copy()
    q[3] = model.q_min[3] + math.radians(1.0)
    why = rules.margin_problem(q)
    assert why is not None and why.startswith("J4 = ") and "1.00° from its limit" in why
    assert not rules.clear(q)
    # straight up (q = 0): singular
    problem = path_problem(rules, (home, np.zeros(model.n)))
    assert problem is not None and "cond(J)" in problem[2]
    # J2 forward: the wrist goes through the table; J1 round: the tool through the box
    down = home.copy()
    down[1] = model.q_max[1] - 0.05
    problem = path_problem(rules, (home, down))
    assert problem is not None and "above the table" in problem[2]
    assert path_problem(rules, (home, _turned(model, 150.0))) is not None
    # the second clearance of a searched path: in it the quick check passes, the wide one not
    ctx = rules.ctx
    P = joint_transforms(model, home)
    assert check_geometry(ctx, P, None, False) is None
    assert rules.wide.cfg.clearance == pytest.approx(2 * cfg.clearance)


def test_the_lever_arms_bound_how_far_a_body_point_travels(model: ArmModel, rules: PathRules) -> None:
    rng = np.random.default_rng(3)
    lever = lever_arms(model)
    ctx: SafetyContext = rules.ctx
    for _ in range(200):
        q = rng.uniform(model.q_min, model.q_max)
        dq = rng.normal(size=model.n) * 1e-3
        a = body_points(ctx, joint_transforms(model, q))[0]
        b = body_points(ctx, joint_transforms(model, q + dq))[0]
        assert float(np.max(np.linalg.norm(b - a, axis=1))) <= float(lever @ np.abs(dq)) * (1 + 1e-6) + 1e-12


def test_the_straight_path_is_kept_when_it_is_valid(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> None:
    q = model.home_q.copy()
    q[0] = math.radians(-30.0)  # away from the box
    path = joint_path(model, scene, cfg, q, model.home_q, "home")
    assert not path.searched and len(path.waypoints) == 2


@needs_ompl
def test_a_start_past_the_box_plans_and_runs_home_around_it(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, rules: PathRules
) -> None:
    for q in _starts(model):
        path = joint_path(model, scene, cfg, q, model.home_q, "home", rules=rules, time_cap=math.inf)
        assert path.searched
        np.testing.assert_array_equal(path.waypoints[0], q)
        np.testing.assert_array_equal(path.waypoints[-1], model.home_q)
        assert path_problem(rules, path.waypoints) is None
        plan = make_plan(model, scene, cfg, q)
        clock = SimClock()
        with KinematicSim(model, clock=clock, q0=plan.q_start) as sim:
            result = Supervisor(sim, model, scene, cfg, plan, clock=clock).run()
        assert result.result == "done", result.fault
        assert result.peak_position_error <= 1e-3
        assert result.min_joint_margin >= cfg.plan_min_joint_margin - 1e-9


@needs_ompl
def test_the_same_start_gives_the_same_path(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, rules: PathRules
) -> None:
    q = _turned(model, 150.0)
    a = joint_path(model, scene, cfg, q, model.home_q, "home", rules=rules, time_cap=math.inf)
    b = joint_path(model, scene, cfg, q, model.home_q, "home", rules=rules, time_cap=math.inf)
    assert len(a.waypoints) == len(b.waypoints)
    for x, y in zip(a.waypoints, b.waypoints, strict=True):
        np.testing.assert_array_equal(x, y)


@needs_ompl
def test_the_way_home_of_a_move_plan_goes_around_the_box(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> None:
    q = _turned(model, 150.0)
    plan = make_move_plan(model, scene, cfg, q, model.home_q, dry_run=False)
    (seg,) = next(iter(plan.phases.values())).segments
    assert seg.pieces > 8  # not the straight path's pieces


def test_a_start_in_collision_or_inside_the_margin_is_refused_naming_it(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> None:
    r = ik(model, make_T(np.diag([1.0, -1.0, -1.0]), np.array([0.15, 0.0, 0.004])), [model.home_q])
    assert r.ok
    # The planner refuses such a start before any path (naming the start and the rule); the joint
    # path, asked on its own, refuses it too.
    in_table = r"start pose is the problem: keep-out: tool -?0.00\d m above the table"
    with pytest.raises(PlanError, match=in_table):
        make_plan(model, scene, cfg, r.q)
    touching = r"the start cannot be left: .* at 0 %: tool -?0.00\d m above the table"
    with pytest.raises(PlanError, match=touching):
        joint_path(model, scene, cfg, r.q, model.home_q, "home")
    q = model.home_q.copy()
    q[3] = model.q_min[3] + math.radians(1.5)
    with pytest.raises(PlanError) as info:
        make_plan(model, scene, cfg, q)
    assert info.value.where == "start" and "J4 = " in info.value.reason
    assert "1.50° from its limit" in str(info.value)


def test_a_start_across_the_elbow_singularity_is_refused_naming_the_joint(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, rules: PathRules
) -> None:
    """Home has the elbow (J4) at −90°; with J4 > 0 every way home straightens the elbow, where
    J is rank deficient: refused at once, naming the joint, not after a search."""
    q = model.home_q.copy()
    q[3] = math.radians(30.0)
    assert path_problem(rules, (q, q)) is None  # a valid start
    with pytest.raises(PlanError, match=r"J4 goes from 30.0° to -90.0° and at J4 = 0 the arm is singular"):
        joint_path(model, scene, cfg, q, model.home_q, "home", rules=rules)


def test_without_ompl_the_straight_path_serves_and_a_blocked_one_says_what_to_install(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(joint_paths, "have_ompl", lambda: False)
    q = model.home_q.copy()
    q[0] = math.radians(-30.0)
    assert not joint_path(model, scene, cfg, q, model.home_q, "home").searched
    hint = r"inside the box; a path around needs OMPL: pip install 'myarm-hil\[plan\]'"
    with pytest.raises(PlanError, match=hint):
        joint_path(model, scene, cfg, _turned(model, 150.0), model.home_q, "home")


def test_the_batched_check_agrees_with_the_sample_walk(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    rules: PathRules,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """path_problem's batch answers "clear" only where its own walk, sample by sample, finds
    nothing either; on paths through the box, near the limits and near the elbow singularity
    it defers to the walk, which names the problem."""
    rng = np.random.default_rng(3)
    lo, hi = model.q_min + 0.05, model.q_max - 0.05
    paths = [(model.home_q, _turned(model, 100.0)), (model.home_q, model.home_q + 0.3)]
    paths += [(rng.uniform(lo, hi), rng.uniform(lo, hi)) for _ in range(30)]
    paths += [(model.home_q, model.home_q + rng.normal(0.0, 0.3, model.n)) for _ in range(30)]
    batched = [joint_paths._clear_throughout(rules, p) for p in paths]
    with monkeypatch.context() as m:
        m.setattr(joint_paths, "_clear_throughout", lambda _rules, _waypoints: False)
        walked = [path_problem(rules, p) for p in paths]
    assert any(batched) and any(w is not None for w in walked)  # both answers occur
    for clear, walk in zip(batched, walked, strict=True):
        if clear:
            assert walk is None
    # Where the batch says clear, every sample of its grid keeps the safety layer's own check.
    ctx = SafetyContext.build(model, scene, cfg)
    for (q_a, q_b), clear in zip(paths, batched, strict=True):
        if clear:
            for u in np.linspace(0.0, 1.0, 41):
                assert (
                    check_geometry(ctx, joint_transforms(model, q_a + (q_b - q_a) * u), None, False) is None
                )
