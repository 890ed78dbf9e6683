"""The simulated person's hand (myarm_hil.sim_backend.hand) and the hand=FILE option of the
simulated backends; the backends' teach mode itself is in tests/test_contract.py."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from myarm_hil.backend import JointCommand, SimClock, open_backend
from myarm_hil.config import load_robot
from myarm_hil.errors import ConfigError
from myarm_hil.sim_backend.hand import Hand, load_hand
from myarm_hil.sim_backend.kinematic import KinematicSim

MODEL = load_robot()
HOME = MODEL.home_q


def test_the_hand_moves_smoothly_to_each_pose_in_turn_then_holds() -> None:
    a, b = HOME + 0.3, HOME - 0.2
    hand = Hand([a, b], move_time=2.0)
    assert not hand.holding
    hand.grab(HOME)
    np.testing.assert_allclose(hand.q, HOME)
    np.testing.assert_allclose(hand.dq, 0.0)
    hand.advance(1.0)  # half way in time is half way on a symmetric profile
    np.testing.assert_allclose(hand.q, HOME + 0.15)
    assert np.all(hand.dq > 0.0)
    hand.advance(1.5)
    np.testing.assert_allclose(hand.q, a)
    np.testing.assert_allclose(hand.dq, 0.0)
    hand.let_go()
    hand.grab(a)  # the next release: the next pose
    hand.advance(5.0)
    np.testing.assert_allclose(hand.q, b)
    hand.grab(b + 0.01)  # the script used up: it holds the arm where it is
    hand.advance(5.0)
    np.testing.assert_allclose(hand.q, b + 0.01)


def test_a_hand_file_is_read_and_its_mistakes_named(tmp_path: Path) -> None:
    path = tmp_path / "hand.toml"
    path.write_text('move_s = 0.5\n[[pose]]\nname = "grasp"\nq_deg = [0, 10, 0, -90, 0, -90, 0]\n')
    hand = load_hand(path, 7)
    assert hand.move_time == 0.5
    np.testing.assert_allclose(hand.poses[0], np.radians([0, 10, 0, -90, 0, -90, 0]))
    for text, key in [
        ("[[pose]]\nq_deg = [0, 1]\n", "pose[0].q_deg"),
        ("move_s = -1\n[[pose]]\nq_deg = [0, 0, 0, 0, 0, 0, 0]\n", "move_s"),
        ("[[pose]]\nq = [0, 0, 0, 0, 0, 0, 0]\n", "pose[0].q_deg"),
        ("moves = 1\n", "pose"),
    ]:
        path.write_text(text)
        with pytest.raises(ConfigError, match=re.escape(f"{path}: {key}")):
            load_hand(path, 7)


def test_hand_on_a_url_that_has_no_simulated_arm_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such hand file"):
        open_backend(f"sim://?hand={tmp_path / 'missing.toml'}", model=MODEL)
    path = tmp_path / "hand.toml"
    path.write_text("[[pose]]\nq_deg = [0, 0, 0, 0, 0, 0, 0]\n")
    with pytest.raises(ConfigError, match=r"hand = .*unknown can:// option"):
        open_backend(f"can://virtual/x?emulator=0&hand={path}", model=load_robot(_can_robot()))


def _can_robot() -> Path:
    from myarm_hil.config import DATA_DIR

    return DATA_DIR / "robot-can-arm.toml"


def test_limp_joints_follow_the_hand_and_the_others_their_commands() -> None:
    clock = SimClock()
    target = HOME + np.radians([20, -10, 5, 10, -5, 15, 30])
    sim = KinematicSim(MODEL, clock=clock, hand=Hand([target], move_time=1.0))
    mask = np.array([True, True, False, False, False, False, False])
    with sim:
        sim.limp(mask)
        dq = np.full(7, 0.1)
        sim.write(JointCommand(HOME + dq, dq, 2.0, 0.0, period=1.0))
        clock.sleep_until(1.5)
        q = sim.read().q
        np.testing.assert_allclose(q[:2], target[:2])  # the hand's
        np.testing.assert_allclose(q[2:], HOME[2:] + 0.15)  # the command's
        sim.limp(np.zeros(7, dtype=bool))
        assert sim.hand is not None and not sim.hand.holding
        clock.sleep_until(3.0)
        np.testing.assert_allclose(sim.read().q[:2], target[:2])  # held where the hand left them
    assert math.isfinite(float(q[0]))
