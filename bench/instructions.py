"""Instructions per supervisor tick, counted by valgrind's callgrind: ``python -m bench --instructions``.

A tick's time on a shared virtual machine moves with the host (the same code measured 229 µs
median in one hour and 480–500 µs in another on this project's machine); the instructions it
executes do not. The count is (Ir of 3 runs − Ir of 1 run) / 2 / ticks: process start-up,
imports and the plan cancel out, and what is left is the ticks (with their sim:// backend and
recorder). The plan is made in this process and handed to the child as a pickle, so the child
under valgrind (about 50× slower) only runs the task.

Run as a module, it is that child: ``python -m bench.instructions PLAN.pkl RUNS``.
"""

from __future__ import annotations

import pickle
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from myarm_hil.backend import SimClock
from myarm_hil.config import load_robot, load_scene, load_supervisor
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan

_TOTALS = re.compile(r"^(?:summary|totals):\s+(\d+)", re.MULTILINE)


def instructions_row(plan: Plan) -> dict[str, Any]:
    """The count for ``plan``, made from the default files (the child loads those)."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        return {"skipped": "valgrind is not installed (apt install valgrind)"}
    counts: dict[int, int] = {}
    ticks = 0
    with tempfile.TemporaryDirectory() as tmp:
        plan_file = Path(tmp) / "plan.pkl"
        plan_file.write_bytes(pickle.dumps(plan))
        for runs in (1, 3):
            out = Path(tmp) / f"callgrind.{runs}"
            done = subprocess.run(
                [
                    valgrind,
                    "--tool=callgrind",
                    f"--callgrind-out-file={out}",
                    sys.executable,
                    "-m",
                    "bench.instructions",
                    str(plan_file),
                    str(runs),
                ],
                capture_output=True,
                text=True,
                timeout=1800,
                check=False,
            )
            if done.returncode != 0:
                return {"skipped": f"valgrind run failed: {done.stderr.strip().splitlines()[-1:]}"}
            ticks = int(done.stdout.split()[-1])
            found = _TOTALS.search(out.read_text(encoding="utf-8", errors="replace"))
            if found is None:
                return {"skipped": "no instruction total in callgrind's output"}
            counts[runs] = int(found.group(1))
    return {"ticks": ticks, "per_tick": (counts[3] - counts[1]) / 2 / ticks}


def _child(plan_file: str, runs: int) -> int:
    model, scene, cfg = load_robot(), load_scene(), load_supervisor()
    plan = pickle.loads(Path(plan_file).read_bytes())  # our own file, just written
    ticks = 0
    for _ in range(runs):
        clock = SimClock()
        with KinematicSim(model, clock=clock) as sim:
            result = Supervisor(sim, model, scene, cfg, plan, clock=clock).run()
        if result.result != "done":
            raise RuntimeError(f"the task did not finish: {result.fault}")
        ticks = result.ticks
    sys.stdout.write(f"{ticks}\n")
    return 0


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1], int(sys.argv[2])))
