"""Command line: ``myarm-hil run | plan``.

Every failure the user can fix (a bad file, an unreachable scene, an unknown backend) ends in
one line ``myarm-hil: error: ...`` and exit code 2, never a traceback. ``run`` exits 0 only
when the task is done; a fault exits 1.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from myarm_hil import __version__
from myarm_hil.backend import Clock, SimClock, WallClock, in_process, open_backend
from myarm_hil.config import (
    DEFAULT_ROBOT,
    DEFAULT_SCENE,
    DEFAULT_SUPERVISOR,
    SceneConfig,
    SupervisorConfig,
    load_robot,
    load_scene,
    load_supervisor,
    shipped_files,
)
from myarm_hil.errors import ArmError, PlanError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import log3
from myarm_hil.supervisor.fsm import Transition
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.records import RunResult, TickRecord

EXIT_INTERRUPTED = 130  # Ctrl-C, during planning or motion alike (128 + SIGINT, as shells report it)
RERUN_HELP = "show it in Rerun: save:PATH.rrd, spawn, connect[:URL] or serve (web viewer)"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="myarm-hil", description="myArm 300 Pi driver and supervisor")
    p.add_argument("--version", action="version", version=f"myarm-hil {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML")
        sp.add_argument("--scene", type=Path, default=DEFAULT_SCENE, help="scene TOML")
        sp.add_argument("--config", type=Path, default=DEFAULT_SUPERVISOR, help="supervisor TOML")
        sp.add_argument(
            "--rate",
            type=float,
            default=None,
            metavar="HZ",
            help="control rate (overrides the config)",
        )
        sp.add_argument(
            "--json", action="store_true", help="print one JSON object as the last line of stdout"
        )

    run = sub.add_parser("run", help="run the pick-and-place task once")
    common(run)
    run.add_argument("--backend", default="sim://", metavar="URL", help="backend URL (default sim://)")
    run.add_argument("--realtime", action="store_true", help="pace the simulator in wall-clock time")
    run.add_argument("--rerun", default=None, metavar="SPEC", help=RERUN_HELP)
    run.add_argument(
        "--plots", type=Path, default=None, metavar="DIR", help="write the report's figures as PNG files here"
    )

    plan = sub.add_parser("plan", help="validate the plan and print the waypoint table")
    common(plan)
    plan.add_argument(
        "--start",
        default="home",
        metavar="Q",
        help="start configuration: home, zero or degrees d1,...,d7",
    )

    check = sub.add_parser("check", help="bring-up report of an arm behind our driver")
    check.add_argument("--backend", required=True, metavar="URL", help="serial:///dev/ttyAMA0 or emulator://")
    check.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML")
    check.add_argument("--move", action="store_true", help="also wiggle the wrist joint ±2° at low speed")
    check.add_argument("--json", action="store_true", help="print the report as one JSON object")
    serve = sub.add_parser("serve", help="run as a service: hold the arm, publish on Zenoh, obey commands")
    common(serve)
    serve.add_argument("--backend", default="sim://", metavar="URL", help="backend URL (default sim://)")
    serve.add_argument("--robot-id", default="arm1", metavar="ID", help="the robot's name in key expressions")
    serve.add_argument(
        "--zenoh", default=None, metavar="FILE", help="Zenoh JSON5 config (overrides the defaults)"
    )
    serve.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="listen endpoint (default tcp/127.0.0.1:7447; repeatable)",
    )
    serve.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="peer/router to connect to"
    )
    serve.add_argument(
        "--fast", action="store_true", help="sim:// only: simulated time, as fast as it computes"
    )
    serve.add_argument("--rerun", default=None, metavar="SPEC", help=RERUN_HELP)
    serve.add_argument(
        "--journal",
        type=Path,
        default=None,
        metavar="FILE",
        help="what ran and how it ended (default $XDG_STATE_HOME/myarm-hil/ID.json)",
    )
    serve.add_argument(
        "--insecure",
        action="store_true",
        help="allow listening beyond loopback without authentication (anyone who reaches it may command)",
    )
    mon = sub.add_parser("monitor", help="watch robots on a Zenoh network; report lost supervisors")
    who = mon.add_mutually_exclusive_group()
    who.add_argument("--robot-id", default=None, metavar="ID", help="one robot (default: all)")
    who.add_argument("--all", action="store_true", help="every robot (the default)")
    mon.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="peer/router to connect to"
    )
    mon.add_argument("--zenoh", default=None, metavar="FILE", help="Zenoh JSON5 config")
    mon.add_argument(
        "--send", default=None, metavar="CMD", help="send one command (needs --robot-id), print the reply"
    )
    mon.add_argument("--payload", default="{}", metavar="JSON", help="payload of --send")
    mon.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    mon.add_argument(
        "--lost-after", type=float, default=0.3, metavar="S", help="heartbeat silence that means lost"
    )
    mon.add_argument("--rerun", default=None, metavar="SPEC", help=RERUN_HELP + " (robots/<id>/...)")
    mon.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML (for --rerun)")
    mon.add_argument("--scene", type=Path, default=DEFAULT_SCENE, help="scene TOML (for --rerun)")
    mon.add_argument("--config", type=Path, default=DEFAULT_SUPERVISOR, help="supervisor TOML (for --rerun)")
    files = sub.add_parser("files", help="list the shipped robot, scene and deployment files, or copy them")
    files.add_argument(
        "--copy", type=Path, default=None, metavar="DIR", help="copy them into DIR to edit (never overwrites)"
    )
    # Parsed by the emulator itself (see `myarm-hil emulate --help`); listed here for --help.
    sub.add_parser("emulate", help="firmware emulator on a pty or a TCP port", add_help=False)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["emulate"]:
        from myarm_hil.cli_emulate import main as emulate_main

        return int(emulate_main(argv[1:]))
    args = _parser().parse_args(argv)
    if args.command == "monitor":
        from myarm_hil.cli_service import monitor_command

        return _guarded(args, lambda: monitor_command(args))
    if args.command == "check":
        return _guarded(args, lambda: _check(args))
    if args.command == "files":
        return _guarded(args, lambda: _files(args.copy))
    try:
        model = load_robot(args.robot)
        scene = load_scene(args.scene)
        cfg = load_supervisor(args.config, rate_hz=args.rate)
        if args.command == "plan":
            return _plan(args, model, scene, cfg)
        if args.command == "serve":
            from myarm_hil.cli_service import serve_command

            return serve_command(args, model, scene, cfg)
        return _run(args, model, scene, cfg)
    except PlanError as exc:
        print(f"myarm-hil: plan refused: {exc}", file=sys.stderr)
        if args.json:
            print(json.dumps({"result": "infeasible", "where": exc.where, "reason": exc.reason}))
        return 2
    except ArmError as exc:
        print(f"myarm-hil: error: {exc}", file=sys.stderr)
        if args.json:
            print(json.dumps({"result": "error", "error": str(exc)}))
        return 2
    except KeyboardInterrupt:
        # Before the motion (planning, connecting) or after it: nothing is moving.
        print("myarm-hil: interrupted", file=sys.stderr)
        if getattr(args, "json", False):
            print(json.dumps({"result": "interrupted"}))
        return EXIT_INTERRUPTED


def _guarded(args: argparse.Namespace, body: Callable[[], int]) -> int:
    try:
        return body()
    except ArmError as exc:
        print(f"myarm-hil: error: {exc}", file=sys.stderr)
        if getattr(args, "json", False):
            print(json.dumps({"result": "error", "error": str(exc)}))
        return 2


def _files(copy_to: Path | None) -> int:
    shipped = shipped_files()
    if copy_to is None:
        for path in shipped:
            print(path)
        return 0
    # Check everything before writing anything: a refused copy leaves DIR as it was.
    clash = [copy_to / p.name for p in shipped if (copy_to / p.name).exists()]
    if clash:
        raise ArmError(f"{clash[0]} exists: copy into an empty folder, or move it away first")
    if copy_to.exists() and not copy_to.is_dir():
        raise ArmError(f"{copy_to} is not a folder: give a folder to copy the files into")
    try:
        copy_to.mkdir(parents=True, exist_ok=True)
        for path in shipped:
            shutil.copyfile(path, copy_to / path.name)
    except OSError as exc:
        raise ArmError(f"cannot copy into {copy_to}: {exc.strerror}") from None
    print(f"copied {len(shipped)} files into {copy_to}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from myarm_hil.driver.backend import MyArmBackend
    from myarm_hil.driver.bringup import bring_up_report

    model = load_robot(args.robot)
    backend = open_backend(args.backend, model=model, clock=WallClock())
    if not isinstance(backend, MyArmBackend):
        raise ArmError(
            f"check talks to an arm through our driver (serial:// or emulator://), not {args.backend}"
        )
    with backend:
        report = bring_up_report(backend, move=args.move)
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"backend       {report['backend']}")
    print(
        f"firmware      {report['system_version']}, powered {report['powered']}, "
        f"fresh mode {report['fresh_mode']}"
    )
    rt = report["round_trip_ms"]
    print(
        f"read rate     {report['read_rate_hz']:.1f} Hz "
        f"(round trip median {rt['median']:.1f} ms, max {rt['max']:.1f} ms)"
    )
    print("joint limits  firmware / config / used (deg)")
    for row in report["joint_limits_deg"]:
        print(f"  J{row['joint']}  {row['firmware']}  {row['config']}  {row['used']}")
    print(f"servos        {report['servos']}")
    if "wiggle" in report:
        w = report["wiggle"]
        head = f"wiggle        J{w['joint']} ±{w['amplitude_deg']:g}° at {w['speed_percent']} %"
        if "error" in w:
            print(f"{head}: {w['error']}")
        else:
            print(
                f"{head}: {w['speed_deg_s']:.2f} ± {w['speed_uncertainty_deg_s']:.2f} °/s, implied full "
                f"speed {w['implied_full_speed_deg_s']:.1f} "
                f"± {w['implied_full_speed_uncertainty_deg_s']:.1f} °/s"
            )
            print(
                f"              {w['samples_used']} of {w['samples']} readings, {w['sweeps']} sweeps: "
                f"{w['method']}"
            )
    return 0


def _start_q(spec: str, model: ArmModel) -> np.ndarray:
    if spec == "home":
        return model.home_q.copy()
    if spec == "zero":
        return np.zeros(model.n)
    try:
        q = np.radians([float(x) for x in spec.split(",")])
    except ValueError:
        raise PlanError("--start", f"{spec!r}: use home, zero or {model.n} comma-separated degrees") from None
    if q.shape != (model.n,):
        raise PlanError("--start", f"{spec!r}: needs {model.n} comma-separated degrees")
    return np.asarray(q)


def _plan(args: argparse.Namespace, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> int:
    err = sys.stderr
    plan = make_plan(
        model, scene, cfg, _start_q(args.start, model), progress=lambda m: print(f"  {m}", file=err)
    )
    if args.json:
        print(json.dumps(_plan_json(plan, model)))
        return 0
    print(f"plan for {model.name} ({Path(model.source).name}) in {Path(scene.source).name}: feasible")
    print(
        f"{'waypoint':<11} {'x':>7} {'y':>7} {'z':>7}  {'rotation (axis·angle, deg)':<27} "
        f"{'IK solution q (deg)':<52} {'margin':>7} {'cond':>6}"
    )
    for w in plan.waypoints:
        rv = np.degrees(log3(w.T[:3, :3]))
        q = " ".join(f"{x:6.1f}" for x in np.degrees(w.q))
        print(
            f"{w.name:<11} {w.T[0, 3]:7.3f} {w.T[1, 3]:7.3f} {w.T[2, 3]:7.3f}  "
            f"[{rv[0]:7.1f} {rv[1]:7.1f} {rv[2]:7.1f}]   {q:<52} {math.degrees(w.margin):6.1f}° {w.cond:6.1f}"
        )
    for note in plan.notes:
        print(f"- {note}")
    print(f"motion time {plan.duration:.1f} s at {cfg.rate_hz:g} Hz")
    return 0


def _plan_json(plan: Plan, model: ArmModel) -> dict[str, object]:
    return {
        "result": "feasible",
        "robot": model.name,
        "insertion_depth_m": plan.task.depth,
        "grasp_yaw_deg": math.degrees(plan.task.grasp_yaw),
        "place_yaw_deg": math.degrees(plan.task.place_yaw),
        "cube_goal_position_m": [float(x) for x in plan.task.T_s_cube_goal[:3, 3]],
        "duration_s": plan.duration,
        "waypoints": [
            {
                "name": w.name,
                "position_m": [float(x) for x in w.T[:3, 3]],
                "rotation_vector_rad": [float(x) for x in log3(w.T[:3, :3])],
                "q_rad": [float(x) for x in w.q],
                "margin_rad": w.margin,
                "cond": w.cond,
            }
            for w in plan.waypoints
        ],
        "notes": list(plan.notes),
    }


class _CtrlC:
    """SIGINT during the motion: the first a controlled stop (the same ramp as ``serve``'s
    ``stop``), the second an immediate hold. The handler only sets flags; the loop acts on them at
    its next tick, and a sink reports them."""

    def __init__(self, cfg: SupervisorConfig, out: TextIO) -> None:
        self.sup: Supervisor | None = None  # set once made: its sinks include ``tell``
        self.cfg = cfg
        self.out = out
        self.count = 0
        self._told = 0
        self._previous: Any = None

    def __enter__(self) -> _CtrlC:
        self._previous = signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.signal(signal.SIGINT, self._previous)

    def _on_sigint(self, _signum: int, _frame: object) -> None:
        self.count += 1
        if self.sup is not None:
            self.sup.request_stop(immediate=self.count > 1)

    def tell(self, _rec: TickRecord | None = None) -> None:
        if self._told < self.count:
            self._told = self.count
            what = (
                "holding the arm now"
                if self.count > 1
                else f"stopping: slowing down along the path over {self.cfg.pause_ramp:g} s "
                "(Ctrl-C again to hold at once)"
            )
            print(f"  interrupted: {what}", file=self.out, flush=True)


def _check_outputs(args: argparse.Namespace) -> None:
    """Refuse a bad --rerun or --plots before the arm moves or the plan is made."""
    if args.rerun:
        from myarm_hil.supervisor import viz

        viz.check_spec(args.rerun)
    if args.plots is not None:
        from myarm_hil.supervisor.figures import require_matplotlib

        require_matplotlib()
        if args.plots.exists() and not args.plots.is_dir():
            raise ArmError(f"--plots {args.plots}: exists and is not a folder; give a folder for the figures")
        try:
            args.plots.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ArmError(f"--plots {args.plots}: the folder cannot be made ({exc.strerror})") from None
        if not os.access(args.plots, os.W_OK):
            raise ArmError(f"--plots {args.plots}: the folder is not writable")


def _run(args: argparse.Namespace, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> int:
    clock: Clock = WallClock() if (args.realtime or not in_process(args.backend)) else SimClock()
    # With --json, stdout carries only the JSON line: progress goes to stderr.
    out = sys.stderr if args.json else sys.stdout
    _check_outputs(args)
    backend = open_backend(args.backend, model=model, clock=clock)
    recording = None
    viewer_reached = True
    with backend:
        try:
            if args.rerun:
                recording = open_rerun(args.rerun, [""], model)
            q_start = backend.read().q
            print(
                f"planning on {model.name} from q = {np.round(np.degrees(q_start), 1).tolist()} deg",
                file=out,
            )
            plan = make_plan(model, scene, cfg, q_start, progress=lambda m: print(f"  {m}", file=out))
            t_motion: list[float] = []  # the first transition's time: printed times count from it

            def on_transition(tr: Transition) -> None:
                if not t_motion:
                    t_motion.append(tr.t)
                print(
                    f"  {tr.t - t_motion[0]:7.2f} s  {tr.source.value} -> {tr.target.value}"
                    + (f"  ({tr.detail})" if tr.detail else ""),
                    file=out,
                    flush=True,
                )

            sinks: list[Callable[[TickRecord], None]] = []
            listeners = [on_transition]
            records: list[TickRecord] = []
            if args.plots is not None:
                sinks.append(records.append)
            if recording is not None:
                from myarm_hil.supervisor import viz

                rerun_sink = viz.RerunSink(recording, model, scene, cfg, plan)
                sinks.append(rerun_sink)
                listeners.append(rerun_sink.on_transition)

            def on_any_transition(tr: Transition) -> None:
                for listener in listeners:
                    listener(tr)

            ctrl_c = _CtrlC(cfg, out)
            sinks.append(ctrl_c.tell)
            sup = Supervisor(
                backend, model, scene, cfg, plan, clock=clock, sinks=sinks, on_transition=on_any_transition
            )
            ctrl_c.sup = sup
            with ctrl_c:
                result = sup.run()
            ctrl_c.tell()  # a hold at once ends the loop before a tick could tell it
            if recording is not None:
                rerun_sink.finish()
        finally:
            if recording is not None:
                from myarm_hil.supervisor import viz

                viewer_reached = viz.close_recording(recording, timeout_s=viz.flush_timeout(args.rerun))
        # Backends that can say what their link saw (serial://, emulator://) add it.
        report = backend.report() if hasattr(backend, "report") else None
    if not viewer_reached:
        print(
            f"myarm-hil: warning: --rerun {args.rerun}: the viewer did not take the recording within "
            f"{viz.FLUSH_TIMEOUT_S:g} s; not waiting for it",
            file=sys.stderr,
            flush=True,
        )
    if args.plots is not None:
        from myarm_hil.supervisor.figures import write_figures

        written = write_figures(
            args.plots,
            records,
            plan,
            model,
            cfg,
            scene=scene,
            backend=result.backend,
            final_state=sup.fsm.state,
        )
        print(f"figures: {len(written)} PNG files in {args.plots}", file=out)
    if args.rerun and args.rerun == "serve":
        _serve_viewer_until_interrupted()
    summary = {
        **result.summary(),
        "insertion_depth_m": plan.task.depth,
        "plan_notes": list(plan.notes),
    }
    if ctrl_c.count:
        summary["interrupted"] = True
    if report is not None:
        summary["backend_report"] = report
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(result, summary, plan)
    if not viewer_reached:
        # rerun-sdk waits seconds at exit for a viewer that is not there, deaf to Ctrl-C:
        # everything is printed and the arm is closed, so leave without that wait.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(EXIT_INTERRUPTED if ctrl_c.count else _exit_code(result))
    if ctrl_c.count:
        return EXIT_INTERRUPTED
    return _exit_code(result)


def _exit_code(result: RunResult) -> int:
    return 0 if result.result == "done" else 1


def open_rerun(spec: str, roots: list[str], model: ArmModel) -> Any:
    """The recording ``--rerun SPEC`` asks for, laid out for ``roots``; its URL (serve) on stderr."""
    from myarm_hil.supervisor import viz

    recording, line = viz.open_recording(spec, viz.blueprint(roots, model))
    if line:
        print(line, file=sys.stderr, flush=True)
    return recording


def _serve_viewer_until_interrupted() -> None:
    # The web viewer lives as long as this process: keep it up for the user until Ctrl-C.
    import time

    print("rerun: serving the recording; Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        return


def _print_summary(result: RunResult, s: dict[str, object], plan: Plan) -> None:
    fault = result.fault
    print(f"result: {result.result}" + (f" ({fault.code}: {fault.message})" if fault else ""))
    print(
        f"  backend    {result.backend} at {result.rate_hz:g} Hz, {result.ticks} ticks, "
        f"{result.sim_time:.2f} s of motion in {result.wall_time:.2f} s"
    )
    print(f"  states     {' -> '.join(result.states)}")
    final = result.T_s_cube_final[:3, 3]
    print(
        f"  cube       at ({final[0]:.4f}, {final[1]:.4f}, {final[2]:.4f}) m, "
        f"{float(s['cube_position_error_m']) * 1000:.4f} mm / "  # type: ignore[arg-type]
        f"{float(s['cube_orientation_error_rad']) * 1000:.4f} mrad from its goal "  # type: ignore[arg-type]
        f"(insertion depth {plan.task.depth * 1000:.1f} mm)"
    )
    print(
        f"  tracking   peak {result.peak_position_error * 1000:.3f} mm, "
        f"{result.peak_rotation_error * 1000:.2f} mrad"
    )
    print(
        f"  joints     closest to a limit {math.degrees(result.min_joint_margin):.2f} deg, "
        f"fastest {result.max_joint_speed:.2f} rad/s"
    )
    if result.safety_interventions:
        print(f"  safety     {result.safety_interventions}")
    for note in plan.notes:
        print(f"  plan       {note}")


if __name__ == "__main__":
    sys.exit(main())
