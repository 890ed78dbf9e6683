"""Zenoh telemetry: the supervisor's state and events on the network, and its presence.

Key expressions (JSON payloads, encoding ``application/json``):

- ``myarm/<id>/state``: one sample per tick (or at ``state_rate_hz``): ``seq`` (strictly
  increasing), ``t`` [s], ``mode`` (FSM state), ``q``, ``dq``, ``q_cmd`` [rad, rad/s],
  ``ee`` {``position`` [m], ``quaternion_xyzw``}, ``gripper``, ``safety`` {``status``,
  ``reasons``, ``scale``, ``cond``}, ``tracking`` (null or {``position`` [m], ``orientation``
  [rad]} against the reference), ``fault`` (null or {code, message,
  last_ticks}: :meth:`~myarm_hil.supervisor.records.Fault.summary`), ``joint_margin``
  (each joint's distance to its nearer limit [rad]), ``paused`` and ``speed`` (the
  reference's playback speed, 0…1), ``cube`` (null while idle, or the cube's pose as the
  supervisor tracks it: {``position``, ``quaternion_xyzw``, ``attached``}), ``stale`` (true
  while the arm does not answer: the rest is its last reading, and ``fault`` says why);
  published with a dropping congestion policy, so a slow network never stalls the control loop;
- ``myarm/<id>/event``: FSM transitions, faults, pauses and command results, each with its
  own ``seq``;
- ``myarm/<id>/alive``: a liveliness token while the session lives, plus a heartbeat put every
  ``heartbeat_s`` from a background thread, so a monitor notices a lost supervisor in well
  under the Zenoh lease (about 10 s). On a clean shutdown (:meth:`Telemetry.announce_down`) a
  liveliness token on ``myarm/<id>/event`` appears before the alive token goes: a monitor shows
  the robot ``down``, not lost.

``zenoh`` is imported lazily: the rest of the package works without it.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from myarm_hil.backend import JointState
from myarm_hil.errors import ConfigError, NetworkError
from myarm_hil.kinematics.lie import quaternion_xyzw
from myarm_hil.supervisor.fsm import Transition
from myarm_hil.supervisor.records import Fault, TickRecord

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
# Zenoh drops a received message bigger than this before it reaches a callback (its default is
# 1 GiB; below about 4 MiB it keeps its own floor: measured with zenoh 1.10, 4.0 MB passes and
# 5 MB is dropped). Commands are refused beyond 64 KiB in code; this bounds what gets that far.
MAX_MESSAGE_SIZE = 4 * 2**20  # [bytes]
_ZENOH_MAX_MESSAGE_SIZE = 2**30  # Zenoh's own default: a file that leaves it gets ours


def _zenoh() -> Any:
    try:
        import zenoh
    except ImportError:
        raise ConfigError(
            "zenoh", "import", "eclipse-zenoh", "install it: pip install eclipse-zenoh"
        ) from None
    return zenoh


def zenoh_config(
    *,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] = (),
    file: str | None = None,
) -> Any:
    """A Zenoh config. Without ``file``: peer mode, multicast scouting off, listening on
    ``listen`` (default loopback only). With ``file``, its settings, and ``listen`` /
    ``connect`` replace its endpoints when given. Either way a received message is bounded
    (:data:`MAX_MESSAGE_SIZE`) unless the file sets its own bound."""
    zenoh = _zenoh()
    try:
        conf = zenoh.Config.from_file(file) if file else zenoh.Config()
    except Exception as exc:  # zenoh raises its own error types for bad files
        why = _RUST_LOCATION.sub("", str(exc)).strip()
        raise ConfigError(str(file), "<file>", file, f"is not a valid Zenoh JSON5 config ({why})") from None
    if not file:
        conf.insert_json5("mode", json.dumps("peer"))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if listen is None:
            listen = [DEFAULT_LISTEN]
    if json.loads(conf.get_json("transport/link/rx/max_message_size")) == _ZENOH_MAX_MESSAGE_SIZE:
        conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_SIZE))
    if listen is not None:
        _insert_endpoints(conf, "listen", listen)
    if connect:
        _insert_endpoints(conf, "connect", connect)
    return conf


_ENDPOINT_FORM = "must be <protocol>/<address>[:<port>], e.g. tcp/127.0.0.1:7447 or tcp/0.0.0.0:7447"


def _insert_endpoints(conf: Any, key: str, endpoints: Sequence[str]) -> None:
    zenoh = _zenoh()
    try:
        conf.insert_json5(f"{key}/endpoints", json.dumps(list(endpoints)))
    except zenoh.ZError:
        # Zenoh refuses the list as a whole: name the endpoint it objects to.
        bad: object = list(endpoints)
        for endpoint in endpoints:
            try:
                zenoh.Config().insert_json5(f"{key}/endpoints", json.dumps([endpoint]))
            except zenoh.ZError:
                bad = endpoint
                break
        raise ConfigError(f"--{key}", "endpoint", bad, _ENDPOINT_FORM) from None


def endpoints(conf: Any, key: str) -> list[str]:
    """The ``listen`` or ``connect`` endpoints ``conf`` holds for its mode."""
    value = json.loads(conf.get_json(f"{key}/endpoints"))
    if isinstance(value, dict):  # per mode: {"router": [...], "peer": [...], "client": [...]}
        value = value.get(json.loads(conf.get_json("mode")) or "peer", [])
    return [str(e) for e in value] if isinstance(value, list) else []


def open_session(conf: Any) -> Any:
    """``zenoh.open(conf)``; a failure to listen or connect is one :class:`NetworkError` that
    says where and what to do (Zenoh's own message is a chain of Rust source locations)."""
    zenoh = _zenoh()
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise NetworkError(
            open_error_message(str(exc), endpoints(conf, "listen"), endpoints(conf, "connect"))
        ) from None


_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")
_LISTENER = re.compile(r"listener bound to (\S+?): \[.*?: (.+?) \(os error (\d+)\)")
_PROTOCOL = re.compile(r"not supported for (\S+) protocol")
_WHY = {
    errno.EADDRINUSE: "the address is in use (another serve? stop it, or use --listen {scheme}/{host}:PORT "
    "with another PORT)",
    errno.EADDRNOTAVAIL: "no network interface of this machine has the address {host} (use "
    "{scheme}/127.0.0.1:PORT for this machine only, {scheme}/0.0.0.0:PORT for every interface, or an "
    "address that `ip -brief address` lists)",
    errno.EACCES: "permission denied (ports below 1024 need privileges: use a PORT of 1024 or more)",
}


def open_error_message(text: str, listen: Sequence[str], connect: Sequence[str]) -> str:
    """One line for a Zenoh session that did not open: what failed, where, and what to do."""
    text = _RUST_LOCATION.sub("", text).strip()
    m = _LISTENER.search(text)
    if m:
        endpoint, reason, code = m.group(1), m.group(2), int(m.group(3))
        scheme, _, address = endpoint.partition("/")
        host = address.rpartition(":")[0] or address
        why = _WHY.get(code, reason.lower()).format(scheme=scheme, host=host)
        return f"cannot listen on {endpoint}: {why}"
    m = _PROTOCOL.search(text)
    if m:
        proto = m.group(1)
        where = [e for e in [*listen, *connect] if e.startswith(f"{proto}/")] or [*listen, *connect]
        return (
            f"cannot use {', '.join(where)}: Zenoh has no {proto!r} transport here "
            f"(endpoints {_ENDPOINT_FORM}; tcp/ and udp/ are built in)"
        )
    if text.startswith("Unable to connect"):
        return (
            f"cannot connect to {', '.join(connect)}: nothing answers there, or it refused this "
            "session's credentials (is the router or serve running? check the address, the port "
            "and the user/password or certificate in the --zenoh file)"
        )
    hint = f" (endpoints {_ENDPOINT_FORM})" if "invalid" in text else ""
    return f"cannot open the Zenoh session ({describe_endpoints(listen, connect)}): {text}{hint}"


def wait_for_peer(session: Any, timeout: float, stop: Callable[[], bool] = lambda: False) -> bool:
    """Whether ``session`` reaches a peer or router within ``timeout`` [s] (``stop`` ends it early)."""
    deadline = time.monotonic() + timeout
    while not stop():
        if session.info.peers_zid() or session.info.routers_zid():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)
    return False


