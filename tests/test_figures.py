"""The ``--plots`` figures (myarm_hil.app.figures), drawn from real runs on the simulator
and read back as matplotlib artists: what each figure shows, not only that a file exists."""

from __future__ import annotations

import datetime
import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.text import Annotation

from myarm_hil.app.figures import FIGURES, command_derivatives, draw_figures, write_figures
from myarm_hil.backend import SimClock
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.records import RunStats, TickRecord
from myarm_hil.supervisor.scene import channel, insertion_axis

pytestmark = pytest.mark.timeout(180)

DATE = datetime.date(2031, 5, 6)
BACKEND = "sim://?gripper_time=0.4"
# The figures with a time axis, shaded by task phase.
TIME_FIGURES = (
    "joint_velocities",
    "joint_positions",
    "joint_accelerations",
    "tracking_error",
    "effort",
    "condition_number",
    "safety_scale",
    "time_scaling",
    "gripper",
)


@dataclass
class Run:
    records: list[TickRecord]
    plan: Plan
    final_state: State
    backend: str


def _run(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, plan: Plan, stop_at: int | None = None
) -> Run:
    clock = SimClock()
    records: list[TickRecord] = []
    with KinematicSim.from_url(BACKEND, model=model, clock=clock) as sim:
        box: list[Supervisor] = []

        def stop(rec: TickRecord) -> None:
            if rec.k == stop_at:
                box[0].request_stop()

        sup = Supervisor(sim, model, scene, cfg, plan, clock=clock, sinks=[records.append, stop])
        box.append(sup)
        sup.run()
        return Run(records, plan, sup.fsm.state, sim.url)


