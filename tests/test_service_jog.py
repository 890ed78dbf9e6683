"""``serve``'s ``move`` command and jogging, against real ``serve`` processes on loopback Zenoh.

The service reports the times it acted on (its own clock): the halt after a jog stream is
checked on those, so the verdicts do not depend on how this machine schedules the test.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")
from test_service import Serve, StateLog, ask, finish, start_serve  # noqa: E402
from test_service import served_realtime as served_realtime  # noqa: E402  (a fixture)
from test_service_robust import Events  # noqa: E402

from myarm_hil.app.telemetry import zenoh_config  # noqa: E402
from myarm_hil.config import load_robot, load_scene, load_supervisor  # noqa: E402
from myarm_hil.kinematics.arm import fk, joint_transforms  # noqa: E402
from myarm_hil.kinematics.lie import R_to_rpy  # noqa: E402
from myarm_hil.supervisor.safety import SafetyContext, body_clearance  # noqa: E402

pytestmark = pytest.mark.timeout(180)

MODEL = load_robot()
SCENE = load_scene()
CFG = load_supervisor()
CTX = SafetyContext.build(MODEL, SCENE, CFG)


class Client:
    """A Zenoh session on a serve's endpoint: its states, its events, commands and a jog stream."""

    def __init__(self, endpoint: str) -> None:
        self.session = zenoh.open(zenoh_config(listen=[], connect=[endpoint]))
        self.states = StateLog(self.session)
        self.events = Events(self.session)
        self.jog_pub = self.session.declare_publisher("myarm/r7/jog")
        self.states.wait(lambda m: True, 20, "no state from serve")

    def stream(self, message: dict[str, Any] | Callable[[], dict[str, Any]], seconds: float) -> None:
        """Put a jog message every 20 ms for ``seconds`` (wall time), then stop."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.jog_pub.put(json.dumps(message() if callable(message) else message))
            time.sleep(0.02)

    def jog_events(self, status: str) -> list[dict[str, Any]]:
        with self.events._lock:
            return [e for e in self.events._items if e.get("kind") == "jog" and e.get("status") == status]

    def wait_idle_after_jog(self) -> dict[str, Any]:
        """The end event of the last jog session, once the service has published two idle states
        after it."""
        self.states.wait(lambda m: m["mode"] == "idle", 30, "not idle again after the jog")
        self.states.wait(lambda m: m["mode"] == "idle", 30, "a second idle state")
        ends = self.jog_events("halted")
        assert ends, self.events._items[-5:]
        return ends[-1]

    def close(self) -> None:
        self.events.close()
        self.session.close()


@pytest.fixture
def client(served_realtime: tuple[Serve, str]) -> Iterator[Client]:
    c = Client(served_realtime[1])
    try:
        yield c
    finally:
        c.close()


def q_of(msg: dict[str, Any]) -> np.ndarray:
    return np.array(msg["q"])


def test_a_jog_stream_that_stops_halts_the_arm_within_the_timeout_plus_one_period(client: Client) -> None:
    q0 = q_of(client.states.items[-1][1])
    client.stream({"joints": [1, 0, 0, 0, 0, 0, 0]}, 1.0)
    end = client.wait_idle_after_jog()
    # Every session (a stream gap on a busy machine starts a new one) halted in time, by the
    # service's own clock: the timeout, one period, and however late its ticks ran.
    for e in client.jog_events("halted"):
        assert e["rest_after_s"] <= CFG.jog_timeout + CFG.dt + e["max_late_s"] + 1e-6, e
    # At rest: two states after the end read the same joints, and J1 alone moved.
    after = [m for _, m in client.states.items if m["mode"] == "idle"][-2:]
    assert len(after) == 2 and np.array_equal(q_of(after[0]), q_of(after[1])), after
    moved = q_of(after[-1]) - q0
    assert moved[0] > math.radians(5) and np.abs(moved[1:]).max() < 1e-9, np.degrees(moved)
    jogging = [m for _, m in client.states.items if m["mode"] == "jogging"]
    assert jogging and all(m["safety"]["status"] in ("jogging", "held") for m in jogging)
    assert end["held_ticks"] == 0


def test_jogging_into_the_box_over_zenoh_is_held_outside_its_clearance(client: Client) -> None:
    T0 = fk(MODEL, q_of(client.states.items[-1][1]))
    toward = SCENE.T_s_box[:3, 3] - T0[:3, 3]
    toward /= np.linalg.norm(toward)
    client.stream({"twist": [*(0.05 * toward), 0, 0, 0], "units": "si"}, 6.0)
    client.wait_idle_after_jog()
    gaps = [body_clearance(CTX, joint_transforms(MODEL, q_of(m))) for _, m in client.states.items]
    assert min(gaps) >= -1e-9, min(gaps)
    assert gaps[-1] < 0.005, gaps[-1]  # it went all the way to the box, and stopped there
    reasons = {r for _, m in client.states.items for r in m["safety"]["reasons"]}
    assert "slowed" in reasons, reasons


def test_a_jog_while_faulted_is_refused_and_nothing_moves(client: Client) -> None:
    assert ask(client.session, "estop")["ok"]
    q0 = q_of(client.states.wait(lambda m: m["mode"] == "fault", 10, "no fault state"))
    client.stream({"joints": [0, 1, 0, 0, 0, 0, 0]}, 0.5)
    refused = client.events.wait(
        lambda e: e.get("kind") == "jog" and e.get("status") == "refused", 10, "no jog refusal event"
    )
    assert refused["code"] == "faulted" and "send reset first" in refused["message"], refused
    last = client.states.wait(lambda m: True, 10, "no state")
    assert np.array_equal(q_of(last), q0) and last["mode"] == "fault"


def test_a_bad_jog_message_is_said_once_and_the_service_goes_on(client: Client) -> None:
    for body in ("{", json.dumps({"joints": [5, 0, 0, 0, 0, 0, 0]}), json.dumps([1, 2])):
        client.jog_pub.put(body)
    refused = client.events.wait(
        lambda e: e.get("kind") == "jog" and e.get("status") == "refused", 10, "no jog refusal event"
    )
    assert refused["code"] == "bad_payload", refused
    assert ask(client.session, "status")["mode"] == "idle"


def test_move_to_a_joint_target_and_a_pose_over_zenoh(client: Client) -> None:
    target = np.degrees(MODEL.home_q) + np.array([15, 10, 0, 5, 0, -10, 20])
    reply = ask(client.session, "move", json.dumps({"q_deg": target.tolist()}))
    assert reply["ok"] and reply["mode"] == "planning", reply
    done = client.states.wait(lambda m: m["mode"] == "done", 60, "the move did not end done")
    np.testing.assert_allclose(q_of(done), np.radians(target), atol=2e-3)
    # A pose 3 cm down, in a straight line, from there (up, J6 would leave its margin).
    T = fk(MODEL, np.radians(target))
    pose = {
        "position": (T[:3, 3] + [0, 0, -0.03]).tolist(),
        "rpy_deg": np.degrees(R_to_rpy(T[:3, :3])).tolist(),
    }
    assert ask(client.session, "move", json.dumps({"pose": pose, "path": "line"}))["ok"]
    client.states.wait(lambda m: m["mode"] == "planning", 30, "not planning")
    done = client.states.wait(lambda m: m["mode"] == "done", 60, "the line did not end done")
    np.testing.assert_allclose(fk(MODEL, q_of(done))[:3, 3], pose["position"], atol=1e-3)


def test_a_move_the_planner_refuses_says_what_the_api_says(client: Client) -> None:
    bad = ask(client.session, "move", json.dumps({"q": [0, 1]}))
    assert bad["ok"] is False and bad["error"] == "bad_payload", bad
    assert bad["message"] == 'move: "q" must be 7 finite numbers (joint positions [rad]), got [0, 1]'
    far = {"pose": {"position": [0.6, 0.0, 0.2], "rpy_deg": [180, 0, 0]}}
    assert ask(client.session, "move", json.dumps(far))["ok"]
    fault = client.events.wait(lambda e: e.get("kind") == "fault", 60, "no plan fault")
    assert (
        fault["code"] == "plan"
        and "move: the goal pose has no IK solution that keeps 2.0°" in fault["message"]
    )


def test_commands_during_a_jog_are_answered_and_a_stop_ends_it(client: Client) -> None:
    stop_sent = threading.Event()

    def stream() -> None:
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and not stop_sent.is_set():
            client.jog_pub.put(json.dumps({"joints": [0, 0, 0, 0, 0, 0, 1]}))
            time.sleep(0.02)

    th = threading.Thread(target=stream, daemon=True)
    th.start()
    try:
        client.states.wait(lambda m: m["mode"] == "jogging", 20, "not jogging")
        busy = ask(client.session, "move", json.dumps({"q": MODEL.home_q.tolist()}))
        assert busy["ok"] is False and busy["error"] == "busy", busy
        assert ask(client.session, "status")["mode"] == "jogging"
        assert ask(client.session, "stop")["mode"] == "stopping"
        stopped = client.events.wait(
            lambda e: e.get("kind") == "jog" and e.get("status") == "stopped",
            20,
            "the stop did not end the jog",
        )
        assert stopped["mode"] == "idle"
        # The stream goes on, and the stop wins: no new session until the stream has paused.
        for _ in range(5):
            client.states.wait(lambda m: m["mode"] == "idle", 20, "not idle while the stream goes on")
        assert th.is_alive() and len(client.jog_events("started")) == 1, client.events._items
    finally:
        stop_sent.set()
        th.join(timeout=10)
    finish_ok = client.states.wait(lambda m: m["mode"] == "idle", 20, "not idle")
    assert finish_ok["safety"]["status"] == "held"


def test_jogging_into_a_joint_limit_over_zenoh_is_held_at_its_margin() -> None:
    # J1 starts 8° short of its margin band: a jog at 0.4 rad/s for 2 s would pass it by 38°.
    q0_deg = [-151.0, 0, 0, -90, 0, -90, 0]
    proc, endpoint = start_serve(backend=f"sim://?q0={','.join(str(x) for x in q0_deg)}")
    c = Client(endpoint)
    try:
        c.stream({"joints": [-0.4, 0, 0, 0, 0, 0, 0], "units": "si"}, 2.0)
        c.wait_idle_after_jog()
        band = CTX.limits.q_lo[0]
        qs = np.array([q_of(m) for _, m in c.states.items])
        assert qs[:, 0].min() >= band - 1e-9, math.degrees(qs[:, 0].min() - band)
        assert qs[-1, 0] - band < math.radians(0.5), math.degrees(qs[-1, 0] - band)
        reasons = {r for _, m in c.states.items for r in m["safety"]["reasons"]}
        assert "slowed" in reasons, reasons
    finally:
        c.close()
        finish(proc)
