"""The batched kinematics and pose search: each batched function against its single-row
counterpart (log6, partial products, space Jacobian, the IK's Newton run, the self-motion
widening, the body clearance), and the pose search's outcome on varied scenes against the
sequential search it replaced."""

from __future__ import annotations

import importlib
import math
from pathlib import Path

import numpy as np
import pytest

from myarm_hil.config import DATA_DIR, load_robot, load_scene, load_supervisor
from myarm_hil.config.scene import SceneConfig
from myarm_hil.errors import KinematicsError
from myarm_hil.kinematics import ArmModel, fk, ik, joint_margin, space_jacobian
from myarm_hil.kinematics.arm import chains, jacobian_from_chains, joint_transforms
from myarm_hil.kinematics.ik import IKBatch, IKResult, ik_batch, widen_margin_batch
from myarm_hil.kinematics.lie import cross_rows, exp6, log6, log6_batch, pose_error
from myarm_hil.supervisor.poses import PoseSearch, _tenths, _Widened
from myarm_hil.supervisor.safety import SafetyContext, body_clearance, body_clearance_batch
from myarm_hil.supervisor.scene import insertion_axis, task_poses

ik_module = importlib.import_module("myarm_hil.kinematics.ik")
poses_module = importlib.import_module("myarm_hil.supervisor.poses")

REPORT = load_robot()
VENDOR = load_robot(DATA_DIR / "robot-vendor-urdf.toml")
SCENE = load_scene()
CFG = load_supervisor()


@pytest.fixture(params=["report", "vendor"])
def model(request: pytest.FixtureRequest) -> ArmModel:
    return REPORT if request.param == "report" else VENDOR