def describe_endpoints(listen: Sequence[str], connect: Sequence[str]) -> str:
    """``listen A, connect B`` (the parts that are there), for messages."""
    parts = [f"{key} {', '.join(eps)}" for key, eps in (("listen", listen), ("connect", connect)) if eps]
    return "; ".join(parts) or "no endpoints"


def state_dict(
    seq: int,
    t: float,
    mode: str,
    state: JointState,
    q_cmd: np.ndarray,
    T_s_ee: np.ndarray,
    *,
    status: str,
    reasons: list[str],
    cond: float,
    fault: Fault | None,
    margin: np.ndarray,
    paused: bool = False,
    speed: float = 0.0,
    scale: float = 0.0,
    tracking: tuple[float, float] | None = None,
    T_s_cube: np.ndarray | None = None,
    attached: bool = False,
    stale: bool = False,
) -> dict[str, object]:
    """The JSON object published on ``myarm/<id>/state`` (one schema for ticks and idle holds);
    ``stale``: the arm does not answer, ``q`` and the rest are its last reading."""
    return {
        "seq": seq,
        "t": t,
        "mode": mode,
        "q": [float(x) for x in state.q],
        "dq": [float(x) for x in state.dq],
        "q_cmd": [float(x) for x in q_cmd],
        "ee": {
            "position": [float(x) for x in T_s_ee[:3, 3]],
            "quaternion_xyzw": quaternion_xyzw(T_s_ee[:3, :3]),
        },
        "gripper": state.gripper,
        "safety": {
            "status": status,
            "reasons": reasons,
            "scale": scale,
            "cond": cond if math.isfinite(cond) else None,
        },
        "fault": None if fault is None else fault.summary(),
        "stale": stale,
        "joint_margin": [float(x) for x in margin],
        "paused": paused,
        "speed": speed,
        "tracking": None if tracking is None else {"position": tracking[0], "orientation": tracking[1]},
        "cube": None
        if T_s_cube is None
        else {
            "position": [float(x) for x in T_s_cube[:3, 3]],
            "quaternion_xyzw": quaternion_xyzw(T_s_cube[:3, :3]),
            "attached": attached,
        },
    }


