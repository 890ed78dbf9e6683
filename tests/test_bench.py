"""The benchmark entry point runs as a user runs it (``python -m bench``, a real subprocess) and
its cross-checks hold. No number is timed here: the benchmark prints those, the test checks that
the fast paths it times compute what the reference libraries compute."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(240)
def test_python_m_bench_quick_prints_the_table_and_one_json_object() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "bench", "--quick", "--json", "--skip", "driver,rerun"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=220,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    r = json.loads(lines[-1])
    table = "\n".join(lines[:-1])
    assert "targets (issue 7)" in table and "per call [µs]" in table
    k = r["kinematics"]
    for row in ("fk", "jacobian", "fk_jacobian"):
        assert k[row]["ours"] > 0.0
    # Same joint vectors, same poses and Jacobians as modern_robotics (always installed with
    # the test extra) and pinocchio (when the bench extra is installed).
    assert k["max_abs_difference"]["modern_robotics"] < 1e-12
    if "pinocchio" in k["max_abs_difference"]:
        assert k["max_abs_difference"]["pinocchio"] < 1e-12
        assert r["batch"]["max_abs_difference"] < 1e-12
    ik = r["ik"]
    assert ik["ours"]["success"] >= 0.995
    assert ik["ours"]["worst_error_of_solutions"] < ik["tolerance"]
    assert 0.0 <= ik["modern_robotics"]["within_limits"] <= ik["modern_robotics"]["success"] <= 1.0
    loop = r["loop"]
    assert loop["ticks"] > 1000 and loop["median_us"] <= loop["p99_us"] <= loop["max_us"]
    assert r["zenoh"]["states_received"] > 0
    names = [v[0] for v in r["verdicts"]]
    assert "tick p99 [µs]" in names and "IK success" in names


def test_bench_refuses_an_unknown_section() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "bench", "--skip", "kinematic"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "unknown section(s) kinematic" in proc.stderr and "allowed: kinematics" in proc.stderr