def random_q(model: ArmModel, m: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(model.q_min, model.q_max, size=(m, model.n))


# ------------------------------------------------------------------------------------ lie


def test_log6_batch_equals_log6_near_zero_generic_and_near_pi() -> None:
    rng = np.random.default_rng(1)
    Ts = [np.eye(4)]
    for scale in (1e-12, 1e-7, 5e-5, 2e-4, 0.3, 1.0, 2.5):
        Ts += [exp6(rng.normal(size=6) * scale) for _ in range(3)]
    for theta in (math.pi - 2e-3, math.pi - 1e-4, math.pi):  # the near-π branch of log3
        axis = rng.normal(size=3)
        Ts.append(exp6(np.concatenate((axis / np.linalg.norm(axis) * theta, rng.normal(size=3)))))
    V = log6_batch(np.array(Ts))
    for T, v in zip(Ts, V, strict=True):
        np.testing.assert_allclose(v, log6(T), atol=1e-12)


def test_cross_rows_is_the_cross_product() -> None:
    a, b = np.random.default_rng(2).normal(size=(2, 5, 4, 3))
    np.testing.assert_allclose(cross_rows(a, b), np.cross(a, b), atol=1e-15)


# ------------------------------------------------------------------------------------ arm


@pytest.mark.parametrize("m", [1, 2, 3, 17])
def test_chains_and_their_jacobians_equal_the_single_configuration_ones(model: ArmModel, m: int) -> None:
    Q = random_q(model, m)
    C = chains(model, Q)
    J = jacobian_from_chains(model, C)
    assert C.shape == (model.n + 2, m, 4, 4) and J.shape == (m, 6, model.n)
    for i, q in enumerate(Q):
        np.testing.assert_allclose(C[:-1, i], joint_transforms(model, q), atol=1e-14)
        np.testing.assert_allclose(C[-1, i], fk(model, q), atol=1e-14)
        np.testing.assert_allclose(J[i], space_jacobian(model, q), atol=1e-14)


def test_chains_rejects_bad_input() -> None:
    with pytest.raises(KinematicsError):
        chains(REPORT, np.zeros((3, REPORT.n + 1)))
    with pytest.raises(KinematicsError):
        chains(REPORT, np.full((2, REPORT.n), np.nan))


# ------------------------------------------------------------------------------------- ik


def targets_and_seeds(model: ArmModel, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Reachable targets (FK of random q) and seeds near them, far from them and at home."""
    Q = random_q(model, m, seed=3)
    T = np.array([fk(model, q) for q in Q])
    noise = np.random.default_rng(4).normal(scale=0.6, size=Q.shape)
    seeds = np.clip(Q + noise, model.q_min, model.q_max)
    seeds[::5] = model.home_q
    return T, seeds


def test_ik_batch_is_the_single_row_newton_run_row_by_row(model: ArmModel) -> None:
    T, seeds = targets_and_seeds(model, 30)
    res = ik_batch(model, T, seeds, max_iterations=50)
    assert 0 < res.converged.sum() < len(T)  # some rows stall or run out: compacted away
    for i in range(len(T)):
        q, it, ok = ik_module._newton(model, T[i], seeds[i], 1e-7, 1e-7, 50)
        assert ok == res.converged[i] and it == res.iterations[i], i
        np.testing.assert_allclose(res.q[i], q, atol=1e-8)
        ep, er = pose_error(T[i], fk(model, res.q[i]))
        assert res.position_error[i] == pytest.approx(ep, abs=1e-12)
        assert res.rotation_error[i] == pytest.approx(er, abs=1e-7)
        np.testing.assert_allclose(res.chains[-1, i], fk(model, res.q[i]), atol=1e-14)


def test_ik_batch_agrees_with_ik_without_restarts(model: ArmModel) -> None:
    T, seeds = targets_and_seeds(model, 10)
    res = ik_batch(model, T, seeds)
    for i in range(len(T)):
        r = ik(model, T[i], [seeds[i]], restarts=0, optimize_margin=False)
        if r.attempts == 1:  # converged from the seed (else ik went on to FIRST_GUESS)
            assert res.converged[i]
            np.testing.assert_allclose(res.q[i], r.q, atol=1e-8)
        else:
            assert not res.converged[i]


@pytest.mark.parametrize(
    ("T", "seeds"),
    [
        (np.zeros((2, 4, 4)), np.zeros((2, 7))),  # not rigid
        (np.array([np.eye(4)] * 2), np.zeros((3, 7))),  # one seed per target
        (np.array([np.eye(4)] * 2), np.full((2, 7), np.nan)),
        (np.eye(4), np.zeros((1, 7))),  # not a stack
    ],
)
def test_ik_batch_rejects_bad_input(T: np.ndarray, seeds: np.ndarray) -> None:
    with pytest.raises(KinematicsError):
        ik_batch(REPORT, T, seeds)


def test_widening_in_batch_keeps_the_pose_and_does_at_least_as_well_as_one_at_a_time() -> None:
    model = REPORT
    T, seeds = targets_and_seeds(model, 24)
    res = ik_batch(model, T, seeds)
    ok = np.flatnonzero(res.converged)

    def margin(q: np.ndarray) -> float:
        return float(np.min(joint_margin(model, q)))

    def margins(Q: np.ndarray, C: np.ndarray) -> np.ndarray:
        return np.minimum(Q - model.q_min, model.q_max - Q).min(axis=1)

    w = widen_margin_batch(model, T[ok], res.q[ok], margins)
    moved = 0
    for j, i in enumerate(ok):
        single = ik_module._widen_margin(model, T[i], res.q[i], 1e-7, 1e-7, margin)

        def value(q: np.ndarray, i: int = i) -> float:
            return margin(q) - ik_module._SELF_MOTION_COST * float(np.linalg.norm(q - res.q[i]))

        assert value(w.q[j]) >= value(single) - 1e-9, i
        assert max(pose_error(T[i], fk(model, w.q[j]))) < 1e-6
        np.testing.assert_allclose(w.chains[-1, j], fk(model, w.q[j]), atol=1e-14)
        moved += value(w.q[j]) > value(res.q[i]) + 1e-6
    assert moved > len(ok) // 3  # most walks find a wider margin


# --------------------------------------------------------------------------------- safety


def test_body_clearance_batch_equals_body_clearance() -> None:
    ctx = SafetyContext.build(REPORT, SCENE, CFG)
    Q = random_q(REPORT, 40, seed=5)
    P = chains(REPORT, Q)[:-1].transpose(1, 0, 2, 3)
    got = body_clearance_batch(ctx, P)
    want = [body_clearance(ctx, joint_transforms(REPORT, q)) for q in Q]
    np.testing.assert_allclose(got, want, atol=1e-14)
    assert (got < 0).any() and (got > 0).any()  # both sides of the clearance were sampled


# ----------------------------------------------------------------------------- pose search


def edited(tmp_path: Path, old: str, new: str) -> SceneConfig:
    text = (DATA_DIR / "scene.toml").read_text()
    assert text.count(old) == 1
    p = tmp_path / "scene.toml"
    p.write_text(text.replace(old, new))
    return load_scene(p)


HOLE = "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 45, 0]"

# The candidates (grasp yaw, place yaw [deg], worst-waypoint margin [deg]) and automatic depth
# [mm] that the sequential search (one seed of one target at a time) found for these scenes.
SEQUENTIAL = {
    "default": (
        [(0, 180, 4.948), (90, 90, 4.948), (270, 270, 4.948), (180, 0, 4.948)],
        23.1,
    ),
    "hole-tilted-0deg": (
        [
            *[(0, 180, 4.299), (90, 90, 4.299), (270, 270, 4.299), (180, 0, 4.299)],
            *[(90, 180, 3.296), (0, 270, 3.296), (180, 90, 3.296), (270, 0, 3.296)],
        ],
        19.9,
    ),
}


@pytest.mark.parametrize("name", list(SEQUENTIAL))
def test_the_batched_search_finds_what_the_sequential_one_found(tmp_path: Path, name: str) -> None:
    scene = SCENE if name == "default" else edited(tmp_path, HOLE, HOLE.replace("45", "0"))
    search = PoseSearch(REPORT, scene, CFG)
    found = search.candidates()
    want, depth = SEQUENTIAL[name]
    got = [(round(math.degrees(c.grasp_yaw)), round(math.degrees(c.place_yaw))) for c in found]
    # The same candidates with the same margins, best first. Pairs a whole turn apart reach the
    # same place pose and tie: among equal margins the order is the scan's (the sequential
    # search broke those ties on its last digits).
    margins = [math.degrees(c.margin) for c in found]
    assert margins == sorted(margins, reverse=True)
    by_pair = dict(zip(got, margins, strict=True))
    assert sorted(by_pair) == sorted((g, p) for g, p, _ in want)
    for g, p, m in want:
        assert by_pair[g, p] == pytest.approx(m, abs=2e-3), (g, p)
    poses, qs, notes = search.resolve(found[0], 0)
    assert poses.depth * 1000 == pytest.approx(depth, abs=1e-9)
    for w, q in qs.items():
        ep, er = pose_error(poses.tool[w], fk(REPORT, q))
        assert ep < 1e-6 and er < 1e-6, w
        need = scene.insertion_margin if w == "place" else CFG.plan_min_joint_margin
        assert float(np.min(joint_margin(REPORT, q))) >= need - 1e-9, w
    # The place keeps the insertion margin at the depth chosen and not 0.1 mm deeper.
    assert float(np.min(joint_margin(REPORT, qs["place"]))) < scene.insertion_margin + math.radians(0.1)
    assert "deeper leaves less than" in " ".join(notes)


def test_the_depth_grid_lies_on_whole_tenths_of_a_millimetre() -> None:
    assert _tenths(0.0200, 0.0250, 8) == [0.0205, 0.0211, 0.0216, 0.0222, 0.0227, 0.0233, 0.0238, 0.0244]
    assert _tenths(0.0227, 0.0233, 8) == [0.0228, 0.0229, 0.023, 0.0231, 0.0232]
    assert _tenths(0.0231, 0.0232, 8) == []


def test_place_poses_shifted_along_the_axis_are_the_task_poses() -> None:
    T0 = task_poses(SCENE, 0.0, math.pi, 0.01).tool["place"]
    for d in (0.0123, 0.0231, 0.05):
        T = T0.copy()
        T[:3, 3] += insertion_axis(SCENE) * (d - 0.01)
        np.testing.assert_allclose(T, task_poses(SCENE, 0.0, math.pi, d).tool["place"], atol=1e-15)


def test_rows_already_at_the_scores_ceiling_are_not_walked() -> None:
    T, seeds = targets_and_seeds(REPORT, 6)
    res = ik_batch(REPORT, T, seeds)
    ok = np.flatnonzero(res.converged)

    def flat(Q: np.ndarray, C: np.ndarray) -> np.ndarray:
        return np.full(len(Q), 0.2)  # every configuration scores the ceiling: moving only costs

    w = widen_margin_batch(REPORT, T[ok], res.q[ok], flat, ceiling=0.2)
    np.testing.assert_array_equal(w.q, res.q[ok])
    assert (w.iterations == 0).all()


@pytest.mark.parametrize("hole_rpy", ["[0, 45, 0]", "[-15, 45, 0]", "[30, 45, 0]"])
def test_widening_the_fallbacks_only_when_needed_chooses_what_widening_every_row_does(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, hole_rpy: str
) -> None:
    # The pose search widens the retry and fallback rows only for the targets whose choice looks
    # at them; every choice must be the one made with every row widened.
    scene = edited(tmp_path, HOLE, HOLE.replace("[0, 45, 0]", hole_rpy))
    walks: list[tuple[SafetyContext, np.ndarray, IKBatch]] = []
    widen, choose = poses_module._widen, poses_module._choose
    checked = 0

    def recording_widen(
        ctx: SafetyContext, T_rows: np.ndarray, start: IKBatch, rows: list[int], out: dict[int, _Widened]
    ) -> None:
        walks.append((ctx, T_rows, start))
        widen(ctx, T_rows, start, rows, out)

    def checking_choose(
        model: ArmModel,
        res: IKBatch,
        widened: dict[int, _Widened],
        top: list[int],
        retry: int | None,
        fallback: list[int],
        *rest: float,
    ) -> IKResult:
        nonlocal checked
        got = choose(model, res, widened, top, retry, fallback, *rest)
        ctx, T_rows, start = walks[-1]
        every = dict(widened)
        widen(ctx, T_rows, start, [r for r in (*top, retry, *fallback) if r is not None], every)
        want = choose(model, res, every, top, retry, fallback, *rest)
        assert (got.status, got.reason) == (want.status, want.reason)
        np.testing.assert_allclose(got.q, want.q, atol=1e-12)
        checked += 1
        return got

    monkeypatch.setattr(poses_module, "_widen", recording_widen)
    monkeypatch.setattr(poses_module, "_choose", checking_choose)
    search = PoseSearch(REPORT, scene, CFG)
    search.resolve(search.candidates()[0], 0)
    assert checked > 20


def step_by_step_walk(
    model: ArmModel, T: np.ndarray, Q: np.ndarray, score: ik_module.BatchScore
) -> tuple[np.ndarray, np.ndarray]:
    """widen_margin_batch's walk one step per Newton batch, as it was before it tried each
    row's halving ladder at once: the reference for the ladder."""
    m = len(Q)
    C0 = chains(model, Q)
    d0 = ik_module._null_directions(jacobian_from_chains(model, C0))
    origin = np.concatenate((np.arange(m), np.arange(m)))
    q0, T_w, direction = Q[origin], T[origin], np.concatenate((d0, -d0))
    best, best_q, qc = score(Q, C0)[origin], q0.copy(), q0.copy()
    h, steps = np.full(2 * m, 0.1), np.zeros(2 * m, dtype=int)
    restarted, moved = np.zeros(2 * m, dtype=bool), np.zeros(2 * m, dtype=bool)
    alive = np.isfinite(direction).all(axis=1)
    while alive.any():
        a = np.flatnonzero(alive)
        steps[a] += 1
        ha = h[a]
        q_try = np.clip(qc[a] + direction[a] * ha[:, None], model.q_min, model.q_max)
        res = ik_module._newton_batch(model, T_w[a], q_try, 1e-7, 1e-7, ik_module._WALK_STEPS)
        v = np.full(a.size, -math.inf)
        ok = res.converged
        dist = np.sqrt(((res.q[ok] - q0[a[ok]]) ** 2).sum(axis=1))
        v[ok] = score(res.q[ok], res.chains[:, ok]) - ik_module._SELF_MOTION_COST * dist
        better = v > best[a] + 1e-9
        b = a[better]
        qc[b] = best_q[b] = res.q[better]
        best[b], moved[b] = v[better], True
        J = jacobian_from_chains(model, res.chains[:, better])
        direction[b] = ik_module._project_null(J, direction[b])
        ha = np.where(better, np.minimum(2.0 * ha, 0.2), 0.5 * ha)
        h[a] = ha
        ended = a[ha <= 0.01]
        again = ended[moved[ended] & ~restarted[ended]]
        h[again], restarted[again] = 0.1, True
        alive[ended] = False
        alive[again] = True
    pick = np.where(best[m:] > best[:m], np.arange(m, 2 * m), np.arange(m))
    return best_q[pick], steps[:m] + steps[m:]


def test_the_walk_trying_each_halving_ladder_at_once_is_the_step_by_step_walk(model: ArmModel) -> None:
    T, seeds = targets_and_seeds(model, 24)
    res = ik_batch(model, T, seeds)
    ok = np.flatnonzero(res.converged)

    def margins(Q: np.ndarray, C: np.ndarray) -> np.ndarray:
        return np.minimum(Q - model.q_min, model.q_max - Q).min(axis=1)

    w = widen_margin_batch(model, T[ok], res.q[ok], margins)
    q, steps = step_by_step_walk(model, T[ok], res.q[ok], margins)
    np.testing.assert_allclose(w.q, q, atol=1e-12)
    np.testing.assert_array_equal(w.iterations, steps)
    # Given the Newton run's chains and errors, the same walk.
    start = IKBatch(
        *(getattr(res, f)[ok] for f in ("q", "converged", "iterations")),
        res.position_error[ok],
        res.rotation_error[ok],
        res.chains[:, ok],
    )
    again = widen_margin_batch(model, T[ok], res.q[ok], margins, start=start)
    np.testing.assert_allclose(again.q, w.q, atol=1e-12)
    np.testing.assert_array_equal(again.iterations, w.iterations)
    assert (steps > 8).sum() > len(ok) // 3  # most walks moved, some more than once


def test_the_next_depths_are_the_tenths_around_where_the_margin_reaches_the_rule() -> None:
    two = math.radians(2.0)
    # The default scene's first grid: 2.01° kept at 23.1 mm, 1.17° at 27.5 mm: 2° is reached at
    # 23.15 mm, the first tenths after 23.1 mm.
    got = poses_module._next_depths(0.0231, 0.0275, math.radians(2.01), math.radians(1.17), two)
    assert got == [0.0232, 0.0233, 0.0234, 0.0235, 0.0236, 0.0237, 0.0238, 0.0239]
    mid = poses_module._next_depths(0.02, 0.03, math.radians(3.0), math.radians(1.0), two)
    assert mid == [0.0247, 0.0248, 0.0249, 0.025, 0.0251, 0.0252, 0.0253, 0.0254]  # 2° at 25 mm
    # No margin known at the failing end (not converged there): the even spread.
    assert poses_module._next_depths(0.02, 0.025, two, math.nan, two) == _tenths(0.02, 0.025, 8)


@pytest.mark.parametrize("hole_rpy", ["[0, 45, 0]", "[0, 0, 0]", "[-5, 40, 0]", "[30, 45, 0]"])
def test_the_depth_search_finds_the_depth_the_even_spread_found(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, hole_rpy: str
) -> None:
    scene = edited(tmp_path, HOLE, HOLE.replace("[0, 45, 0]", hole_rpy))

    def depth_and_notes() -> tuple[float, list[str]]:
        search = PoseSearch(REPORT, scene, CFG)
        poses, _, notes = search.resolve(search.candidates()[0], 0)
        return poses.depth, notes

    got = depth_and_notes()
    monkeypatch.setattr(poses_module, "_next_depths", lambda lo, hi, *_: _tenths(lo, hi, 8))
    assert got == depth_and_notes()


def test_surely_in_reach_only_where_reach_check_finds_the_pose_in_reach(model: ArmModel) -> None:
    T, _ = targets_and_seeds(model, 40)
    rng = np.random.default_rng(6)
    T[::2, :3, 3] *= rng.uniform(1.0, 3.0, size=(20, 1))  # half of them pushed outwards
    got = ik_module.surely_in_reach(model, T)
    want = np.array([ik_module.reach_check(model, t) == "" for t in T])
    assert not (got & ~want).any()
    assert got.any() and (~want).any() and (got == want).mean() > 0.9


def test_the_default_depth_search_and_the_rest_of_the_place_side_take_two_batches(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The second grid brackets 23.1 mm to a tenth, and its batch also solved the waypoints seeded
    # from the place at 23.1 mm: the rest of the place side finds them in the cache.
    search = PoseSearch(REPORT, SCENE, CFG)
    best = search.candidates()[0]
    solve_new, batches = poses_module._solve_new, []

    def counting(*args: object) -> list[IKResult]:
        batches.append(len(args[1]))  # type: ignore[arg-type]
        return solve_new(*args)  # type: ignore[no-any-return]

    monkeypatch.setattr(poses_module, "_solve_new", counting)
    poses, qs, _ = search.resolve(best, 0)
    assert poses.depth == pytest.approx(0.0231, abs=1e-9)
    assert len(batches) == 2, batches
    for w in ("place", "retreat"):
        ep, er = pose_error(poses.tool[w], fk(REPORT, qs[w]))
        assert ep < 1e-6 and er < 1e-6, w


def test_the_ik_cache_takes_a_pose_with_negative_zeros_for_the_same_pose() -> None:
    """Yaw pairs a whole turn apart reach the same place pose with −0.0 where the other has 0.0:
    it is solved once, not once per pair."""
    T = fk(REPORT, REPORT.home_q)
    T[0, 1] = 0.0
    T_neg = T.copy()
    T_neg[0, 1] = -0.0
    assert T.tobytes() != T_neg.tobytes()
    assert poses_module._pose_key(T) == poses_module._pose_key(T_neg)
    assert poses_module._pose_key(T) != poses_module._pose_key(T + 1e-6)
