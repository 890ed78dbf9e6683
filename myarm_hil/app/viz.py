"""Rerun views of a run: the 3D scene and the plots of its ticks, live, saved or served.

Recordings go where ``--rerun SPEC`` says (:mod:`myarm_hil.app.rerun_spec`: save, spawn, connect
or serve; for serve the web viewer's URL is given back to print). rerun-sdk is imported only
here and there, and only when asked for (``pip install 'myarm-hil[viz]'``).

Entities (``<root>`` is empty for a run, ``robots/<id>`` for each robot a monitor sees):

- ``<root>/world/…``: ``table``, ``box`` with its ``hole``, ``workspace``, ``waypoints``
  (named), ``path/desired`` (static), ``path/actual`` (growing), ``robot/links`` and
  ``robot/joints`` (FK of the configured model: the centre line the safety layer checks),
  ``robot/urdf`` (the arm drawn from its URDF, :mod:`myarm_hil.app.urdf_view`: a .urdf robot's
  own geometry, a TOML robot's cylinders; without it, a warning in ``events`` and the centre line
  alone), ``tool`` (frame axes), ``cube``;
- ``<root>/plots/…``: ``joint_velocity`` (commanded, with the saturation bound),
  ``joint_position/J<i>`` (with its limits), ``tracking`` (position [mm], orientation [mrad]),
  ``effort`` ‖θ̇‖, ``condition`` cond(J), ``safety`` (the scale factor; reasons go to the log),
  ``speed`` (the reference's playback speed: pauses), ``fsm`` (a state timeline),
  ``time_scaling`` (s, ṡ, s̈);
- ``<root>/events``: FSM transitions, faults and safety reasons as a text log.

Timelines: ``tick`` (sequence) and ``sim_time`` (duration) for every tick; a monitor logs
``seq``, the robot's ``t`` as ``sim_time`` and the arrival ``wall_time`` (timestamp).
"""

from __future__ import annotations

import math
import threading
import time
import urllib.parse
from collections.abc import Sequence
from typing import Any

import numpy as np

from myarm_hil.app.rerun_spec import parse_spec, rerun_module
from myarm_hil.app.urdf_view import UrdfArm
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.kinematics.arm import ArmModel, link_points
from myarm_hil.kinematics.lie import Array, quaternion_to_R, quaternion_xyzw
from myarm_hil.supervisor.fsm import Transition
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.records import TickRecord
from myarm_hil.supervisor.scene import channel

FLUSH_TIMEOUT_S = 3.0  # at the end of a run, the longest a viewer may keep it waiting
_PATH_EVERY = 5  # ticks between re-logs of the growing actual path
_REMOTE_PATH = 2000  # a long-running robot's path keeps its latest points only


def blueprint(roots: Sequence[str], model: ArmModel) -> Any:
    """3D view, plots and log side by side for each root (one tab per robot)."""
    rrb = rerun_module().blueprint

    def one(root: str) -> Any:
        p = f"{root}/" if root else ""
        joints = [
            rrb.TimeSeriesView(origin=f"{p}plots/joint_position/J{i + 1}", name=f"J{i + 1} [deg]")
            for i in range(model.n)
        ]
        return rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin=f"{p}world", name="scene"),
                rrb.StateTimelineView(origin=f"{p}plots/fsm", name="FSM"),
                rrb.TextLogView(origin=f"{p}events", name="events"),
                row_shares=[4, 1, 2],
            ),
            rrb.Tabs(
                rrb.Vertical(
                    rrb.TimeSeriesView(origin=f"{p}plots/tracking", name="tracking error"),
                    rrb.TimeSeriesView(origin=f"{p}plots/joint_velocity", name="joint velocity [rad/s]"),
                    rrb.TimeSeriesView(origin=f"{p}plots/effort", name="effort ‖θ̇‖ [rad/s]"),
                    name="tracking",
                ),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin=f"{p}plots/condition", name="cond(J)"),
                    rrb.TimeSeriesView(origin=f"{p}plots/safety", name="safety scale"),
                    rrb.TimeSeriesView(origin=f"{p}plots/speed", name="playback speed"),
                    rrb.TimeSeriesView(origin=f"{p}plots/time_scaling", name="s, ṡ, s̈"),
                    name="safety & timing",
                ),
                rrb.Grid(*joints, name="joint positions"),
            ),
            column_shares=[3, 2],
            name=root or "run",
        )

    views = [one(r) for r in roots] or [one("")]
    return rrb.Blueprint(views[0] if len(views) == 1 else rrb.Tabs(*views), collapse_panels=True)


