"""Tests for the command line (myarm_hil.cli), as real subprocesses of ``python -m myarm_hil.cli``.

Each full run or plan takes seconds (the planner's dry run), so the slow commands are started
together, once per module, and every test reads their recorded output. The quick failures
(bad config, unknown backend) run on their own.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"
WAYPOINTS = ["home", "hover", "pregrasp", "grasp", "lift", "depart", "semi_final", "place", "retreat"]
TASK_STATES = ["idle", "approach", "grasp", "transport", "insert", "release", "retreat", "return", "done"]
SLOW = {
    "run_json": ["run", "--backend", "sim://", "--json"],
    "run_text": ["run"],
    "run_100": ["run", "--rate", "100", "--json"],
    "plan_text": ["plan"],
    "plan_json": ["plan", "--json"],
    "plan_vendor": ["plan", "--robot", "config/robot-vendor-urdf.toml"],
}


@dataclass(frozen=True)
class Done:
    args: list[str]
    returncode: int
    stdout: str
    stderr: str
    seconds: float

    def last_json(self) -> Any:
        lines = [line for line in self.stdout.splitlines() if line.strip()]
        assert lines, f"no stdout from {self.args}; stderr:\n{self.stderr}"
        return json.loads(lines[-1])


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _cli(*args: str, timeout: float = 60.0) -> Done:
    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, "-m", "myarm_hil.cli", *args],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    return Done(list(args), p.returncode, p.stdout, p.stderr, time.monotonic() - t0)


@pytest.fixture(scope="module")
def slow(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Done]:
    """Start every slow command at once (they are independent) and wait for all of them."""
    out_dir = tmp_path_factory.mktemp("cli")
    started: dict[str, tuple[subprocess.Popen[bytes], Path, Path, float]] = {}
    try:
        for name, args in SLOW.items():
            out, err = out_dir / f"{name}.out", out_dir / f"{name}.err"
            with out.open("wb") as fo, err.open("wb") as fe:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "myarm_hil.cli", *args],
                    cwd=ROOT,
                    env=_env(),
                    stdout=fo,
                    stderr=fe,
                )
            started[name] = (proc, out, err, time.monotonic())
        done: dict[str, Done] = {}
        for name, (proc, out, err, t0) in started.items():
            rc = proc.wait(timeout=110)
            done[name] = Done(
                SLOW[name],
                rc,
                out.read_text(encoding="utf-8"),
                err.read_text(encoding="utf-8"),
                time.monotonic() - t0,
            )
        return done
    finally:
        for proc, *_ in started.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.fixture(scope="module")
def run_json(slow: dict[str, Done]) -> dict[str, Any]:
    d = slow["run_json"]
    assert d.returncode == 0, d.stderr
    summary = d.last_json()
    assert isinstance(summary, dict)
    return summary


# ------------------------------------------------------------------ run


@pytest.mark.timeout(120)
def test_run_json_exits_0_with_one_json_object_last(slow: dict[str, Done], run_json: dict[str, Any]) -> None:
    d = slow["run_json"]
    assert d.returncode == 0
    assert "Traceback" not in d.stderr
    # --json: stdout carries the JSON line and nothing else.
    lines = [line for line in d.stdout.splitlines() if line.strip()]
    assert len(lines) == 1
    for key in (
        "result",
        "fault",
        "backend",
        "ticks",
        "rate_hz",
        "sim_time_s",
        "wall_time_s",
        "cube_position_error_m",
        "cube_orientation_error_rad",
        "cube_final_position_m",
        "peak_position_error_m",
        "peak_orientation_error_rad",
        "min_joint_margin_rad",
        "max_joint_speed_rad_s",
        "max_joint_acceleration_rad_s2",
        "max_joint_jerk_rad_s3",
        "states",
    ):
        assert key in run_json, key


@pytest.mark.timeout(120)
def test_run_json_reports_a_done_task_within_bounds(run_json: dict[str, Any]) -> None:
    s = run_json
    assert s["result"] == "done"
    assert s["fault"] is None
    assert s["backend"] == "sim://"
    assert s["rate_hz"] == 20.0
    assert isinstance(s["ticks"], int) and s["ticks"] > 100
    assert s["sim_time_s"] == pytest.approx(s["ticks"] / s["rate_hz"], abs=1e-6)
    # The simulator runs on simulated time: faster than real time.
    assert 0.0 < s["wall_time_s"] < s["sim_time_s"]
    assert 0.0 <= s["cube_position_error_m"] <= 1e-4
    assert 0.0 <= s["cube_orientation_error_rad"] <= 1e-3
    final = s["cube_final_position_m"]
    assert isinstance(final, list) and len(final) == 3
    assert all(isinstance(x, float) and math.isfinite(x) for x in final)
    assert final[1] >= 0.085
    assert final[0] == pytest.approx(0.10, abs=1e-3)
    assert final[2] == pytest.approx(0.10, abs=1e-3)
    assert 0.0 < s["peak_position_error_m"] <= 1e-3
    assert 0.0 < s["peak_orientation_error_rad"] <= 1e-2
    assert 0.0 < s["min_joint_margin_rad"] < math.pi
    assert 0.0 < s["max_joint_speed_rad_s"] <= 1.5
    assert 0.0 < s["max_joint_acceleration_rad_s2"] <= 2.0
    assert 0.0 < s["max_joint_jerk_rad_s3"] <= 50.0
    assert s["states"] == TASK_STATES


@pytest.mark.timeout(120)
def test_run_json_progress_goes_to_stderr(slow: dict[str, Done]) -> None:
    d = slow["run_json"]
    for a, b in itertools.pairwise(TASK_STATES):
        assert f"{a} -> {b}" in d.stderr, f"{a} -> {b}"
        assert f"{a} -> {b}" not in d.stdout
    # In order of time.
    positions = [d.stderr.index(f"{a} -> {b}") for a, b in itertools.pairwise(TASK_STATES)]
    assert positions == sorted(positions)


@pytest.mark.timeout(120)
def test_run_without_json_prints_a_readable_summary(slow: dict[str, Done], run_json: dict[str, Any]) -> None:
    d = slow["run_text"]
    assert d.returncode == 0, d.stderr
    assert "Traceback" not in d.stderr
    assert "result: done" in d.stdout
    assert "idle -> approach" in d.stdout
    assert " -> ".join(TASK_STATES) in d.stdout
    assert f"{run_json['ticks']} ticks" in d.stdout
    joints = next(line for line in d.stdout.splitlines() if line.strip().startswith("joints"))
    assert f"fastest {run_json['max_joint_speed_rad_s']:.2f} rad/s" in joints, joints
    assert f"commanded acceleration ≤ {run_json['max_joint_acceleration_rad_s2']:.2f} rad/s²" in joints
    assert f"jerk ≤ {run_json['max_joint_jerk_rad_s3']:.1f} rad/s³" in joints
    with pytest.raises(json.JSONDecodeError):
        json.loads(d.stdout.splitlines()[-1])


@pytest.mark.timeout(120)
def test_run_at_100_hz_tracks_closer(slow: dict[str, Done], run_json: dict[str, Any]) -> None:
    d = slow["run_100"]
    assert d.returncode == 0, d.stderr
    s = d.last_json()
    assert s["result"] == "done"
    assert s["rate_hz"] == 100.0
    assert s["peak_position_error_m"] <= 3e-4
    assert 0.0 < s["max_joint_acceleration_rad_s2"] <= 2.0
    assert 0.0 < s["max_joint_jerk_rad_s3"] <= 50.0
    assert s["peak_position_error_m"] < run_json["peak_position_error_m"]
    assert s["cube_position_error_m"] <= 1e-4
    assert s["states"] == TASK_STATES
    # Five times the rate, about five times the ticks for the same task.
    assert s["ticks"] == pytest.approx(5 * run_json["ticks"], rel=0.1)


# ------------------------------------------------------------------ plan


@pytest.mark.timeout(120)
def test_plan_prints_the_waypoint_table(slow: dict[str, Done]) -> None:
    d = slow["plan_text"]
    assert d.returncode == 0, d.stderr
    assert "Traceback" not in d.stderr
    assert "feasible" in d.stdout
    rows = {line.split()[0]: line for line in d.stdout.splitlines() if line.strip()}
    for name in WAYPOINTS:
        assert name in rows, name
        # name, x, y, z, ... : the row carries numbers.
        fields = rows[name].split()
        assert all(math.isfinite(float(x)) for x in fields[1:4]), rows[name]


@pytest.mark.timeout(120)
def test_plan_json_parses(slow: dict[str, Done]) -> None:
    d = slow["plan_json"]
    assert d.returncode == 0, d.stderr
    p = d.last_json()
    assert p["result"] == "feasible"
    assert [w["name"] for w in p["waypoints"]] == WAYPOINTS
    for w in p["waypoints"]:
        assert len(w["position_m"]) == 3
        assert len(w["q_rad"]) == 7
        assert w["margin_rad"] > 0.0
        assert w["cond"] >= 1.0
    assert 0.0 < p["insertion_depth_m"] <= 0.05
    assert p["duration_s"] > 0.0
    assert len(p["cube_goal_position_m"]) == 3
    assert p["cube_goal_position_m"][1] >= 0.085


@pytest.mark.timeout(120)
def test_plan_reports_the_yaw_candidates_and_the_winner(slow: dict[str, Done]) -> None:
    p = slow["plan_json"].last_json()
    cands = p["candidates"]
    assert [c["verdict"] for c in cands].count("chosen") == 1
    chosen = next(c for c in cands if c["verdict"] == "chosen")
    assert (chosen["grasp_yaw_deg"], chosen["place_yaw_deg"]) == pytest.approx(
        (p["grasp_yaw_deg"], p["place_yaw_deg"])
    )
    assert all(c["margin_rad"] >= math.radians(2.0) - 1e-9 for c in cands)
    text = slow["plan_text"]
    lines = [line for line in text.stdout.splitlines() if line.startswith("candidate ")]
    assert len(lines) == len(cands) and sum(line.endswith(": chosen") for line in lines) == 1
    # Progress on stderr: before the IK and on every candidate tried.
    assert "solving the waypoints for 16 grasp/place yaw pairs" in text.stderr
    assert "candidate 1/" in text.stderr


@pytest.mark.timeout(120)
def test_plan_json_and_run_agree_on_the_goal(slow: dict[str, Done], run_json: dict[str, Any]) -> None:
    p = slow["plan_json"].last_json()
    assert run_json["cube_goal_position_m"] == pytest.approx(p["cube_goal_position_m"], abs=1e-12)


@pytest.mark.timeout(120)
def test_plan_on_the_vendor_model_is_refused_naming_the_waypoint(slow: dict[str, Done]) -> None:
    d = slow["plan_vendor"]
    assert d.returncode == 2
    assert "Traceback" not in d.stderr
    assert "feasible" not in d.stdout
    refusal = [line for line in d.stderr.splitlines() if "refused" in line]
    assert len(refusal) == 1, d.stderr
    line = refusal[0]
    assert line.startswith("myarm-hil: ")
    assert "place" in line
    # A reason follows the waypoint's name.
    reason = line.split("place", 1)[1].lstrip(": ")
    assert len(reason) > 10


# ------------------------------------------------------------------ user errors


def _broken_config(tmp_path: Path) -> Path:
    text = (CONFIG / "supervisor.toml").read_text(encoding="utf-8")
    assert text.count("cond_stop = 400.0") == 1
    bad = tmp_path / "supervisor.toml"
    bad.write_text(text.replace("cond_stop = 400.0", 'cond_stop = "lots"'), encoding="utf-8")
    return bad


@pytest.mark.timeout(120)
@pytest.mark.parametrize("command", ["run", "plan"])
def test_bad_config_file_is_one_line_naming_file_and_key(tmp_path: Path, command: str) -> None:
    bad = _broken_config(tmp_path)
    d = _cli(command, "--config", str(bad))
    assert d.returncode == 2
    assert "Traceback" not in d.stderr
    lines = d.stderr.strip().splitlines()
    assert len(lines) == 1, d.stderr
    assert lines[0].startswith("myarm-hil: error: ")
    assert str(bad) in lines[0]
    assert "limits.cond_stop" in lines[0]
    assert "lots" in lines[0]
    assert d.stdout == ""


@pytest.mark.timeout(120)
def test_bad_config_with_json_prints_an_error_object(tmp_path: Path) -> None:
    bad = _broken_config(tmp_path)
    d = _cli("run", "--config", str(bad), "--json")
    assert d.returncode == 2
    assert "Traceback" not in d.stderr
    obj = d.last_json()
    assert obj["result"] == "error"
    assert "limits.cond_stop" in obj["error"]


@pytest.mark.timeout(120)
def test_missing_config_file_is_a_clear_error(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.toml"
    d = _cli("plan", "--scene", str(missing))
    assert d.returncode == 2
    assert "Traceback" not in d.stderr
    assert str(missing) in d.stderr
    assert d.stderr.startswith("myarm-hil: error: ")


@pytest.mark.timeout(120)
def test_unknown_backend_exits_2_with_a_clear_message() -> None:
    d = _cli("run", "--backend", "nope://")
    assert d.returncode == 2
    assert "Traceback" not in d.stderr
    lines = d.stderr.strip().splitlines()
    assert len(lines) == 1, d.stderr
    assert lines[0].startswith("myarm-hil: error: ")
    assert "nope://" in lines[0]
    assert "sim://" in lines[0]  # the schemes that do exist
    assert d.stdout == ""


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("sim://?lag=abc", ["lag", "abc"]),
        ("sim://?speed=2", ["speed"]),
        ("ttyUSB0", ["scheme://", "serial:///dev/ttyUSB0"]),
        ("/dev/ttyAMA0", ["serial:///dev/ttyAMA0"]),
    ],
)
def test_bad_backend_url_exits_2(url: str, words: list[str]) -> None:
    d = _cli("run", "--backend", url)
    assert d.returncode == 2
    assert "Traceback" not in d.stderr
    assert d.stderr.startswith("myarm-hil: error: ")
    for w in words:
        assert w in d.stderr


@pytest.mark.timeout(120)
@pytest.mark.parametrize("rate", ["5000", "2"])
def test_bad_rate_exits_2_blaming_the_flag(rate: str) -> None:
    d = _cli("plan", "--rate", rate)
    assert d.returncode == 2
    assert "Traceback" not in d.stderr
    assert d.stderr.startswith("myarm-hil: error: --rate: rate_hz = ")
    assert "above 10 Hz and at most 1000 Hz" in d.stderr
    assert d.stderr.count("\n") == 1


@pytest.mark.timeout(120)
def test_version_and_usage() -> None:
    v = _cli("--version")
    assert v.returncode == 0
    assert v.stdout.startswith("myarm-hil ")
    u = _cli()
    assert u.returncode == 2  # argparse: a command is required
    assert "usage:" in u.stderr
    assert "Traceback" not in u.stderr
