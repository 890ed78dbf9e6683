"""Benchmarks side by side with the reference libraries, all in this process: ``python -m bench``.

Rows: FK, space Jacobian and FK + Jacobian per call (ours, modern_robotics, pinocchio); batched
FK of 10 000 configurations (ours in one call, pinocchio in a loop); IK over 1 000 random
reachable poses (ours, modern_robotics' IKinSpace); plan time; one supervisor tick on sim://
(median, p99, max); the task's real-time factor headless, with the Zenoh publisher and with
``--rerun save:``; the serial driver's read + write cycles against the emulator, as a share of
the 115200-baud wire limit and against pymycobot. Each target of issue 7 is printed with its
verdict. A benchmark, not a test: nothing fails on a number.

    python -m bench [--quick] [--json] [--skip driver,rerun,...] [--instructions]

``--instructions`` adds instructions counted by valgrind (``bench/instructions.py``): per tick,
of one warm plan and of one IK call (several minutes): unlike times, they do not move with the
host's load.

The reference libraries are optional (``pip install -e '.[bench]'``): a missing one is a
skipped column, never an error.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
from typing import Any

import numpy as np

from bench import instructions, kinematics, loop
from myarm_hil.config import load_robot, load_scene, load_supervisor

SECTIONS = ("kinematics", "batch", "ik", "loop", "zenoh", "rerun", "driver")


def machine() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return {
        "date": datetime.date.today().isoformat(),
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def driver_row(quick: bool) -> dict[str, Any]:
    from bench import bench_driver as bd

    if kinematics.optional("pymycobot") is None:
        return {"skipped": "pymycobot is not installed (pip install -e '.[bench]')"}
    s = bd.QUICK if quick else bd.DEFAULT
    model = load_robot()
    ours = bd.rate_ours(model, s, query_delay=0.0, motion_ack=False)
    theirs = bd.rate_vendor(model, s, query_delay=0.0, motion_ack=False, motion="radians")
    return {
        "ours_cycles_per_s": ours.hz,
        "wire_limit_cycles_per_s": bd.WIRE_LIMIT_HZ,
        "share_of_wire_limit": ours.hz / bd.WIRE_LIMIT_HZ,
        "pymycobot_cycles_per_s": theirs.hz,
        "vs_pymycobot": ours.hz / theirs.hz,
        "cycle_bytes": bd.CYCLE_BYTES,
    }


def ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else a / b


def verdicts(r: dict[str, Any]) -> list[tuple[str, float | None, str, bool | None]]:
    """(target, measured, bound, met) for each Done-when line of issue 7."""
    out: list[tuple[str, float | None, str, bool | None]] = []

    def add(name: str, value: float | None, bound: str, ok: bool | None) -> None:
        out.append((name, value, bound, ok if value is not None else None))

    k = r.get("kinematics")
    if k:
        fkj = k["fk_jacobian"]
        mr_x = ratio(fkj.get("modern_robotics"), fkj["ours"])
        pin_x = ratio(fkj["ours"], fkj.get("pinocchio"))
        add("FK+J speed-up over modern_robotics", mr_x, "≥ 30×", mr_x is not None and mr_x >= 30)
        add("FK+J time / pinocchio's", pin_x, "≤ 10×", pin_x is not None and pin_x <= 10)
    b = r.get("batch")
    if b:
        x = ratio(b["configs_per_s"]["ours_batched"], b["configs_per_s"].get("pinocchio_loop"))
        add("batched FK throughput / pinocchio per-call", x, "≥ 1×", x is not None and x >= 1)
    ik = r.get("ik")
    if ik:
        x = ratio(ik.get("modern_robotics", {}).get("median_ms"), ik["ours"]["median_ms"])
        add("IK median speed-up over modern_robotics", x, "≥ 10×", x is not None and x >= 10)
        s = ik["ours"]["success"]
        add("IK success", 100 * s, "≥ 99.5 %", s >= 0.995)
    lp = r.get("loop")
    if lp:
        add("tick p99 [µs]", lp["p99_us"], "≤ 200", lp["p99_us"] <= 200)
        add("headless real-time factor", lp["rtf_headless"], "≥ 200", lp["rtf_headless"] >= 200)
    pi = r.get("plan_instructions")
    if pi and not isinstance(pi["plan"], dict):  # issue 17
        add("plan instructions [G]", pi["plan"] / 1e9, "≤ 1.0", pi["plan"] <= 1e9)
        ins = r.get("instructions")
        if ins and "per_tick" in ins:
            # The planner's own work, the plan less its one dry run (the task's ticks at the
            # tick's cost), against what the 1.0 G bound leaves it at this tick.
            run = ins["per_tick"] * ins["ticks"]
            own, left = pi["plan"] - run, 1e9 - run
            add("plan less one task run [G]", own / 1e9, f"≤ {left / 1e9:.2f}", own <= left)
        fast = pi.get("plan_fast")
        if fast is not None and not isinstance(fast, dict):
            x = fast / pi["plan"]
            add(f"plan at {instructions.FAST_RATE_HZ:g} Hz / plan", x, "≤ 5×", x <= 5.0)
    d = r.get("driver")
    if d and "share_of_wire_limit" in d:
        share = d["share_of_wire_limit"]
        add("driver cycles / wire limit [%]", 100 * share, "≥ 80 %", share >= 0.8)
    return out


def fmt(x: float | None, digits: int = 1) -> str:
    return "—" if x is None else f"{x:,.{digits}f}"


def report(r: dict[str, Any]) -> str:
    m = r["machine"]
    lines = [
        f"myarm-hil bench, {m['date']}, {m['cpu']} ({m['cpus']} CPUs), "
        f"Python {m['python']}, numpy {m['numpy']}",
        "reference libraries: " + ", ".join(f"{k} {v or 'not installed'}" for k, v in r["versions"].items()),
        "",
    ]
    k = r.get("kinematics")
    if k:
        lines.append(f"per call [µs], best of {k['rounds']} rounds over {k['configurations']} random q")
        lines.append(
            f"  {'':<14}{'ours':>10}{'modern_robotics':>17}{'pinocchio':>11}{'MR/ours':>9}{'ours/pin':>10}"
        )
        for row in ("fk", "jacobian", "fk_jacobian"):
            v = k[row]
            lines.append(
                f"  {row:<14}{fmt(v['ours'], 2):>10}{fmt(v.get('modern_robotics'), 1):>17}"
                f"{fmt(v.get('pinocchio'), 2):>11}{fmt(ratio(v.get('modern_robotics'), v['ours'])):>8}×"
                f"{fmt(ratio(v['ours'], v.get('pinocchio'))):>9}×"
            )
        diffs = ", ".join(f"{lib} {d:.1e}" for lib, d in k["max_abs_difference"].items())
        lines.append(f"  results cross-checked, largest |difference|: {diffs or 'no reference library'}")
        lines.append("")
    b = r.get("batch")
    if b:
        c = b["configs_per_s"]
        lines.append(
            f"batched FK of {b['configurations']:,} configurations: ours {fmt(c['ours_batched'], 0)}/s, "
            f"pinocchio in a loop {fmt(c.get('pinocchio_loop'), 0)}/s "
            f"({fmt(ratio(c['ours_batched'], c.get('pinocchio_loop')))}×)"
        )
        lines.append("")
    ik = r.get("ik")
    if ik:
        o, t = ik["ours"], ik.get("modern_robotics")
        lines.append(
            f"IK over {ik['poses']} random reachable poses, tolerance {ik['tolerance']:g}, seed: home"
        )
        lines.append(
            f"  ours             median {o['median_ms']:.3f} ms, p99 {o['p99_ms']:.2f} ms, "
            f"success {100 * o['success']:.1f} % (within the joint limits)"
        )
        if t:
            lines.append(
                f"  modern_robotics  median {t['median_ms']:.3f} ms, p99 {t['p99_ms']:.2f} ms, "
                f"converged {100 * t['success']:.1f} %, "
                f"within the joint limits {100 * t['within_limits']:.1f} %"
            )
        lines.append("")
    if "plan" in r:
        lines.append(f"plan (make_plan, the default task): median {r['plan']['median_s']:.2f} s")
    lp = r.get("loop")
    if lp:
        lines.append(
            f"one tick on sim:// ({lp['ticks']} ticks): median {lp['median_us']:.0f} µs, "
            f"p99 {lp['p99_us']:.0f} µs, max {lp['max_us']:.0f} µs"
        )
        lines.append(f"task real-time factor: headless {lp['rtf_headless']:.0f}")
    ins = r.get("instructions")
    if ins:
        if "skipped" in ins:
            lines.append(f"  instructions per tick: {ins['skipped']}")
        else:
            per_tick = ins["per_tick"]
            rate = f", {per_tick / lp['median_us']:,.0f} per µs at this run's median" if lp else ""
            lines.append(
                f"  instructions per tick (callgrind, {ins['ticks']} ticks): {per_tick / 1e3:,.0f} k"
                f"{rate}; a 200 µs tick needs {per_tick / 200:,.0f} per µs"
            )
    pi = r.get("plan_instructions")
    if pi:
        for key, what in (
            ("plan", "plan (make_plan, warm)"),
            ("plan_fast", f"plan at {instructions.FAST_RATE_HZ:g} Hz"),
            ("ik_per_call", "one ik call (its defaults)"),
        ):
            v = pi[key]
            text = v["skipped"] if isinstance(v, dict) else f"{v / 1e6:,.1f} M"
            lines.append(f"  instructions of {what}: {text}")
    z = r.get("zenoh")
    if z:
        lines.append(
            f"  with the Zenoh publisher (one subscriber): {z['rtf']:.0f} "
            f"({z['states_received']} states received)"
        )
    rr = r.get("rerun")
    if rr:
        lines.append(
            f"  with --rerun save: {fmt(rr.get('rtf'), 0)}"
            + (f" ({rr['skipped']})" if "skipped" in rr else "")
        )
    d = r.get("driver")
    if d:
        lines.append("")
        if "skipped" in d:
            lines.append(f"driver: {d['skipped']}")
        else:
            lines.append(
                f"driver read+write cycles on the emulator (no delay): {d['ours_cycles_per_s']:.0f}/s = "
                f"{100 * d['share_of_wire_limit']:.0f} % of the 115200-baud wire limit "
                f"({d['wire_limit_cycles_per_s']:.1f}/s for {d['cycle_bytes']} bytes); "
                f"pymycobot {d['pymycobot_cycles_per_s']:.0f}/s ({d['vs_pymycobot']:.2f}×)"
            )
    lines += ["", "targets (issues 7 and 17)"]
    for name, value, bound, ok in r["verdicts"]:
        mark = "—" if ok is None else ("met" if ok else "NOT MET")
        digits = 2 if name.endswith("[G]") else 1  # a bound of 0.5 G needs its hundredths
        lines.append(f"  {name:<45}{fmt(value, digits):>10}  {bound:<9}{mark}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples (about a minute instead of several)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (after the table)")
    ap.add_argument("--skip", default="", help=f"comma-separated sections to skip: {', '.join(SECTIONS)}")
    ap.add_argument(
        "--instructions",
        action="store_true",
        help="also count instructions with valgrind: per tick, plan, IK call (minutes)",
    )
    args = ap.parse_args(argv)
    skip = {s for s in args.skip.split(",") if s}
    unknown = skip - set(SECTIONS)
    if unknown:
        ap.error(f"--skip: unknown section(s) {', '.join(sorted(unknown))}; allowed: {', '.join(SECTIONS)}")
    quick = args.quick
    model, scene, cfg = load_robot(), load_scene(), load_supervisor()
    libs = kinematics.Libraries.load(model)
    r: dict[str, Any] = {"machine": machine(), "versions": libs.versions(), "quick": quick}
    if "kinematics" not in skip:
        r["kinematics"] = kinematics.kinematics_rows(
            libs, n_q=100 if quick else 300, rounds=3 if quick else 7
        )
    if "batch" not in skip:
        r["batch"] = kinematics.batch_row(libs, m=10_000, rounds=3 if quick else 5)
    if "ik" not in skip:
        r["ik"] = kinematics.ik_row(libs, n_poses=200 if quick else 1000)
    if not {"loop", "zenoh", "rerun"} <= skip:  # each of these runs the planned task
        plan, r["plan"] = loop.plan_row(model, scene, cfg, repeat=1 if quick else 3)
        if "loop" not in skip:
            r["loop"] = loop.tick_row(model, scene, cfg, plan, runs=3 if quick else 10)
        if args.instructions:
            r["instructions"] = instructions.instructions_row(plan)
            r["plan_instructions"] = instructions.plan_instructions_row()
        if "zenoh" not in skip:
            r["zenoh"] = loop.zenoh_rtf(model, scene, cfg, plan, runs=1 if quick else 3)
        if "rerun" not in skip:
            r["rerun"] = loop.rerun_rtf(model, scene, cfg, plan, runs=1 if quick else 3)
    if "driver" not in skip:
        r["driver"] = driver_row(quick)
    r["verdicts"] = verdicts(r)
    print(report(r))
    if args.json:
        print(json.dumps(r, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
