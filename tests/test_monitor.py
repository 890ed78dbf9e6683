"""``myarm-hil monitor`` as a real process against real ``serve`` processes on loopback."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import pytest

zenoh = pytest.importorskip("zenoh")
from test_service import ROOT, Serve, finish, free_port, run_cli, start_serve  # noqa: E402

from myarm_hil.supervisor.telemetry import DEFAULT_LISTEN, zenoh_config  # noqa: E402

pytestmark = pytest.mark.timeout(180)


class Watch:
    """A ``myarm-hil monitor ARGS`` child; its stdout and stderr lines, read as they come."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "myarm_hil.cli", "monitor", *args],
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._lock = threading.Lock()
        self._out: list[str] = []
        self._err: list[str] = []
        self._readers = [
            threading.Thread(target=self._read, args=(self.proc.stdout, self._out), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stderr, self._err), daemon=True),
        ]
        for reader in self._readers:
            reader.start()

    def _read(self, pipe: object, into: list[str]) -> None:
        for line in pipe:  # type: ignore[attr-defined]
            with self._lock:
                into.append(line.rstrip("\n"))

    @property
    def out(self) -> list[str]:
        with self._lock:
            return list(self._out)

    @property
    def err(self) -> list[str]:
        with self._lock:
            return list(self._err)

    def wait_for(self, pred: Callable[[list[str]], bool], what: str, timeout: float = 20.0) -> None:
        """Poll until ``pred(stdout lines)`` holds (a generous deadline, never a measured time)."""
        deadline = time.monotonic() + timeout
        while not pred(self.out):
            assert self.proc.poll() is None or pred(self.out), (
                f"{what}: monitor exited {self.proc.returncode}: {self.err[-3:]}"
            )
            assert time.monotonic() < deadline, f"{what}: {self.out[-6:]} {self.err[-3:]}"
            time.sleep(0.05)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        for reader in self._readers:
            reader.join(timeout=5)
        for pipe in (self.proc.stdout, self.proc.stderr):
            if pipe is not None:
                pipe.close()


def status_lines(lines: list[str], rid: str) -> list[str]:
    """The once-a-second status lines of ``rid`` (not its event or LOST/down lines)."""
    return [line for line in lines if line.startswith(f"{rid} ") and " mode=" in line]


@pytest.fixture
def served() -> Iterator[tuple[Serve, str]]:
    proc, endpoint = start_serve("--fast")
    try:
        yield proc, endpoint
    finally:
        finish(proc)


def test_a_bare_monitor_finds_serve_on_its_default_address() -> None:
    port = int(DEFAULT_LISTEN.rsplit(":", 1)[1])
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            pytest.skip(f"{DEFAULT_LISTEN} is in use on this machine")
    proc, _ = start_serve("--fast", robot_id="bare3", listen=False)  # serve's default address
    watch = Watch()
    try:
        watch.wait_for(lambda lines: bool(status_lines(lines, "bare3")), "the local serve's status")
        assert "mode=idle" in status_lines(watch.out, "bare3")[0]
    finally:
        watch.close()
        finish(proc)


def test_monitor_says_when_no_robot_is_seen() -> None:
    # A Zenoh peer with no robot behind it: the monitor connects, then says it sees nothing.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(listen=[endpoint])):
        watch = Watch("--connect", endpoint)
        try:
            deadline = time.monotonic() + 30
            while not any("no robot seen in" in line for line in watch.err):
                assert watch.proc.poll() is None, watch.err
                assert time.monotonic() < deadline, (watch.out[-3:], watch.err[-3:])
                time.sleep(0.05)
            line = next(line for line in watch.err if "no robot seen in" in line)
            assert f"(connected to {endpoint})" in line, line
            assert watch.proc.poll() is None  # it keeps watching: a robot may come later
        finally:
            watch.close()


def test_monitor_exits_non_zero_when_it_cannot_connect() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    out = run_cli("monitor", "--connect", endpoint, "--duration", "60", timeout=120)
    assert out.returncode == 2, (out.returncode, out.stdout[-300:], out.stderr)
    lines = out.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert lines[0].startswith("myarm-hil: error: cannot connect to") and endpoint in lines[0], lines[0]


def test_a_clean_shutdown_shows_as_down_not_lost(served: tuple[Serve, str]) -> None:
    proc, endpoint = served
    watch = Watch("--connect", endpoint)
    try:
        watch.wait_for(lambda lines: bool(status_lines(lines, "r7")), "a status line")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        watch.wait_for(lambda lines: "r7 down" in lines, "the down line")
        # Two status lines after it: the heartbeat has been silent far longer than lost_after.
        watch.wait_for(
            lambda lines: len(status_lines(lines[lines.index("r7 down") :], "r7")) >= 2,
            "status lines after the shutdown",
        )
        after = status_lines(watch.out[watch.out.index("r7 down") :], "r7")
        assert all(line.startswith("r7 down mode=") for line in after), after
        assert not any("LOST" in line for line in watch.out), watch.out[-8:]
    finally:
        watch.close()


def test_the_status_rate_is_recent_not_a_lifetime_average(
    served: tuple[Serve, str],
) -> None:
    proc, endpoint = served
    watch = Watch("--connect", endpoint)
    try:

        def rates(lines: list[str]) -> list[float]:
            return [float(x.split("rate=")[1].split("Hz")[0]) for x in status_lines(lines, "r7")]

        watch.wait_for(lambda lines: any(r > 0.0 for r in rates(lines)), "a status line with a rate")
        proc.kill()
        watch.wait_for(lambda lines: any(line.startswith("r7 LOST") for line in lines), "the loss")
        # Nothing arrives any more: the rate falls to zero (a lifetime average would stay put).
        watch.wait_for(
            lambda lines: any(x.startswith("r7 LOST mode=") and "rate=0.0Hz" in x for x in lines),
            "a zero rate once the robot is lost",
        )
    finally:
        watch.close()


def test_no_status_line_is_printed_before_a_first_state(
    served: tuple[Serve, str],
) -> None:
    _, endpoint = served
    # A "robot" whose liveliness token is seen but which never publishes a state.
    ghost_endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(listen=[ghost_endpoint])) as ghost:
        token = ghost.liveliness().declare_token("myarm/ghost/alive")
        watch = Watch("--connect", endpoint, "--connect", ghost_endpoint)
        try:
            watch.wait_for(lambda lines: len(status_lines(lines, "r7")) >= 3, "three status cycles")
            assert not status_lines(watch.out, "ghost"), watch.out
            assert not any("mode=?" in line or "seq=-" in line for line in watch.out), watch.out
            assert status_lines(watch.out, "r7")[0].startswith("r7 mode=idle seq="), watch.out
        finally:
            watch.close()
            token.undeclare()
