"""``serve`` against its own network and a failing arm (issue 15): fuzzed selectors and payloads,
a killed or frozen backend, estop ahead of a flood, a bounded queue, the journal of a restart.

Every test runs real ``serve`` processes and talks to them over real Zenoh sessions on loopback.
No assertion depends on timing: the service reports the order it acted in, and the tests wait
for conditions with generous deadlines.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

zenoh = pytest.importorskip("zenoh")
from test_service import ROOT, Serve, StateLog, ask, finish, free_port, start_serve  # noqa: E402

from myarm_hil.app.telemetry import zenoh_config  # noqa: E402

pytestmark = pytest.mark.timeout(180)

OUR_KEYS = "myarm/r7/cmd/**"


def replies_of(handle: Any) -> list[dict[str, Any]]:
    """Each reply of one get as {"ok": bool (a Zenoh ok reply), "key": str | None, "body": ...}."""
    out: list[dict[str, Any]] = []
    for r in handle:
        sample = r.ok if r.ok is not None else r.err
        text = sample.payload.to_string()
        try:
            body: Any = json.loads(text)
        except ValueError:
            body = text
        key = str(r.ok.key_expr) if r.ok is not None else None
        out.append({"ok": r.ok is not None, "key": key, "body": body})
    return out


class Events:
    """Every event of robot r7 (thread-safe)."""

    def __init__(self, session: Any) -> None:
        self._lock = threading.Lock()
        self._items: list[dict[str, Any]] = []
        self._sub = session.declare_subscriber("myarm/r7/event", self._on)

    def _on(self, sample: Any) -> None:
        with self._lock:
            self._items.append(json.loads(sample.payload.to_string()))

    def wait(self, pred: Any, timeout: float, what: str) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                found = next((e for e in self._items if pred(e)), None)
            if found is not None:
                return found
            assert time.monotonic() < deadline, what
            time.sleep(0.02)

    def close(self) -> None:
        self._sub.undeclare()


# -- item 1: nothing a client sends ends the service

CHUNKS = ["myarm", "r7", "r8", "cmd", "status", "start", "stop", "x", "*", "**", "r*", "$*", "st$*", "é"]
NAMES = ["status", "pause", "resume", "fly", "reset", "gripper", "stop", "x", ""]


def fuzz_key(rng: random.Random) -> str:
    """A key expression: mostly of the command form with a twist, sometimes any chunks."""
    if rng.random() < 0.6:
        robot = rng.choice(["r7", "*", "**", "r*", "$*", "r7/x"])
        name = rng.choice(NAMES) or rng.choice(CHUNKS)
        extra = rng.choice(["", "", "/x", "/**", "/status", "/*"])
        prefix = rng.choice(["", "", "x/"])
        return f"{prefix}myarm/{robot}/cmd/{name}{extra}"
    return "/".join(rng.choice(CHUNKS) for _ in range(rng.randint(1, 6)))


def fuzz_json(rng: random.Random, depth: int = 0) -> Any:
    kind = rng.randint(0, 7 if depth < 4 else 3)
    if kind == 0:
        return rng.choice([None, True, False, 0, -1, 1e308, 2**70, 0.5])
    if kind == 1:
        return rng.choice(["open", "close", "", "\u0000", "\ud800", "é" * 50, "x" * rng.randint(0, 3000)])
    if kind == 2:
        return rng.choice(["action", "timeout_s", "{"])
    if kind == 3:
        return {"action": rng.choice(["open", "close", "half", 1, None, [], {}])}
    if kind in (4, 5):
        keys = ["action", "timeout_s", "a", "", "é"]
        return {rng.choice(keys): fuzz_json(rng, depth + 1) for _ in range(3)}
    return [fuzz_json(rng, depth + 1) for _ in range(rng.randint(0, 4))]


def fuzz_payload(rng: random.Random) -> bytes:
    """A payload from a small grammar: JSON values, deep nests, broken JSON, bytes, big strings."""
    kind = rng.randint(0, 9)
    if kind <= 3:
        return json.dumps(fuzz_json(rng)).encode()
    if kind == 4:
        n = rng.choice([20, 200, 1000, 5000])
        opener, closer = rng.choice([("[", "]"), ('{"a":', "}")])
        return (opener * n + "1" + closer * n).encode()
    if kind == 5:  # truncated or spliced JSON
        text = json.dumps(fuzz_json(rng))
        return text[: rng.randint(0, len(text))].encode() + rng.choice([b"", b"}", b"]]", b'"', b"\\"])
    if kind == 6:
        return bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    if kind == 7:
        return rng.choice([b"", b"   ", b"{}", b"NaN", b"Infinity", b"-0", b"1" * 5000, b'{"a":1,"a":2}'])
    if kind == 8:
        return json.dumps({"action": "x" * rng.choice([1000, 70_000, 300_000])}).encode()
    return ('{"timeout_s": ' + rng.choice(["0", "-1", "1e-9", "1e999", '"x"', "null", "5"]) + "}").encode()


def well_formed(reply: dict[str, Any], query_key: str) -> None:
    body = reply["body"]
    assert isinstance(body, dict) and isinstance(body.get("ok"), bool), reply
    assert body["ok"] is reply["ok"], reply
    if reply["ok"]:
        key = reply["key"]
        assert key.startswith("myarm/r7/cmd/") and zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(query_key))
        assert body["command"] == key.rsplit("/", 1)[-1]
    else:
        assert isinstance(body.get("error"), str) and isinstance(body.get("message"), str), reply


def test_known_killers_get_an_error_reply_and_serve_lives() -> None:
    proc, endpoint = start_serve("--fast")
    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            time.sleep(0.5)
            cases = [
                ("myarm/r7/cmd/start", "[" * 1000 + "]" * 1000),
                ("myarm/r7/cmd/gripper", '{"action":' * 1000 + "1" + "}" * 1000),
                ("myarm/r7/cmd/x/status", "{}"),
                ("myarm/*/cmd/x/status", "{}"),
                ("myarm/r7/cmd/**", "{}"),
                ("myarm/**", "{}"),
                ("myarm/r7/cmd/status", "x" * 200_000),
            ]
            for key, payload in cases:
                got = replies_of(session.get(key, payload=payload, timeout=10.0))
                assert len(got) == 1, (key, got)
                well_formed(got[0], key)
                assert got[0]["ok"] is False, (key, got)
                assert proc.poll() is None, (key, proc.log()[-5:])
            # Beyond Zenoh's own limit the message is dropped before it reaches us.
            list(session.get("myarm/r7/cmd/status", payload=b"x" * 6_000_000, timeout=3.0))
            assert ask(session, "status")["ok"] is True
            # The wildcard robot id: each robot answers on its own concrete key.
            got = replies_of(session.get("myarm/*/cmd/status", payload="{}", timeout=5.0))
            assert [g["key"] for g in got] == ["myarm/r7/cmd/status"], got
        assert proc.poll() is None
        assert not any("Traceback" in line for line in proc.log()), proc.log()[-20:]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        finish(proc)


def test_fuzzed_selectors_and_payloads_are_each_answered_once() -> None:
    proc, endpoint = start_serve("--fast")
    rng = random.Random(15)
    ours = zenoh.KeyExpr(OUR_KEYS)
    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            time.sleep(0.5)
            sent = 0
            for _ in range(24):
                batch: list[tuple[str, Any]] = []
                while len(batch) < 25:
                    key = fuzz_key(rng)
                    params = rng.choice(["", "", "?x=1", "?_anyke", "?a=b;c=d", "?é=%"])
                    try:
                        ke = zenoh.KeyExpr(key)
                    except zenoh.ZError:
                        continue  # not a key expression: the client library refuses it itself
                    handle = session.get(key + params, payload=fuzz_payload(rng), timeout=10.0)
                    batch.append((key, ke, handle))  # type: ignore[arg-type]
                for key, ke, handle in batch:  # type: ignore[misc]
                    got = replies_of(handle)
                    if ke.intersects(ours):
                        assert len(got) == 1, (key, got)
                        well_formed(got[0], key)
                    else:
                        assert got == [], (key, got)
                sent += len(batch)
                assert proc.poll() is None, proc.log()[-5:]
            assert sent == 600
            assert ask(session, "status")["ok"] is True
        assert not any("Traceback" in line for line in proc.log()), proc.log()[-20:]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        finish(proc)


# -- item 2: a lost backend is a latched fault


class Emulator:
    """``myarm-hil emulate`` as a child process: over TCP on ``port``, or on a pty whose path a
    symlink at ``link`` names (a restarted emulator gets a new pty; the link follows it)."""

    def __init__(self, *, port: int | None = None, link: Path | None = None) -> None:
        self.port, self.link = port, link
        self.proc: subprocess.Popen[str] | None = None
        self.start()

    def start(self) -> None:
        where = ["--tcp", f"127.0.0.1:{self.port}"] if self.port is not None else ["--pty"]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "myarm_hil.cli", "emulate", *where],
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()
        assert line, "the emulator did not start"
        if self.link is not None:
            tmp = self.link.with_suffix(".new")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(line)
            os.replace(tmp, self.link)

    @property
    def url(self) -> str:
        return (
            f"serial://socket://127.0.0.1:{self.port}" if self.port is not None else f"serial://{self.link}"
        )

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)
        if sig == signal.SIGKILL:
            self.proc.wait(timeout=10)
            self.proc.communicate(timeout=10)

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
            self.proc.communicate(timeout=10)


@pytest.mark.parametrize("how", ["tcp-killed", "pty-killed", "tcp-frozen"])
def test_a_lost_backend_is_a_latched_fault_and_reset_reconnects(how: str, tmp_path: Path) -> None:
    emu = Emulator(port=free_port()) if how.startswith("tcp") else Emulator(link=tmp_path / "arm")
    proc: Serve | None = None
    try:
        proc, endpoint = start_serve(backend=emu.url)
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            log, events = StateLog(session), Events(session)
            log.wait(lambda m: m["mode"] == "idle" and m["fault"] is None, 20, "idle state")
            # The arm goes away while the gripper closes (a command in flight).
            assert ask(session, "gripper", '{"action": "close"}')["ok"] is True
            emu.signal(signal.SIGSTOP if how.endswith("frozen") else signal.SIGKILL)
            fault = events.wait(lambda e: e["kind"] == "fault", 20, "no fault event")
            assert fault["code"] == "backend", fault
            # State keeps coming, marked stale, with the fault.
            first = log.wait(lambda m: m["stale"] is True, 10, "no stale state")
            later = log.wait(lambda m: m["seq"] >= first["seq"] + 5, 20, "state stopped")
            assert later["stale"] is True and later["fault"]["code"] == "backend", later
            assert later["mode"] == "fault"
            assert proc.poll() is None, proc.log()[-5:]
            # A command still gets its answer; a reset while the arm is away fails and says so.
            assert ask(session, "status")["fault"]["code"] == "backend"
            if how.endswith("killed"):
                refused = ask(session, "reset")
                assert refused["ok"] is False and refused["error"] == "backend", refused
                emu.start()
            else:
                emu.signal(signal.SIGCONT)
            r = ask(session, "reset")
            assert r["ok"] is True and r["mode"] == "idle", r
            fresh = log.wait(lambda m: m["stale"] is False, 10, "no fresh state after reset")
            assert fresh["fault"] is None and fresh["mode"] == "idle"
            status = ask(session, "status")
            assert status["ok"] and status["fault"] is None
            log.close()
            events.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0, proc.log()[-5:]
        assert not any("Traceback" in line for line in proc.log()), proc.log()[-20:]
    finally:
        if proc is not None:
            finish(proc)
        emu.close()


# -- item 4: commands by priority, with bounds


def test_estop_is_acted_on_ahead_of_a_flood_of_queued_commands() -> None:
    proc, endpoint = start_serve(backend="sim://?q0=zero")  # real time: 20 Hz ticks
    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            log = StateLog(session)
            log.wait(lambda m: m["mode"] == "idle", 20, "idle state")
            assert ask(session, "home")["ok"] is True
            log.wait(lambda m: m["mode"] == "move", 60, "moving home")
            flood = [session.get("myarm/r7/cmd/status", payload="{}", timeout=30.0) for _ in range(2000)]
            estop = replies_of(session.get("myarm/r7/cmd/estop", payload="{}", timeout=30.0))
            statuses = [replies_of(h) for h in flood]
            log.close()
        assert len(estop) == 1 and estop[0]["ok"], estop
        e = estop[0]["body"]
        assert all(len(s) == 1 for s in statuses)
        bodies = [s[0]["body"] for s in statuses]
        busy = [b for b in bodies if not b["ok"] and b["error"] == "busy"]
        answered = [b for b in bodies if b.get("n") is not None]
        assert {b["error"] for b in bodies if not b["ok"]} <= {"busy", "expired"}
        assert busy, "the queue is bounded: some of the flood is refused at once"
        # Deterministic by the service's own counters: commands were waiting when the estop came,
        # it overtook them, and at most the one being answered finished between its arrival and it.
        assert e["queued_at_rx"] >= 1, e
        overtaken = [b for b in answered if b["rx"] < e["rx"] and b["n"] > e["n"]]
        assert overtaken, e
        assert e["answered_since_rx"] <= 1, e
        between = [b for b in answered if e["n_at_rx"] < b["n"] < e["n"]]
        assert len(between) == e["answered_since_rx"]
        print(  # noqa: T201  (the measured numbers, for the record: pytest -s)
            f"estop waited {e['waited_s'] * 1000:.1f} ms behind {e['queued_at_rx']} queued, "
            f"{len(busy)} busy, {len(overtaken)} overtaken"
        )
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        finish(proc)


def test_a_command_whose_client_gave_up_is_not_executed_but_estop_is() -> None:
    proc, endpoint = start_serve("--fast")
    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            log = StateLog(session)
            log.wait(lambda m: m["mode"] == "idle" and m["gripper"] == 1.0, 20, "idle state")
            # timeout_s: how long the client waits; a command that waited longer is not run.
            r = ask(session, "gripper", '{"action": "close", "timeout_s": 1e-9}')
            assert r["ok"] is False and r["error"] == "expired", r
            r = ask(session, "start", '{"timeout_s": 1e-9}')
            assert r["error"] == "expired", r
            r = ask(session, "status")
            assert r["mode"] == "idle" and r["last_result"] is None, r
            later = log.wait(lambda m: m["seq"] > 0, 5, "state")
            log.wait(lambda m: m["seq"] >= later["seq"] + 5, 10, "more state")
            assert all(m["gripper"] == 1.0 for _, m in log.items), "an expired gripper command moved it"
            for bad in ("0", "-1", '"x"', "1e999"):
                assert ask(session, "status", '{"timeout_s": ' + bad + "}")["error"] == "bad_payload"
            # estop always runs, late or not, and says how late.
            r = ask(session, "estop", '{"timeout_s": 1e-9}')
            assert r["ok"] is True and r["waited_s"] > 1e-9, r
            assert ask(session, "status")["fault"]["code"] == "estop"
            log.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        finish(proc)


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


RSS_BOUND = 30 * 2**20  # growth allowed over the soak [bytes]


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
def test_memory_stays_flat_under_a_query_flood() -> None:
    proc, endpoint = start_serve()
    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            log = StateLog(session)
            log.wait(lambda m: m["mode"] == "idle", 20, "idle state")

            def flood(n: int) -> dict[str, int]:
                counts: dict[str, int] = {}
                for _ in range(n // 1000):
                    handles = [
                        session.get("myarm/r7/cmd/status", payload='{"x": "' + "y" * 200 + '"}', timeout=30.0)
                        for _ in range(1000)
                    ]
                    for h in handles:
                        got = replies_of(h)
                        assert len(got) == 1, got
                        b = got[0]["body"]
                        key = "ok" if b["ok"] else b["error"]
                        counts[key] = counts.get(key, 0) + 1
                return counts

            flood(2000)  # warm-up: Zenoh's and Python's pools reach their working size
            before = rss_bytes(proc.pid)
            counts = flood(20_000)
            after = rss_bytes(proc.pid)
            assert sum(counts.values()) == 20_000
            assert set(counts) <= {"ok", "busy", "expired"}, counts
            log.wait(lambda m: True, 5, "state after the flood")  # the loop is still publishing
            log.close()
            assert ask(session, "status")["ok"] is True
        print(f"RSS {before / 2**20:.1f} -> {after / 2**20:.1f} MiB over 20000 queries: {counts}")  # noqa: T201
        assert after - before < RSS_BOUND, (before, after)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        finish(proc)


# -- item 6: the journal


@pytest.fixture(autouse=True)
def state_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """serve's journal goes to $XDG_STATE_HOME/myarm-hil/<id>.json: here, a temporary folder."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    yield tmp_path / "myarm-hil" / "r7.json"


