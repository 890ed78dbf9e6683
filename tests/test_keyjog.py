"""Jogging from the keyboard: the key map, the stream a press makes (on a clock of the test's),
and ``myarm-hil monitor --jog`` as a real process with its keys piped in, jogging a real
``serve`` over loopback Zenoh."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from myarm_hil.app.keyjog import HOLD_S, STREAM_HZ, JogStreamer, KeyMap
from myarm_hil.supervisor.jog import parse_jog

zenoh = pytest.importorskip("zenoh")
from test_service import ROOT, Serve, run_cli  # noqa: E402
from test_service import served_realtime as served_realtime  # noqa: E402  (a fixture)
from test_service_jog import Client  # noqa: E402

pytestmark = pytest.mark.timeout(180)


def test_each_key_is_a_jog_message_the_service_accepts() -> None:
    km = KeyMap(7)
    for key, axis, sign in (("w", 0, 1), ("d", 1, -1), ("f", 2, -1), ("u", 3, 1), ("k", 4, -1), ("o", 5, 1)):
        action = km.action(key)
        assert action is not None and action.jog is not None
        twist = [0.0] * 6
        twist[axis] = float(sign)
        assert action.jog == {"twist": twist, "frame": "base"}
        cmd = parse_jog(action.jog, 7, 0.0)
        assert cmd.unitless and cmd.frame == "base"
    assert km.action("t") is not None and km.frame == "tool"
    assert km.action("r").jog == {"twist": [0, 0, 1.0, 0, 0, 0], "frame": "tool"}  # type: ignore[union-attr]
    assert km.action("3").jog == {"joints": [0, 0, 1.0, 0, 0, 0, 0]}  # type: ignore[union-attr]
    km.action("-")
    assert km.action("7").jog == {"joints": [0, 0, 0, 0, 0, 0, -1.0]}  # type: ignore[union-attr]
    assert km.action("8") is None and km.action("?") is None  # a 7-joint arm: no eighth joint
    assert km.action(" ").command == "stop"  # type: ignore[union-attr]
    assert km.action("x").quit and km.action("\x04").quit  # type: ignore[union-attr]


def test_a_press_streams_for_the_hold_then_stops_and_a_halt_stops_it_at_once() -> None:
    now = [100.0]
    sent: list[str] = []
    streamer = JogStreamer(sent.append, clock=lambda: now[0], thread=False)
    assert not streamer.tick()  # nothing pressed
    streamer.press({"joints": [1, 0, 0, 0, 0, 0, 0]})
    assert len(sent) == 1  # at once
    period = 1.0 / STREAM_HZ
    ticks = 0
    while streamer.tick():
        ticks += 1
        now[0] += period
    assert abs(ticks * period - HOLD_S) <= period + 1e-9  # held for HOLD_S (to a tick), then silent
    assert not streamer.tick()
    streamer.press({"joints": [0, 1, 0, 0, 0, 0, 0]})
    streamer.halt()
    assert not streamer.tick()
    assert {json.loads(t)["joints"][1] for t in sent[-1:]} == {1}


class Monitor:
    """``myarm-hil monitor --jog`` with its stdin a pipe."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "myarm_hil.cli", "monitor", *args],
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def keys(self, text: str) -> None:
        assert self.proc.stdin is not None
        if self.proc.poll() is not None:
            _, err = self.proc.communicate(timeout=10)
            pytest.fail(f"monitor exited {self.proc.returncode}: {err[-500:]}")
        self.proc.stdin.write(text)
        self.proc.stdin.flush()

    def finish(self) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=30)
        return self.proc.returncode, out, err


def test_monitor_jogs_the_arm_from_piped_keys_and_quits_on_x(served_realtime: tuple[Serve, str]) -> None:
    _, endpoint = served_realtime
    client = Client(endpoint)
    mon = Monitor("--connect", endpoint, "--robot-id", "r7", "--jog")
    try:
        q0 = np.array(client.states.items[-1][1]["q"])
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # "1" held down: a press every 0.1 s
            mon.keys("1")
            time.sleep(0.1)
        client.wait_idle_after_jog()
        q1 = np.array(client.states.items[-1][1]["q"])
        assert q1[0] > q0[0] + 0.1 and np.abs(q1[1:] - q0[1:]).max() < 1e-9, np.degrees(q1 - q0)
        for e in client.jog_events("halted"):
            assert e["rest_after_s"] <= 0.1 + 0.05 + e["max_late_s"] + 1e-6, e
        # Space halts the stream and sends stop: the jog ends at once (stopped) or, when the stop
        # comes after the jog timeout on a busy machine, by itself (halted); either way at rest.
        ended = len(client.jog_events("halted")) + len(client.jog_events("stopped"))
        mon.keys("-2")
        client.states.wait(lambda m: m["mode"] == "jogging", 20, "the second jog did not start")
        mon.keys(" ")
        deadline = time.monotonic() + 20
        while len(client.jog_events("halted")) + len(client.jog_events("stopped")) == ended:
            assert time.monotonic() < deadline, "the second jog did not end"
            time.sleep(0.05)
        client.states.wait(lambda m: m["mode"] == "idle", 20, "not idle after the stop")
        mon.keys("x")
        code, out, err = mon.finish()
        assert code == 0, (out[-300:], err[-300:])
        assert "jog: w/s a/d r/f" in err and "joints -" in err, err
        assert 'r7 stop: {"ok": true' in out, out[-500:]
    finally:
        if mon.proc.poll() is None:
            mon.proc.kill()
            mon.proc.communicate(timeout=10)
        client.close()


def test_jog_without_a_robot_id_is_one_clear_error() -> None:
    out = run_cli("monitor", "--connect", "tcp/127.0.0.1:1", "--jog", "--duration", "1", timeout=60)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("myarm-hil: error:"), out.stderr


def test_a_terminal_reads_keys_without_enter_inside_and_is_restored_after() -> None:
    import pty
    import termios

    from myarm_hil.cli_service import _cbreak

    master, slave = pty.openpty()
    try:
        with os.fdopen(slave, "r", closefd=False) as tty_in:
            before = termios.tcgetattr(slave)
            assert before[3] & termios.ICANON  # a fresh terminal is line-buffered
            with _cbreak(tty_in):
                assert not termios.tcgetattr(slave)[3] & termios.ICANON  # a key at a time
                assert termios.tcgetattr(slave)[3] & termios.ISIG  # Ctrl-C is still a signal
            assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)