@pytest.fixture(scope="module")
def plan(model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> Plan:
    return make_plan(model, scene, cfg)


@pytest.fixture(scope="module")
def run(model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, plan: Plan) -> Run:
    r = _run(model, scene, cfg, plan)
    assert r.final_state is State.DONE
    return r


@pytest.fixture(scope="module")
def figs(run: Run, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> Iterator[dict[str, Figure]]:
    import matplotlib.pyplot as plt

    out = draw_figures(
        run.records,
        run.plan,
        model,
        cfg,
        scene=scene,
        backend=run.backend,
        date=DATE,
        final_state=run.final_state,
    )
    yield out
    for fig in out.values():
        plt.close(fig)


def legend_texts(fig: Figure) -> list[str]:
    legends: list[Any] = [*fig.legends, *(ax.get_legend() for ax in fig.axes)]
    return [t.get_text() for leg in legends if leg is not None for t in leg.get_texts()]


def lines(fig: Figure, label: str) -> list[Any]:
    return [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_label() == label]


def phases_of(records: list[TickRecord]) -> list[str]:
    return [s.value for s, _ in itertools.groupby(r.state for r in records)]


def test_every_figure_is_drawn_and_written(
    run: Run, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, tmp_path: Path
) -> None:
    import matplotlib.image as mpimg

    assert "gripper" in FIGURES
    paths = write_figures(
        tmp_path / "figs",
        run.records,
        run.plan,
        model,
        cfg,
        scene=scene,
        backend=run.backend,
        date=DATE,
        final_state=run.final_state,
    )
    assert [p.name for p in paths] == [f"{name}.png" for name in FIGURES]
    for p in paths:
        img = mpimg.imread(p)
        assert img.shape[0] > 300 and img.shape[1] > 600, p.name
        assert float((img[..., :3] < 0.9).mean()) > 0.01, p.name


def test_every_figure_carries_the_backend_rate_and_date(figs: dict[str, Figure], run: Run) -> None:
    assert list(figs) == list(FIGURES)
    for name, fig in figs.items():
        texts = [fig.get_suptitle(), *(t.get_text() for t in fig.texts)]
        stamp = [t for t in texts if run.backend in t and "20 Hz" in t and "2031-05-06" in t]
        assert stamp, (name, texts)
        assert "done" in stamp[0], (name, stamp)


def test_the_phase_bands_have_a_legend(figs: dict[str, Figure], run: Run) -> None:
    phases = phases_of(run.records)
    assert phases == ["approach", "grasp", "transport", "insert", "release", "retreat", "return"]
    for name in TIME_FIGURES:
        fig = figs[name]
        texts = legend_texts(fig)
        for phase in phases:
            assert phase in texts, (name, phase, texts)
        # Every axes but a twin (its background is the host's) is shaded.
        for ax in (a for a in fig.axes if a.patch.get_visible()):
            bands = [p.get_gid() for p in ax.patches if str(p.get_gid()).startswith("phase:")]
            assert bands == [f"phase:{p}" for p in phases], (name, bands)


def test_joint_velocities_show_measured_beside_commanded(
    figs: dict[str, Figure], run: Run, model: ArmModel, cfg: SupervisorConfig
) -> None:
    fig = figs["joint_velocities"]
    commanded = np.array([r.sent.dq for r in run.records])
    measured = np.array([r.measured.dq for r in run.records])
    cmd, meas = lines(fig, "commanded"), lines(fig, "measured")
    assert len(cmd) == len(meas) == model.n
    for i in range(model.n):
        np.testing.assert_allclose(cmd[i].get_ydata(), commanded[:, i])
        np.testing.assert_allclose(meas[i].get_ydata(), measured[:, i])
        assert cmd[i].axes is meas[i].axes  # side by side on the joint's own axes
        bound = model.dq_max[i] * cfg.velocity_share
        levels = sorted(
            float(ln.get_ydata()[0])
            for ln in cmd[i].axes.get_lines()
            if ln.get_label() in ("bound", "_bound")
        )
        assert levels == pytest.approx([-bound, bound])
    # The measured rates are the arm's, not a copy of the commands: one period behind them.
    assert not np.allclose(measured, commanded)
    texts = legend_texts(fig)
    assert "commanded" in texts and "measured" in texts


def test_joint_accelerations_show_the_commanded_acceleration_and_jerk(
    figs: dict[str, Figure], run: Run, model: ArmModel, cfg: SupervisorConfig
) -> None:
    fig = figs["joint_accelerations"]
    dq = np.array([r.sent.dq for r in run.records])
    h = cfg.dt
    # From rest before the first command; the jerk's first row is that of rest, dq_0, dq_1.
    acc = np.diff(dq, axis=0, prepend=np.zeros((1, model.n))) / h
    jerk = np.vstack([np.zeros((1, model.n)), np.diff(acc, axis=0) / h])
    got_acc, got_jerk = command_derivatives(run.records)
    np.testing.assert_allclose(got_acc, acc, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got_jerk, jerk, rtol=1e-9, atol=1e-6)
    a_lines, j_lines = lines(fig, "acceleration"), lines(fig, "jerk")
    assert len(a_lines) == len(j_lines) == model.n
    for i in range(model.n):
        np.testing.assert_allclose(a_lines[i].get_ydata(), got_acc[:, i])
        np.testing.assert_allclose(j_lines[i].get_ydata(), got_jerk[:, i])
        assert a_lines[i].axes is not j_lines[i].axes  # a panel each, side by side
        levels = sorted(
            float(ln.get_ydata()[0])
            for ln in a_lines[i].axes.get_lines()
            if ln.get_label() in ("bound", "_bound")
        )
        assert levels == pytest.approx([-cfg.ddq_max, cfg.ddq_max])
    # The title's maxima are the run summary's (RunStats over the same ticks).
    stats = RunStats(model)
    for r in run.records:
        stats.add(r)
    title = fig.get_suptitle()
    assert f"largest {stats.max_acceleration:.2f} rad/s²" in title, title
    assert f"largest {stats.max_jerk:.1f} rad/s³" in title, title
    assert float(np.max(np.abs(got_acc))) == pytest.approx(stats.max_acceleration, rel=1e-9)
    assert float(np.max(np.abs(got_jerk))) == pytest.approx(stats.max_jerk, rel=1e-9)
    assert {"acceleration", "jerk"} <= set(legend_texts(fig))


def test_joint_positions_say_which_they_are(figs: dict[str, Figure], run: Run, model: ArmModel) -> None:
    fig = figs["joint_positions"]
    assert "measured" in fig.get_suptitle()
    q = np.degrees(np.array([r.measured.q for r in run.records]))
    target = np.degrees(np.array([r.sent.q_target for r in run.records]))
    meas, cmd = lines(fig, "measured"), lines(fig, "commanded target")
    assert len(meas) == len(cmd) == model.n
    for i in range(model.n):
        np.testing.assert_allclose(meas[i].get_ydata(), q[:, i])
        np.testing.assert_allclose(cmd[i].get_ydata(), target[:, i])
    texts = legend_texts(fig)
    assert {"measured", "commanded target", "joint limit"} <= set(texts)


def _collection(ax: Any, label: str) -> np.ndarray[Any, Any]:
    found = [c for c in ax.collections if isinstance(c, PolyCollection) and c.get_label() == label]
    assert len(found) == 1, (label, [c.get_label() for c in ax.collections])
    # Every 3D vertex of the collection, (k, 3). matplotlib has no public getter for them: it keeps
    # ragged faces padded in _faces, with _invalid_vertices marking the padding.
    faces = np.asarray(found[0]._faces)  # type: ignore[attr-defined]
    invalid = np.broadcast_to(found[0]._invalid_vertices, faces.shape[:2])  # type: ignore[attr-defined]
    return np.asarray(faces[~invalid], dtype=float)


def test_the_3d_path_has_equal_axes_and_the_scene(
    figs: dict[str, Figure], run: Run, scene: SceneConfig
) -> None:
    fig = figs["path_3d"]
    ax: Any = fig.axes[0]  # an Axes3D
    assert len(fig.axes) == 1 and ax.get_aspect() == "equal"
    spans = np.array([np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())])
    box_aspect = np.asarray(ax.get_box_aspect())
    np.testing.assert_allclose(box_aspect / box_aspect[0], spans / spans[0], rtol=1e-6)
    # The table at its height, under everything else.
    table = _collection(ax, "table")
    np.testing.assert_allclose(table[:, 2], scene.table_z)
    # The box: its eight corners, where the scene puts it.
    box = _collection(ax, "box")
    local = (box - scene.T_s_box[:3, 3]) @ scene.T_s_box[:3, :3]
    np.testing.assert_allclose(np.abs(local).max(axis=0), 0.5 * scene.box_size, atol=1e-9)
    # The hole: its square outline at the entry and exit faces of the channel.
    hole = _collection(ax, "hole")
    local = (hole - scene.T_s_hole[:3, 3]) @ scene.T_s_hole[:3, :3]
    across = local - np.outer(local @ scene.hole_axis, scene.hole_axis)
    np.testing.assert_allclose(np.abs(across).max(axis=1), 0.5 * scene.hole_size, atol=1e-9)
    along = (hole - scene.T_s_hole[:3, 3]) @ insertion_axis(scene)
    np.testing.assert_allclose(np.abs(along), 0.5 * channel(scene).length, atol=1e-9)
    # The cube where it started and where the run left it.
    for label, T in (
        ("cube at the start", run.records[0].T_s_cube),
        ("cube at the end", run.records[-1].T_s_cube),
    ):
        cube = _collection(ax, label)
        local = (cube - T[:3, 3]) @ T[:3, :3]
        np.testing.assert_allclose(np.abs(local), 0.5 * scene.cube_size, atol=1e-9)
    texts = legend_texts(fig)
    for label in ("desired", "actual", "table", "box", "hole", "cube at the start", "cube at the end"):
        assert label in texts, (label, texts)
    # Everything drawn is inside the axes' limits.
    lo = np.array([ax.get_xlim()[0], ax.get_ylim()[0], ax.get_zlim()[0]])
    hi = np.array([ax.get_xlim()[1], ax.get_ylim()[1], ax.get_zlim()[1]])
    for pts in (table, box, hole):
        assert (pts >= lo - 1e-9).all() and (pts <= hi + 1e-9).all()


def test_the_waypoint_labels_do_not_overlap(figs: dict[str, Figure], run: Run) -> None:
    fig = figs["path_3d"]
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    ax: Any = fig.axes[0]  # an Axes3D
    labels = [t for t in ax.texts if isinstance(t, Annotation)]
    named = [name for t in labels for name in t.get_text().split(" = ")]
    assert sorted(named) == sorted(w.name for w in run.plan.waypoints)
    boxes = [t.get_window_extent(renderer) for t in labels]
    for a, b in itertools.combinations(range(len(boxes)), 2):
        assert not boxes[a].overlaps(boxes[b]), (labels[a].get_text(), labels[b].get_text())
    legend = [leg.get_window_extent(renderer) for leg in [*fig.legends, ax.get_legend()] if leg is not None]
    for t, bb in zip(labels, boxes, strict=True):
        assert not any(bb.overlaps(lg) for lg in legend), t.get_text()
        assert fig.bbox.contains(bb.x0, bb.y0) and fig.bbox.contains(bb.x1, bb.y1), t.get_text()
    # Nor do the axes' numbers, where two axes meet at a corner.
    ticks = [
        (axis.axis_name, t.get_window_extent(renderer))
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis)
        for t in axis.get_ticklabels()
        if t.get_visible() and t.get_text()
    ]
    for (name_a, box_a), (name_b, box_b) in itertools.combinations(ticks, 2):
        assert name_a == name_b or not box_a.overlaps(box_b), (name_a, name_b)


