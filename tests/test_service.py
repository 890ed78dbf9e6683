"""``myarm-hil serve`` as a real process, commanded and watched from a separate Zenoh session."""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

zenoh = pytest.importorskip("zenoh")
from cli_run import run_cli  # noqa: E402

from myarm_hil.app.telemetry import zenoh_config  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(180)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Serve(subprocess.Popen[str]):
    """A ``serve`` child whose stderr (its log) goes to a file: a long log (a burst of commands)
    would fill an unread pipe and block the service."""

    def __init__(self, args: list[str]) -> None:
        fd, self.log_path = tempfile.mkstemp(prefix="serve-", suffix=".log")
        os.close(fd)
        with open(self.log_path, "ab") as log:  # append mode: the child writes, we read any time
            super().__init__(
                args,
                cwd=ROOT,
                env={**os.environ, "PYTHONPATH": str(ROOT)},
                stdout=subprocess.PIPE,
                stderr=log,
                text=True,
            )

    def log(self) -> list[str]:
        """The lines serve has written to stderr so far."""
        return Path(self.log_path).read_text(encoding="utf-8", errors="replace").splitlines()


def start_serve(
    *extra: str, robot_id: str = "r7", backend: str = "sim://", listen: bool = True
) -> tuple[Serve, str]:
    """``myarm-hil serve --backend sim:// --robot-id r7`` on a free loopback port, once it is ready."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    where = ["--listen", endpoint] if listen else []
    proc = Serve(
        [
            sys.executable,
            "-m",
            "myarm_hil.cli",
            "serve",
            "--backend",
            backend,
            "--robot-id",
            robot_id,
            *where,
            *extra,
        ]
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.communicate(timeout=10)
        pytest.fail(f"serve exited before it was ready: {proc.log()[-3:]}")
    assert json.loads(line)["serving"] == f"myarm/{robot_id}"
    return proc, endpoint


def finish(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=10)  # also closes the pipes
    if isinstance(proc, Serve):
        Path(proc.log_path).unlink(missing_ok=True)


@pytest.fixture
def served_realtime() -> Iterator[tuple[Serve, str]]:
    proc, endpoint = start_serve()
    try:
        yield proc, endpoint
    finally:
        finish(proc)


def ask(session: Any, name: str, payload: str = "{}") -> dict[str, Any]:
    replies = list(session.get(f"myarm/r7/cmd/{name}", payload=payload, timeout=5.0))
    assert len(replies) == 1, replies
    r = replies[0]
    return dict(json.loads((r.ok if r.ok is not None else r.err).payload.to_string()))


def test_serve_runs_the_task_on_command_and_stops_on_sigterm(
    served: tuple[Serve, str],
) -> None:
    proc, endpoint = served
    states: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_state(sample: Any) -> None:
        with lock:
            states.append(json.loads(sample.payload.to_string()))

    with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
        sub = session.declare_subscriber("myarm/r7/state", on_state)
        deadline = time.monotonic() + 10
        while not states:
            assert time.monotonic() < deadline, "no idle state published"
            time.sleep(0.05)
        assert states[-1]["mode"] == "idle"
        # Bad input gets an error reply, never a crash.
        assert ask(session, "fly")["error"] == "unknown_command"
        assert ask(session, "start", "[1, 2]")["error"] == "bad_payload"
        assert ask(session, "start")["ok"] is True
        assert ask(session, "start")["error"] == "busy"
        deadline = time.monotonic() + 120
        while True:
            with lock:
                modes = [m["mode"] for m in states]
            if modes and modes[-1] == "done":
                break
            assert time.monotonic() < deadline, f"task not done; last mode {modes[-1] if modes else None}"
            time.sleep(0.1)
        status = ask(session, "status")
        assert status["ok"] and status["last_result"]["result"] == "done"
        sub.undeclare()
    with lock:
        seqs = [m["seq"] for m in states]
        modes = [m["mode"] for m in states]
    assert all(b > a for a, b in itertools.pairwise(seqs))
    seen = [m for i, m in enumerate(modes) if i == 0 or modes[i - 1] != m]
    for state in ("approach", "grasp", "transport", "insert", "release", "retreat", "return", "done"):
        assert state in seen, (state, seen)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0, proc.log()[-5:]


def test_estop_latches_until_reset(served: tuple[Serve, str]) -> None:
    proc, endpoint = served
    with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
        time.sleep(0.5)
        assert ask(session, "estop")["ok"] is True
        refused = ask(session, "start")
        assert refused["error"] == "faulted" and "reset" in refused["message"]
        assert ask(session, "status")["fault"]["code"] == "estop"
        assert ask(session, "reset")["mode"] == "idle"
        assert ask(session, "status")["fault"] is None
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) == 0, proc.log()[-5:]


def test_a_burst_of_bad_commands_is_answered_and_the_loop_keeps_its_rate(
    served_realtime: tuple[Serve, str],
) -> None:
    proc, endpoint = served_realtime
    states: list[tuple[float, dict[str, Any]]] = []
    lock = threading.Lock()

    def on_state(sample: Any) -> None:
        with lock:
            states.append((time.monotonic(), json.loads(sample.payload.to_string())))

    with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
        sub = session.declare_subscriber("myarm/r7/state", on_state)
        time.sleep(0.5)
        assert ask(session, "start")["ok"] is True
        deadline = time.monotonic() + 60
        while True:  # wait until the task is moving (planning done)
            with lock:
                moving = states and states[-1][1]["mode"] == "approach"
            if moving:
                break
            assert time.monotonic() < deadline, "task did not start"
            time.sleep(0.05)
        replies: list[Any] = []
        bad = ["fly", "start", "reset"] + ["nope"] * 7  # unknown, busy, busy (task running)
        payloads = ["{", "[]", "null", "{}", '{"x": 1}']
        t0 = time.monotonic()
        handles = [
            session.get(
                f"myarm/r7/cmd/{bad[i % len(bad)]}", payload=payloads[i % len(payloads)], timeout=30.0
            )
            for i in range(1000)
        ]
        for h in handles:
            replies.extend(h)
        t1 = time.monotonic()
        sub.undeclare()
        ask(session, "stop")
    errors = [json.loads(r.err.payload.to_string()) for r in replies if r.err is not None]
    assert len(replies) == 1000 and len(errors) == 1000
    assert {e["error"] for e in errors} <= {"unknown_command", "bad_payload", "busy"}
    with lock:
        during = [m for (t, m) in states if t0 <= t <= t1]
    # 20 Hz loop: ticks during the burst, with a generous bound (half the rate, two ticks slack).
    assert len(during) >= 0.5 * 20 * (t1 - t0) - 2, (len(during), t1 - t0)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0


def test_monitor_reports_a_killed_supervisor_within_half_a_second(
    served: tuple[Serve, str],
) -> None:
    proc, endpoint = served
    mon = subprocess.Popen(
        [sys.executable, "-m", "myarm_hil.cli", "monitor", "--connect", endpoint, "--duration", "30"],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[tuple[float, str]] = []

    def read() -> None:
        assert mon.stdout is not None
        for line in mon.stdout:
            lines.append((time.monotonic(), line.strip()))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 20
        while not any("r7 mode=idle" in line for _, line in lines):
            assert time.monotonic() < deadline, f"no status line: {lines[-5:]}"
            time.sleep(0.05)
        t_kill = time.monotonic()
        proc.kill()
        deadline = t_kill + 5
        while not any("LOST" in line for _, line in lines):
            assert time.monotonic() < deadline, f"loss not reported: {lines[-5:]}"
            time.sleep(0.01)
        t_lost = next(t for t, line in lines if "LOST" in line)
        assert t_lost - t_kill <= 0.5, f"reported {t_lost - t_kill:.2f} s after the kill"
    finally:
        mon.terminate()
        mon.communicate(timeout=10)
        reader.join(timeout=5)


def test_monitor_sends_a_command(served: tuple[Serve, str]) -> None:
    proc, endpoint = served
    out = run_cli("monitor", "--connect", endpoint, "--robot-id", "r7", "--send", "status")
    assert out.returncode == 0, out.stderr
    reply = json.loads(out.stdout.strip().splitlines()[-1])
    assert reply["ok"] is True and reply["mode"] == "idle"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0


def test_access_control_with_operator_monitor_and_anonymous_sessions() -> None:
    proc, endpoint = start_serve("--zenoh", "config/zenoh-acl.json5", "--fast")
    try:
        configs = {
            "operator": zenoh_config(file=str(ROOT / "config/zenoh-operator.json5"), connect=[endpoint]),
            "monitor": zenoh_config(file=str(ROOT / "config/zenoh-monitor.json5"), connect=[endpoint]),
            "anonymous": zenoh_config(listen=[], connect=[endpoint]),
        }
        seen: dict[str, int] = {}
        answers: dict[str, list[str]] = {}
        for who, conf in configs.items():
            count = [0]
            with zenoh.open(conf) as session:
                sub = session.declare_subscriber(
                    "myarm/r7/state", lambda _s, c=count: c.__setitem__(0, c[0] + 1)
                )
                time.sleep(1.0)
                replies = list(session.get("myarm/r7/cmd/status", payload="{}", timeout=2.0))
                answers[who] = [r.ok.payload.to_string() for r in replies if r.ok is not None]
                sub.undeclare()
            seen[who] = count[0]
        # The operator's command works; the monitor's and the anonymous one's are refused.
        assert len(answers["operator"]) == 1 and json.loads(answers["operator"][0])["ok"] is True
        assert answers["monitor"] == [] and answers["anonymous"] == []
        # State still reaches the monitor (and the operator), not the anonymous session.
        assert seen["monitor"] > 3 and seen["operator"] > 3
        assert seen["anonymous"] == 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        finish(proc)


class StateLog:
    """Every state sample of one robot, with its arrival time (thread-safe)."""

    def __init__(self, session: Any, robot_id: str = "r7") -> None:
        self._lock = threading.Lock()
        self._items: list[tuple[float, dict[str, Any]]] = []
        self._sub = session.declare_subscriber(f"myarm/{robot_id}/state", self._on)

    def _on(self, sample: Any) -> None:
        with self._lock:
            self._items.append((time.monotonic(), json.loads(sample.payload.to_string())))

    @property
    def items(self) -> list[tuple[float, dict[str, Any]]]:
        with self._lock:
            return list(self._items)

    def wait(self, pred: Any, timeout: float, what: str) -> dict[str, Any]:
        """The first sample (from now on) for which ``pred`` holds."""
        start = len(self.items)
        deadline = time.monotonic() + timeout
        while True:
            for _, msg in self.items[start:]:
                if pred(msg):
                    return msg
            last = self.items[-1][1] if self.items else {}
            assert time.monotonic() < deadline, (
                f"{what}: last state mode={last.get('mode')}, fault={last.get('fault')}"
            )
            time.sleep(0.02)

    def close(self) -> None:
        self._sub.undeclare()


HOME_Q = [0.0, 0.0, 0.0, -1.5707963, 0.0, -1.5707963, 0.0]  # config/robot-report.toml


def test_home_gripper_and_commands_out_of_turn() -> None:
    proc, endpoint = start_serve("--fast", backend="sim://?q0=zero")
    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            log = StateLog(session)
            first = log.wait(lambda m: m["mode"] == "idle", 10, "idle state")
            assert max(abs(x) for x in first["q"]) < 1e-9  # sim://?q0=zero
            assert len(first["joint_margin"]) == 7 and first["paused"] is False
            # Out of turn: nothing runs, so there is nothing to pause or resume.
            for name in ("pause", "resume"):
                r = ask(session, name)
                assert (r["ok"], r["error"]) == (False, "not_running"), r
            # The gripper: bad actions are refused naming what is allowed; good ones move it.
            for payload in ("{}", '{"action": "half"}', '{"action": 1}'):
                r = ask(session, "gripper", payload)
                assert r["error"] == "bad_payload" and '"open" or "close"' in r["message"], r
            assert ask(session, "gripper", '{"action": "close"}')["target"] == 0.0
            log.wait(lambda m: m["gripper"] == 0.0, 10, "gripper closed")
            assert ask(session, "gripper", '{"action": "open"}')["ok"] is True
            log.wait(lambda m: m["gripper"] == 1.0, 10, "gripper open")
            # home: a planned motion outside the task, through the safety layer.
            r = ask(session, "home")
            assert r["ok"] and r["at_home"] is False
            assert ask(session, "start")["error"] == "busy"
            assert ask(session, "gripper", '{"action": "close"}')["error"] == "busy"
            log.wait(lambda m: m["mode"] == "move", 30, "moving home")
            done = log.wait(lambda m: m["mode"] == "done", 30, "home reached")
            assert max(abs(a - b) for a, b in zip(done["q"], HOME_Q, strict=True)) < 2e-3
            status = ask(session, "status")
            assert status["last_result"] == {
                "motion": "home",
                "result": "done",
                "fault": None,
                "ticks": status["last_result"]["ticks"],
                "ended": status["last_result"]["ended"],  # the journal's wall time [s since epoch]
            }
            assert ask(session, "home")["at_home"] is True
            # Every state went out in order; the move went idle -> move -> done.
            modes = [m["mode"] for _, m in log.items]
            seen = [m for i, m in enumerate(modes) if i == 0 or modes[i - 1] != m]
            assert seen[-3:] == ["planning", "move", "done"], seen
            seqs = [m["seq"] for _, m in log.items]
            assert all(b > a for a, b in itertools.pairwise(seqs))
            log.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0, proc.log()[-5:]
    finally:
        finish(proc)


def test_pause_holds_the_arm_and_resume_finishes_the_task(
    served_realtime: tuple[Serve, str],
) -> None:
    proc, endpoint = served_realtime
    events: list[dict[str, Any]] = []
    with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
        session.declare_subscriber(
            "myarm/r7/event", lambda s: events.append(json.loads(s.payload.to_string()))
        )
        log = StateLog(session)
        log.wait(lambda m: m["mode"] == "idle", 10, "idle state")
        assert ask(session, "start")["ok"] is True
        log.wait(lambda m: m["mode"] == "transport", 90, "transport")
        r = ask(session, "pause")
        assert (r["ok"], r["paused"]) == (True, True)
        assert ask(session, "pause")["error"] == "already_paused"
        assert ask(session, "status")["paused"] is True
        # Within the 0.3 s ramp (and some slack) the reference stops; the arm then stands still.
        held = log.wait(lambda m: m["speed"] == 0.0, 2, "speed 0")
        assert held["paused"] is True and held["mode"] == "transport"
        time.sleep(1.0)
        later = log.items[-1][1]
        assert later["seq"] > held["seq"] + 10  # still ticking (and commanding) while paused
        assert later["mode"] == "transport" and later["speed"] == 0.0
        assert max(abs(a - b) for a, b in zip(later["q"], held["q"], strict=True)) < 2e-3
        r = ask(session, "resume")
        assert (r["ok"], r["paused"]) == (True, False)
        assert ask(session, "resume")["error"] == "not_paused"
        log.wait(lambda m: m["speed"] == 1.0, 2, "speed back to 1")
        log.wait(lambda m: m["mode"] == "done", 60, "task done")
        assert ask(session, "status")["last_result"]["result"] == "done"
        log.close()
    kinds = [e["kind"] for e in events]
    assert "paused" in kinds and "resumed" in kinds
    assert kinds.index("paused") < kinds.index("resumed")
    seqs = [e["seq"] for e in events]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0


def test_stop_is_controlled_and_estop_is_immediate(
    served_realtime: tuple[Serve, str],
) -> None:
    proc, endpoint = served_realtime
    with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
        log = StateLog(session)
        log.wait(lambda m: m["mode"] == "idle", 10, "idle state")
        assert ask(session, "start")["ok"] is True
        log.wait(lambda m: m["mode"] == "approach" and m["speed"] == 1.0, 90, "approach")
        time.sleep(1.0)
        assert ask(session, "stop")["mode"] == "stopping"
        stopped = log.wait(lambda m: m["mode"] == "stopped", 5, "stopped")
        # Decelerated: between the command and "stopped" the speed fell through the ramp.
        ramp = [m["speed"] for _, m in log.items if m["mode"] == "approach" and 0.0 < m["speed"] < 1.0]
        assert len(ramp) >= 3 and ramp == sorted(ramp, reverse=True)
        assert stopped["fault"] is None
        # estop: latched and immediate.
        assert ask(session, "reset")["mode"] == "idle"
        assert ask(session, "start")["ok"] is True
        log.wait(lambda m: m["mode"] == "approach", 90, "approach again")
        assert ask(session, "estop")["mode"] == "fault"
        halted = log.wait(lambda m: m["mode"] in ("stopped", "fault"), 2, "halted")
        assert halted["speed"] == 1.0 or halted["mode"] == "fault"  # no ramp before the halt
        log.wait(lambda m: m["mode"] == "fault", 2, "fault mode")
        assert ask(session, "start")["error"] == "faulted"
        assert ask(session, "home")["error"] == "faulted"
        assert ask(session, "gripper", '{"action": "open"}')["error"] == "faulted"
        log.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0


def test_two_robots_on_one_network_are_monitored_together() -> None:
    a, endpoint_a = start_serve("--fast", robot_id="left")
    b, endpoint_b = start_serve("--fast", "--connect", endpoint_a, robot_id="right")
    mon = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "myarm_hil.cli",
            "monitor",
            "--all",
            "--connect",
            endpoint_a,
            "--duration",
            "60",
        ],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []

    def read() -> None:
        assert mon.stdout is not None
        for line in mon.stdout:
            lines.append(line.strip())

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 20
        while not all(
            any(line.startswith(f"{rid} mode=idle") for line in lines) for rid in ("left", "right")
        ):
            assert time.monotonic() < deadline, f"not both robots seen: {lines[-6:]}"
            time.sleep(0.05)
        status = next(line for line in lines if line.startswith("right mode=idle"))
        # The status line: mode, rate, the tightest joint's margin and the fault.
        assert "margin=" in status and "°@J" in status and "fault=none" in status, status
        # Commands go to one robot only.
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint_b])) as session:
            replies = list(session.get("myarm/right/cmd/home", payload="{}", timeout=5.0))
            assert json.loads(replies[0].ok.payload.to_string())["at_home"] is True
            replies = list(session.get("myarm/*/cmd/status", payload="{}", timeout=5.0))
            ids = sorted(str(r.ok.key_expr).split("/")[1] for r in replies)
            assert ids == ["left", "right"]
        b.kill()
        deadline = time.monotonic() + 5
        while not any(line.startswith("right LOST") for line in lines):
            assert time.monotonic() < deadline, f"loss not reported: {lines[-6:]}"
            time.sleep(0.02)
        assert not any(line.startswith("left LOST") for line in lines)
    finally:
        mon.terminate()
        mon.communicate(timeout=10)
        reader.join(timeout=5)
        finish(b)
        finish(a)


def test_a_site_router_from_the_example_config_carries_two_clients() -> None:
    # The router is config/zenoh-router.json5 opened in this process (zenohd reads the same
    # schema), on a free loopback port; serve and monitor run as its clients.
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    client = str(ROOT / "config" / "zenoh-client.json5")  # serve's: it logs in as `robot`
    monitor, operator = (str(ROOT / "config" / f"zenoh-{who}.json5") for who in ("monitor", "operator"))
    router = zenoh_config(file=str(ROOT / "config" / "zenoh-router.json5"), listen=[router_ep])
    # The file's dictionary path is relative to where zenohd runs; this process may run elsewhere.
    router.insert_json5(
        "transport/auth/usrpwd/dictionary_file", json.dumps(str(ROOT / "config" / "zenoh-users.txt"))
    )
    with zenoh.open(router):
        procs = [
            start_serve("--fast", "--zenoh", client, "--connect", router_ep, robot_id=rid, listen=False)[0]
            for rid in ("arm1", "arm2")
        ]
        try:
            out = run_cli("monitor", "--all", "--zenoh", monitor, "--connect", router_ep, "--duration", "2.5")
            assert out.returncode == 0, out.stderr
            for rid in ("arm1", "arm2"):
                assert any(line.startswith(f"{rid} mode=idle") for line in out.stdout.splitlines()), (
                    out.stdout
                )
            # And a command through the router reaches the one robot it names.
            with zenoh.open(zenoh_config(file=operator, connect=[router_ep])) as session:
                replies = list(session.get("myarm/arm2/cmd/status", payload="{}", timeout=5.0))
                assert [str(r.ok.key_expr) for r in replies] == ["myarm/arm2/cmd/status"]
            for p in procs:
                p.send_signal(signal.SIGTERM)
                assert p.wait(timeout=20) == 0
        finally:
            for p in procs:
                finish(p)


def test_a_fault_in_serve_is_published_with_its_last_ticks_and_no_event_is_lost() -> None:
    # The simulator glitches J1's reading 12 s (simulated) after connecting: mid-task.
    proc, endpoint = start_serve("--fast", backend="sim://?inject=glitch@12")
    events: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_event(sample: Any) -> None:
        with lock:
            events.append(json.loads(sample.payload.to_string()))

    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            session.declare_subscriber("myarm/r7/event", on_event)
            log = StateLog(session)
            log.wait(lambda m: m["mode"] == "idle", 10, "idle state")
            assert ask(session, "start")["ok"] is True
            faulted = log.wait(lambda m: m["mode"] == "fault", 60, "the injected fault")
            assert faulted["fault"]["code"] == "encoder_jump"
            assert ask(session, "start")["error"] == "faulted"
            # Reset re-enables from where the arm is; the task then runs to the end.
            assert ask(session, "reset")["mode"] == "idle"
            assert ask(session, "start")["ok"] is True
            log.wait(lambda m: m["mode"] == "done", 60, "done after the reset")
            time.sleep(0.3)
            log.close()
        with lock:
            got = list(events)
        seqs = [e["seq"] for e in got]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), seqs  # no gaps, no repeats
        fault = next(e for e in got if e["kind"] == "fault")
        assert fault["code"] == "encoder_jump" and "J1" in fault["message"]
        assert len(fault["log"]) == 20
        assert fault["log"][-1]["k"] == fault["log"][0]["k"] + 19
        assert {"q", "q_cmd", "dq_cmd", "position_error", "mode"} <= set(fault["log"][-1])
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        # The journal's story: the fault with its code, then the reset that cleared it.
        log = proc.log()
        at = next(i for i, line in enumerate(log) if "fault encoder_jump: " in line and "J1" in line)
        assert any("-> fault (encoder_jump: " in line for line in log[:at]), log
        assert any("command reset: ok" in line for line in log[at:]), log[at:]
    finally:
        finish(proc)


def assert_one_line_error(out: subprocess.CompletedProcess[str], *parts: str) -> str:
    """Exit 2 and exactly one stderr line ``myarm-hil: error: ...`` naming ``parts``; no traceback."""
    assert "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("myarm-hil: error: "), lines[0]
    for part in parts:
        assert part in lines[0], (part, lines[0])
    assert out.returncode == 2, (out.returncode, out.stderr)
    return lines[0]


def test_a_second_serve_on_a_port_in_use_is_one_line_and_exit_2(
    served: tuple[Serve, str],
) -> None:
    proc, endpoint = served
    out = run_cli("serve", "--fast", "--robot-id", "r8", "--listen", endpoint)
    line = assert_one_line_error(out, endpoint, "in use", "--listen")
    assert "serving" not in out.stdout, out.stdout
    assert "os error" not in line and ".rs:" not in line, line  # Zenoh's internals stay out
    assert proc.poll() is None  # the first serve carries on


@pytest.mark.parametrize(
    ("args", "parts"),
    [
        # 192.0.2.0/24 is reserved for documentation: no interface here has it.
        (
            ("serve", "--listen", "tcp/192.0.2.1:7447", "--insecure"),
            ("tcp/192.0.2.1:7447", "cannot listen", "0.0.0.0"),
        ),
        (("serve", "--listen", "bogus"), ("--listen", "'bogus'", "tcp/")),
        (("serve", "--connect", "bogus"), ("--connect", "'bogus'", "tcp/")),
        (("monitor", "--connect", "bogus"), ("--connect", "'bogus'", "tcp/")),
    ],
    ids=["unassignable", "listen-bogus", "connect-bogus", "monitor-connect-bogus"],
)
def test_zenoh_endpoint_errors_are_one_line_and_exit_2(args: tuple[str, ...], parts: tuple[str, ...]) -> None:
    extra = (
        ["--fast", "--listen", f"tcp/127.0.0.1:{free_port()}"] if args[:2] == ("serve", "--connect") else []
    )
    out = run_cli(*args, *extra)
    line = assert_one_line_error(out, *parts)
    assert "os error" not in line and ".rs:" not in line and "Json5Err" not in line, line


def in_order(lines: list[str], *parts: str) -> None:
    """Each of ``parts`` is in a line, each after the line of the one before it."""
    at = 0
    for part in parts:
        found = next((i for i in range(at, len(lines)) if part in lines[i]), None)
        assert found is not None, f"{part!r} not after line {at}: {lines[at:][:12]}"
        at = found + 1


def test_serve_logs_one_line_per_event_to_stderr() -> None:
    proc, endpoint = start_serve("--fast")
    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            log = StateLog(session)
            log.wait(lambda m: m["mode"] == "idle", 10, "idle state")
            assert ask(session, "status")["ok"] is True
            assert ask(session, "fly")["error"] == "unknown_command"
            assert ask(session, "gripper", '{"action": "close"}')["ok"] is True
            assert ask(session, "start")["ok"] is True
            log.wait(lambda m: m["mode"] == "done", 90, "task done")
            assert ask(session, "estop")["ok"] is True
            assert ask(session, "reset")["mode"] == "idle"
            log.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        lines = proc.log()
    finally:
        finish(proc)
    assert not any("Traceback" in line for line in lines), lines
    in_order(
        lines,
        f"up: myarm/r7 (backend sim://, listen {endpoint}), mode idle",
        "command status: ok",
        "command fly: refused (unknown_command): 'fly' is not a command",
        'command gripper {"action": "close"}: ok',
        "command start: ok, mode planning",
        "mode idle -> planning",
        "mode planning -> approach",
        "mode approach -> grasp",
        "mode grasp -> transport (grasp point",
        "mode return -> done",
        "fault estop: emergency stop requested",
        "command estop: ok",
        "command reset: ok, mode idle",
        "down: SIGTERM, mode idle, arm held",
    )
    assert lines[-1].endswith("down: SIGTERM, mode idle, arm held"), lines[-3:]
    # One line per event: the mode lines are the FSM's transitions, each once.
    assert sum("-> grasp" in line for line in lines) == 1, lines


UNIT = ROOT / "config" / "myarm-hil.service"


def test_the_systemd_unit_runs_serve_and_restarts_on_failure() -> None:
    import configparser
    import shlex

    from myarm_hil.cli_args import parser

    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys are case-sensitive
    unit.read(UNIT, encoding="utf-8")
    argv = shlex.split(unit["Service"]["ExecStart"])
    assert argv[0].endswith("/.venv/bin/myarm-hil") and argv[1] == "serve", argv
    args = parser().parse_args(argv[1:])  # every flag is one serve accepts
    assert args.command == "serve" and args.backend.startswith("serial:///dev/ttyAMA0"), args
    assert unit["Service"]["Restart"] == "on-failure"
    assert unit["Install"]["WantedBy"] == "multi-user.target"


def test_the_systemd_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    import shutil

    analyze, true = shutil.which("systemd-analyze"), shutil.which("true")
    if analyze is None or true is None:
        pytest.skip("systemd-analyze is not installed")
    # verify insists that ExecStart's program exists: the Pi's venv path becomes /bin/true here.
    text = UNIT.read_text(encoding="utf-8")
    program = text.split("ExecStart=", 1)[1].split()[0]
    copy = tmp_path / UNIT.name
    copy.write_text(text.replace(program, true), encoding="utf-8")
    out = subprocess.run(
        [analyze, "verify", "--man=no", str(copy)], capture_output=True, text=True, timeout=60, check=False
    )
    # It exits 0 on some mistakes (an unknown Restart= value is "ignored"): stderr must be empty.
    assert out.returncode == 0 and out.stderr == "", out.stderr