def state_message(seq: int, rec: TickRecord, fault: Fault | None) -> dict[str, object]:
    """The state object for one supervisor tick."""
    reasons = [r.value for r in rec.sent.reasons]
    return state_dict(
        seq,
        rec.t,
        rec.state.value,
        rec.measured,
        rec.sent.q_target,
        rec.T,
        status=reasons[0] if reasons else "ok",
        reasons=reasons,
        cond=rec.control.cond,
        fault=fault,
        margin=rec.margin,
        paused=rec.paused,
        speed=rec.speed,
        scale=rec.sent.scale,
        tracking=(rec.position_error, rec.rotation_error),
        T_s_cube=rec.T_s_cube,
        attached=rec.attached,
    )


def tick_summary(rec: TickRecord) -> dict[str, object]:
    """One tick in a fault's log: what was measured, asked and sent."""
    return {
        "k": rec.k,
        "t": rec.t,
        "mode": rec.state.value,
        "q": [float(x) for x in rec.measured.q],
        "dq": [float(x) for x in rec.measured.dq],
        "q_cmd": [float(x) for x in rec.sent.q_target],
        "dq_cmd": [float(x) for x in rec.sent.dq],
        "position_error": rec.position_error,
        "rotation_error": rec.rotation_error,
        "safety": [r.value for r in rec.sent.reasons],
    }


