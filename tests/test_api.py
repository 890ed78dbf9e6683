"""The Python API (``myarm_hil.Arm``): the README's example as a user runs it, moves on the three
in-process backends, the task, the gripper, and a refused target with the planner's message."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from cli_run import run_cli

import myarm_hil
from myarm_hil import Arm, MotionFailed
from myarm_hil.errors import ArmError, PlanError, TargetError, UnreachableError
from myarm_hil.kinematics.lie import pose_error
from myarm_hil.supervisor.dry_run import model_backend
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.planner import make_line_plan, make_plan
from myarm_hil.supervisor.records import TickRecord

ROOT = Path(__file__).resolve().parents[1]
CAN_ROBOT = ROOT / "config" / "robot-can-arm.toml"

pytestmark = pytest.mark.timeout(300)


def test_the_readmes_python_example_runs_as_a_script(tmp_path: Path) -> None:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "the README has a Python example"
    script = tmp_path / "example.py"
    script.write_text(blocks[0])
    assert len(blocks[0].strip().splitlines()) <= 6
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "done" in out.stdout


@pytest.mark.parametrize(
    ("url", "robot"),
    [("sim://", None), ("emulator://?pty=0", None), ("can://virtual/api", CAN_ROBOT)],
)
def test_move_j_and_home_on_the_in_process_backends(url: str, robot: Path | None) -> None:
    kwargs = {} if robot is None else {"robot": robot}
    with Arm(url, **kwargs) as arm:
        q0 = arm.q
        goal = q0.copy()
        goal[0] += math.radians(20.0)
        result = arm.move_j(goal)
        assert result.result == "done"
        assert result.peak_position_error <= 1e-3 and result.peak_rotation_error <= 10e-3
        np.testing.assert_allclose(arm.q, goal, atol=math.radians(0.1))
        # the tool pose is FK of the reading: J1 turned the tool about the base's z
        x, y = arm.tool_pose[:2, 3]
        assert math.atan2(y, x) == pytest.approx(q0[0] + math.radians(20.0), abs=math.radians(0.2))
        assert arm.home().result == "done"
        np.testing.assert_allclose(arm.q, arm.model.home_q, atol=math.radians(0.1))


@pytest.mark.parametrize(("url", "robot"), [("emulator://?pty=0", None), ("can://virtual/apit", CAN_ROBOT)])
def test_the_task_from_python_on_the_arm_like_backends(url: str, robot: Path | None) -> None:
    with Arm(url, **({} if robot is None else {"robot": robot})) as arm:
        result = arm.run_task()
        assert result.result == "done" and result.peak_position_error <= 1e-3
        assert result.insertion is not None and result.insertion.in_channel


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return run_cli(*args, timeout=120)


def test_the_clis_move_is_the_apis_move() -> None:
    out = cli("move", "--q-deg", "20,10,0,-80,0,-90,0", "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout.splitlines()[-1])
    assert summary["result"] == "done" and summary["states"] == ["idle", "move", "done"]
    np.testing.assert_allclose(summary["q_deg"], [20, 10, 0, -80, 0, -90, 0], atol=0.1)
    with Arm("sim://") as arm:
        assert arm.move({"q_deg": [20, 10, 0, -80, 0, -90, 0]}).ticks == summary["ticks"]
    # Already there: nothing to do, and that is success.
    out = cli("move", "--home")
    assert out.returncode == 0 and out.stdout.startswith("move: already there"), (out.stdout, out.stderr)


@pytest.mark.parametrize(
    "target",
    [
        '{"pose": {"position": [0.6, 0.0, 0.2], "rpy_deg": [180, 0, 0]}}',
        '{"pose": {"position": [0.6, 0.0, 0.2], "rpy_deg": [180, 0, 0]}, "path": "line"}',
        '{"q": [0, 1]}',
        '{"pose": {"position": [0.1, 0, 0.1]}}',
    ],
)
def test_a_refused_target_says_the_same_from_python_and_the_cli(target: str) -> None:
    with Arm("sim://") as arm, pytest.raises(ArmError) as info:
        arm.move(json.loads(target))
    out = cli("move", "--target", target)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and str(info.value) in out.stderr, (
        str(info.value),
        out.stderr,
    )


def test_the_task_and_the_gripper_from_python() -> None:
    with Arm("sim://") as arm:
        assert arm.gripper(0.0) == pytest.approx(0.0, abs=0.02)
        assert arm.gripper(1.0) == pytest.approx(1.0, abs=0.02)
        result = arm.run_task()
        assert result.result == "done"
        assert result.insertion is not None and result.insertion.in_channel
    assert myarm_hil.__all__ == ["Arm", "MotionFailed", "__version__"]


def test_a_target_the_planner_refuses_raises_its_message_and_nothing_moves() -> None:
    with Arm("sim://") as arm:
        q0 = arm.q
        beyond = q0.copy()
        beyond[1] = arm.model.q_max[1]  # on the limit: inside no margin
        with pytest.raises(
            PlanError, match=r"J2 = 115.0° is 0.00° from its limit; the plan keeps 2.0°"
        ) as info:
            arm.move_j(beyond)
        assert "Traceback" not in str(info.value)
        np.testing.assert_allclose(arm.q, q0)
        with pytest.raises(TargetError, match=r'"q" must be 7 finite numbers \(joint positions \[rad\]\)'):
            arm.move_j([0.0, 1.0])
        with pytest.raises(TargetError, match="a pose must be a rigid transform"):
            arm.move_l(np.diag([2.0, 1.0, 1.0, 1.0]))
        arm.stop()  # nothing running: holds, raises nothing
    assert issubclass(MotionFailed, ArmError)


@pytest.mark.parametrize(
    ("url", "robot"),
    [("sim://", None), ("emulator://?pty=0", None), ("can://virtual/apil", CAN_ROBOT)],
)
def test_move_l_keeps_the_tool_on_its_line_to_the_goal(url: str, robot: Path | None) -> None:
    with Arm(url, **({} if robot is None else {"robot": robot})) as arm:
        T_a = arm.tool_pose
        T_b = T_a.copy()
        T_b[:3, 3] += [0.02, -0.01, -0.03]
        c, s = math.cos(0.2), math.sin(0.2)
        T_b[:3, :3] = T_a[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        # the same plan the API makes, played with a recorder: the tool stays on the line
        plan = make_line_plan(
            arm.model, arm.scene, arm.cfg, arm.q, T_b, backend_factory=model_backend(arm.backend.dynamics)
        )
        records: list[TickRecord] = []
        sup = Supervisor(
            arm.backend, arm.model, arm.scene, arm.cfg, plan, clock=arm.clock, sinks=[records.append]
        )
        assert sup.run().result == "done"
        d = T_b[:3, 3] - T_a[:3, 3]
        off = [np.linalg.norm(np.cross(r.T[:3, 3] - T_a[:3, 3], d)) / np.linalg.norm(d) for r in records]
        assert max(off) < 1e-3
        ep, er = pose_error(T_b, arm.tool_pose)
        assert ep < 1e-3 and er < 10e-3
        # and through the API, back to where it started
        assert arm.move_l(T_a).result == "done"
        ep, er = pose_error(T_a, arm.tool_pose)
        assert ep < 1e-3 and er < 10e-3


def test_move_l_refuses_a_pose_out_of_reach_and_a_line_into_the_box() -> None:
    with Arm("sim://") as arm:
        q0 = arm.q
        far = arm.tool_pose.copy()
        far[:3, 3] = [1.0, 0.0, 0.3]
        with pytest.raises(UnreachableError, match=r"no IK solution that keeps 2\.0°"):
            arm.move_l(far)
        np.testing.assert_allclose(arm.q, q0)
        # Above the cube (the task's pregrasp), then 5 cm straight down: the elbow would swing
        # into the box, and the dry run's safety layer says so before anything moves.
        plan = make_plan(arm.model, arm.scene, arm.cfg, q0, dry_run=False)
        T = next(w.T for w in plan.waypoints if w.name == "pregrasp")
        assert arm.move_l(T).result == "done"
        q_above = arm.q
        low = T.copy()
        low[2, 3] -= 0.05
        with pytest.raises(PlanError, match=r"dry run: keep_out: link \S+ at .* inside the box"):
            arm.move_l(low)
        np.testing.assert_allclose(arm.q, q_above, atol=1e-9)


def test_stop_from_another_thread_ends_the_motion_stopped_and_held() -> None:
    # In wall time: the stop arrives while the 4 s move runs (the thread waits for it to start;
    # only a thread held off for the whole move could miss it).
    with Arm("sim://", realtime=True) as arm:
        goal = arm.q.copy()
        goal[0] -= math.radians(60.0)  # away from the box
        stopper = threading.Thread(target=_stop_when_running, args=(arm,))
        stopper.start()
        with pytest.raises(MotionFailed, match="stopped") as info:
            arm.move_j(goal)
        stopper.join(timeout=10)
        assert info.value.result.result == "stopped"
        q_held = arm.q
        assert abs(q_held[0] - goal[0]) > math.radians(1.0)  # it did not get there


def _stop_when_running(arm: Arm) -> None:
    for _ in range(2000):
        if arm.moving:
            arm.stop()
            return
        time.sleep(0.005)


def test_released_from_python_the_arm_reads_and_refuses_motion_until_engaged() -> None:
    from myarm_hil.sim_backend.hand import Hand

    with Arm("emulator://?pty=0") as arm:
        target = arm.q + np.radians([10, -5, 5, 10, 0, 5, 20])
        arm.backend.emulator.hand = Hand([target], move_time=0.5)  # type: ignore[attr-defined]
        arm.release_servos()
        assert arm.released
        arm.clock.sleep_until(arm.clock.now() + 1.0)
        np.testing.assert_allclose(arm.q, target, atol=math.radians(0.011))  # the hand moved it
        with pytest.raises(ArmError, match="the servos are released"):
            arm.move_j(arm.q + 0.1)
        arm.engage_servos()
        assert not arm.released
        assert arm.move_j(arm.q - np.radians([0, 0, 0, 5, 0, 0, 0])).result == "done"
