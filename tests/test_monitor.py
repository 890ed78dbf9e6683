"""``myarm-hil monitor`` as a real process against real ``serve`` processes on loopback, and the
Monitor in process against fake robots on real Zenoh sessions: STALE, RESTARTED, and a grammar
fuzz of state, event and heartbeat payloads."""

from __future__ import annotations

import json
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")
from test_service import ROOT, Serve, finish, free_port, run_cli, start_serve  # noqa: E402

from myarm_hil.app.monitor import MAX_MESSAGE_BYTES, Monitor, RobotView  # noqa: E402
from myarm_hil.app.telemetry import DEFAULT_LISTEN, state_dict, zenoh_config  # noqa: E402
from myarm_hil.backend import JointState  # noqa: E402
from myarm_hil.errors import ArmError  # noqa: E402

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


# ------------------------------------------------- the Monitor against fake robots, in process


class FakeClock:
    """The Monitor's clock, moved by hand: arrivals and polls see exactly the times set."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def legit_state(seq: int, mode: str = "transport", **extra: object) -> dict[str, object]:
    """A state as serve publishes it (the real schema function)."""
    q = np.array([0.0, 0.1, 0.0, -1.5, 0.0, -1.5, 0.0])
    measured = JointState(q, np.zeros(7), 0.0, 0.05 * seq)
    msg = state_dict(
        seq,
        0.05 * seq,
        mode,
        measured,
        q,
        np.eye(4),
        status="ok",
        reasons=[],
        cond=3.0,
        fault=None,
        margin=np.full(7, 0.2),
    )
    msg.update(extra)
    return msg


class Net:
    """A publisher session (the fake robots) and a Monitor on a second session connected to it."""

    def __init__(self, *, clock: Callable[[], float] = time.monotonic) -> None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.pub = zenoh.open(zenoh_config(listen=[endpoint]))
        self.sub = zenoh.open(zenoh_config(listen=[], connect=[endpoint]))
        self.lines: list[str] = []
        self.monitor = Monitor(self.sub, out=self.lines.append, clock=clock)
        self.tokens: list[Any] = []
        # Wait until all three subscriptions reach the publisher: a probe robot on each key.
        deadline = time.monotonic() + 30
        while not self._probe_seen():
            assert time.monotonic() < deadline, "the monitor's subscriptions never arrived"
            self.put("probe", "state", legit_state(1))
            self.put("probe", "event", {"seq": 1, "kind": "probe"})
            self.put("probe", "alive", {"seq": 1, "t": 0.0})
            time.sleep(0.05)

    def _probe_seen(self) -> bool:
        view = self.monitor.robots.get("probe")
        return view is not None and bool(view.states_seen and view.events_seen and view.beats_seen)

    def put(self, rid: str, key: str, payload: object) -> None:
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        # BLOCK: on loopback every message arrives, so the test can count them all.
        self.pub.put(f"myarm/{rid}/{key}", data, congestion_control=zenoh.CongestionControl.BLOCK)

    def token(self, rid: str) -> None:
        self.tokens.append(self.pub.liveliness().declare_token(f"myarm/{rid}/alive"))

    def poll(self, *, status: bool = False) -> list[str]:
        n = len(self.lines)
        self.monitor.poll(status=status)
        return [line for line in self.lines[n:] if not line.startswith("probe ")]

    def close(self) -> None:
        self.monitor.close()
        for token in self.tokens:
            token.undeclare()
        self.sub.close()
        self.pub.close()


def wait_until(pred: Callable[[], bool], what: str, timeout: float = 30.0) -> None:
    """A condition with a generous deadline (never a measured time)."""
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, what
        time.sleep(0.005)


def _view(net: Net, rid: str) -> RobotView | None:
    return net.monitor.robots.get(rid)


def _count(net: Net, rid: str, field: str) -> int:
    view = _view(net, rid)
    return 0 if view is None else int(getattr(view, field))


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def net(clock: FakeClock) -> Iterator[Net]:
    n = Net(clock=clock)
    try:
        yield n
    finally:
        n.close()


PERIOD = 0.125  # a fake robot's heartbeat period [s] (exact in binary: no drift in the sums)


def _step(net: Net, clock: FakeClock, rid: str, *, state: dict[str, object] | None, beat: int) -> list[str]:
    """One period of a fake robot: its heartbeat and, if given, a state; then a poll."""
    clock.t += PERIOD
    beats, states = _count(net, rid, "beats_seen"), _count(net, rid, "states_seen")
    net.put(rid, "alive", {"seq": beat, "t": time.time()})
    if state is not None:
        net.put(rid, "state", state)
    wait_until(lambda: _count(net, rid, "beats_seen") == beats + 1, "the heartbeat")
    if state is not None:
        wait_until(lambda: _count(net, rid, "states_seen") == states + 1, "the state")
    return net.poll()


def test_a_robot_whose_state_stops_while_its_heartbeat_goes_on_is_stale(net: Net, clock: FakeClock) -> None:
    net.token("r1")
    for k in range(1, 21):
        assert _step(net, clock, "r1", state=legit_state(k), beat=k) == []
    [line] = net.poll(status=True)
    assert line.startswith("r1 mode=transport seq=20 "), line
    # Only the state stops. A state each 0.125 s: the threshold is max(1 s, 5 x 0.125 s) = 1 s.
    for k in range(21, 29):
        assert _step(net, clock, "r1", state=None, beat=k) == [], f"stale too early at beat {k}"
    assert _step(net, clock, "r1", state=None, beat=29) == ["r1 STALE (no state for 1.1 s)"]
    for k in range(30, 34):
        assert _step(net, clock, "r1", state=None, beat=k) == []  # said once
    [line] = net.poll(status=True)
    assert line.startswith("r1 STALE (no state for 1.6 s) mode=transport seq=20 "), line
    assert not [line for line in net.lines if line.startswith("r1 LOST")]
    # The state resumes: back to normal.
    assert _step(net, clock, "r1", state=legit_state(21), beat=34) == ["r1 state resumed after 1.8 s"]
    [line] = net.poll(status=True)
    assert line.startswith("r1 mode=transport seq=21 "), line


def test_a_slow_state_stream_is_stale_only_after_five_of_its_periods(net: Net, clock: FakeClock) -> None:
    # A state every 5 beats (0.625 s): stale after 5 x 0.625 = 3.125 s, not the 1 s floor.
    beat = 0
    for k in range(1, 8):
        for i in range(5):
            beat += 1
            _step(net, clock, "r2", state=legit_state(k) if i == 4 else None, beat=beat)
    said: list[str] = []
    for _ in range(25):
        beat += 1
        said += _step(net, clock, "r2", state=None, beat=beat)
    assert said == []
    beat += 1
    assert _step(net, clock, "r2", state=None, beat=beat) == ["r2 STALE (no state for 3.2 s)"]


def test_a_robot_whose_heartbeat_stops_too_is_lost_not_stale(net: Net, clock: FakeClock) -> None:
    for k in range(1, 11):
        _step(net, clock, "r3", state=legit_state(k), beat=k)
    clock.t += 0.5
    assert net.poll() == ["r3 LOST (no heartbeat for 0.50 s)"]
    clock.t += 5.0
    assert net.poll() == []
    [line] = net.poll(status=True)
    assert line.startswith("r3 LOST mode=transport"), line


def test_a_down_that_arrives_after_the_token_went_is_still_a_clean_shutdown(
    net: Net, clock: FakeClock
) -> None:
    # The order CI once saw: the alive token's end overtook serve's "down" event.
    net.token("r4")
    wait_until(lambda: _view(net, "r4") is not None, "the token")
    for k in range(1, 4):
        _step(net, clock, "r4", state=legit_state(k), beat=k)
    net.tokens.pop().undeclare()
    wait_until(lambda: _view(net, "r4").alive is False, "the token's end")  # type: ignore[union-attr]
    clock.t += 0.1  # less than lost_after (0.3 s): no verdict yet
    assert net.poll() == []
    net.put("r4", "event", {"seq": 9, "kind": "service", "status": "down", "mode": "idle"})
    wait_until(lambda: _count(net, "r4", "events_seen") == 1, "the down event")
    clock.t += 5.0
    said = net.poll()
    assert said[-1] == "r4 down", said
    assert not any("LOST" in line for line in said + net.poll(status=True)), net.lines


def test_a_token_that_goes_without_a_down_is_lost_after_lost_after(net: Net, clock: FakeClock) -> None:
    net.token("r5")
    wait_until(lambda: _view(net, "r5") is not None, "the token")
    _step(net, clock, "r5", state=legit_state(1), beat=1)
    net.tokens.pop().undeclare()
    wait_until(lambda: _view(net, "r5").alive is False, "the token's end")  # type: ignore[union-attr]
    clock.t += 0.25
    assert net.poll() == []  # the heartbeat and the token's end are 0.25 s old: not yet
    clock.t += 0.125
    assert net.poll() == ["r5 LOST (liveliness token gone)"]
    clock.t += 5.0
    assert net.poll() == []  # said once


def test_a_state_marked_stale_by_serve_shows_as_stale(net: Net, clock: FakeClock) -> None:
    _step(net, clock, "r4", state=legit_state(1), beat=1)
    said = _step(net, clock, "r4", state=legit_state(2, mode="fault", stale=True), beat=2)
    assert said == ["r4 STALE (the arm does not answer)"]
    [line] = net.poll(status=True)
    assert line.startswith("r4 STALE (the arm does not answer) mode=fault seq=2 "), line
    # Then the stale states stop too: the status line says for how long.
    for k in range(3, 13):
        assert _step(net, clock, "r4", state=None, beat=k) == []
    [line] = net.poll(status=True)
    assert line.startswith("r4 STALE (no state for 1.2 s) mode=fault seq=2 "), line
    assert _step(net, clock, "r4", state=legit_state(3, mode="idle"), beat=13) == [
        "r4 state resumed after 1.4 s"
    ]
    [line] = net.poll(status=True)
    assert line.startswith("r4 mode=idle seq=3 "), line


def test_a_seq_that_goes_back_is_a_restart(net: Net, clock: FakeClock) -> None:
    for k in range(1, 6):
        _step(net, clock, "r5", state=legit_state(k), beat=k)
    assert _step(net, clock, "r5", state=legit_state(1, mode="idle"), beat=1) == [
        "r5 RESTARTED (seq 1 after 5)"
    ]
    [line] = net.poll(status=True)
    assert line.startswith("r5 mode=idle seq=1 "), line
    assert _step(net, clock, "r5", state=legit_state(2, mode="idle"), beat=2) == []


# ------------------------------------------------------------------------------------ fuzz

_BAD_VALUES: dict[str, list[object]] = {
    "seq": [-1, 1.5, "1", True, None, [], {}, 1e400],
    "mode": ["", 5, None, "x" * 65, "a b", "\x1b[2J", "\ud800", [], {"m": 1}],
    "fault": ["x", 1, [], True, {"code": 5}, {"code": "a b"}, {"message": "m"}, {"code": "c", "message": 5}],
    "joint_margin": ["x", [math.nan], [math.inf], ["1"], [True], [10**400], {"a": 1}, [0.1] * 65, None],
    "paused": ["yes", 1, None],
    "stale": ["no", 0, []],
}
_BAD_EVENT_VALUES: dict[str, list[object]] = {
    "seq": _BAD_VALUES["seq"],
    "kind": ["", 7, None, "a b", "x" * 65, "\u202e"],
}
_BAD_BEAT_VALUES: dict[str, list[object]] = {"seq": _BAD_VALUES["seq"], "t": ["x", math.nan, None, 10**400]}


def _random_json(rng: random.Random, depth: int = 0) -> object:
    """Any JSON value: numbers of every kind, odd strings, containers nested a random depth."""
    kind = rng.randrange(9 if depth < 6 else 6)
    if kind == 0:
        return None
    if kind == 1:
        return rng.choice([True, False])
    if kind == 2:
        return rng.choice([0, -1, 2**63, 10**400, rng.randrange(-(10**6), 10**6)])
    if kind == 3:
        return rng.choice([math.nan, math.inf, -math.inf, 1e308, rng.uniform(-10, 10)])
    if kind in (4, 5):
        alphabet = 'ab \x00\x1b\r\n\t\u202e\ud800\udfff\u00e9\u4e2d\U0001f916"\\/{}[]'
        return "".join(rng.choice(alphabet) for _ in range(rng.randrange(0, 40)))
    if kind in (6, 7):
        return [_random_json(rng, depth + 1) for _ in range(rng.randrange(0, 5))]
    keys = ["seq", "mode", "fault", "kind", "status", "t", "q", "joint_margin", "paused", "stale", "x"]
    return {rng.choice(keys): _random_json(rng, depth + 1) for _ in range(rng.randrange(0, 6))}


def _right_shape(rng: random.Random, key: str) -> dict[str, object]:
    if key == "state":
        return legit_state(rng.randrange(0, 10**6), mode=rng.choice(["idle", "transport", "fault"]))
    if key == "event":
        return {
            "seq": rng.randrange(10**6),
            "kind": rng.choice(["transition", "service", "fault"]),
            "status": "up",
        }
    return {"seq": rng.randrange(10**6), "t": rng.uniform(0, 2e9)}


def _surely_bad(rng: random.Random, key: str) -> bytes:
    """A payload the monitor must refuse, whatever else it holds."""
    base = _right_shape(rng, key)
    text = json.dumps(base).encode()
    how = rng.randrange(8)
    if how == 0:  # a field it uses, of the wrong type or out of range
        table = {"state": _BAD_VALUES, "event": _BAD_EVENT_VALUES, "alive": _BAD_BEAT_VALUES}[key]
        field = rng.choice(sorted(table))
        return json.dumps({**base, field: rng.choice(table[field])}).encode()
    if how == 1:  # a field it needs, missing
        need = {"state": ["seq", "mode"], "event": ["seq", "kind"], "alive": ["seq"]}[key]
        gone = rng.choice(need)
        return json.dumps({k: v for k, v in base.items() if k != gone}).encode()
    if how == 2:  # not UTF-8
        i = rng.randrange(len(text))
        return text[:i] + rng.choice([b"\xff", b"\xc3", b"\xed\xa0\x80", b"\x80\x80"]) + text[i:]
    if how == 3:  # not JSON
        return rng.choice(
            [b"", b"{", text[: rng.randrange(1, len(text))], b"{'seq': 1}", b"NaN x", b"\x00" * 9]
        )
    if how == 4:  # JSON, not an object
        return json.dumps(rng.choice([[base], 1, "state", None, True, [[[]]]])).encode()
    if how == 5:  # nested past any parser's patience
        n = rng.choice([1_000, 50_000, 400_000])
        return b"[" * n + b"]" * n
    if how == 6:  # the right shape with a deep extra field
        d = rng.choice([17, 100, 3_000])
        return text[:-1] + b', "extra": ' + b"[" * d + b"]" * d + b"}"
    # Over the size bound (but under Zenoh's own limit, so it does arrive).
    return json.dumps({**base, "pad": "x" * (MAX_MESSAGE_BYTES + rng.randrange(1, 500_000))}).encode()


def _anything(rng: random.Random, key: str) -> bytes:
    """Right shapes, wrong shapes, random JSON: for robots nobody watches for correctness."""
    pick = rng.randrange(4)
    if pick == 0:
        return json.dumps(_right_shape(rng, key)).encode()
    if pick == 1:
        return json.dumps(_random_json(rng)).encode()
    if pick == 2:  # the right shape with random values in its fields
        base = _right_shape(rng, key)
        for field in rng.sample(sorted(base), k=min(3, len(base))):
            base[field] = _random_json(rng)
        return json.dumps(base).encode()
    return _surely_bad(rng, key)


@pytest.mark.timeout(300)
def test_fuzzed_messages_never_break_the_monitor_and_a_real_robot_still_shows_right() -> None:
    rng = random.Random(15)
    net = Net()  # the wall clock: a status line's rate is real here
    seen: list[tuple[str, str, object]] = []
    net.monitor.listeners.append(lambda rid, kind, msg: seen.append((rid, kind, msg)))
    published: dict[str, int] = {}
    good_bad = 0
    keys = ("state", "event", "alive")
    try:
        net.token("good")
        for rnd in range(1, 9):
            for _ in range(60):
                key = rng.choice(keys)
                if rng.random() < 0.35:  # forged garbage on the real robot's own keys
                    rid, payload = "good", _surely_bad(rng, key)
                    good_bad += 1
                else:
                    rid, payload = f"fz{rng.randrange(4)}", _anything(rng, key)
                net.put(rid, key, payload)
                published[rid] = published.get(rid, 0) + 1
            # The real robot, after the garbage.
            net.put("good", "alive", {"seq": rnd, "t": time.time()})
            net.put("good", "event", {"seq": rnd, "kind": "transition", "target": "transport"})
            net.put("good", "state", legit_state(rnd))
            published["good"] = published.get("good", 0) + 3

            def accounted() -> bool:
                # Every message is either taken or counted bad: none was lost to an exception.
                return all(
                    sum(_count(net, rid, f) for f in ("states_seen", "events_seen", "beats_seen", "bad")) == n
                    for rid, n in published.items()
                )

            wait_until(accounted, f"round {rnd}: every message accounted for")
            lines = net.poll(status=True)
            good = [line for line in lines if line.startswith("good ")]
            status = [line for line in good if " mode=" in line]
            assert len(status) == 1, good
            assert re.fullmatch(
                rf"good mode=transport seq={rnd} rate=[0-9.]+Hz margin=11\.5°@J1 fault=none bad={good_bad}",
                status[0],
            ), status[0]
            assert f'good event {{"seq": {rnd}, "kind": "transition", "target": "transport"}}' in good
            assert not any("RESTARTED" in line or "LOST" in line for line in good), good
            assert all(line.isprintable() for line in lines), [x for x in lines if not x.isprintable()]
            view = _view(net, "good")
            assert view is not None
            assert (view.states_seen, view.events_seen, view.beats_seen, view.bad) == (
                rnd,
                rnd,
                rnd,
                good_bad,
            )
        assert good_bad > 50 and sum(_count(net, f"fz{i}", "bad") for i in range(4)) > 50
        # Listeners get only what passed the checks.
        assert all(isinstance(msg, dict) for _, _, msg in seen)
    finally:
        net.close()


def test_the_monitor_process_survives_a_fault_that_is_a_string() -> None:
    # The report's reproduction: one state with "fault": "x" ended `myarm-hil monitor`.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(listen=[endpoint])) as pub:
        watch = Watch("--connect", endpoint)
        try:
            seq = 0

            def publish_until(pred: Callable[[list[str]], bool], what: str) -> None:
                nonlocal seq
                deadline = time.monotonic() + 30
                while not pred(watch.out):
                    assert watch.proc.poll() is None, f"{what}: monitor exited: {watch.err[-5:]}"
                    assert time.monotonic() < deadline, (what, watch.out[-5:], watch.err[-3:])
                    seq += 1
                    pub.put("myarm/good/state", json.dumps(legit_state(seq)))
                    pub.put("myarm/good/alive", json.dumps({"seq": seq, "t": time.time()}))
                    time.sleep(0.05)

            publish_until(lambda lines: bool(status_lines(lines, "good")), "a first status line")
            pub.put("myarm/evil/state", json.dumps(legit_state(1, fault="x")))
            publish_until(
                lambda lines: any(line.startswith("evil a bad message") for line in lines), "the bad message"
            )
            n = len(status_lines(watch.out, "good"))
            publish_until(lambda lines: len(status_lines(lines, "good")) >= n + 2, "two more status lines")
            assert "evil a bad message (state: fault is neither null nor an object; 1 in all)" in watch.out
            assert not status_lines(watch.out, "evil")
            assert watch.proc.poll() is None
        finally:
            watch.close()


def test_send_tells_the_service_how_long_it_waits(net: Net) -> None:
    # The service answers a command still queued after the client's timeout_s "expired".
    def echo(query: Any) -> None:
        body = query.payload.to_string() if query.payload is not None else ""
        query.reply(query.key_expr, json.dumps({"ok": True, "got": body}))

    queryable = net.pub.declare_queryable("myarm/echo/cmd/*", echo)
    try:
        deadline = time.monotonic() + 30
        while True:  # until the queryable's declaration has reached the monitor's session
            try:
                first = net.monitor.send("echo", "gripper", '{"action": "open"}', timeout=4.0)
                break
            except ArmError:  # no reply yet
                assert time.monotonic() < deadline, "the echo queryable never answered"
        assert json.loads(first["got"]) == {"action": "open", "timeout_s": 4.0}
        own = net.monitor.send("echo", "start", '{"timeout_s": 1.5}', timeout=4.0)
        assert json.loads(own["got"]) == {"timeout_s": 1.5}  # the payload's own is kept
        raw = net.monitor.send("echo", "start", "not json", timeout=4.0)
        assert raw["got"] == "not json"  # sent as it is: the service says bad_payload
    finally:
        queryable.undeclare()
