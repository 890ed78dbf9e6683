"""Zenoh telemetry with real sessions on loopback (free ports, multicast off): state with
strictly increasing seq through every task state, events, liveliness and heartbeat."""

from __future__ import annotations

import itertools
import json
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from myarm_hil.backend import SimClock
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.planner import make_plan

zenoh = pytest.importorskip("zenoh")
from myarm_hil.app.telemetry import Telemetry, zenoh_config  # noqa: E402

pytestmark = pytest.mark.timeout(120)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def sessions() -> Iterator[tuple[Any, Any]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(zenoh_config(listen=[endpoint]))
    b = zenoh.open(zenoh_config(listen=[], connect=[endpoint]))
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def test_state_events_and_presence_of_a_whole_run(
    sessions: tuple[Any, Any], model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> None:
    pub_session, sub_session = sessions
    states: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    beats: list[dict[str, Any]] = []
    alive: list[str] = []
    lock = threading.Lock()

    def collect(into: list[dict[str, Any]]) -> Any:
        def on_sample(sample: Any) -> None:
            with lock:
                into.append(json.loads(sample.payload.to_string()))

        return on_sample

    subs = [
        sub_session.declare_subscriber("myarm/r1/state", collect(states)),
        sub_session.declare_subscriber("myarm/r1/event", collect(events)),
        sub_session.declare_subscriber("myarm/r1/alive", collect(beats)),
        sub_session.liveliness().declare_subscriber(
            "myarm/*/alive",
            lambda s: alive.append(f"{'PUT' if s.kind == zenoh.SampleKind.PUT else 'DELETE'}:{s.key_expr}"),
            history=True,
        ),
    ]
    plan = make_plan(model, scene, cfg)
    telemetry = Telemetry(pub_session, "r1", heartbeat_s=0.05)
    time.sleep(0.5)  # let the declarations propagate
    clock = SimClock()
    sim = KinematicSim(model, clock=clock)
    with sim:
        result = Supervisor(
            sim,
            model,
            scene,
            cfg,
            plan,
            clock=clock,
            sinks=[telemetry.sink],
            on_transition=telemetry.on_transition,
        ).run()
    time.sleep(0.5)
    telemetry.close()
    time.sleep(0.3)
    for s in subs:
        s.undeclare()

    assert result.result == "done"
    with lock:
        seqs = [m["seq"] for m in states]
        modes = [m["mode"] for m in states]
        kinds = [e["target"] for e in events]
    assert len(states) == result.ticks
    assert all(b > a for a, b in itertools.pairwise(seqs))
    # Every task state appears on the state topic, in order.
    seen = [m for i, m in enumerate(modes) if i == 0 or modes[i - 1] != m]
    assert seen == ["approach", "grasp", "transport", "insert", "release", "retreat", "return"]
    assert kinds[-1] == "done" and [e["seq"] for e in events] == list(range(1, len(events) + 1))
    last = states[-1]
    assert len(last["q"]) == 7 and len(last["ee"]["quaternion_xyzw"]) == 4 and last["fault"] is None
    assert len(beats) >= 5
    assert any(a.startswith("PUT") and a.endswith("myarm/r1/alive") for a in alive)
    assert any(a.startswith("DELETE") for a in alive)  # the token goes with close()


def test_robot_id_is_checked(sessions: tuple[Any, Any]) -> None:
    from myarm_hil.errors import ConfigError

    with pytest.raises(ConfigError):
        Telemetry(sessions[0], "a/b")
