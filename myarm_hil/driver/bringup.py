"""Bring-up report for an arm behind our driver (``myarm-hil check``).

What a first session on new hardware needs to know before letting the supervisor move it:
firmware versions, power, fresh mode, the firmware's joint limits against the configured ones,
the measured read rate and round-trip time, servo health, and — only when asked — a ±2° wiggle
of the wrist joint at low speed, with the speed the joint actually reached.
"""

from __future__ import annotations

import math
import statistics
import time
from typing import Any

import numpy as np

from myarm_hil.driver.backend import MyArmBackend
from myarm_hil.errors import BackendError, LinkTimeout

WIGGLE = math.radians(2.0)
WIGGLE_SPEED = 10  # percent


def bring_up_report(backend: MyArmBackend, *, move: bool = False, samples: int = 30) -> dict[str, Any]:
    """Probe a connected backend; with ``move`` wiggle the last joint ±2° and measure it."""
    arm = backend.arm
    report: dict[str, Any] = {"backend": backend.url}
    report["system_version"] = backend.firmware.get("system_version")
    report["powered"] = arm.is_powered()
    report["fresh_mode"] = arm.fresh_mode()
    fw_min = np.asarray(backend.firmware["q_min"])
    fw_max = np.asarray(backend.firmware["q_max"])
    report["joint_limits_deg"] = [
        {
            "joint": j + 1,
            "firmware": [round(math.degrees(fw_min[j]), 1), round(math.degrees(fw_max[j]), 1)],
            "config": [
                round(math.degrees(backend.model.q_min[j]), 1),
                round(math.degrees(backend.model.q_max[j]), 1),
            ],
            "used": [round(math.degrees(backend.q_min[j]), 1), round(math.degrees(backend.q_max[j]), 1)],
        }
        for j in range(backend.n_joints)
    ]
    rtts = []
    t0 = time.monotonic()
    for _ in range(samples):
        t = time.monotonic()
        arm.angles()
        rtts.append(time.monotonic() - t)
    elapsed = time.monotonic() - t0
    report["read_rate_hz"] = samples / elapsed
    report["round_trip_ms"] = {
        "median": 1000 * statistics.median(rtts),
        "max": 1000 * max(rtts),
    }
    try:
        health = arm.servo_health()
        report["servos"] = {
            "voltages_v": list(health.voltages),
            "temperatures_c": list(health.temperatures),
            "status": list(health.status),
            "healthy": health.healthy,
        }
    except (LinkTimeout, BackendError) as exc:
        report["servos"] = {"error": str(exc)}
    if move:
        report["wiggle"] = _wiggle(backend)
    return report


def _wiggle(backend: MyArmBackend) -> dict[str, Any]:
    arm = backend.arm
    q0 = arm.angles()
    j = backend.n_joints - 1
    out: dict[str, Any] = {"joint": j + 1, "amplitude_deg": 2.0, "speed_percent": WIGGLE_SPEED}
    speeds = []
    for offset in (WIGGLE, -WIGGLE, 0.0):
        start = arm.angles()
        target = q0.copy()
        target[j] = float(np.clip(q0[j] + offset, backend.q_min[j], backend.q_max[j]))
        t0 = time.monotonic()
        arm.send_angles(target, WIGGLE_SPEED)
        deadline = t0 + 5.0
        while time.monotonic() < deadline:
            q = arm.angles()
            if abs(q[j] - target[j]) < math.radians(0.05):
                # Mean speed over the move (reads are ~20 ms apart on the real controller:
                # differencing single readings is too noisy to measure a speed).
                speeds.append(abs(target[j] - start[j]) / (time.monotonic() - t0))
                break
        else:
            out["error"] = f"J{j + 1} did not reach {math.degrees(target[j]):.2f}° within 5 s"
            break
    if speeds:
        mean = math.degrees(max(speeds))
        out["mean_speed_deg_s"] = mean
        # The speed at 100 % this implies (the configured full speed should match it).
        out["implied_full_speed_deg_s"] = mean * 100.0 / WIGGLE_SPEED
    return out
