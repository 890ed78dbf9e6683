"""The serial driver against the firmware emulator on a real pseudo-terminal: the link's
matching, timeouts and late replies, the typed client, the serial backend's probe and limits,
the vendor-library backend, and the task end to end over emulator://."""

from __future__ import annotations

import errno
import json
import math
import os
import subprocess
import sys
import termios
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import serial

from myarm_hil.backend import Backend, JointCommand, SimClock, WallClock, open_backend
from myarm_hil.config import load_robot
from myarm_hil.driver import protocol as p
from myarm_hil.driver.backend import LEAD_PERIODS, MyArmBackend, lead_seconds, speed_percent
from myarm_hil.driver.bringup import bring_up_report
from myarm_hil.driver.link import SerialLink
from myarm_hil.driver.myarm import MyArm
from myarm_hil.driver.protocol import DEFAULT_FULL_SPEED, SERVO_ACCEL, Command
from myarm_hil.errors import BackendError, ConfigError, ConnectionFailed, LinkTimeout, NotConnected
from myarm_hil.rigs import EmulatedArmBackend
from myarm_hil.sim_backend.emulator import FirmwareEmulator

ROOT = Path(__file__).resolve().parent.parent
MODEL = load_robot()
TOL = math.radians(0.02)
# A reply wait [s] for tests that are not about timing: the emulator is a thread of this
# process, which a loaded machine can hold past the arm's 0.1 s.
LOADED = 1.0

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def emulator() -> Iterator[FirmwareEmulator]:
    em = FirmwareEmulator(MODEL, query_delay=0.005)
    try:
        yield em
    finally:
        em.close()


@pytest.fixture
def link(emulator: FirmwareEmulator) -> Iterator[SerialLink]:
    lk = SerialLink(emulator.serve_pty(), timeout=0.1)
    lk.open()
    try:
        yield lk
    finally:
        lk.close()


def move_to(arm: MyArm, emulator: FirmwareEmulator, q: np.ndarray) -> None:
    arm.send_angles(q, 100)
    deadline = time.monotonic() + 5.0
    # The wire carries hundredths of a degree (truncated): arrive within that.
    while float(np.max(np.abs(emulator.q - q))) > math.radians(0.011) or emulator.moving:
        assert time.monotonic() < deadline, "the emulated arm did not reach its target"
        time.sleep(0.01)


# ------------------------------------------------------------------------------------ link


def test_request_returns_the_matching_reply(link: SerialLink, emulator: FirmwareEmulator) -> None:
    reply = link.request(p.encode_query(Command.GET_ANGLES), Command.GET_ANGLES)
    assert reply.cmd == Command.GET_ANGLES
    np.testing.assert_allclose(p.decode_angles(reply.payload), emulator.q, atol=TOL)
    assert link.stats.requests == 1 and link.stats.timeouts == 0


def test_a_late_reply_does_not_shift_later_replies(link: SerialLink, emulator: FirmwareEmulator) -> None:
    arm = MyArm(link)
    home = MODEL.home_q
    poses = [home + np.radians([5 * k, -3 * k, 2 * k, 4 * k, -2 * k, 3 * k, -6 * k]) for k in range(1, 6)]
    move_to(arm, emulator, poses[0])
    # The next reply arrives 0.3 s late: past the 0.1 s timeout, inside the 0.5 s resync window.
    emulator.inject("delay", seconds=0.3)
    np.testing.assert_allclose(arm.angles(), poses[0], atol=TOL)
    assert link.stats.timeouts == 1 and link.stats.retries == 1
    for q in poses[1:]:
        move_to(arm, emulator, q)
        # Every later reading is the arm's position now, never the previous one.
        np.testing.assert_allclose(arm.angles(), q, atol=TOL)