def open_recording(spec: str, bp: Any, *, app_id: str = "myarm-hil") -> tuple[Any, str | None]:
    """A RecordingStream sending where ``spec`` says, and a line to show the user (or None)."""
    s = parse_spec(spec)
    rr = rerun_module()
    rec = rr.RecordingStream(app_id)
    if s.kind == "save":
        assert s.arg is not None
        rec.save(s.arg, default_blueprint=bp)
        return rec, None
    if s.kind == "spawn":
        rec.spawn(default_blueprint=bp)
        return rec, None
    if s.kind == "connect":
        rec.connect_grpc(s.arg, default_blueprint=bp)
        return rec, None
    uri = rec.serve_grpc(default_blueprint=bp)
    rr.serve_web_viewer(open_browser=False, connect_to=uri)
    url = "http://127.0.0.1:9090/?url=" + urllib.parse.quote(uri, safe="")
    return rec, f"rerun: web viewer at {url} (gRPC {uri})"


def flush_timeout(spec: str) -> float | None:
    """How long closing the recording ``spec`` asks for may wait: a file as long as it takes to be
    complete (a local write does not hang), a viewer at most :data:`FLUSH_TIMEOUT_S`."""
    return None if parse_spec(spec).kind == "save" else FLUSH_TIMEOUT_S


def close_recording(rec: Any, *, timeout_s: float | None = None) -> bool:
    """Flush what is buffered and close the sink (a saved file is complete after this).

    With ``timeout_s`` (a viewer's sink), wait at most that long and in short slices, so Ctrl-C
    is heard; False when the sink could not take everything (a viewer gone or never there): the
    caller says so and does not wait for it again. A sink that did not flush is left as it is:
    closing it would wait seconds more.
    """
    if timeout_s is None:
        rec.flush()
        rec.disconnect()
        return True
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:  # (a zero timeout would start a flush and not wait for it)
            return False
        try:
            rec.flush(timeout_sec=min(0.2, remaining))
            break
        except RuntimeError:  # rerun-sdk: "Flush timed out", or the gRPC link's own failure
            time.sleep(0.05)
    rec.disconnect()
    return True