def test_the_journal_defaults_to_the_state_home(state_home: Path) -> None:
    from myarm_hil.app.journal import default_journal

    assert default_journal("r7") == state_home


def test_a_restart_reports_the_interrupted_task(tmp_path: Path) -> None:
    journal_file = tmp_path / "journal" / "arm.json"
    proc, endpoint = start_serve("--journal", str(journal_file))
    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            log = StateLog(session)
            log.wait(lambda m: m["mode"] == "idle", 20, "idle state")
            assert ask(session, "start")["ok"] is True
            log.wait(lambda m: m["mode"] == "approach", 90, "task moving")
            log.close()
        journal = json.loads(journal_file.read_text())
        assert journal["running"]["motion"] == "task", journal
        proc.kill()  # no clean shutdown: the journal still says the task is running
        proc.wait(timeout=10)
    finally:
        finish(proc)
    proc, endpoint = start_serve("--fast", "--journal", str(journal_file))
    try:
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            status = ask(session, "status")
            last = status["last_result"]
            assert last is not None and last["result"] == "interrupted" and last["motion"] == "task", status
            # The next task's end replaces it, in the status and in the journal.
            log = StateLog(session)
            assert ask(session, "start")["ok"] is True
            log.wait(lambda m: m["mode"] == "done", 90, "task done")
            log.close()
            assert ask(session, "status")["last_result"]["result"] == "done"
        journal = json.loads(journal_file.read_text())
        assert journal["running"] is None and journal["last_result"]["result"] == "done", journal
        assert any("up: myarm/r7" in line and "interrupted" in line for line in proc.log()), proc.log()[:5]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        finish(proc)