@pytest.mark.parametrize(
    ("kind", "params"),
    [("drop", {}), ("wrong_cmd", {}), ("corrupt", {}), ("garbage", {})],
)
def test_transient_faults_are_retried(
    link: SerialLink, emulator: FirmwareEmulator, kind: str, params: dict[str, object]
) -> None:
    emulator.inject(kind, **params)
    q = MyArm(link).angles()
    np.testing.assert_allclose(q, emulator.q, atol=TOL)
    if kind == "garbage":
        assert link.stats.timeouts == 0  # stray bytes before the reply cost nothing
    else:
        assert link.stats.retries >= 1


def test_no_reply_is_a_link_timeout(link: SerialLink, emulator: FirmwareEmulator) -> None:
    link.resync = 0.05
    emulator.inject("drop", count=10)
    t0 = time.monotonic()
    with pytest.raises(LinkTimeout) as exc:
        MyArm(link).angles()
    assert isinstance(exc.value, TimeoutError)
    assert "get-angles" in str(exc.value) and "3 tries" in str(exc.value)
    assert time.monotonic() - t0 < 2.0


def test_closed_link_fails_loudly(link: SerialLink, emulator: FirmwareEmulator) -> None:
    link.resync = 0.05
    link.retries = 0
    emulator.inject("close")
    with pytest.raises(BackendError):
        MyArm(link).angles()
        MyArm(link).angles()


class FakePort:
    """A port whose ``write``, ``flush`` or ``read`` raises ``exc`` (``fail_at``), as a USB-serial
    adapter unplugged or a pty hung up does; ``open`` raises ``open_exc``. Otherwise silent."""

    def __init__(self, fail_at: str = "", exc: BaseException | None = None) -> None:
        self.fail_at = fail_at
        self.exc = exc
        self.open_exc: BaseException | None = None
        self.exclusive = False
        self.rts = True
        self.written = bytearray()

    def _maybe_fail(self, point: str) -> None:
        if point == self.fail_at and self.exc is not None:
            raise self.exc

    def open(self) -> None:
        if self.open_exc is not None:
            raise self.open_exc

    def close(self) -> None:
        pass

    @property
    def in_waiting(self) -> int:
        return 0

    def reset_input_buffer(self) -> None:
        pass

    def write(self, data: bytes) -> int:
        self._maybe_fail("write")
        self.written += data
        return len(data)

    def flush(self) -> None:
        self._maybe_fail("flush")

    def read(self, n: int = 1) -> bytes:
        self._maybe_fail("read")
        return b""


def fake_link(port: FakePort, url: str = "/dev/ttyUSB7") -> SerialLink:
    return SerialLink(url, timeout=0.05, retries=0, resync=0.01, opener=lambda *a, **k: port)


PORT_ERRORS = {
    # What each layer raises for an unplugged adapter or a hung-up pty (EIO).
    "termios.error": lambda: termios.error(errno.EIO, "Input/output error"),
    "OSError": lambda: OSError(errno.EIO, "Input/output error"),
    "SerialException": lambda: serial.SerialException(
        "device reports readiness to read but returned no data (device disconnected?)"
    ),
}


@pytest.mark.parametrize("kind", sorted(PORT_ERRORS))
@pytest.mark.parametrize("point", ["write", "flush", "read"])
def test_a_dead_port_is_connection_failed_naming_the_port_and_the_step(point: str, kind: str) -> None:
    cause = PORT_ERRORS[kind]()
    lk = fake_link(FakePort(point, cause))
    with lk, pytest.raises(ConnectionFailed) as exc:
        lk.request(p.encode_query(Command.GET_ANGLES), Command.GET_ANGLES)
    text = str(exc.value)
    assert exc.value.__cause__ is cause
    assert "/dev/ttyUSB7" in text and f"{point} failed" in text
    assert ("device disconnected" if kind == "SerialException" else "Input/output error") in text
    if point != "read":  # a motion frame meets the same
        with lk, pytest.raises(ConnectionFailed, match=f"{point} failed"):
            lk.send(p.encode_query(Command.STOP))