class Telemetry:
    """Publishes state and events of one robot on an open Zenoh session.

    Use ``telemetry.sink`` as a Supervisor sink and ``telemetry.on_transition`` as its
    transition callback; ``close()`` undeclares everything (the session stays the caller's).
    """

    def __init__(
        self,
        session: Any,
        robot_id: str,
        *,
        state_rate_hz: float | None = None,
        heartbeat_s: float = 0.1,
    ) -> None:
        if not robot_id or any(c in robot_id for c in "/*$?#"):
            raise ConfigError(
                "--robot-id", "robot_id", robot_id, "must be a non-empty name without / * $ ? #"
            )
        zenoh = _zenoh()
        self._session = session
        self.robot_id = robot_id
        self.prefix = f"myarm/{robot_id}"
        self._json = zenoh.Encoding.APPLICATION_JSON
        self._state = session.declare_publisher(
            f"{self.prefix}/state", encoding=self._json, congestion_control=zenoh.CongestionControl.DROP
        )
        self._event = session.declare_publisher(f"{self.prefix}/event", encoding=self._json)
        self._alive_pub = session.declare_publisher(
            f"{self.prefix}/alive", encoding=self._json, congestion_control=zenoh.CongestionControl.DROP
        )
        self._token = session.liveliness().declare_token(f"{self.prefix}/alive")
        self._down_token: Any = None
        self._min_period = 0.0 if not state_rate_hz else 1.0 / state_rate_hz
        self._last_state_t = -math.inf
        self.state_seq = 0
        self.event_seq = 0
        self.fault: Fault | None = None
        # Called with ("state" | "event", message) after each put (serve's Rerun view).
        self.listeners: list[Callable[[str, dict[str, object]], None]] = []
        self._stop = threading.Event()
        self._heartbeat_s = heartbeat_s
        self._beat = threading.Thread(target=self._heartbeat, name=f"{self.prefix}/alive", daemon=True)
        self._beat.start()

    def _heartbeat(self) -> None:
        seq = 0
        while not self._stop.wait(self._heartbeat_s):
            seq += 1
            try:
                self._alive_pub.put(json.dumps({"seq": seq, "t": time.time()}))
            except Exception as exc:  # the session may be closing under us
                log.debug("heartbeat stopped: %s", exc)
                return

    def sink(self, rec: TickRecord) -> None:
        """Supervisor sink: one state sample per tick (rate-limited if asked)."""
        if rec.t - self._last_state_t < self._min_period - 1e-9:
            return
        self._last_state_t = rec.t
        self.state_seq += 1
        self.publish_state(state_message(self.state_seq, rec, self.fault))

    def publish_state(self, message: dict[str, object]) -> None:
        """Put one state message (its ``seq`` taken from ``state_seq`` by the caller)."""
        self._state.put(json.dumps(message))
        for listener in self.listeners:
            listener("state", message)

    def event(self, kind: str, **data: object) -> None:
        """Publish one event {seq, kind, ...}."""
        self.event_seq += 1
        message = {"seq": self.event_seq, "kind": kind, **data}
        self._event.put(json.dumps(message))
        for listener in self.listeners:
            listener("event", message)

    def announce_down(self, **data: object) -> None:
        """A clean shutdown: the ``service`` ``down`` event, then a liveliness token on the event
        key. Declarations travel ahead of data in Zenoh (control priority), so the alive token's
        removal could overtake the event; it cannot overtake a declaration made before it."""
        self.event("service", status="down", **data)
        self._down_token = self._session.liveliness().declare_token(f"{self.prefix}/event")

    def on_transition(self, tr: Transition) -> None:
        """Supervisor transition callback: every FSM change is an event; a fault is remembered
        (from the transition's detail, ``code: message``)."""
        if tr.target.value == "fault":
            code, _, message = tr.detail.partition(": ")
            self.fault = Fault(code, message)
        self.event(
            "transition",
            t=tr.t,
            source=tr.source.value,
            event=tr.event.value,
            target=tr.target.value,
            detail=tr.detail,
        )

    def close(self) -> None:
        self._stop.set()
        self._beat.join(timeout=1.0)
        for entity in (self._token, self._state, self._event, self._alive_pub, self._down_token):
            if entity is None:
                continue
            try:
                entity.undeclare()
            except Exception as exc:  # already gone with the session
                log.debug("undeclare: %s", exc)