class _LockedWake(threading.Event):
    """The wake event as the loop holds it when a signal lands: inside ``wait`` or ``clear``, its
    lock taken by the very thread the handler then runs on. Taking it there waits for ever."""

    def set(self) -> None:
        raise AssertionError("the signal handler took the wake event's lock (a self-deadlock)")


def test_a_signal_that_lands_inside_the_wake_lock_still_ends_the_service(tmp_path: Path) -> None:
    # CI once saw serve ignore SIGTERM for 20 s: the handler set an Event on the loop's thread
    # while the loop was inside that Event's lock. Now the handler sets plain flags only.
    from myarm_hil.app.service import Service
    from myarm_hil.app.telemetry import open_session
    from myarm_hil.backend import SimClock, open_backend
    from myarm_hil.config import (
        DEFAULT_ROBOT,
        DEFAULT_SCENE,
        DEFAULT_SUPERVISOR,
        load_robot,
        load_scene,
        load_supervisor,
    )

    model, clock = load_robot(DEFAULT_ROBOT), SimClock()
    backend = open_backend("sim://", model=model, clock=clock)
    conf = zenoh_config(listen=[f"tcp/127.0.0.1:{free_port()}"])
    with open_session(conf) as session, backend:
        service = Service(
            backend, model, load_scene(DEFAULT_SCENE), load_supervisor(DEFAULT_SUPERVISOR), session, "sig1",
            clock=clock, journal=tmp_path / "journal.json",
        )  # fmt: skip
        try:
            real_wake, service._wake = service._wake, _LockedWake()
            service.shutdown("SIGTERM", in_signal_handler=True)  # returns: no lock taken
            service._wake = real_wake
            service.run()  # sees the flag within one idle period, holds the arm, returns
        finally:
            service.close()
        assert backend.read().dq.tolist() == [0.0] * model.n
