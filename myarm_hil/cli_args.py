"""The command line's grammar: every ``myarm-hil`` subcommand and its options (what each one
does is in :mod:`myarm_hil.cli` and :mod:`myarm_hil.cli_service`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from myarm_hil import __version__
from myarm_hil.config import DEFAULT_ROBOT, DEFAULT_SCENE, DEFAULT_SUPERVISOR

RERUN_HELP = "show it in Rerun: save:PATH.rrd, spawn, connect[:URL] or serve (web viewer)"


def parser() -> argparse.ArgumentParser:
    """``myarm-hil`` and its subcommands (``args.command`` names the one given)."""
    p = argparse.ArgumentParser(prog="myarm-hil", description="myArm 300 Pi driver and supervisor")
    p.add_argument("--version", action="version", version=f"myarm-hil {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    _add_run(sub)
    _add_plan(sub)
    _add_check(sub)
    _add_serve(sub)
    _add_monitor(sub)
    _add_files(sub)
    _add_move(sub)
    _add_urdf(sub)
    _add_teach(sub)
    # Parsed by the emulator itself (see `myarm-hil emulate --help`); listed here for --help.
    sub.add_parser("emulate", help="firmware emulator on a pty or a TCP port", add_help=False)
    return p


def _common(sp: argparse.ArgumentParser) -> None:
    """The robot, scene and supervisor files, the rate and --json: run, plan and serve."""
    sp.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML or .urdf")
    sp.add_argument("--scene", type=Path, default=DEFAULT_SCENE, help="scene TOML")
    sp.add_argument("--config", type=Path, default=DEFAULT_SUPERVISOR, help="supervisor TOML")
    sp.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="control rate (overrides the config)",
    )
    sp.add_argument("--json", action="store_true", help="print one JSON object as the last line of stdout")


def _add_run(sub: Any) -> None:
    """``run``: the task once, on a backend, with its views and figures."""
    run = sub.add_parser("run", help="run the pick-and-place task once")
    _common(run)
    run.add_argument("--backend", default="sim://", metavar="URL", help="backend URL (default sim://)")
    run.add_argument("--realtime", action="store_true", help="pace the simulator in wall-clock time")
    run.add_argument("--rerun", default=None, metavar="SPEC", help=RERUN_HELP)
    run.add_argument(
        "--plots", type=Path, default=None, metavar="DIR", help="write the run's figures as PNG files here"
    )


def _add_move(sub: Any) -> None:
    """``move``: one motion outside the task (the Python API's ``Arm.move``)."""
    mv = sub.add_parser("move", help="move the arm to a joint target or a tool pose, planned and checked")
    _common(mv)
    mv.add_argument("--backend", default="sim://", metavar="URL", help="backend URL (default sim://)")
    mv.add_argument("--realtime", action="store_true", help="pace the simulator in wall-clock time")
    to = mv.add_mutually_exclusive_group(required=True)
    to.add_argument(
        "--target",
        metavar="JSON",
        help='{"q": [...]} rad, {"q_deg": [...]}, or {"pose": {"position": [x, y, z], "rpy_deg": [r, p, y]}, '
        '"path": "joint" | "line"}',
    )
    to.add_argument("--q-deg", metavar="D1,D2,...", help="joint target in degrees")
    to.add_argument("--home", action="store_true", help="the robot file's home configuration")


def _add_plan(sub: Any) -> None:
    """``plan``: the plan alone, checked, as a table."""
    plan = sub.add_parser("plan", help="validate the plan and print the waypoint table")
    _common(plan)
    plan.add_argument(
        "--start",
        default="home",
        metavar="Q",
        help="start configuration: home, zero or degrees d1,...,d7",
    )


def _add_check(sub: Any) -> None:
    """``check``: the bring-up report of an arm behind our driver."""
    check = sub.add_parser("check", help="bring-up report of an arm behind our driver")
    check.add_argument("--backend", required=True, metavar="URL", help="serial:///dev/ttyAMA0 or emulator://")
    check.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML or .urdf")
    check.add_argument("--move", action="store_true", help="also wiggle the wrist joint ±2° at low speed")
    check.add_argument(
        "--dynamics",
        action="store_true",
        help="measure the arm's model (query time, full speed, servo acceleration; wiggles the wrist ±2°)",
    )
    check.add_argument(
        "--out",
        type=Path,
        metavar="FILE",
        help="with --dynamics: write the model as TOML, for serial://...?dynamics=FILE",
    )
    check.add_argument("--json", action="store_true", help="print the report as one JSON object")


def _add_serve(sub: Any) -> None:
    """``serve``: the service on Zenoh."""
    serve = sub.add_parser("serve", help="run as a service: hold the arm, publish on Zenoh, obey commands")
    _common(serve)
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


def _add_monitor(sub: Any) -> None:
    """``monitor``: watch robots on Zenoh, or send one command."""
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
    mon.add_argument(
        "--jog",
        action="store_true",
        help="jog the robot from the keyboard (needs --robot-id; keys: see stderr)",
    )
    mon.add_argument(
        "--jog-frame", choices=("base", "tool"), default="base", help="frame of the twist keys (t switches)"
    )
    mon.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    mon.add_argument(
        "--lost-after", type=float, default=0.3, metavar="S", help="heartbeat silence that means lost"
    )
    mon.add_argument("--rerun", default=None, metavar="SPEC", help=RERUN_HELP + " (robots/<id>/...)")
    mon.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML (for --rerun)")
    mon.add_argument("--scene", type=Path, default=DEFAULT_SCENE, help="scene TOML (for --rerun)")
    mon.add_argument("--config", type=Path, default=DEFAULT_SUPERVISOR, help="supervisor TOML (for --rerun)")


def _add_teach(sub: Any) -> None:
    """``teach``: the scene's cube and hole taught by guiding the released arm."""
    teach = sub.add_parser("teach", help="teach the scene's cube and hole by guiding the released arm")
    teach.add_argument("--backend", required=True, metavar="URL", help="the arm (emulators: hand=FILE)")
    teach.add_argument("--out", type=Path, required=True, metavar="FILE", help="the scene TOML to write")
    teach.add_argument(
        "--scene", type=Path, default=DEFAULT_SCENE, help="base scene TOML (its box, table, timing are kept)"
    )
    teach.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML")
    teach.add_argument("--config", type=Path, default=DEFAULT_SUPERVISOR, help="supervisor TOML")
    teach.add_argument(
        "--yes", action="store_true", help="release a real arm's servos without asking (it goes limp)"
    )
    teach.add_argument("--json", action="store_true", help="print one JSON object as the last line of stdout")


def _add_files(sub: Any) -> None:
    """``files``: the shipped files, listed or copied."""
    files = sub.add_parser("files", help="list the shipped robot, scene and deployment files, or copy them")
    files.add_argument(
        "--copy", type=Path, default=None, metavar="DIR", help="copy them into DIR to edit (never overwrites)"
    )


def _add_urdf(sub: Any) -> None:
    """``urdf``: the robot model written as a URDF with its sidecar."""
    urdf = sub.add_parser(
        "urdf", help="write the robot model as a URDF (cylinder links) and its sidecar TOML"
    )
    urdf.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML or .urdf")
    urdf.add_argument(
        "--out", type=Path, default=None, metavar="FILE", help="the URDF to write (default NAME.urdf here)"
    )