class Painter:
    """Draws one robot's scene and plots under ``root`` on a RecordingStream."""

    def __init__(
        self,
        rec: Any,
        model: ArmModel,
        scene: SceneConfig,
        cfg: SupervisorConfig,
        *,
        root: str = "",
        max_path: int | None = None,
    ) -> None:
        self.rr = rerun_module()
        self.rec = rec
        self.model = model
        self.scene = scene
        self.cfg = cfg
        self.p = f"{root}/" if root else ""
        self.max_path = max_path
        self._bound = float(np.max(model_bound(model, cfg)))
        self._path: list[Array] = []
        self._since_flush = 0
        self._state: str | None = None
        self._reasons: tuple[str, ...] = ()
        self._urdf: UrdfArm | None = None

    # ------------------------------------------------------------------ static
    def static_scene(self, plan: Plan | None = None) -> None:
        """Everything that does not move: the scene, the plan (when given), the plots' series."""
        self._scene_objects()
        if plan is not None:
            self.plan(plan)
        self._plot_series()

    def _scene_objects(self) -> None:
        rr, rec, p, sc, cfg = self.rr, self.rec, self.p, self.scene, self.cfg
        urdf = UrdfArm.open(rr, rec, self.model, p)
        if isinstance(urdf, str):
            self.log_text(f"robot: no URDF view ({urdf}); drawn as its centre line", "WARN")
        else:
            self._urdf = urdf
        lo, hi = np.array(cfg.workspace_min), np.array(cfg.workspace_max)
        rec.log(
            f"{p}world/table",
            rr.Boxes3D(
                centers=[[0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), sc.table_z - 0.005]],
                half_sizes=[[0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), 0.005]],
                colors=[(150, 120, 90, 255)],
                fill_mode="solid",
            ),
            static=True,
        )
        rec.log(
            f"{p}world/workspace",
            rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[(120, 120, 120, 255)], labels=["workspace"]),
            static=True,
        )
        rec.log(
            f"{p}world/box",
            rr.Boxes3D(
                centers=[sc.T_s_box[:3, 3]],
                half_sizes=[0.5 * sc.box_size],
                quaternions=[quaternion_xyzw(sc.T_s_box[:3, :3])],
                colors=[(70, 110, 200, 255)],
                labels=["box"],
            ),
            static=True,
        )
        axis = np.abs(sc.hole_axis)
        half = 0.5 * sc.hole_size * (1.0 - axis) + 0.5 * channel(sc).length * axis
        rec.log(
            f"{p}world/box/hole",
            rr.Boxes3D(
                centers=[channel(sc).midpoint],
                half_sizes=[half],
                quaternions=[quaternion_xyzw(sc.T_s_hole[:3, :3])],
                colors=[(230, 80, 60, 255)],
                labels=["hole"],
            ),
            static=True,
        )
        s = 0.5 * sc.cube_size
        rec.log(
            f"{p}world/cube",
            rr.Boxes3D(half_sizes=[[s, s, s]], colors=[(240, 200, 40, 255)], fill_mode="solid"),
            static=True,
        )
        rec.log(f"{p}world/tool", rr.TransformAxes3D(0.04), static=True)

    def _plot_series(self) -> None:
        rr, rec, p = self.rr, self.rec, self.p
        for i in range(self.model.n):
            rec.log(
                f"{p}plots/joint_position/J{i + 1}",
                rr.SeriesLines(
                    names=["q", "min", "max"], colors=[(40, 120, 220), (200, 60, 60), (200, 60, 60)]
                ),
                static=True,
            )
        names = [f"J{i + 1}" for i in range(self.model.n)]
        rec.log(f"{p}plots/joint_velocity/dq", rr.SeriesLines(names=names), static=True)
        rec.log(
            f"{p}plots/joint_velocity/bound",
            rr.SeriesLines(names=["+bound", "-bound"], colors=[(200, 60, 60), (200, 60, 60)]),
            static=True,
        )
        rec.log(f"{p}plots/tracking/position_mm", rr.SeriesLines(names=["position [mm]"]), static=True)
        rec.log(
            f"{p}plots/tracking/orientation_mrad", rr.SeriesLines(names=["orientation [mrad]"]), static=True
        )
        rec.log(f"{p}plots/time_scaling", rr.SeriesLines(names=["s", "ṡ", "s̈"]), static=True)

    def plan(self, plan: Plan) -> None:
        rr, rec, p = self.rr, self.rec, self.p
        rec.log(
            f"{p}world/waypoints",
            rr.Points3D(
                [w.T[:3, 3] for w in plan.waypoints],
                labels=[w.name for w in plan.waypoints],
                radii=0.004,
                colors=[(30, 160, 90, 255)],
            ),
            static=True,
        )
        strips = []
        for traj in plan.phases.values():
            ts = np.linspace(0.0, traj.duration, max(2, int(traj.duration * 40)))
            strips.append([traj.sample(float(t)).T_d[:3, 3] for t in ts])
        rec.log(
            f"{p}world/path/desired",
            rr.LineStrips3D(strips, colors=[(30, 160, 90, 255)], radii=0.001),
            static=True,
        )

    # ------------------------------------------------------------------ per sample
    def time(self, *, tick: int, sim_time: float, wall: bool = False) -> None:
        self.rec.set_time("tick", sequence=tick)
        self.rec.set_time("sim_time", duration=sim_time)
        if wall:
            self.rec.set_time("wall_time", timestamp=time.time())

    def cube(self, T_s_cube: Array) -> None:
        self.rec.log(
            f"{self.p}world/cube",
            self.rr.Transform3D(translation=T_s_cube[:3, 3], mat3x3=T_s_cube[:3, :3]),
        )

    def arm(self, q: Array, T_s_ee: Array, gripper: float) -> None:
        rr, rec, p = self.rr, self.rec, self.p
        pts = link_points(self.model, q, samples_per_link=1)
        rec.log(f"{p}world/robot/links", rr.LineStrips3D([pts], radii=self.model.link_radius * 0.5))
        rec.log(f"{p}world/robot/joints", rr.Points3D(pts, radii=self.model.link_radius * 0.6))
        if self._urdf is not None:
            self._urdf.update(q)
        rec.log(f"{p}world/tool", rr.Transform3D(translation=T_s_ee[:3, 3], mat3x3=T_s_ee[:3, :3]))
        rec.log(f"{p}plots/gripper", rr.Scalars(gripper))
        p_ee = T_s_ee[:3, 3].copy()
        if self._path and float(np.linalg.norm(p_ee - self._path[-1])) < 1e-4:
            return  # standing still: the path does not grow
        self._path.append(p_ee)
        if self.max_path is not None and len(self._path) > self.max_path:
            del self._path[: len(self._path) - self.max_path]
        self._since_flush += 1
        if self._since_flush >= _PATH_EVERY:
            self.flush_path()

    def flush_path(self) -> None:
        self._since_flush = 0
        if len(self._path) > 1:
            self.rec.log(
                f"{self.p}world/path/actual",
                self.rr.LineStrips3D([self._path], colors=[(220, 60, 160, 255)], radii=0.0012),
            )

    def joints(self, q: Array, dq: Array) -> None:
        rr, rec, p, m = self.rr, self.rec, self.p, self.model
        for i in range(m.n):
            rec.log(
                f"{p}plots/joint_position/J{i + 1}",
                rr.Scalars([math.degrees(q[i]), math.degrees(m.q_min[i]), math.degrees(m.q_max[i])]),
            )
        rec.log(f"{p}plots/joint_velocity/dq", rr.Scalars(dq))
        rec.log(f"{p}plots/joint_velocity/bound", rr.Scalars([self._bound, -self._bound]))
        rec.log(f"{p}plots/effort", rr.Scalars(float(np.linalg.norm(dq))))

    def mode(self, state: str) -> None:
        if state == self._state:
            return
        self._state = state
        self.rec.log(f"{self.p}plots/fsm", self.rr.StateChange(state=state))

    def log_text(self, text: str, level: str = "INFO") -> None:
        self.rec.log(f"{self.p}events", self.rr.TextLog(text, level=level))

    def safety(self, scale: float, reasons: tuple[str, ...], cond: float) -> None:
        rr, rec, p = self.rr, self.rec, self.p
        rec.log(f"{p}plots/safety", rr.Scalars(scale))
        if math.isfinite(cond):
            rec.log(f"{p}plots/condition", rr.Scalars(cond))
        if reasons != self._reasons:
            self._reasons = reasons
            if reasons:
                self.log_text("safety: " + ", ".join(reasons), "WARN")

    def tracking(self, position: float, orientation: float) -> None:
        rec, rr, p = self.rec, self.rr, self.p
        rec.log(f"{p}plots/tracking/position_mm", rr.Scalars(position * 1000.0))
        rec.log(f"{p}plots/tracking/orientation_mrad", rr.Scalars(orientation * 1000.0))