@pytest.mark.parametrize(
    "refusal",
    [
        # pyserial's own form of os.open's EACCES, and the bare one.
        serial.SerialException(
            errno.EACCES,
            "could not open port /dev/ttyAMA0: [Errno 13] Permission denied: '/dev/ttyAMA0'",
        ),
        PermissionError(errno.EACCES, "Permission denied", "/dev/ttyAMA0"),
    ],
    ids=["SerialException", "PermissionError"],
)
def test_a_refused_port_gives_the_dialout_hint(refusal: BaseException) -> None:
    port = FakePort()
    port.open_exc = refusal
    with pytest.raises(ConnectionFailed) as exc:
        fake_link(port, "/dev/ttyAMA0").open()
    text = str(exc.value)
    assert "/dev/ttyAMA0" in text and "permission denied" in text.lower()
    assert "dialout" in text and "usermod" in text


def test_another_open_error_has_no_dialout_hint() -> None:
    port = FakePort()
    port.open_exc = serial.SerialException(
        errno.ENOENT, "could not open port /dev/ttyAMA9: [Errno 2] No such file or directory"
    )
    with pytest.raises(ConnectionFailed) as exc:
        fake_link(port, "/dev/ttyAMA9").open()
    assert "No such file" in str(exc.value) and "dialout" not in str(exc.value)


def test_a_silent_device_names_the_request_in_words() -> None:
    # A real pty nobody answers on: every request times out, deterministically.
    master, slave = os.openpty()
    try:
        lk = SerialLink(os.ttyname(slave), timeout=0.1, retries=0, resync=0.01)
        with lk, pytest.raises(LinkTimeout) as exc:
            MyArm(lk).angles()
        text = str(exc.value)
        assert "no reply to get-angles within 100 ms" in text
        assert "is the arm powered" in text and "baud rate 115200" in text
        assert "0x20" not in text
        assert p.command_name(0x99) == "command 0x99"  # a code the protocol does not know
        lk.baudrate = 1_000_000
        with lk, pytest.raises(LinkTimeout, match=r"no reply to get-system-version .* 1000000"):
            MyArm(lk).system_version()
    finally:
        os.close(master)
        os.close(slave)


def test_link_errors_are_typed(tmp_path: Path) -> None:
    with pytest.raises(ConnectionFailed):
        SerialLink(str(tmp_path / "no-such-port")).open()
    with pytest.raises(NotConnected):
        SerialLink("loop://").send(b"\x00")


def test_own_echo_is_not_a_reply() -> None:
    # loop:// echoes every write: the echo of a request must not be taken for its reply.
    lk = SerialLink("loop://", timeout=0.05, retries=0, resync=0.01)
    with lk, pytest.raises(LinkTimeout):
        lk.request(p.encode_query(Command.GET_ANGLES), Command.GET_ANGLES)


def test_only_one_owner_of_a_device(emulator: FirmwareEmulator) -> None:
    path = emulator.serve_pty()
    first = SerialLink(path)
    first.open()
    try:
        with pytest.raises(ConnectionFailed):
            SerialLink(path).open()
    finally:
        first.close()


# ----------------------------------------------------------------------------------- client


def test_client_reads_and_commands_in_si_units(link: SerialLink, emulator: FirmwareEmulator) -> None:
    arm = MyArm(link)
    assert arm.system_version() == pytest.approx(1.2)
    assert arm.is_powered()
    arm.set_fresh_mode(0)
    assert arm.fresh_mode() == 0
    arm.set_fresh_mode(1)
    assert arm.fresh_mode() == 1
    lo, hi = arm.joint_limits()
    np.testing.assert_allclose(lo, MODEL.q_min, atol=math.radians(0.1))
    np.testing.assert_allclose(hi, MODEL.q_max, atol=math.radians(0.1))
    health = arm.servo_health()
    assert health.healthy and len(health.voltages) == 7
    arm.set_gripper_value(30)
    time.sleep(0.6)
    assert arm.gripper_value() == 30
    arm.power_off()
    assert not arm.is_powered()
    arm.power_on()
    assert arm.is_powered()


