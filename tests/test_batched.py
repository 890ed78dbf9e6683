"""The batched kinematics and pose search: each batched function against its single-row
counterpart (log6, partial products, space Jacobian, the IK's Newton run, the self-motion
widening, the body clearance), and the pose search's outcome on varied scenes against the
sequential search it replaced."""

from __future__ import annotations

import importlib
import math

import numpy as np
import pytest

from myarm_hil.config import DATA_DIR, load_robot, load_scene, load_supervisor
from myarm_hil.errors import KinematicsError
from myarm_hil.kinematics import ArmModel, fk, space_jacobian
from myarm_hil.kinematics.arm import chains, jacobian_from_chains, joint_transforms
from myarm_hil.kinematics.lie import cross_rows, exp6, log6, log6_batch

ik_module = importlib.import_module("myarm_hil.kinematics.ik")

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