def model_bound(model: ArmModel, cfg: SupervisorConfig) -> Array:
    """The joint-velocity saturation bound the reference respects [rad/s]."""
    return cfg.joint_speed_bound(model.dq_max)


class RerunSink:
    """Supervisor sink and transition callback that paint every tick of a run."""

    def __init__(
        self,
        rec: Any,
        model: ArmModel,
        scene: SceneConfig,
        cfg: SupervisorConfig,
        plan: Plan,
        *,
        root: str = "",
    ) -> None:
        self.painter = Painter(rec, model, scene, cfg, root=root)
        self.painter.static_scene(plan)
        self._next_k = 0
        self._final: str | None = None  # the terminal state, drawn after the tick that reached it

    def __call__(self, rec: TickRecord) -> None:
        pt = self.painter
        self._next_k = rec.k + 1
        pt.time(tick=rec.k, sim_time=rec.t)
        pt.mode(rec.state.value)
        pt.arm(rec.measured.q, rec.T, rec.measured.gripper)
        pt.cube(rec.T_s_cube)
        pt.joints(rec.measured.q, rec.sent.dq)
        pt.tracking(rec.position_error, rec.rotation_error)
        pt.safety(rec.sent.scale, tuple(r.value for r in rec.sent.reasons), rec.control.cond)
        pt.rec.log(f"{pt.p}plots/speed", pt.rr.Scalars(rec.speed))
        ref = rec.reference
        pt.rec.log(f"{pt.p}plots/time_scaling", pt.rr.Scalars([ref.s, ref.sd, ref.sdd]))
        self.finish()

    def on_transition(self, tr: Transition) -> None:
        # Fired inside the tick that the next sink call records: logged on that tick.
        pt = self.painter
        pt.time(tick=self._next_k, sim_time=tr.t)
        level = "ERROR" if tr.target.value == "fault" else "INFO"
        detail = f" ({tr.detail})" if tr.detail else ""
        pt.log_text(f"{tr.t:.2f} s {tr.source.value} --{tr.event.value}--> {tr.target.value}{detail}", level)
        if tr.target.value in ("done", "fault", "stopped"):
            self._final = tr.target.value

    def finish(self) -> None:
        """Draw a terminal state after the tick that reached it (and the whole path)."""
        if self._final is not None:
            self.painter.mode(self._final)
            self.painter.flush_path()
            self._final = None


