"""Soak: task after task on one backend, the cube put down a little differently each time.

Every cycle plans from where the arm is, runs the task, and must end done within the P1
bounds (tracking ≤ 1 mm / 10 mrad, cube ≤ 1 mm from its goal) with no target outside the joint
limits or the workspace; across the cycles neither memory (tracemalloc) nor the thread count
grows. CI runs a few cycles (each plans for about 5 s; an emulator cycle runs 30 s of real
time); the issue's 200 on sim:// and 20 on emulator:// run with
``MYARM_SOAK_SIM=200 MYARM_SOAK_EMULATOR=20 MYARM_SOAK_PROGRESS=1 pytest -s tests/test_soak.py``.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import sys
import threading
import time
import tracemalloc
from typing import Any

import numpy as np
import pytest

from myarm_hil.backend import Clock, SimClock, WallClock
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.kinematics.arm import ArmModel, fk
from myarm_hil.kinematics.lie import exp3
from myarm_hil.rigs import EmulatedArmBackend
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.planner import make_plan

N_SIM = int(os.environ.get("MYARM_SOAK_SIM", "3"))
N_EMULATOR = int(os.environ.get("MYARM_SOAK_EMULATOR", "1"))
# In wall time: the emulator's reply wait and the loop's overrun limit [s], the most the link and
# the supervisor file allow (a fresh-clone run saw the whole machine stop for 1.4 s), and the
# command timeout, the most the file allows.
LOADED, COMMAND_TIMEOUT = 5.0, 1.0
SHIFT = 0.005  # cube displacement, each of x and y, at most [m]
TURN = math.radians(5.0)  # and about z
LINES: list[str] = []  # one per cycle, shown in the terminal summary (conftest.py)
# With pytest -s, one line per cycle on stderr. (Not through logging: pytest's log capture keeps
# every record for the report, which a tracemalloc soak then counts as growth.)
PROGRESS = bool(os.environ.get("MYARM_SOAK_PROGRESS"))


def displaced(scene: SceneConfig, rng: np.random.Generator) -> SceneConfig:
    T = scene.T_s_cube.copy()
    T[:2, 3] += rng.uniform(-SHIFT, SHIFT, 2)
    T[:3, :3] = exp3(np.array([0.0, 0.0, rng.uniform(-TURN, TURN)])) @ T[:3, :3]
    return dataclasses.replace(scene, T_s_cube=T)


def soak(kind: str, cycles: int, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> list[str]:
    rng = np.random.default_rng(2026)
    clock: Clock
    backend: Any
    if kind == "sim":
        clock = SimClock()
        backend = KinematicSim(model, clock=clock)
    else:
        clock = WallClock()
        backend = EmulatedArmBackend.from_url(
            "emulator://?query_delay=0.005", model=model, clock=clock, link_timeout=LOADED
        )
        # In wall time, on a machine that may be loaded: a stall of the loop or of the emulator's
        # thread past the shipped 0.1 s is the machine's, not the task's (test_faults stalls the
        # loop on purpose and sees the overrun latch).
        cfg = dataclasses.replace(cfg, overrun=LOADED, command_timeout=COMMAND_TIMEOUT)
    lines: list[str] = []
    lo, hi = np.array(cfg.workspace_min), np.array(cfg.workspace_max)
    backend.connect()
    try:
        baseline: tuple[int, int] | None = None
        for cycle in range(cycles):
            sc = displaced(scene, rng)
            t0 = time.perf_counter()
            plan = make_plan(model, sc, cfg, backend.read().q)
            t_plan = time.perf_counter() - t0
            result = Supervisor(backend, model, sc, cfg, plan, clock=clock).run()
            summary = result.summary()
            lines.append(
                f"{kind} cycle {cycle}: {result.result}, peak {result.peak_position_error * 1000:.3f} mm / "
                f"{result.peak_rotation_error * 1000:.2f} mrad, "
                f"cube {summary['cube_position_error_m'] * 1000:.4f} mm, planned in {t_plan:.1f} s"
            )
            if PROGRESS:
                sys.stderr.write(lines[-1] + "\n")
            assert result.result == "done", (cycle, result.fault)
            # The final error within the P1 bound; on the simulator the tracking too (the
            # emulated servos' own trapezoid profiles lag by a millimetre or two on the way).
            assert float(summary["cube_position_error_m"]) <= 1e-3, lines[-1]  # type: ignore[arg-type]
            if kind == "sim":
                assert result.peak_position_error <= 1e-3 and result.peak_rotation_error <= 1e-2, lines[-1]
            # What reached the arm, then forget it (the recorders would grow the memory).
            if kind == "sim":
                targets = [q for _, q, _ in backend.targets]
                assert backend.out_of_limit_targets == 0
                backend.targets.clear()
            else:
                em = backend.emulator
                targets = [r.q for r in em.targets]
                assert not em.out_of_limit_targets
                em.clear_records()
            for q in targets:
                p = fk(model, q)[:3, 3]
                assert np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9)
            del plan, result, targets
            gc.collect()
            if cycle == min(1, cycles - 1):
                baseline = (tracemalloc.get_traced_memory()[0], threading.active_count())
        assert baseline is not None
        memory, threads = tracemalloc.get_traced_memory()[0], threading.active_count()
        lines.append(
            f"{kind}: memory {baseline[0] / 1e6:.2f} -> {memory / 1e6:.2f} MB, "
            f"threads {baseline[1]} -> {threads}"
        )
        assert threads <= baseline[1], lines[-1]
        assert memory - baseline[0] < 2_000_000, lines[-1]
    finally:
        backend.close()
    return lines


@pytest.fixture
def traced() -> Any:
    tracemalloc.start()
    yield
    tracemalloc.stop()


@pytest.mark.timeout(max(3600, 60 * N_SIM))
def test_soak_on_the_simulator(
    traced: Any, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> None:
    LINES.extend(soak("sim", N_SIM, model, scene, cfg))


@pytest.mark.timeout(max(3600, 120 * N_EMULATOR))
def test_soak_on_the_emulator(
    traced: Any, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> None:
    LINES.extend(soak("emulator", N_EMULATOR, model, scene, cfg))
