"""``myarm-hil teach``: real subprocesses with stdin piped (a real pty for ``emulator://``, the
others in simulated time), the simulated person's hand given by ``hand=FILE``; and the session
itself in-process, to look at the arm it leaves (myarm_hil.cli_teach.teach)."""

from __future__ import annotations

import io
import json
import math
import signal
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_run import cli_env, run_cli

from myarm_hil.backend import BackendBase, JointCommand, JointLimits, JointState, SimClock, open_backend
from myarm_hil.cli_teach import rejected_path, teach
from myarm_hil.config import DATA_DIR, load_robot, load_scene, load_supervisor
from myarm_hil.driver.protocol import Command
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.ik import ik
from myarm_hil.kinematics.lie import exp3, rotation_angle
from myarm_hil.rigs import EmulatedArmBackend
from myarm_hil.sim_backend.hand import Hand
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.scene import channel, grasp_pose
from myarm_hil.supervisor.teach import tool_at_entry

ROOT = Path(__file__).resolve().parent.parent
MODEL = load_robot()
CFG = load_supervisor()
BASE_TEXT = (DATA_DIR / "scene.toml").read_text()
CUBE = "position = [0.175, 0.025, 0.025]\nrpy_deg = [0, 0, 0]"
HOLE = "position = [0.10, 0.125, 0.10]\nrpy_deg = [0, 45, 0]"
# Where the hand puts the cube and the hole (the hole centres at the box's mid-depth, y 0.125).
CASES = {
    "default": (CUBE, HOLE),
    "cube-moved-and-turned": ("position = [0.19, -0.03, 0.025]\nrpy_deg = [0, 0, -35]", HOLE),
    "hole-rolled-15deg-down": (CUBE, "position = [0.10, 0.125, 0.10]\nrpy_deg = [-15, 45, 0]"),
    "channel-tilted-30deg-cube-turned": (
        "position = [0.16, 0.01, 0.025]\nrpy_deg = [0, 0, 20]",
        "position = [0.12, 0.125, 0.09]\nrpy_deg = [0, 30, 0]",
    ),
}


