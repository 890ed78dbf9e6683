"""The serial link over ``socket://``: the socket options a serial-over-network link needs, and
the task end to end through ``myarm-hil emulate --tcp`` as separate processes."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from myarm_hil.config import load_robot
from myarm_hil.driver.link import SerialLink
from myarm_hil.driver.myarm import MyArm
from myarm_hil.sim_backend.emulator import FirmwareEmulator

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def tcp_emulator() -> Iterator[tuple[FirmwareEmulator, str]]:
    em = FirmwareEmulator(load_robot(), query_delay=0.005)
    try:
        host, port = em.serve_tcp()
        yield em, f"socket://{host}:{port}"
    finally:
        em.close()


def _socket_of(link: SerialLink) -> socket.socket:
    sock = link._port._socket  # pyserial's socket:// handler keeps its socket here
    assert isinstance(sock, socket.socket)
    return sock


def _assert_options(sock: socket.socket) -> None:
    # Nagle off: a query written after a fire-and-forget motion frame goes out at once instead
    # of waiting for the ACK of the motion frame (~40 ms delayed ACK on Linux).
    assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
    # Keepalive on: a peer that vanished without a FIN is noticed while the link is idle.
    assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE) != 0
    if hasattr(socket, "TCP_KEEPIDLE"):
        assert 0 < sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPIDLE) <= 10
    if hasattr(socket, "TCP_USER_TIMEOUT"):
        # Unacknowledged data fails the connection within seconds, not the kernel's ~15 min.
        assert 0 < sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT) <= 10_000


def test_a_socket_link_has_nagle_off_and_keepalive_on(tcp_emulator: tuple[FirmwareEmulator, str]) -> None:
    _, url = tcp_emulator
    with SerialLink(url, timeout=0.2) as link:
        _assert_options(_socket_of(link))
        MyArm(link).angles()  # and it still talks


def test_the_options_survive_a_reconnect(tcp_emulator: tuple[FirmwareEmulator, str]) -> None:
    _, url = tcp_emulator
    with SerialLink(url, timeout=0.2) as link:
        first = _socket_of(link)
        link.reconnect()
        second = _socket_of(link)
        assert second is not first
        _assert_options(second)
        MyArm(link).angles()


class _Emulate:
    """``myarm-hil emulate --tcp 127.0.0.1:0`` as a child; its first line is HOST:PORT."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "myarm_hil.cli", "emulate", "--tcp", "127.0.0.1:0"],
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        stdout = self.proc.stdout
        assert stdout is not None
        first: list[str] = []
        # Read on a thread: a child that prints nothing must not hang the test.
        reader = threading.Thread(target=lambda: first.append(stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout=30)
        if not first or not first[0].strip():
            pytest.fail(f"emulate --tcp printed no address: {self.close()[-500:]}")
        self.address = first[0].strip()

    def close(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate(timeout=10)
        return err


@pytest.mark.timeout(300)
def test_task_runs_over_serial_socket_to_emulate_tcp(tmp_path: Path) -> None:
    # In wall time at 20 Hz (about 35 s). The subject is the link: a stall of the loop or of the
    # emulating process past the shipped 0.1 s is the machine's (a fresh-clone run saw it stop
    # for 1.1 s), so the run waits up to 5 s for a reply and for a tick, the most the link and
    # the file allow, with commands valid 1 s (test_faults stalls the loop on purpose and sees
    # the overrun latch; test_driver sees a missing reply).
    shipped = (ROOT / "config" / "supervisor.toml").read_text()
    assert shipped.count("overrun_s = 0.1\n") == 1 and shipped.count("command_timeout_s = 0.1\n") == 1
    loaded = tmp_path / "supervisor.toml"
    loaded.write_text(
        shipped.replace("overrun_s = 0.1\n", "overrun_s = 5.0\n").replace(
            "command_timeout_s = 0.1\n", "command_timeout_s = 1.0\n"
        )
    )
    emulate = _Emulate()
    try:
        host, _, port = emulate.address.rpartition(":")
        assert host == "127.0.0.1" and port.isdigit(), emulate.address
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "myarm_hil.cli",
                "run",
                "--backend",
                f"serial://socket://{emulate.address}?timeout=5.0",
                "--config",
                str(loaded),
                "--json",
            ],
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            capture_output=True,
            text=True,
            timeout=250,
            check=False,
        )
    finally:
        emulate_err = emulate.close()
    assert proc.stdout.strip(), (proc.returncode, proc.stderr[-2000:], emulate_err[-500:])
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["result"] == "done", (summary.get("fault"), proc.stderr[-2000:])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert summary["cube_position_error_m"] <= 1e-3
    assert summary["min_joint_margin_rad"] > 0
    report = summary["backend_report"]
    assert report["timeouts"] == 0, report
