"""Rerun views and PNG figures: real CLI runs, .rrd files read back with Rerun's own reader."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from myarm_hil.app.rerun_spec import parse_spec  # noqa: E402
from myarm_hil.app.viz import RemotePainter  # noqa: E402
from myarm_hil.config import SceneConfig, SupervisorConfig  # noqa: E402
from myarm_hil.errors import ConfigError  # noqa: E402
from myarm_hil.kinematics.arm import ArmModel  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
pytestmark = pytest.mark.timeout(180)


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "myarm_hil.cli", *args],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


class Rrd:
    """What a .rrd holds, per entity: static or not, rows, and the tick values logged."""

    def __init__(self, path: Path) -> None:
        with warnings.catch_warnings():
            # A file saved by a receiving viewer has no footer; stream() reads it all the same.
            warnings.filterwarnings("ignore", message="RRD file has no footer")
            reader = RrdReader(path)
        self.blueprints = len(reader.blueprints())
        self.static: set[str] = set()
        self.rows: Counter[str] = Counter()
        self.ticks: dict[str, list[int]] = {}
        self.timelines: dict[str, set[str]] = {}
        self.batches: dict[str, list[Any]] = {}
        for chunk in reader.stream().to_chunks():
            path_ = chunk.entity_path
            batch = chunk.to_record_batch()
            self.batches.setdefault(path_, []).append(batch)
            if chunk.is_static:
                self.static.add(path_)
                continue
            self.rows[path_] += chunk.num_rows
            self.timelines.setdefault(path_, set()).update(chunk.timeline_names)
            if "tick" in chunk.timeline_names:
                self.ticks.setdefault(path_, []).extend(batch.column("tick").to_pylist())

    def column(self, entity: str, component: str) -> list[Any]:
        out: list[Any] = []
        rows: list[tuple[Any, Any]] = []
        for b in self.batches[entity]:
            if component in b.schema.names:
                index = b.column("tick").to_pylist() if "tick" in b.schema.names else [None] * b.num_rows
                rows.extend(zip(index, b.column(component).to_pylist(), strict=True))
        rows.sort(key=lambda r: -1 if r[0] is None else r[0])
        out.extend(v for _, v in rows)
        return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Rrd, Path]:
    out = tmp_path_factory.mktemp("viz")
    rrd = out / "run.rrd"
    res = cli("run", "--backend", "sim://", "--rerun", f"save:{rrd}", "--plots", str(out / "figs"), "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    return summary, Rrd(rrd), out / "figs"


def test_the_saved_run_has_the_3d_scene(recorded: tuple[dict[str, Any], Rrd, Path]) -> None:
    summary, rrd, _ = recorded
    assert summary["result"] == "done"
    for entity in (
        "/world/table",
        "/world/box",
        "/world/box/hole",
        "/world/workspace",
        "/world/waypoints",
        "/world/path/desired",
        "/world/cube",
    ):
        assert entity in rrd.static, entity
    labels = rrd.column("/world/waypoints", "Points3D:labels")[0]
    assert labels[:3] == ["home", "hover", "pregrasp"] and "place" in labels and "retreat" in labels
    # The robot, its tool frame and the cube move every tick; the actual path grows.
    ticks = summary["ticks"]
    for entity in ("/world/robot/links", "/world/robot/joints", "/world/tool", "/world/cube"):
        assert rrd.ticks[entity] == list(range(ticks)), entity
    path_rows = rrd.column("/world/path/actual", "LineStrips3D:strips")
    lengths = [len(strip[0]) for strip in path_rows]
    assert lengths == sorted(lengths) and lengths[-1] > 100
    # The cube ends where the run says it does.
    final = rrd.column("/world/cube", "Transform3D:translation")[-1][0]
    assert final == pytest.approx(summary["cube_final_position_m"], abs=1e-5)
    assert rrd.blueprints == 1


def test_every_plot_has_one_row_per_tick(recorded: tuple[dict[str, Any], Rrd, Path]) -> None:
    summary, rrd, _ = recorded
    ticks = summary["ticks"]
    plots = [e for e in rrd.rows if e.startswith("/plots/") and e != "/plots/fsm"]
    assert {
        "/plots/joint_velocity/dq",
        "/plots/joint_velocity/bound",
        "/plots/joint_position/J1",
        "/plots/joint_position/J7",
        "/plots/tracking/position_mm",
        "/plots/tracking/orientation_mrad",
        "/plots/effort",
        "/plots/condition",
        "/plots/safety",
        "/plots/speed",
        "/plots/time_scaling",
    } <= set(plots)
    for entity in plots:
        assert rrd.ticks[entity] == list(range(ticks)), entity
        assert {"tick", "sim_time"} <= rrd.timelines[entity]
    # The plotted values are the run's: the peak tracking error and seven joint rates per row.
    pos = [row[0] for row in rrd.column("/plots/tracking/position_mm", "Scalars:scalars")]
    assert max(pos) == pytest.approx(summary["peak_position_error_m"] * 1000.0, rel=1e-6)
    dq = rrd.column("/plots/joint_velocity/dq", "Scalars:scalars")
    assert all(len(row) == 7 for row in dq)
    assert max(max(abs(x) for x in row) for row in dq) <= 1.5
    # The FSM timeline: one state change per state, in order, ending in done.
    states = [row[0] for row in rrd.column("/plots/fsm", "StateChange:state")]
    assert states == summary["states"][1:]
    log = [row[0] for row in rrd.column("/events", "TextLog:text")]
    assert len(log) == len(summary["events"]) and "return --motion_done--> done" in log[-1]


def test_plots_writes_the_reports_figures(recorded: tuple[dict[str, Any], Rrd, Path]) -> None:
    import matplotlib.image as mpimg

    from myarm_hil.app.figures import FIGURES

    _, _, figs = recorded
    for name in FIGURES:
        path = figs / f"{name}.png"
        img = mpimg.imread(path)
        assert img.shape[0] > 300 and img.shape[1] > 600, name
        # Not a blank canvas: plenty of non-white pixels.
        assert float((img[..., :3] < 0.9).mean()) > 0.01, name


@pytest.mark.parametrize("spec", ["save:", "bogus", "spawn:now", "file:x.rrd", ""])
def test_a_bad_spec_is_one_clear_error(spec: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_spec(spec)
    assert "save:PATH.rrd, spawn, connect[:URL] or serve" in str(info.value)


def test_good_specs_parse() -> None:
    assert parse_spec("save:a/b.rrd").arg == "a/b.rrd"
    assert parse_spec("connect").arg is None
    assert parse_spec("connect:rerun+http://10.0.0.2:9876/proxy").arg == "rerun+http://10.0.0.2:9876/proxy"
    assert parse_spec("spawn").kind == "spawn" and parse_spec("serve").kind == "serve"


def test_the_cli_refuses_a_bad_spec_before_moving() -> None:
    res = cli("run", "--backend", "sim://", "--rerun", "bogus", "--json")
    assert res.returncode == 2
    assert "--rerun" in res.stderr and "save:PATH.rrd" in res.stderr
    assert json.loads(res.stdout.strip().splitlines()[-1])["result"] == "error"


def test_without_rerun_the_error_names_the_extra(tmp_path: Path) -> None:
    # A real interpreter in which `import rerun` fails, as on a machine without the extra.
    code = (
        "import sys; sys.modules['rerun'] = None\n"
        "from myarm_hil.cli import main\n"
        f"sys.exit(main(['run', '--backend', 'sim://', '--rerun', 'save:{tmp_path / 'x.rrd'}']))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode == 2, res.stderr
    assert "pip install 'myarm-hil[viz]'" in res.stderr
    assert not (tmp_path / "x.rrd").exists()


def test_a_malformed_state_is_counted_not_fatal(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, tmp_path: Path
) -> None:
    rec = rr.RecordingStream("myarm-hil-test")
    rec.save(tmp_path / "m.rrd")
    painter = RemotePainter(rec, model, scene, cfg)
    painter.listener("r1", "state", {"seq": 1, "q": "not a vector"})
    painter.listener("r1", "state", {"mode": "idle"})
    assert painter.skipped == 2
    rec.flush()
    rec.disconnect()


def _start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "myarm_hil.cli", *args],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_monitor_and_serve_turn_a_served_run_into_recordings(tmp_path: Path) -> None:
    import socket

    zenoh = pytest.importorskip("zenoh")
    from myarm_hil.app.telemetry import zenoh_config

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    served_rrd, monitored_rrd = tmp_path / "serve.rrd", tmp_path / "monitor.rrd"
    serve = _start(
        [
            *("serve", "--backend", "sim://", "--fast", "--robot-id", "r7", "--listen", endpoint),
            # Its own journal: a last result from another serve of r7 would end the wait below.
            *("--journal", str(tmp_path / "journal.json")),
            *("--rerun", f"save:{served_rrd}"),
        ]
    )
    monitor: subprocess.Popen[str] | None = None
    try:
        assert serve.stdout is not None
        assert json.loads(serve.stdout.readline())["serving"] == "myarm/r7"
        monitor = _start(["monitor", "--all", "--connect", endpoint, "--rerun", f"save:{monitored_rrd}"])
        lines: list[str] = []

        def read() -> None:
            assert monitor is not None and monitor.stdout is not None
            for line in monitor.stdout:
                lines.append(line.strip())

        threading.Thread(target=read, daemon=True).start()
        deadline = time.monotonic() + 20
        while not any(line.startswith("r7 mode=idle") for line in lines):
            assert time.monotonic() < deadline, lines[-5:]
            time.sleep(0.05)
        with zenoh.open(zenoh_config(listen=[], connect=[endpoint])) as session:
            replies = list(session.get("myarm/r7/cmd/start", payload="{}", timeout=5.0))
            assert json.loads(replies[0].ok.payload.to_string())["ok"] is True
            deadline = time.monotonic() + 90
            while True:
                replies = list(session.get("myarm/r7/cmd/status", payload="{}", timeout=5.0))
                status = json.loads(replies[0].ok.payload.to_string())
                if status["last_result"] is not None:
                    break
                assert time.monotonic() < deadline, status
                time.sleep(0.2)
        assert status["last_result"]["result"] == "done"
        # "done" on the monitor's status line (a line a second; every listener, the recording's
        # too, has seen a state before the line shows it): then the recording has them all.
        after = len(lines)
        deadline = time.monotonic() + 30
        while not any(line.startswith("r7 mode=done") for line in lines[after:]):
            assert time.monotonic() < deadline, lines[-5:]
            time.sleep(0.05)
        monitor.send_signal(signal.SIGTERM)
        assert monitor.wait(timeout=20) == 0
        serve.send_signal(signal.SIGTERM)
        assert serve.wait(timeout=20) == 0
    finally:
        for p in (serve, monitor):
            if p is not None:
                if p.poll() is None:
                    p.kill()
                p.communicate(timeout=10)
    for path in (served_rrd, monitored_rrd):
        rrd = Rrd(path)
        for entity in ("/robots/r7/world/table", "/robots/r7/world/box/hole", "/robots/r7/world/cube"):
            assert entity in rrd.static, (path.name, entity)
        for entity in (
            "/robots/r7/world/robot/links",
            "/robots/r7/world/tool",
            "/robots/r7/plots/joint_velocity/dq",
            "/robots/r7/plots/tracking/position_mm",
        ):
            assert rrd.rows[entity] > 100, (path.name, entity, rrd.rows[entity])
            assert {"tick", "sim_time", "wall_time"} <= rrd.timelines[entity]
        # The tick timeline is the state's seq: strictly increasing.
        seqs = rrd.ticks["/robots/r7/plots/joint_velocity/dq"]
        assert seqs == sorted(set(seqs))
        states = [row[0] for row in rrd.column("/robots/r7/plots/fsm", "StateChange:state")]
        for state in ("idle", "planning", "approach", "transport", "insert", "release", "return", "done"):
            assert state in states, (path.name, states)
        assert rrd.blueprints >= 1
    # Only serve knows the plan: its recording has the waypoints and the desired path.
    assert "/robots/r7/world/waypoints" in Rrd(served_rrd).static


def test_a_run_streams_live_to_a_running_viewer(tmp_path: Path) -> None:
    # Rerun's own server (the `rerun` binary of the pinned wheel), headless, on a free loopback
    # port, saving what it receives: the path a laptop's viewer gets with --rerun connect.
    import shutil
    import socket

    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun binary of rerun-sdk is not on PATH")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    received = tmp_path / "received.rrd"
    server = subprocess.Popen(
        [exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), "--save", str(received)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert server.stdout is not None
        deadline = time.monotonic() + 30
        for line in server.stdout:  # wait until it listens
            if "Listening for gRPC" in line:
                break
            assert time.monotonic() < deadline, "rerun server did not start"
        res = cli(
            "run", "--backend", "sim://", "--rerun", f"connect:rerun+http://127.0.0.1:{port}/proxy", "--json"
        )
        assert res.returncode == 0, res.stderr
        summary = json.loads(res.stdout.strip().splitlines()[-1])
        server.send_signal(signal.SIGINT)
        server.wait(timeout=20)
    finally:
        if server.poll() is None:
            server.kill()
        server.communicate(timeout=10)
    rrd = Rrd(received)
    assert "/world/box/hole" in rrd.static
    assert rrd.ticks["/plots/tracking/position_mm"] == list(range(summary["ticks"]))
    assert rrd.ticks["/world/robot/links"] == list(range(summary["ticks"]))
