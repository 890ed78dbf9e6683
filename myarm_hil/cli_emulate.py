"""Command line, the emulator: ``myarm-hil emulate [--pty | --tcp HOST:PORT]``.

Prints the device path (or ``HOST:PORT``) on its first line and serves the firmware emulator
(:mod:`myarm_hil.sim_backend.emulator`) until SIGINT or SIGTERM. It parses its own arguments:
:mod:`myarm_hil.cli` hands it everything after ``emulate``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path
from types import FrameType

from myarm_hil.config import DEFAULT_ROBOT, load_robot
from myarm_hil.errors import ArmError, ConfigError
from myarm_hil.sim_backend.emulator import FirmwareEmulator


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError("myarm-hil emulate", "--tcp", text, "must be HOST:PORT (PORT 0-65535, 0 = any)")
    return host, int(port)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="myarm-hil emulate",
        description="Emulate the myArm 300 Pi base controller on a pseudo-terminal or a TCP socket.",
    )
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal (default)")
    where.add_argument("--tcp", metavar="HOST:PORT", help="serve on a TCP socket (for socket://HOST:PORT)")
    ap.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot model TOML (joint limits, home)")
    ap.add_argument("--query-delay", type=float, default=0.02, metavar="S", help="reply delay [s] (0.02)")
    ap.add_argument("--motion-ack", action="store_true", help="acknowledge motion commands")
    ap.add_argument("-v", "--verbose", action="store_true", help="log every connection and fault")
    return ap


def main(argv: list[str] | None = None) -> int:
    """``myarm-hil emulate``: print the device path (or HOST:PORT), serve until SIGINT/SIGTERM.

    Returns the exit status: 0 after a signal, 2 on a configuration or backend error.
    """
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr)
    stop: list[int] = []

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        model = load_robot(args.robot)
        with FirmwareEmulator(model, query_delay=args.query_delay, motion_ack=args.motion_ack) as emu:
            if args.tcp is not None:
                host, port = emu.serve_tcp(*_host_port(args.tcp))
                print(f"{host}:{port}", flush=True)  # noqa: T201
            else:
                print(emu.serve_pty(), flush=True)  # noqa: T201
            while not stop:
                time.sleep(0.05)
    except ArmError as exc:
        print(f"myarm-hil emulate: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