# ---------------------------------------------------------------------------------- backend


def test_speed_percent() -> None:
    full = math.radians(180)
    assert speed_percent(np.zeros(7), full) == 1
    assert speed_percent(np.full(7, full), full) == 100
    assert speed_percent(np.full(7, 10 * full), full) == 100
    assert speed_percent(np.array([0, 0, math.radians(18), 0, 0, 0, 0]), full) == 10


def test_probe_sets_fresh_mode_and_takes_the_narrower_limits() -> None:
    em = FirmwareEmulator(MODEL, query_delay=0.002, fresh_mode=0)
    try:
        path = em.serve_pty()
        setup = SerialLink(path)
        with setup:
            setup.send(p.encode_set_joint_limit_deg(Command.SET_JOINT_MIN, 4, -100.0))
            time.sleep(0.05)
        backend = MyArmBackend(SerialLink(path, timeout=LOADED), MODEL, clock=WallClock())
        assert isinstance(backend, Backend)
        with backend:
            assert em.fresh_mode == 1
            assert backend.limits.q_min[3] == pytest.approx(math.radians(-100.0))
            assert backend.limits.q_min[0] == pytest.approx(MODEL.q_min[0])
            # A command past the narrower limit reaches the wire clipped to it.
            q = backend.read().q
            target = q.copy()
            target[3] = math.radians(-110)
            backend.write(JointCommand(target, np.zeros(7), 0.1, 0.0, period=0.05))
            time.sleep(0.05)
        sent = em.targets[-1].q
        assert sent[3] >= math.radians(-100.0) - math.radians(0.01)
        time.sleep(0.1)
        assert em.commands[Command.STOP] >= 1  # close stops the arm
    finally:
        em.close()


def test_a_new_backend_reads_the_gripper_it_finds(emulator: FirmwareEmulator) -> None:
    # A supervisor restarted mid-transport: the gripper is closed on the cube. The new backend
    # must say so from its first reading, not assume it open.
    path = emulator.serve_pty()
    first = MyArmBackend(SerialLink(path, timeout=LOADED), MODEL, clock=WallClock())
    with first:
        assert first.read().gripper == pytest.approx(1.0)
        first.set_gripper(0.0)
        deadline = time.monotonic() + 10.0
        while emulator.gripper_value > 0.0:
            assert time.monotonic() < deadline, "the emulated gripper did not close"
            time.sleep(0.02)
    asked = emulator.commands[Command.GET_GRIPPER_VALUE]
    second = MyArmBackend(SerialLink(path, timeout=LOADED), MODEL, clock=WallClock())
    with second:
        assert emulator.commands[Command.GET_GRIPPER_VALUE] == asked + 1  # once, at connect
        assert second.read().gripper == 0.0
        assert second.read().gripper == 0.0  # and it stays what was read, not an estimate


def test_backend_never_sends_a_target_outside_the_limits() -> None:
    backend = open_backend("emulator://?query_delay=0.002", model=MODEL, clock=WallClock())
    assert isinstance(backend, EmulatedArmBackend)
    em = backend.emulator
    with backend:
        q = backend.read().q
        for bad in (MODEL.q_max + 0.5, MODEL.q_min - 0.5):
            backend.write(JointCommand(bad, np.full(7, 10.0), 0.1, 0.0, period=0.05))
        with pytest.raises(BackendError):
            backend.write(JointCommand(np.full(7, np.nan), np.zeros(7), 0.1, 0.0, period=0.05))
        backend.write(JointCommand(q, np.zeros(7), 0.1, 0.0, period=0.05))
        time.sleep(0.05)
        n_targets = len(em.targets)
    assert n_targets == 3
    assert em.out_of_limit_targets == []


