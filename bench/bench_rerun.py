"""Cost of Rerun logging: the task's real-time factor with and without ``--rerun save:`` (issue 5).

Plans once, then runs the whole task on the in-process simulator (simulated time, as fast as it
computes) without sinks and with the Rerun sink saving to a temporary .rrd, ``--repeat`` times
each, alternating. Prints the median real-time factor (simulated seconds / wall seconds), the
logging cost per tick and the file size. A benchmark, not a test: nothing is asserted.

    .venv/bin/python bench/bench_rerun.py [--repeat N] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import rerun as rr

from myarm_hil.app import viz
from myarm_hil.backend import SimClock
from myarm_hil.config import load_robot, load_scene, load_supervisor
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.planner import make_plan


def run_once(model: Any, scene: Any, cfg: Any, plan: Any, rrd: Path | None) -> tuple[float, int, float]:
    """(wall seconds, ticks, simulated seconds) of one run, logging to ``rrd`` if given."""
    sinks: list[Any] = []
    recording = None
    on_transition = None
    t0 = time.perf_counter()
    if rrd is not None:
        recording, _ = viz.open_recording(f"save:{rrd}", viz.blueprint([""], model))
        sink = viz.RerunSink(recording, model, scene, cfg, plan)
        sinks.append(sink)
        on_transition = sink.on_transition
    clock = SimClock()
    with KinematicSim(model, clock=clock) as sim:
        result = Supervisor(
            sim, model, scene, cfg, plan, clock=clock, sinks=sinks, on_transition=on_transition
        ).run()
    if recording is not None:
        sink.finish()
        viz.close_recording(recording)  # a complete file is part of the cost
    wall = time.perf_counter() - t0
    assert result.result == "done", result.fault
    return wall, result.ticks, result.sim_time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    model, scene, cfg = load_robot(), load_scene(), load_supervisor()
    plan = make_plan(model, scene, cfg)
    off: list[float] = []
    on: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "run.rrd"
        run_once(model, scene, cfg, plan, None)  # warm-up (imports, caches)
        run_once(model, scene, cfg, plan, rrd)
        for _ in range(args.repeat):
            wall, ticks, sim_time = run_once(model, scene, cfg, plan, None)
            off.append(wall)
            wall, _, _ = run_once(model, scene, cfg, plan, rrd)
            on.append(wall)
        size = os.path.getsize(rrd)
    w_off, w_on = statistics.median(off), statistics.median(on)
    out = {
        "python": platform.python_version(),
        "rerun_sdk": rr.__version__,
        "cpus": os.cpu_count(),
        "ticks": ticks,
        "sim_time_s": sim_time,
        "headless": {"wall_s": w_off, "real_time_factor": sim_time / w_off},
        "rerun_save": {"wall_s": w_on, "real_time_factor": sim_time / w_on, "rrd_bytes": size},
        "logging_ms_per_tick": 1000 * (w_on - w_off) / ticks,
        "ratio": w_on / w_off,
    }
    print(
        f"python {out['python']}, rerun-sdk {out['rerun_sdk']}, {out['cpus']} CPUs; "
        f"{ticks} ticks, {sim_time:.2f} s simulated"
    )
    print(f"{'run':<22} {'wall s':>8} {'real-time factor':>17}")
    print(f"{'headless':<22} {w_off:8.3f} {sim_time / w_off:17.1f}")
    print(f"{'--rerun save:':<22} {w_on:8.3f} {sim_time / w_on:17.1f}")
    print(
        f"logging costs {out['logging_ms_per_tick']:.3f} ms per tick ({out['ratio']:.2f}x the headless run); "
        f".rrd {size / 1e6:.2f} MB"
    )
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