class RemotePainter:
    """Turns the Zenoh ``state`` / ``event`` stream of many robots into the same views, one
    ``robots/<id>`` subtree each; the 3D arm is FK of the monitor's own robot model at the
    published q (the tool frame is the robot's own published pose)."""

    def __init__(self, rec: Any, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> None:
        self.rec = rec
        self.model = model
        self.scene = scene
        self.cfg = cfg
        self.painters: dict[str, Painter] = {}
        self.skipped = 0  # messages that were not the documented schema
        self._lock = threading.Lock()

    def listener(self, robot_id: str, kind: str, msg: dict[str, Any]) -> None:
        """Monitor listener: paint one state or event (a malformed one is counted, not fatal)."""
        with self._lock:
            try:
                if kind == "state":
                    self.on_state(robot_id, msg)
                else:
                    self.on_event(robot_id, msg)
            except (KeyError, TypeError, ValueError, IndexError):
                self.skipped += 1

    def plan(self, robot_id: str, plan: Plan) -> None:
        with self._lock:
            self._painter(robot_id).plan(plan)

    def _painter(self, robot_id: str) -> Painter:
        pt = self.painters.get(robot_id)
        if pt is None:
            pt = Painter(
                self.rec, self.model, self.scene, self.cfg, root=f"robots/{robot_id}", max_path=_REMOTE_PATH
            )
            self.painters[robot_id] = pt
            pt.static_scene()
            self.rec.send_blueprint(blueprint([f"robots/{r}" for r in self.painters], self.model))
        return pt

    def on_state(self, robot_id: str, msg: dict[str, Any]) -> None:
        pt = self._painter(robot_id)
        q = np.asarray(msg["q"], dtype=np.float64)
        pt.time(tick=int(msg["seq"]), sim_time=float(msg["t"]), wall=True)
        pt.mode(str(msg["mode"]))
        pt.arm(q, _pose(msg["ee"]), float(msg["gripper"]))
        pt.joints(q, np.asarray(msg["dq"], dtype=np.float64))
        safety = msg.get("safety") or {}
        cond = safety.get("cond")
        pt.safety(
            float(safety.get("scale", 0.0)),
            tuple(safety.get("reasons", ())),
            math.nan if cond is None else cond,
        )
        cube = msg.get("cube")
        if cube:
            pt.cube(_pose(cube))
        tracking = msg.get("tracking")
        if tracking:
            pt.tracking(float(tracking["position"]), float(tracking["orientation"]))
        pt.rec.log(f"{pt.p}plots/speed", pt.rr.Scalars(float(msg.get("speed", 0.0))))

    def on_event(self, robot_id: str, msg: dict[str, Any]) -> None:
        pt = self._painter(robot_id)
        kind = str(msg.get("kind", "event"))
        level = "ERROR" if kind == "fault" or msg.get("target") == "fault" else "INFO"
        body = ", ".join(f"{k}={v}" for k, v in msg.items() if k not in ("kind",))
        pt.log_text(f"{kind}: {body}", level)

    def close(self) -> None:
        with self._lock:
            for pt in self.painters.values():
                pt.flush_path()


def _pose(d: dict[str, Any]) -> Array:
    """The 4×4 pose of a published {"position", "quaternion_xyzw"} object."""
    T = np.eye(4)
    T[:3, 3] = d["position"]
    T[:3, :3] = quaternion_to_R(d["quaternion_xyzw"])
    return T
