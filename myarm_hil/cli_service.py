"""Command line, the Zenoh half: ``myarm-hil serve`` and ``myarm-hil monitor``.

Kept beside :mod:`myarm_hil.cli` (which parses the arguments and reports errors) so the service
commands can change without touching the task commands.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import logging
import sys
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

from myarm_hil.backend import Clock, SimClock, WallClock, open_backend, parse_url
from myarm_hil.config import SceneConfig, SupervisorConfig, load_robot, load_scene, load_supervisor
from myarm_hil.errors import ArmError, ConfigError, NetworkError
from myarm_hil.kinematics.arm import ArmModel

if TYPE_CHECKING:  # imported where used: zenoh and rerun-sdk load only for these commands
    from myarm_hil.app.monitor import Monitor
    from myarm_hil.app.service import Service
    from myarm_hil.app.viz import RemotePainter

CONNECT_TIMEOUT = 5.0  # a monitor that has no peer or router this long after opening gives up [s]
NOTHING_SEEN_S = 5.0  # a monitor that sees no robot this long after connecting says so [s]
DUPLICATE_WAIT_S = 1.0  # how long serve asks the network whether its robot id is already alive [s]


class _Signalled:
    """A SIGINT/SIGTERM handler that only notes the signal (a plain flag: safe in a handler)."""

    def __init__(self) -> None:
        self.seen = False

    def __call__(self, _signum: int, _frame: object) -> None:
        self.seen = True

    def install(self) -> _Signalled:
        import signal

        signal.signal(signal.SIGINT, self)
        signal.signal(signal.SIGTERM, self)
        return self


def monitor_command(args: argparse.Namespace) -> int:
    from myarm_hil.app.monitor import Monitor
    from myarm_hil.app.telemetry import (
        DEFAULT_LISTEN,
        describe_endpoints,
        endpoints,
        open_session,
        wait_for_peer,
        zenoh_config,
    )

    if args.jog and not args.robot_id:
        raise ArmError("--jog needs --robot-id: the robot the keys move")  # before anything connects
    if args.rerun:
        from myarm_hil.app.rerun_spec import check_spec

        check_spec(args.rerun)  # before anything connects
    # Without --connect or a file, look where serve listens by default: this machine.
    connect = args.connect or ([] if args.zenoh else [DEFAULT_LISTEN])
    conf = zenoh_config(listen=None if args.zenoh else [], connect=connect, file=args.zenoh)
    targets = endpoints(conf, "connect")
    where = (
        f"connected to {', '.join(targets)}" if targets else describe_endpoints(endpoints(conf, "listen"), [])
    )
    stop = _Signalled().install()
    recording, painter = _monitor_view(args)
    with open_session(conf) as session:
        monitor = Monitor(
            session,
            args.robot_id,
            lost_after=args.lost_after,
            out=lambda line: print(line, flush=True),
            listeners=[] if painter is None else [painter.listener],
        )
        try:
            # A peer that cannot reach its endpoints still opens: ask Zenoh whom it reached.
            if targets and not wait_for_peer(session, CONNECT_TIMEOUT, lambda: stop.seen):
                if stop.seen:
                    return 0
                raise NetworkError(
                    f"cannot connect to {', '.join(targets)}: no Zenoh peer or router answered within "
                    f"{CONNECT_TIMEOUT:g} s (is serve running there? give its address with --connect "
                    "tcp/HOST:PORT; a serve with access control wants credentials: "
                    "--zenoh config/zenoh-monitor.json5)"
                )
            if args.send:
                return _send(monitor, args)
            if args.jog:
                return _jog(monitor, session, args, stop, where)
            _watch(monitor, args, stop, where)
        finally:
            monitor.close()
            if painter is not None:
                from myarm_hil.app import viz

                painter.close()
                viz.close_recording(recording, timeout_s=viz.flush_timeout(args.rerun))
    return 0


def _monitor_view(args: argparse.Namespace) -> tuple[Any, RemotePainter | None]:
    """The recording and the painter of ``monitor --rerun`` (None, None without it)."""
    if not args.rerun:
        return None, None
    from myarm_hil.app import viz
    from myarm_hil.cli import open_rerun

    model = load_robot(args.robot)
    roots = [f"robots/{args.robot_id}"] if args.robot_id else []
    recording = open_rerun(args.rerun, roots, model)
    painter = viz.RemotePainter(recording, model, load_scene(args.scene), load_supervisor(args.config))
    return recording, painter


def _send(monitor: Monitor, args: argparse.Namespace) -> int:
    """``monitor --send``: one command, its reply printed as JSON; 0 when it was obeyed."""
    import time

    if not args.robot_id:
        raise ArmError("--send needs --robot-id")
    time.sleep(0.3)  # let the session find its peers
    reply = monitor.send(args.robot_id, args.send, args.payload)
    print(json.dumps(reply), flush=True)
    return 0 if reply.get("ok") else 1


def _watch(
    monitor: Monitor,
    args: argparse.Namespace,
    stop: _Signalled,
    where: str,
    between: Callable[[], bool] | None = None,
) -> None:
    """Report what the monitor sees (a status line a second) until a signal or ``--duration``,
    or until ``between`` (called every 20 ms) returns False."""
    import time

    t0 = time.monotonic()
    last_status = 0.0
    said_nothing_seen = False
    while not stop.seen and (args.duration is None or time.monotonic() - t0 < args.duration):
        if between is not None and not between():
            return
        now = time.monotonic()
        monitor.poll(status=now - last_status >= 1.0)
        if now - last_status >= 1.0:
            last_status = now
        if not said_nothing_seen and now - t0 >= NOTHING_SEEN_S and not monitor.seen:
            said_nothing_seen = True  # once: a robot may still come, and it is watched for
            who = f"robot {args.robot_id}" if args.robot_id else "robot"
            print(f"myarm-hil: no {who} seen in {NOTHING_SEEN_S:g} s ({where})", file=sys.stderr, flush=True)
        time.sleep(0.02)


def _jog(monitor: Monitor, session: Any, args: argparse.Namespace, stop: _Signalled, where: str) -> int:
    """``monitor --robot-id ID --jog``: watch as usual, and jog the robot from the keyboard
    (:mod:`myarm_hil.app.keyjog`); stdin is read a key at a time (a terminal in cbreak mode, so
    a key needs no Enter; a pipe as it comes)."""
    import queue
    import threading

    from myarm_hil.app.keyjog import HELP, JogStreamer, KeyMap

    keymap = KeyMap(load_robot(args.robot).n, frame=args.jog_frame)
    publisher = session.declare_publisher(f"myarm/{args.robot_id}/jog")
    streamer = JogStreamer(publisher.put)
    keys: queue.Queue[str] = queue.Queue()

    def read_keys() -> None:
        while True:
            key = sys.stdin.read(1)
            keys.put(key if key else "\x04")  # end of input: quit
            if not key:
                return

    def between() -> bool:
        while True:
            try:
                key = keys.get_nowait()
            except queue.Empty:
                return True
            action = keymap.action(key)
            if action is None:
                continue
            if action.quit:
                return False
            if action.note:
                print(action.note, file=sys.stderr, flush=True)
            if action.command:
                streamer.halt()
                reply = monitor.send(args.robot_id, action.command)
                print(f"{args.robot_id} {action.command}: {json.dumps(reply)}", flush=True)
            if action.jog is not None:
                streamer.press(action.jog)

    print(HELP, file=sys.stderr, flush=True)
    with _cbreak(sys.stdin):
        threading.Thread(target=read_keys, name="keys", daemon=True).start()
        try:
            _watch(monitor, args, stop, where, between)
        finally:
            streamer.close()
            publisher.undeclare()
    return 0


@contextlib.contextmanager
def _cbreak(stream: Any) -> Iterator[None]:
    """A terminal in cbreak mode (a key is read without Enter, Ctrl-C still a signal) while
    inside; anything else (a pipe) as it is."""
    try:
        import termios
        import tty

        fd = stream.fileno()
        saved = termios.tcgetattr(fd) if stream.isatty() else None
    except (ImportError, OSError, ValueError, AttributeError):
        saved = None
    if saved is None:
        yield
        return
    tty.setcbreak(fd)
    try:
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def serve_command(
    args: argparse.Namespace, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> int:
    import signal

    from myarm_hil.app.service import Service
    from myarm_hil.app.telemetry import describe_endpoints, endpoints, open_session

    log_to_stderr()
    if args.rerun:
        from myarm_hil.app.rerun_spec import check_spec

        check_spec(args.rerun)  # before the arm or the network is touched
    scheme, _, _ = parse_url(args.backend)
    clock: Clock = SimClock() if (args.fast and scheme == "sim") else WallClock()
    listen, conf = _serve_conf(args)
    backend = open_backend(args.backend, model=model, clock=clock)
    # Zenoh first: a port in use (another serve) is refused before the arm is touched.
    with open_session(conf) as session:
        # Two supervisors under one id would both obey every command meant for one arm.
        refuse_duplicate(session, args.robot_id)
        with backend:
            where = describe_endpoints(endpoints(conf, "listen"), endpoints(conf, "connect"))
            service = Service(
                backend,
                model,
                scene,
                cfg,
                session,
                args.robot_id,
                clock=clock,
                describe=f"backend {args.backend}, {where}",
                journal=args.journal,
            )
            recording, painter = _serve_view(args, service, model, scene, cfg)

            def on_signal(signum: int, _frame: object) -> None:
                service.shutdown(signal.Signals(signum).name, in_signal_handler=True)

            signal.signal(signal.SIGINT, on_signal)
            signal.signal(signal.SIGTERM, on_signal)
            print(
                json.dumps({"serving": f"myarm/{args.robot_id}", "listen": listen, "backend": args.backend}),
                flush=True,
            )
            try:
                service.run()
            finally:
                service.close()
                if painter is not None:
                    from myarm_hil.app import viz

                    painter.close()
                    viz.close_recording(recording, timeout_s=viz.flush_timeout(args.rerun))
    return 0


def _serve_conf(args: argparse.Namespace) -> tuple[list[str] | None, Any]:
    """serve's listen endpoints as asked (None: the file's) and its Zenoh config, refused when it
    listens beyond loopback without authentication (unless ``--insecure``)."""
    from myarm_hil.app.telemetry import DEFAULT_LISTEN, zenoh_config

    listen = args.listen if args.listen is not None else (None if args.zenoh else [DEFAULT_LISTEN])
    conf = zenoh_config(listen=listen, connect=args.connect, file=args.zenoh)
    if not args.insecure:
        check_exposure(conf, "--listen" if args.listen is not None or not args.zenoh else args.zenoh)
    return listen, conf


def _serve_view(
    args: argparse.Namespace, service: Service, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> tuple[Any, RemotePainter | None]:
    """``serve --rerun``: a recording painted from the service's own state, events and plans
    (None, None without it)."""
    if not args.rerun:
        return None, None
    from myarm_hil.app import viz
    from myarm_hil.cli import open_rerun

    recording = open_rerun(args.rerun, [f"robots/{args.robot_id}"], model)
    painter = viz.RemotePainter(recording, model, scene, cfg)
    rid = args.robot_id
    service.telemetry.listeners.append(lambda kind, msg: painter.listener(rid, kind, msg))
    service.plan_listeners.append(lambda plan: painter.plan(rid, plan))
    return recording, painter


def log_to_stderr() -> None:
    """The package's log as plain lines on stderr: under systemd, the journal (which stamps time,
    host and unit itself) gets one line per event of serve."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    root = logging.getLogger("myarm_hil")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    root.propagate = False
    # The loop logs each FSM transition too; the service's mode lines already say it, once.
    logging.getLogger("myarm_hil.supervisor.loop").setLevel(logging.WARNING)