def test_the_lead_is_lead_periods_of_the_commands_period_or_the_braking_distance() -> None:
    # The driver and the firmware by direct calls, in simulated time: each write is handled at once.
    clock = SimClock()
    backend = open_backend("emulator://?pty=0&query_delay=0.002", model=MODEL, clock=clock)
    assert isinstance(backend, EmulatedArmBackend)
    dq = np.zeros(7)
    dq[6] = 0.4
    with backend:
        q = backend.read().q
        backend.lead_periods = 1.0
        for period in (0.05, 0.1):  # 20 Hz: 0.05 s of lead; 10 Hz: 0.1 s
            backend.write(JointCommand(q, dq, 0.1, 0.0, period=period))
            sent = backend.emulator.targets[-1].q
            # the wire carries the nearest hundredth of a degree
            assert sent[6] == pytest.approx(q[6] + 0.4 * period, abs=math.radians(0.0051))
        # auto: the braking distance at the speed byte's speed (0.4 rad/s: 12 or 13 % of 180°/s,
        # by turns, so that the joint's speed is right on average)
        backend.lead_periods = None
        bytes_sent = []
        for period in (0.05, 0.1, 0.05, 0.05):  # the same lead at any rate
            backend.write(JointCommand(q, dq, 0.1, 0.0, period=period))
            record = backend.emulator.targets[-1]
            speed = record.speed / 100.0 * math.radians(180.0)
            expected = q[6] + 0.4 * speed / (2.0 * backend.emulator.max_accel)
            assert record.q[6] == pytest.approx(expected, abs=math.radians(0.0051))
            bytes_sent.append(record.speed)
        assert set(bytes_sent) <= {12, 13} and len(set(bytes_sent)) == 2, bytes_sent
        with pytest.raises(BackendError, match="period"):
            backend.write(JointCommand(q, dq, 0.1, 0.0, period=0.0))


def test_backend_estimates_velocity_and_reports_faults() -> None:
    backend = open_backend("emulator://?query_delay=0.002", model=MODEL, clock=WallClock())
    with backend:
        q0 = backend.read().q
        target = q0.copy()
        target[6] += 0.3
        dq = np.zeros(7)
        dq[6] = 0.5
        backend.write(JointCommand(target, dq, 0.1, 0.0, period=0.05))
        time.sleep(0.1)
        backend.read()
        time.sleep(0.05)
        st = backend.read()
        assert st.dq[6] > 0.1
        backend.link.resync = 0.05
        assert isinstance(backend, EmulatedArmBackend)
        backend.emulator.inject("drop", count=10)
        with pytest.raises(LinkTimeout):
            backend.read()  # a missing reading is an error, never the last value


def test_bad_backend_urls() -> None:
    with pytest.raises(ConfigError):
        open_backend("serial://", model=MODEL)
    with pytest.raises(ConfigError):
        open_backend("serial:///dev/ttyAMA0?bogus=1", model=MODEL)
    with pytest.raises(ConfigError):
        open_backend("emulator://?query_delay=abc", model=MODEL)
    with pytest.raises(NotConnected):
        open_backend("serial:///dev/ttyAMA0", model=MODEL).read()


def test_bring_up_report_with_wiggle() -> None:
    backend = open_backend("emulator://?query_delay=0.005", model=MODEL, clock=WallClock())
    assert isinstance(backend, MyArmBackend)
    with backend:
        report = bring_up_report(backend, move=True, samples=10)
    assert report["powered"] is True and report["fresh_mode"] == 1
    assert report["read_rate_hz"] > 10
    assert len(report["joint_limits_deg"]) == 7
    wiggle = report["wiggle"]
    assert "error" not in wiggle
    # The emulator's full speed is 180°/s: the wiggle measures it back (tests/test_bringup.py
    # at other speeds).
    assert wiggle["implied_full_speed_deg_s"] == pytest.approx(180.0, rel=0.05)
    assert wiggle["speed_deg_s"] == pytest.approx(18.0, rel=0.05)


