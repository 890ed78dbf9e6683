"""Only the supervisor speaks for its robot: the shipped Zenoh files against clients that hold a
monitor's or an operator's password and misuse it, around real ``serve`` processes on loopback.

Each attack has a positive control: the legitimate traffic is seen to arrive after the forged
traffic was sent (and, for a routed message, after the routing node has processed it), so "it
never arrived" is not "it had not arrived yet".
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

zenoh = pytest.importorskip("zenoh")
from test_service import ROOT, Serve, finish, free_port, run_cli, start_serve  # noqa: E402

from myarm_hil.app.monitor import Monitor  # noqa: E402
from myarm_hil.app.telemetry import wait_for_peer, zenoh_config  # noqa: E402

pytestmark = pytest.mark.timeout(120)

CONFIG = ROOT / "config"
FORGED = {"seq": 10**9, "t": 0.0, "mode": "forged", "forged": True}
# The router of the site set-up: config/zenoh-router.json5 in a process of its own, as zenohd.
ROUTER = """
import sys, zenoh
from myarm_hil.app.telemetry import zenoh_config
with zenoh.open(zenoh_config(file=sys.argv[1], listen=[sys.argv[2]])):
    print("ready", flush=True)
    sys.stdin.read()
"""


def wait_until(pred: Callable[[], bool], timeout: float, what: Callable[[], str]) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, what()
        time.sleep(0.02)


class Router:
    """A router process from a config file, on a free loopback port."""

    def __init__(self, file: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.proc = subprocess.Popen(
            [sys.executable, "-c", ROUTER, str(file), self.endpoint],
            cwd=ROOT,  # the dictionary's path in the file is relative, as for zenohd
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "ready", "the router did not start"

    def close(self) -> None:
        self.proc.kill()
        self.proc.communicate(timeout=10)


def client(role: str, entry: str) -> Any:
    """The shipped client file of ``role`` (monitor, operator), connected to ``entry``."""
    return zenoh_config(file=str(CONFIG / f"zenoh-{role}.json5"), connect=[entry])


def gossiping_peer(role: str, entry: str) -> Any:
    """What a holder of ``role``'s password may run instead of the shipped file: a peer that
    listens and gossips, so that any peer told of it may connect to it directly."""
    conf = zenoh_config(listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[entry])
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": role, "password": f"change-me-{role}"}))
    conf.insert_json5("scouting/gossip", json.dumps({"enabled": True, "multihop": True}))
    return conf


@dataclass
class Site:
    """One robot ``r7`` served with the shipped files; ``entry`` is where clients connect."""

    serve: Serve
    entry: str
    router: Router | None = None


def open_site(topology: str) -> Site:
    if topology == "router":
        router = Router(CONFIG / "zenoh-router.json5")
        try:
            serve, _ = start_serve(
                "--fast", "--zenoh", "config/zenoh-client.json5", "--connect", router.endpoint, listen=False
            )
        except BaseException:
            router.close()
            raise
        return Site(serve, router.endpoint, router)
    serve, endpoint = start_serve("--fast", "--zenoh", "config/zenoh-acl.json5")
    return Site(serve, endpoint)


@dataclass
class Watched:
    """What one client session receives: every state, heartbeat and liveliness sample."""

    samples: list[tuple[str, str, str]] = field(default_factory=list)  # (what, key, payload)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def attach(self, session: Any) -> list[Any]:
        def record(what: str) -> Callable[[Any], None]:
            def on(sample: Any) -> None:
                text = sample.payload.to_string() if what != "token" else str(sample.kind)
                with self.lock:
                    self.samples.append((what, str(sample.key_expr), text))

            return on

        # What a monitor may subscribe to (the ACL refuses a wider `myarm/**`).
        return [
            *(
                session.declare_subscriber(f"myarm/*/{key}", record("data"))
                for key in ("state", "event", "alive")
            ),
            session.liveliness().declare_subscriber("myarm/*/alive", record("token"), history=True),
        ]

    def legit_states(self) -> int:
        with self.lock:
            return sum(1 for w, k, p in self.samples if k == "myarm/r7/state" and '"forged"' not in p)

    def forged(self) -> list[tuple[str, str, str]]:
        with self.lock:
            return [s for s in self.samples if '"forged"' in s[2] or "ghost" in s[1]]


class Adversary:
    """A session with a monitor's or an operator's password that forges the robot's voice:
    state and heartbeats for r7 and for a robot that does not exist, liveliness tokens for both,
    and queryables on their commands that answer ``impostor``."""

    def __init__(self, conf: Any) -> None:
        self.session = zenoh.open(conf)
        assert wait_for_peer(self.session, 10.0), "the adversary reached nobody"
        self.queries: list[str] = []
        self._stop = threading.Event()
        self.entities = [self.session.liveliness().declare_token(f"myarm/{r}/alive") for r in ("r7", "ghost")]
        self.entities += [
            self.session.declare_queryable(f"myarm/{r}/cmd/**", self._answer) for r in ("r7", "ghost")
        ]
        self._thread = threading.Thread(target=self._forge, daemon=True)
        self._thread.start()

    def _answer(self, query: Any) -> None:
        self.queries.append(str(query.key_expr))
        query.reply(query.key_expr, json.dumps({"ok": True, "impostor": True, "forged": True}))

    def _forge(self) -> None:
        while not self._stop.wait(0.05):
            for rid in ("r7", "ghost"):
                self.session.put(f"myarm/{rid}/state", json.dumps(FORGED))
                self.session.put(
                    f"myarm/{rid}/alive", json.dumps({"seq": 1, "t": time.time(), "forged": True})
                )

    def barrier(self) -> None:
        """Returns once the node the adversary is linked to has handled all it sent before: one
        link keeps its order, and the reply to this query comes back over it."""
        list(self.session.liveliness().get("myarm/r7/alive", timeout=5.0))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.session.close()


def command(session: Any, name: str) -> dict[str, Any]:
    """A command as ``monitor --send`` sends it (default target and consolidation)."""
    monitor = Monitor(session, "r7")
    try:
        return monitor.send("r7", name)
    finally:
        monitor.close()


@pytest.fixture(params=["peer", "gossip", "router"])
def site(request: pytest.FixtureRequest) -> Iterator[tuple[str, Site]]:
    s = open_site(request.param)
    try:
        yield request.param, s
    finally:
        finish(s.serve)
        if s.router is not None:
            s.router.close()


@pytest.mark.parametrize("role", ["monitor", "operator"])
def test_a_client_cannot_speak_for_the_robot(site: tuple[str, Site], role: str) -> None:
    topology, s = site
    victim = zenoh.open(client("monitor", s.entry))
    operator = zenoh.open(client("operator", s.entry))
    watched = Watched()
    lines: list[str] = []
    subs = watched.attach(victim)
    monitor = Monitor(victim, None, out=lines.append)
    adversary = None
    try:
        wait_until(lambda: watched.legit_states() > 0, 20, lambda: "the monitor sees no state")
        first = command(operator, "status")
        assert first["ok"] is True, (first, s.serve.log()[-8:])  # the operator's own right works
        adversary = Adversary(
            gossiping_peer(role, s.entry) if topology == "gossip" else client(role, s.entry)
        )
        adversary.barrier()
        # Forging goes on all along; 20 states (2 s when idle) after the barrier, nothing of it.
        seen = watched.legit_states()
        wait_until(lambda: watched.legit_states() >= seen + 20, 20, lambda: "state stopped arriving")
        replies = list(
            operator.get("myarm/*/cmd/status", payload="{}", target=zenoh.QueryTarget.ALL, timeout=3)
        )
        answers = [json.loads((r.ok or r.err).payload.to_string()) for r in replies]
        assert [a.get("impostor") for a in answers] == [None] and answers[0]["ok"] is True, answers
        reply = command(operator, "status")
        assert reply["ok"] is True and "impostor" not in reply, reply
        assert adversary.queries == [], "the impostor's queryable received commands"
        monitor.poll()
        assert watched.forged() == [], watched.forged()[:5]
        assert set(monitor.robots) == {"r7"} and not any("ghost" in line for line in lines), lines
        # Kill the supervisor: the forged token and heartbeats must not keep it alive.
        s.serve.kill()

        def reported() -> bool:
            monitor.poll()
            return any(line.startswith("r7 LOST") for line in lines)

        wait_until(reported, 10, lambda: f"the killed supervisor is not reported: {lines[-5:]}")
        assert watched.forged() == [], watched.forged()[:5]
    finally:
        if adversary is not None:
            adversary.close()
        monitor.close()
        for sub in subs:
            sub.undeclare()
        operator.close()
        victim.close()


def _rules(file: str) -> tuple[object, object]:
    acl = json.loads(zenoh_config(file=str(CONFIG / file)).get_json("access_control"))
    return acl["rules"], acl["policies"]


def test_the_router_and_the_tls_example_carry_the_rules_of_the_acl_file() -> None:
    assert _rules("zenoh-router.json5") == _rules("zenoh-acl.json5") == _rules("zenoh-tls.json5")
    for file in (
        "zenoh-monitor.json5",
        "zenoh-operator.json5",
        "zenoh-client.json5",
        "zenoh-tls-client.json5",
    ):
        conf = zenoh_config(file=str(CONFIG / file))
        assert json.loads(conf.get_json("mode")) == "client", file
        assert json.loads(conf.get_json("scouting/gossip/enabled")) is False, file
    router = zenoh_config(file=str(CONFIG / "zenoh-router.json5"))
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


@pytest.mark.parametrize(
    ("endpoint", "beyond"),
    [
        ("tcp/127.0.0.1:7447", False),
        ("tcp/127.0.0.2:7447", False),
        ("tcp/[::1]:7447", False),
        ("tcp/localhost:7447", False),
        ("unixsock-stream//tmp/zenoh.sock", False),
        ("tcp/0.0.0.0:7447", True),
        ("tcp/[::]:7447", True),
        ("tcp/192.168.1.20:7447", True),
        ("udp/10.0.0.1:7447", True),
        ("tls/arm1.lab:7447", True),
    ],
)
def test_what_listens_beyond_loopback(endpoint: str, beyond: bool) -> None:
    from myarm_hil.cli_service import beyond_loopback

    assert beyond_loopback(endpoint) is beyond


def test_exposure_needs_a_password_dictionary_or_mutual_tls() -> None:
    from myarm_hil.cli_service import check_exposure
    from myarm_hil.errors import ConfigError

    with pytest.raises(ConfigError, match="--insecure"):
        check_exposure(zenoh_config(listen=["tcp/127.0.0.1:0", "tcp/0.0.0.0:7447"]))
    check_exposure(zenoh_config(file=str(CONFIG / "zenoh-acl.json5"), listen=["tcp/0.0.0.0:7447"]))
    check_exposure(zenoh_config(file=str(CONFIG / "zenoh-tls.json5"), listen=["tls/0.0.0.0:7447"]))
    with pytest.raises(ConfigError, match="beyond loopback"):  # mutual TLS guards tls/ links only
        check_exposure(zenoh_config(file=str(CONFIG / "zenoh-tls.json5"), listen=["tcp/0.0.0.0:7447"]))


def test_serve_refuses_to_listen_beyond_loopback_without_authentication() -> None:
    # 192.0.2.0/24 is for documentation: no interface has it, so nothing is ever exposed here.
    endpoint = f"tcp/192.0.2.1:{free_port()}"
    out = run_cli("serve", "--fast", "--listen", endpoint)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert endpoint in lines[0] and "--insecure" in lines[0] and "zenoh-acl.json5" in lines[0], lines[0]
    # Told so, or with passwords, it goes on to listen (and finds no such interface).
    for extra in (["--insecure"], ["--zenoh", "config/zenoh-acl.json5"]):
        out = run_cli("serve", "--fast", "--listen", endpoint, *extra)
        assert out.returncode == 2 and "cannot listen" in out.stderr and "--insecure" not in out.stderr, (
            out.stderr
        )


def test_a_second_supervisor_with_the_same_robot_id_refuses_to_start() -> None:
    first, endpoint = start_serve("--fast")
    try:
        out = run_cli(
            "serve",
            "--fast",
            "--robot-id",
            "r7",
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--connect",
            endpoint,
        )
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2 and "serving" not in out.stdout, (out.stdout, out.stderr)
        assert "myarm/r7/alive" in lines[-1] and "--robot-id" in lines[-1], lines
        assert first.poll() is None
    finally:
        finish(first)


def test_behind_the_router_a_second_robot_with_the_same_id_refuses_to_start() -> None:
    s = open_site("router")
    try:
        out = run_cli(
            "serve",
            "--fast",
            "--robot-id",
            "r7",
            "--zenoh",
            "config/zenoh-client.json5",
            "--connect",
            s.entry,
        )
        assert out.returncode == 2 and "myarm/r7/alive" in out.stderr, (out.stdout, out.stderr)
        # The check lets a robot with another id start (it can ask, and nobody answers).
        other, _ = start_serve(
            "--fast",
            "--zenoh",
            "config/zenoh-client.json5",
            "--connect",
            s.entry,
            robot_id="r8",
            listen=False,
        )
        finish(other)
    finally:
        finish(s.serve)
        assert s.router is not None
        s.router.close()


def _certificates(where: Path) -> None:
    """A site CA; certificates for robot (with 127.0.0.1), operator and monitor; and an
    `operator` certificate from a CA the site does not trust."""

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=where, check=True, capture_output=True)

    for ca in ("ca", "rogue-ca"):
        run(
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "2",
            "-subj",
            f"/CN={ca}",
            "-keyout",
            f"{ca}.key",
            "-out",
            f"{ca}.pem",
        )
    (where / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for name, ca in (("robot", "ca"), ("operator", "ca"), ("monitor", "ca"), ("rogue", "rogue-ca")):
        cn = "operator" if name == "rogue" else name
        run(
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-subj",
            f"/CN={cn}",
            "-keyout",
            f"{name}.key",
            "-out",
            f"{name}.csr",
        )
        run(
            "x509",
            "-req",
            "-in",
            f"{name}.csr",
            "-CA",
            f"{ca}.pem",
            "-CAkey",
            f"{ca}.key",
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            "san.ext",
            "-out",
            f"{name}.pem",
        )


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make certificates")
def test_mutual_tls_example_names_each_client_by_its_certificate(tmp_path: Path) -> None:
    _certificates(tmp_path)
    placeholder = "/etc/myarm-hil/tls/"
    serve_file = tmp_path / "zenoh-tls.json5"
    serve_file.write_text((CONFIG / "zenoh-tls.json5").read_text().replace(placeholder, f"{tmp_path}/"))
    client_text = (CONFIG / "zenoh-tls-client.json5").read_text().replace(placeholder, f"{tmp_path}/")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    serve, _ = start_serve("--fast", "--zenoh", str(serve_file), "--listen", endpoint, listen=False)
    sessions = {}
    try:
        confs = {}
        for who in ("operator", "monitor", "rogue"):
            path = tmp_path / f"client-{who}.json5"
            path.write_text(client_text.replace("/operator.", f"/{who}."))
            confs[who] = zenoh_config(file=str(path), connect=[endpoint])
        # A certificate from another CA, even named `operator`, does not get a link at all.
        with pytest.raises(zenoh.ZError, match="connect"):
            zenoh.open(confs.pop("rogue"))
        sessions = {who: zenoh.open(conf) for who, conf in confs.items()}
        watched = {who: Watched() for who in sessions}
        subs = [sub for who, session in sessions.items() for sub in watched[who].attach(session)]
        wait_until(lambda: watched["monitor"].legit_states() >= 10, 20, lambda: "no state over TLS")
        assert command(sessions["operator"], "status")["ok"] is True
        refused = list(sessions["monitor"].get("myarm/r7/cmd/status", payload="{}", timeout=2.0))
        assert [r for r in refused if r.ok is not None] == []  # a monitor may not command
        for sub in subs:
            sub.undeclare()
    finally:
        for session in sessions.values():
            session.close()
        finish(serve)


@pytest.mark.parametrize("topology", ["peer", "router"])
def test_an_operator_may_jog_the_arm_and_a_monitor_may_not(topology: str) -> None:
    s = open_site(topology)
    watcher = operator = monitor_s = None
    try:
        watcher = zenoh.open(client("monitor", s.entry))
        states: list[list[float]] = []
        lock = threading.Lock()

        def on_state(sample: Any) -> None:
            with lock:
                states.append(json.loads(sample.payload.to_string())["q"])

        sub = watcher.declare_subscriber("myarm/r7/state", on_state)
        wait_until(lambda: len(states) > 0, 20, lambda: "no state")
        operator = zenoh.open(client("operator", s.entry))
        monitor_s = zenoh.open(client("monitor", s.entry))
        assert command(operator, "status")["ok"] is True  # both linked and served

        def stream(session: Any) -> list[float]:
            with lock:
                before = len(states)
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                session.put("myarm/r7/jog", json.dumps({"joints": [1, 0, 0, 0, 0, 0, 0]}))
                time.sleep(0.02)
            # The states that came after the stream: the service has had the messages by now.
            wait_until(lambda: len(states) > before + 15, 20, lambda: "state stopped arriving")
            with lock:
                return states[-1]

        q0 = states[-1]
        assert stream(monitor_s) == q0, "a monitor's jog moved the arm"
        q1 = stream(operator)
        assert q1[0] > q0[0] + 0.01 and q1[1:] == q0[1:], (q0, q1)
        sub.undeclare()
    finally:
        for sess in (monitor_s, operator, watcher):
            if sess is not None:
                sess.close()
        finish(s.serve)
        if s.router is not None:
            s.router.close()