def beyond_loopback(endpoint: str) -> bool:
    """Whether a listen endpoint accepts connections from other machines: any host that is not
    127.0.0.0/8, ``::1`` or ``localhost`` (``0.0.0.0`` and ``[::]`` are every interface)."""
    proto, _, address = endpoint.partition("/")
    if proto.startswith("unixsock") or proto == "vsock":
        return False  # a socket file or a VM socket: this machine only
    address = address.split("#", 1)[0].split("?", 1)[0]
    host = address.rpartition(":")[0] if ":" in address else address
    host = host.strip("[]")
    if host.lower() == "localhost":
        return False
    try:
        return not ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return True  # a host name: it may resolve to any interface


def authenticated(conf: Any, endpoint: str) -> bool:
    """Whether ``conf`` makes a session that connects to ``endpoint`` prove who it is: a
    user/password dictionary, or mutual TLS on a TLS or QUIC endpoint."""
    if json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")):
        return True
    tls = json.loads(conf.get_json("transport/link/tls"))
    mutual = bool(tls.get("enable_mtls")) and bool(tls.get("root_ca_certificate"))
    return mutual and endpoint.partition("/")[0] in ("tls", "quic")


def check_exposure(conf: Any, source: str = "--listen") -> None:
    """Refuse (:class:`ConfigError`) to listen beyond loopback without authentication: without
    it, anyone who reaches the port may command the arm."""
    from myarm_hil.app.telemetry import endpoints

    for endpoint in endpoints(conf, "listen"):
        if beyond_loopback(endpoint) and not authenticated(conf, endpoint):
            raise ConfigError(
                source,
                "listen endpoint",
                endpoint,
                "listens beyond loopback without authentication, so anyone who reaches it may "
                "command the arm: add --zenoh config/zenoh-acl.json5 (passwords and access "
                "control; see README, Security), listen on tcp/127.0.0.1:PORT, or pass --insecure",
            )


def refuse_duplicate(session: Any, robot_id: str, wait: float = DUPLICATE_WAIT_S) -> None:
    """Refuse (:class:`ConfigError`) to serve a robot id whose liveliness token is already live
    on the network: both supervisors would obey every command sent to that id."""
    if not robot_id or any(c in robot_id for c in "/*$?#"):
        return  # not a plain name: the service refuses it with its own message
    key = f"myarm/{robot_id}/alive"
    if any(reply.ok is not None for reply in session.liveliness().get(key, timeout=wait)):
        raise ConfigError(
            "--robot-id",
            "robot id",
            robot_id,
            f"another serve already runs under this id ({key} is live on the network): stop it, "
            "or give this arm another --robot-id",
        )