def cli(*args: str, stdin: str = "", timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    return run_cli(*args, stdin=stdin, timeout=timeout)


def scene_file(tmp_path: Path, cube: str, hole: str) -> Path:
    path = tmp_path / "truth.toml"
    path.write_text(BASE_TEXT.replace(CUBE, cube).replace(HOLE, hole))
    return path


def hand_targets(scene_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Joint poses that put the tool at the scene's grasp and at its hole's entry (from its plan's
    chosen yaws, IK seeded by its waypoints)."""
    scene = load_scene(scene_path)
    plan = make_plan(MODEL, scene, CFG, dry_run=False)
    q = {w.name: w.q for w in plan.waypoints}
    T_entry = tool_at_entry(scene, plan.task.grasp_yaw, plan.task.place_yaw)
    entry = ik(MODEL, T_entry, [q["semi_final"], q["place"]], min_margin=CFG.plan_min_joint_margin)
    return q["grasp"], entry.q


def hand_file(path: Path, *poses: np.ndarray, move_s: float = 1.0) -> Path:
    lines = [f"move_s = {move_s}"]
    for q in poses:
        lines += ["[[pose]]", f"q_deg = {np.degrees(q).tolist()}"]
    path.write_text("\n".join(lines) + "\n")
    return path


def one_error_line(p: subprocess.CompletedProcess[str]) -> str:
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert "Traceback" not in p.stderr, p.stderr
    assert len(lines) == 1, p.stderr
    return lines[0]


def _turns_apart(R_a: np.ndarray, R_b: np.ndarray, axis: np.ndarray) -> float:
    """The rotation between two orientations up to quarter turns about ``axis`` (their frame) [rad]."""
    return min(rotation_angle(R_a.T @ R_b @ exp3(axis * k * math.pi / 2)) for k in range(4))


@pytest.mark.timeout(600)
@pytest.mark.parametrize(
    ("case", "url"),
    [
        ("default", "emulator://?hand={hand}"),  # our driver on a real pty, in wall time
        ("cube-moved-and-turned", "emulator://?pty=0&hand={hand}"),
        ("hole-rolled-15deg-down", "sim://?hand={hand}"),
        ("channel-tilted-30deg-cube-turned", "emulator://?pty=0&hand={hand}"),
        ("cube-moved-and-turned", "can://virtual/teach-{tag}?hand={hand}"),  # the CAN arm's robot file
    ],
)
def test_teach_writes_the_scene_the_hand_showed_and_plan_and_run_take_it(
    tmp_path: Path, case: str, url: str
) -> None:
    truth_path = scene_file(tmp_path, *CASES[case])
    hand = hand_file(tmp_path / "hand.toml", *hand_targets(truth_path))
    out = tmp_path / "taught.toml"
    robot = ["--robot", str(DATA_DIR / "robot-can-arm.toml")] if url.startswith("can:") else []
    backend = url.format(hand=hand, tag=uuid.uuid4().hex[:8])
    p = cli("teach", "--backend", backend, *robot, "--out", str(out), "--json", stdin="\n\n")
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.splitlines()[-1])
    assert summary["result"] == "taught" and summary["scene"] == str(out)
    assert "[1/2] servos released" in p.stderr and "[2/2] servos released" in p.stderr
    assert not rejected_path(out).exists()
    truth, got = load_scene(truth_path), load_scene(out)
    # The box, the table and the durations are the base scene's; the cube and the hole where the
    # hand put them.
    np.testing.assert_array_equal(got.T_s_box, truth.T_s_box)
    assert got.durations == truth.durations and got.table_z == truth.table_z
    cube_mm = 1000 * float(np.linalg.norm(got.T_s_cube[:3, 3] - truth.T_s_cube[:3, 3]))
    cube_deg = math.degrees(_turns_apart(got.T_s_cube[:3, :3], truth.T_s_cube[:3, :3], np.array([0, 0, 1.0])))
    ch_got, ch_truth = channel(got), channel(truth)
    entry_mm = 1000 * float(np.linalg.norm(ch_got.entry - ch_truth.entry))
    axis_deg = math.degrees(math.acos(min(1.0, float(ch_got.axis @ ch_truth.axis))))
    hole_deg = math.degrees(_turns_apart(got.T_s_hole[:3, :3], truth.T_s_hole[:3, :3], truth.hole_axis))
    measured = (
        f"cube {cube_mm:.3f} mm / {cube_deg:.3f}°, hole entry {entry_mm:.3f} mm, "
        f"axis {axis_deg:.3f}°, hole turn {hole_deg:.3f}°"
    )
    # The readings come in hundredths of a degree (emulator://): ~0.1 mm at the tool.
    assert cube_mm <= 0.5 and cube_deg <= 0.1, measured
    assert entry_mm <= 0.5 and axis_deg <= 0.1 and hole_deg <= 0.1, measured
    plan = cli("plan", "--scene", str(out), "--json")
    assert plan.returncode == 0, plan.stderr
    assert json.loads(plan.stdout.splitlines()[-1])["result"] == "feasible"
    run = cli("run", "--backend", "sim://", "--scene", str(out), "--json")
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout.splitlines()[-1])["result"] == "done"


def test_a_taught_pose_that_is_a_problem_is_named_and_the_poses_kept(tmp_path: Path) -> None:
    # The hand grips a "cube" where it would overlap the box's front face (y 0.10).
    scene = load_scene(DATA_DIR / "scene.toml")
    grasp, entry = hand_targets(DATA_DIR / "scene.toml")
    T = grasp_pose(scene, 0.0)
    T[:3, 3] = [0.12, 0.09, 0.03]
    q_bad = ik(MODEL, T, [grasp], min_margin=CFG.plan_min_joint_margin).q
    hand = hand_file(tmp_path / "hand.toml", q_bad, entry)
    out = tmp_path / "taught.toml"
    p = cli("teach", "--backend", f"emulator://?pty=0&hand={hand}", "--out", str(out), stdin="\n\n")
    assert p.returncode == 2
    line = one_error_line(p)
    assert "teach: the grasp pose is the problem:" in line and "the cube overlaps the box by" in line, line
    kept = rejected_path(out)
    assert not out.exists() and kept.exists() and str(kept) in line
    text = kept.read_text()
    assert "#   grasp: tool at (0.1200, 0.0900, 0.0300) m" in text and "#   entry: tool at" in text


def test_typing_anything_but_enter_is_one_error_and_nothing_written(tmp_path: Path) -> None:
    out = tmp_path / "taught.toml"
    p = cli("teach", "--backend", "emulator://?pty=0", "--out", str(out), stdin="done\n")
    assert p.returncode == 2
    assert "expected Enter at the grasp prompt, got 'done'" in one_error_line(p)
    assert not out.exists() and not rejected_path(out).exists()


def test_the_end_of_input_at_a_prompt_holds_the_arm_and_exits_1(tmp_path: Path) -> None:
    out = tmp_path / "taught.toml"
    p = cli("teach", "--backend", "sim://", "--out", str(out), stdin="\n")
    assert p.returncode == 1
    assert "end of input at the entry prompt: the servos hold the arm" in one_error_line(p)
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--out", "{tmp}/no/such/dir/x.toml"], "does not exist"),
        (["--out", "{tmp}"], "is a folder"),
        (["--out", "{tmp}/x.toml", "--scene", "{tmp}/missing.toml"], "no such scene file"),
        (["--out", "{tmp}/x.toml", "--backend", "sim://?hand=nope.toml"], "no such hand file"),
        (["--out", "{tmp}/x.toml", "--backend", "bogus://"], "no backend for"),
    ],
)
def test_bad_options_are_one_line_before_anything_is_released(
    tmp_path: Path, args: list[str], words: str
) -> None:
    full = [a.format(tmp=tmp_path) for a in args]
    if "--backend" not in full:
        full += ["--backend", "sim://"]
    p = cli("teach", *full, stdin="\n\n")
    assert p.returncode == 2
    assert words in one_error_line(p)


def test_ctrl_c_at_a_prompt_holds_the_arm_and_exits_130(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "myarm_hil.cli",
            "teach",
            "--backend",
            "sim://",
            "--out",
            str(tmp_path / "x.toml"),
        ],
        cwd=ROOT,
        env=cli_env(),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    prompt = proc.stdout.readline()  # waiting for Enter now
    assert prompt.startswith("[1/2] servos released")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert err.strip() == "myarm-hil: teach: interrupted: the servos hold the arm where it is"


def test_on_a_real_arm_the_release_is_refused_unless_confirmed(tmp_path: Path) -> None:
    # serial:// to an emulator in another process: for this command, a real arm.
    emu = subprocess.Popen(
        [sys.executable, "-m", "myarm_hil.cli", "emulate", "--pty"],
        cwd=ROOT,
        env=cli_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert emu.stdout is not None
        device = emu.stdout.readline().strip()
        p = cli("teach", "--backend", f"serial://{device}", "--out", str(tmp_path / "x.toml"), stdin="no\n")
    finally:
        emu.terminate()
        emu.communicate(timeout=30)
    assert p.returncode == 1
    assert "the arm go limp" in p.stdout and "type yes to release it" in p.stdout
    assert "not released (typed 'no'): type yes, or pass --yes" in one_error_line(p)


# ------------------------------------------------------------------------- in-process: the arm left


class _Pretended(EmulatedArmBackend):
    """The emulator by direct calls, taken for a real arm."""

    @property
    def simulated(self) -> bool:
        return False


def _session(backend: Any, tmp_path: Path, stdin: str, *, yes: bool = False) -> tuple[int, str]:
    out = io.StringIO()
    code = teach(
        backend,
        MODEL,
        load_scene(DATA_DIR / "scene.toml"),
        CFG,
        tmp_path / "taught.toml",
        clock=backend.clock,
        yes=yes,
        inp=io.StringIO(stdin),
        out=out,
    )
    return code, out.getvalue()


def _emulated(cls: type[EmulatedArmBackend] = EmulatedArmBackend) -> EmulatedArmBackend:
    return cls.from_url("emulator://?pty=0", model=MODEL, clock=SimClock())


def test_refused_confirmation_sends_no_release(tmp_path: Path) -> None:
    b = _emulated(_Pretended)
    code, said = _session(b, tmp_path, "nope\n")
    assert code == 1 and "go limp" in said
    assert b.emulator.commands[Command.RELEASE_ALL_SERVOS] == 0
    assert np.all(b.emulator.servo_enabled)


def test_confirmed_with_yes_it_teaches_a_real_arm(tmp_path: Path) -> None:
    b = _emulated(_Pretended)
    b.emulator.hand = Hand(list(hand_targets(DATA_DIR / "scene.toml")), move_time=1.0)
    code, said = _session(b, tmp_path, "\n\n", yes=True)
    assert code == 0, said
    assert "go limp" not in said and (tmp_path / "taught.toml").exists()
    assert b.emulator.commands[Command.RELEASE_ALL_SERVOS] == 2


@pytest.mark.parametrize("stdin", ["\n", "\nwhat\n"])
def test_stopped_at_the_second_prompt_the_arm_is_held_where_the_hand_left_it(
    tmp_path: Path, stdin: str
) -> None:
    b = _emulated()
    grasp, entry = hand_targets(DATA_DIR / "scene.toml")
    b.emulator.hand = Hand([grasp, entry], move_time=1.0)
    code, _ = _session(b, tmp_path, stdin)
    assert code == (1 if stdin == "\n" else 2)
    assert np.all(b.emulator.servo_enabled) and not b.released
    # Held where the second release left it: the grasp (the hand had not moved it yet).
    np.testing.assert_allclose(b.emulator.q, grasp, atol=math.radians(0.011))
    assert not (tmp_path / "taught.toml").exists()


def test_a_moving_arm_is_not_released(tmp_path: Path) -> None:
    clock = SimClock()
    b = open_backend("sim://", model=MODEL, clock=clock)
    b.connect()
    dq = np.full(MODEL.n, 0.2)
    b.write(JointCommand(MODEL.home_q + dq, dq, 10.0, 0.0, period=0.05))
    code, _ = _session(b, tmp_path, "\n\n")
    assert code == 2 and not b.released


class _Stiff(BackendBase):
    """A backend with no teach mode."""

    def __init__(self, model: ArmModel) -> None:
        super().__init__("stiff://", model.n, JointLimits(model.q_min, model.q_max, model.dq_max))
        self.clock = SimClock()

    def _connect(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _read(self) -> JointState:
        return JointState(MODEL.home_q, np.zeros(MODEL.n), 1.0, self.clock.now())


def test_a_backend_that_cannot_release_is_one_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _ = _session(_Stiff(MODEL), tmp_path, "\n\n")
    assert code == 2
    assert "stiff://: this backend cannot release its servos" in capsys.readouterr().err
