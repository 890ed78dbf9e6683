"""Tick time of the supervisor loop with Zenoh publishing on and off (issue 4).

Runs the whole task on the in-process simulator (simulated time, as fast as it computes) three
ways: no sinks; the Zenoh telemetry sink publishing every tick to a subscriber in a second
session on loopback; the same with the subscriber gone. Prints the median and p99 tick times
and the ratio to the run without publishing. A benchmark, not a test: nothing is asserted.

    .venv/bin/python bench/bench_telemetry.py [--json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import socket
import statistics
import sys
import time
from typing import Any

import zenoh

from myarm_hil.app.telemetry import Telemetry, zenoh_config
from myarm_hil.backend import SimClock
from myarm_hil.config import load_robot, load_scene, load_supervisor
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.records import TickRecord


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def timed_run(model: Any, scene: Any, cfg: Any, plan: Any, sinks: list[Any]) -> list[float]:
    """Wall time of each tick [s] (between successive sink calls)."""
    stamps: list[float] = []

    def stamp(_rec: TickRecord) -> None:
        stamps.append(time.perf_counter())

    clock = SimClock()
    with KinematicSim(model, clock=clock) as sim:
        result = Supervisor(sim, model, scene, cfg, plan, clock=clock, sinks=[*sinks, stamp]).run()
    assert result.result == "done", result.fault
    return [b - a for a, b in itertools.pairwise(stamps)]


def summary(ticks: list[float]) -> dict[str, float]:
    s = sorted(ticks)
    return {
        "ticks": len(s),
        "median_ms": 1000 * statistics.median(s),
        "p99_ms": 1000 * s[int(0.99 * (len(s) - 1))],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    model, scene, cfg = load_robot(), load_scene(), load_supervisor()
    plan = make_plan(model, scene, cfg)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    results: dict[str, dict[str, float]] = {}
    results["no publishing"] = summary(timed_run(model, scene, cfg, plan, []))
    with (
        zenoh.open(zenoh_config(listen=[endpoint])) as pub_s,
        zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as sub_s,
    ):
        received = [0]
        sub = sub_s.declare_subscriber(
            "myarm/bench/state", lambda _s: received.__setitem__(0, received[0] + 1)
        )
        telemetry = Telemetry(pub_s, "bench")
        time.sleep(0.5)
        results["publishing, one subscriber"] = summary(timed_run(model, scene, cfg, plan, [telemetry.sink]))
        time.sleep(0.3)
        sub.undeclare()  # type: ignore[no-untyped-call]
        time.sleep(0.3)
        results["publishing, no subscriber"] = summary(timed_run(model, scene, cfg, plan, [telemetry.sink]))
        telemetry.close()
    base = results["no publishing"]["median_ms"]
    n = results["no publishing"]["ticks"]
    print(f"python {sys.version.split()[0]}, eclipse-zenoh, {n} ticks per run")
    print(f"{'run':<30} {'median ms':>10} {'p99 ms':>8} {'ratio':>7}")
    for name, r in results.items():
        print(f"{name:<30} {r['median_ms']:10.3f} {r['p99_ms']:8.3f} {r['median_ms'] / base:7.2f}")
    print(f"state samples received by the subscriber: {received[0]}")
    if args.json:
        print(json.dumps({"runs": results, "received": received[0]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