# ---------------------------------------------------------------------------- vendor library


def test_pymycobot_backend_on_the_emulator(emulator: FirmwareEmulator) -> None:
    pytest.importorskip("pymycobot")
    path = emulator.serve_pty()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        backend = open_backend(f"pymycobot://{path}", model=MODEL, clock=WallClock())
        with backend:
            st = backend.read()
            np.testing.assert_allclose(st.q, emulator.q, atol=math.radians(0.02))
            target = st.q.copy()
            target[6] += 0.1
            backend.write(JointCommand(target, np.full(7, 0.5), 0.1, 0.0, period=0.05))
            time.sleep(0.5)
            # It streams the same led target as our driver: the braking distance at 0.5 rad/s.
            lead = lead_seconds(np.full(7, 0.5), 0.05, LEAD_PERIODS, DEFAULT_FULL_SPEED, SERVO_ACCEL)
            assert emulator.q[6] == pytest.approx(target[6] + 0.5 * lead, abs=math.radians(0.05))
            emulator.inject("drop", count=3)
            with pytest.raises(LinkTimeout):
                backend.read()  # pymycobot's -1 becomes a typed error


# ------------------------------------------------------------------------------ end to end


@pytest.mark.timeout(240)
def test_task_runs_over_the_emulator() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-m", "myarm_hil.cli", "run", "--backend", "emulator://", "--json"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=220,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["result"] == "done"
    # The plan's bounds, on the pty and the emulator's thread in wall time (the same task in
    # simulated time is tests/test_dynamics.py's): tracking ≤ 1 mm / 10 mrad, the cube within
    # 0.1 mm of its goal, 2° of joint margin.
    assert summary["peak_position_error_m"] <= 1e-3
    assert summary["peak_orientation_error_rad"] <= 10e-3
    assert summary["cube_position_error_m"] <= 0.1e-3
    assert summary["min_joint_margin_rad"] >= math.radians(2.0) - 1e-6
    report = summary["backend_report"]
    assert report["emulator_out_of_limit_targets"] == 0
    assert report["emulator_targets"] > 100


def test_reconnect_after_the_link_went_away(emulator: FirmwareEmulator) -> None:
    host, port = emulator.serve_tcp()
    lk = SerialLink(f"socket://{host}:{port}", timeout=0.1, retries=0, resync=0.05)
    with lk:
        arm = MyArm(lk)
        np.testing.assert_allclose(arm.angles(), emulator.q, atol=TOL)
        emulator.inject("close")
        with pytest.raises(BackendError):
            arm.angles()
            arm.angles()
        lk.reconnect()
        np.testing.assert_allclose(arm.angles(), emulator.q, atol=TOL)


def test_a_reply_later_than_the_controller_bound_is_not_taken_for_the_next(
    link: SerialLink, emulator: FirmwareEmulator
) -> None:
    # 0.7 s: past the timeout and past the 0.5 s resync window. J1 moves at 18°/s all along,
    # so an old reading is off by degrees; reads are back to back, as in the control loop.
    arm = MyArm(link)
    target = emulator.q.copy()
    target[0] += math.radians(40)
    arm.send_angles(target, 10)
    time.sleep(0.2)
    emulator.inject("delay", seconds=0.7)
    speed = math.radians(18.0)
    for _ in range(10):
        q = arm.angles()
        # Fresh: no older than one query delay and a little (not 0.7 s, 12.6°).
        assert abs(emulator.q[0] - q[0]) < speed * 0.05, f"{math.degrees(emulator.q[0] - q[0]):.2f}° behind"
    assert link.stats.timeouts == 1
    # Nothing was left over to be read as the next answer: no reply owed, none discarded.
    assert link.stats.stale_bytes == 0