def test_the_safety_scale_does_not_hide_the_playback_speed(figs: dict[str, Figure], run: Run) -> None:
    fig = figs["safety_scale"]
    (scale,), (speed,) = lines(fig, "safety scale"), lines(fig, "playback speed")
    np.testing.assert_allclose(scale.get_ydata(), [r.sent.scale for r in run.records])
    np.testing.assert_allclose(speed.get_ydata(), [r.speed for r in run.records])
    # Both are 1 all through a nominal run: on one axes, one line would cover the other.
    assert scale.axes is not speed.axes


def test_the_gripper_opening_over_time(figs: dict[str, Figure], run: Run) -> None:
    fig = figs["gripper"]
    (opening,) = lines(fig, "opening (measured)")
    np.testing.assert_allclose(opening.get_ydata(), [r.measured.gripper for r in run.records])
    (held,) = lines(fig, "cube held")
    np.testing.assert_allclose(held.get_ydata(), [float(r.attached) for r in run.records])
    assert held.axes is not opening.axes
    # The run closed the gripper on the cube and opened it again.
    y = np.asarray(opening.get_ydata())
    assert y.min() < 0.05 and y[0] > 0.95 and y[-1] > 0.95


def test_a_stopped_run_has_every_figure_and_says_how_it_ended(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, plan: Plan
) -> None:
    import matplotlib.pyplot as plt

    r = _run(model, scene, cfg, plan, stop_at=40)
    assert r.final_state is State.STOPPED and phases_of(r.records) == ["approach"]
    # The module's figures are still open beside these: more than pyplot's 20 by default.
    with plt.rc_context({"figure.max_open_warning": 2 * len(FIGURES)}):
        out = draw_figures(
            r.records,
            r.plan,
            model,
            cfg,
            scene=scene,
            backend=r.backend,
            date=DATE,
            final_state=r.final_state,
        )
    try:
        assert list(out) == list(FIGURES)
        for name, fig in out.items():
            assert any("stopped" in t.get_text() for t in fig.texts), name
        # The speed ramps to 0 on the stop: the lower axes shows it, the scale stays 1.
        (speed,) = lines(out["safety_scale"], "playback speed")
        assert float(np.asarray(speed.get_ydata())[-1]) == 0.0
    finally:
        for fig in out.values():
            plt.close(fig)
