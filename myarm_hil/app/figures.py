"""The report's figures as PNG files (``run --plots DIR``), from the ticks of one run.

One file per figure of the report (task-spec §6): joint velocities (commanded and measured)
with the saturation bound, joint positions (measured and commanded) with their limits,
tracking error, controller effort, condition number, the safety layer's scale beside the
playback speed, the FSM timeline, the time-scaling profiles, the 3D path in the scene (table,
box, hole, cube) with the waypoints, and the gripper opening. Time plots are shaded by task
phase, with a key; every figure is stamped with the backend, the control rate, the date and how
the run ended. matplotlib is imported only here (``pip install 'myarm-hil[plots]'``) and drawn
off-screen (Agg).
"""

from __future__ import annotations

import datetime
import itertools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.records import TickRecord
from myarm_hil.supervisor.safety import Limit
from myarm_hil.supervisor.scene import hole_half_length

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FIGURES = (
    "joint_velocities",
    "joint_positions",
    "tracking_error",
    "effort",
    "condition_number",
    "safety_scale",
    "fsm_states",
    "time_scaling",
    "path_3d",
    "gripper",
)

# One light colour per phase, the same in every figure and every run; lines draw over them.
PHASE_COLORS = {
    State.APPROACH: "#d6e6f5",
    State.GRASP: "#fbd9b9",
    State.TRANSPORT: "#d5eccf",
    State.INSERT: "#f3d1e1",
    State.RELEASE: "#f8eea6",
    State.RETREAT: "#e2d8f0",
    State.RETURN: "#e3e3e3",
    State.MOVE: "#cfeeee",
}
_DPI = 110
# Footer height reserved for the stamp [inch].
_FOOTER = 0.22
# Waypoints closer than this share one label ("hover = lift") [m].
_SAME_POINT = 1e-3


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise ConfigError(
            "--plots",
            "matplotlib",
            "not installed",
            "install the plots extra: pip install 'myarm-hil[plots]'",
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def require_matplotlib() -> None:
    """One ConfigError naming the extra when matplotlib is missing (checked before a run)."""
    _pyplot()


def write_figures(
    out_dir: str | Path,
    records: Sequence[TickRecord],
    plan: Plan,
    model: ArmModel,
    cfg: SupervisorConfig,
    *,
    scene: SceneConfig | None = None,
    backend: str = "sim://",
    date: datetime.date | None = None,
    final_state: State | None = None,
) -> list[Path]:
    """Write every figure of FIGURES into ``out_dir`` (made if missing); the paths written.

    See :func:`draw_figures` for the keywords."""
    if not records:
        raise ConfigError("--plots", "records", 0, "the run has no ticks to plot")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError("--plots", "DIR", str(out), f"cannot be created ({exc.strerror})") from None
    figs = draw_figures(
        records, plan, model, cfg, scene=scene, backend=backend, date=date, final_state=final_state
    )
    plt = _pyplot()
    paths: list[Path] = []
    try:
        for name, fig in figs.items():
            path = out / f"{name}.png"
            fig.savefig(path, dpi=_DPI)
            paths.append(path)
    finally:
        for fig in figs.values():
            plt.close(fig)
    return paths


def draw_figures(
    records: Sequence[TickRecord],
    plan: Plan,
    model: ArmModel,
    cfg: SupervisorConfig,
    *,
    scene: SceneConfig | None = None,
    backend: str = "sim://",
    date: datetime.date | None = None,
    final_state: State | None = None,
) -> dict[str, Figure]:
    """Every figure of FIGURES, by name, open (the caller closes them).

    ``scene``: the run's scene, for the table, box, hole and cube of the 3D path (without it the
    path is drawn alone); ``backend``: the backend's URL and ``date`` the run's date (default
    today, UTC), both for the stamp; ``final_state``: where the run ended (done, fault,
    stopped), which no tick records."""
    if not records:
        raise ConfigError("--plots", "records", 0, "the run has no ticks to plot")
    plt = _pyplot()
    day = date if date is not None else datetime.datetime.now(datetime.UTC).date()
    parts = [
        f"backend {backend}",
        f"{cfg.rate_hz:g} Hz control rate",
        day.isoformat(),
        f"{len(records)} ticks",
    ]
    if final_state is not None:
        parts.append(f"ended {final_state.value}")
    stamp = "  ·  ".join(parts)
    figs: dict[str, Figure] = {}
    try:
        _draw(figs, plt, records, plan, model, cfg, scene, stamp, final_state)
    except BaseException:
        for fig in figs.values():  # pyplot holds every figure until it is closed
            plt.close(fig)
        raise
    return figs


def _draw(
    figs: dict[str, Figure],
    plt: Any,
    records: Sequence[TickRecord],
    plan: Plan,
    model: ArmModel,
    cfg: SupervisorConfig,
    scene: SceneConfig | None,
    stamp: str,
    final_state: State | None,
) -> None:
    """Draw every figure into ``figs``, in the order of FIGURES."""
    t = np.array([r.t for r in records])
    t = t - t[0]
    phases = _phase_spans(records, t, cfg.dt)
    names = [f"J{i + 1}" for i in range(model.n)]

    def figure(name: str, title: str, size: tuple[float, float]) -> Any:
        fig = plt.figure(figsize=size, dpi=_DPI, layout="constrained")
        foot = _FOOTER / size[1]
        fig.get_layout_engine().set(rect=(0.0, foot, 1.0, 1.0 - foot))
        fig.suptitle(title, fontsize=12)
        fig.text(0.006, 0.25 * foot, stamp, fontsize=7.5, color="0.35", ha="left", va="bottom")
        figs[name] = fig
        return fig

    def shade(ax: Any) -> None:
        # Light bands per phase, so every time plot reads against the task's phases.
        for state, t0, t1 in phases:
            ax.axvspan(
                t0, t1, color=PHASE_COLORS.get(state, "#eeeeee"), zorder=0, lw=0, gid=f"phase:{state.value}"
            )

    def keys(fig: Any, handles: Sequence[Any], labels: Sequence[str] | None = None) -> None:
        # One column on the right: the lines, then the key to the shading.
        if handles:
            fig.legend(handles=list(handles), labels=labels, loc="outside right upper", fontsize=8)
        fig.legend(
            handles=_phase_handles(phases),
            loc="outside right lower",
            fontsize=8,
            title="phase (shaded)",
            title_fontsize=8,
        )

    def per_joint(
        name: str,
        title: str,
        lines: tuple[tuple[Array, str], tuple[Array, str]],
        limits: tuple[Array, Array, str],
        ylabel: str,
        key_labels: Sequence[str] | None = None,
    ) -> None:
        # One row per joint: the main line wide and pale, the other thin and dashed over it (where
        # they agree both stay visible), its two limits dotted, the rows' scale set by the limits.
        (main, main_label), (other, other_label) = lines
        lo, hi, limit_label = limits
        fig = figure(name, title, (10, 1.15 * model.n + 1.6))
        axes = fig.subplots(model.n, 1, sharex=True)
        for i, ax in enumerate(axes):
            ax.plot(t, main[:, i], color="tab:blue", lw=2.2, alpha=0.55, label=main_label)
            ax.plot(t, other[:, i], color="k", lw=0.8, ls="--", label=other_label)
            ax.axhline(hi[i], color="r", ls=":", lw=1.2, label=limit_label)
            ax.axhline(lo[i], color="r", ls=":", lw=1.2, label=f"_{limit_label}")
            pad = 0.06 * float(hi[i] - lo[i])
            top = max(float(hi[i]), float(np.max(main[:, i])), float(np.max(other[:, i])))
            bottom = min(float(lo[i]), float(np.min(main[:, i])), float(np.min(other[:, i])))
            ax.set_ylim(bottom - pad, top + pad)
            ax.set_ylabel(names[i], rotation=0, ha="right", va="center")
            shade(ax)
        fig.supylabel(ylabel, fontsize=10)
        axes[-1].set_xlabel("t [s]")
        keys(fig, axes[0].get_lines()[:3], key_labels)

    # ---------------------------------------------------------------- joint velocities
    bound = cfg.joint_speed_bound(model.dq_max)
    dq_cmd = np.array([r.sent.dq for r in records])
    dq_meas = np.array([r.measured.dq for r in records])
    per_joint(
        "joint_velocities",
        "Joint velocities: commanded (sent after the safety layer) and measured",
        ((dq_cmd, "commanded"), (dq_meas, "measured")),
        (-bound, bound, "bound"),
        "θ̇ [rad/s]",
        ["commanded", "measured", f"bound ±{cfg.velocity_share:g}·θ̇_max"],
    )

    # ---------------------------------------------------------------- joint positions
    per_joint(
        "joint_positions",
        "Joint positions: measured, with the commanded target and the joint limits",
        (
            (np.degrees(np.array([r.measured.q for r in records])), "measured"),
            (np.degrees(np.array([r.sent.q_target for r in records])), "commanded target"),
        ),
        (np.degrees(model.q_min), np.degrees(model.q_max), "joint limit"),
        "θ [°]",
    )

    # ---------------------------------------------------------------- tracking error
    fig = figure("tracking_error", "Tracking error: measured tool pose against the reference", (10, 4.4))
    ax = fig.subplots()
    (l1,) = ax.plot(t, [r.position_error * 1000 for r in records], color="tab:blue", label="position [mm]")
    ax2 = ax.twinx()
    (l2,) = ax2.plot(
        t, [r.rotation_error * 1000 for r in records], color="tab:orange", label="orientation [mrad]"
    )
    shade(ax)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("‖p_d − p‖ [mm]", color="tab:blue")
    ax2.set_ylabel("‖log(R_d Rᵀ)‖ [mrad]", color="tab:orange")
    ax.set_ylim(bottom=0.0)
    ax2.set_ylim(bottom=0.0)
    keys(fig, [l1, l2])

    # ---------------------------------------------------------------- effort
    fig = figure("effort", "Controller effort: norm of the joint velocities", (10, 4.0))
    ax = fig.subplots()
    ax.plot(t, np.linalg.norm(dq_cmd, axis=1), color="tab:blue", lw=2.2, alpha=0.55, label="commanded")
    ax.plot(t, np.linalg.norm(dq_meas, axis=1), color="k", lw=0.8, ls="--", label="measured")
    shade(ax)
    ax.set(xlabel="t [s]", ylabel="‖θ̇‖ [rad/s]")
    ax.set_ylim(bottom=0.0)
    keys(fig, ax.get_lines())

    # ---------------------------------------------------------------- condition number
    fig = figure("condition_number", "Jacobian condition number and the singularity thresholds", (10, 4.0))
    ax = fig.subplots()
    ax.semilogy(t, [r.control.cond for r in records], color="tab:blue", label="cond(J)")
    ax.axhline(cfg.cond_slow, color="tab:orange", ls="--", lw=1, label="slow down")
    ax.axhline(cfg.cond_stop, color="r", ls="--", lw=1, label="stop")
    shade(ax)
    ax.set(xlabel="t [s]", ylabel="cond(J)")
    keys(fig, ax.get_lines())

    # ---------------------------------------------------------------- safety scale
    # Two axes: the scale and the speed are both 1 through a nominal run, one would hide the other.
    fig = figure(
        "safety_scale", "Safety layer: speed scale and where a limit acted; playback speed", (10, 5.0)
    )
    ax, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    handles = list(ax.plot(t, [r.sent.scale for r in records], color="tab:blue", label="safety scale"))
    # One marker and colour per limit, none of them the scale line's blue.
    colors = ("tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "k", "tab:olive", "tab:cyan")
    markers = itertools.cycle(zip("xo^sv+D*", colors, strict=True))
    for limit in Limit:
        hits = [k for k, r in enumerate(records) if limit in r.sent.reasons]
        if hits:
            marker, color = next(markers)
            handles.append(
                ax.scatter(
                    t[hits],
                    [records[k].sent.scale for k in hits],
                    marker=marker,
                    color=color,
                    s=18,
                    zorder=3,
                    label=limit.value.replace("_", " "),
                )
            )
    handles += ax2.plot(t, [r.speed for r in records], color="tab:green", label="playback speed")
    for a, label in ((ax, "scale [-]"), (ax2, "speed [-]")):
        a.set_ylim(-0.05, 1.1)
        a.set_ylabel(label)
        shade(a)
    ax2.set_xlabel("t [s]")
    keys(fig, handles)

    # ---------------------------------------------------------------- FSM timeline
    order = list(State)
    fig = figure("fsm_states", "FSM state", (10, 4.0))
    ax = fig.subplots()
    levels = [order.index(r.state) for r in records]
    t_fsm = list(t)
    if final_state is not None:
        levels.append(order.index(final_state))
        t_fsm.append(t[-1] + cfg.dt)
    ax.step(t_fsm, levels, where="post", color="tab:blue")
    ax.set_yticks(range(len(order)), [s.value for s in order])
    ax.grid(axis="y", color="0.9")
    ax.set(xlabel="t [s]")

    # ---------------------------------------------------------------- time scaling
    fig = figure("time_scaling", f"Time scaling ({cfg.time_scaling}) of each segment", (10, 6.4))
    axes = fig.subplots(3, 1, sharex=True)
    for ax, (label, values) in zip(
        axes,
        (
            ("s [-]", [r.reference.s for r in records]),
            ("ṡ [1/s]", [r.reference.sd for r in records]),
            ("s̈ [1/s²]", [r.reference.sdd for r in records]),
        ),
        strict=True,
    ):
        ax.plot(t, values, color="tab:blue")
        ax.set_ylabel(label)
        shade(ax)
    axes[-1].set_xlabel("t [s]")
    keys(fig, [])

    # ---------------------------------------------------------------- 3D path
    fig = figure(
        "path_3d",
        "Tool path in the scene, with the waypoints" if scene is not None else "Tool path with the waypoints",
        (10, 7.6),
    )
    _path_3d(fig, records, plan, scene)

    # ---------------------------------------------------------------- gripper
    fig = figure("gripper", "Gripper opening (as the backend reports it) and the cube held", (10, 4.6))
    ax, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    handles = list(
        ax.plot(t, [r.measured.gripper for r in records], color="tab:blue", label="opening (measured)")
    )
    handles += ax2.step(
        t, [float(r.attached) for r in records], where="post", color="tab:brown", label="cube held"
    )
    ax.set_ylim(-0.05, 1.08)
    ax.set_ylabel("opening [-]\n0 closed, 1 open")
    ax2.set_ylim(-0.2, 1.2)
    ax2.set_yticks([0, 1], ["no", "yes"])
    ax2.set_ylabel("cube held")
    ax2.set_xlabel("t [s]")
    shade(ax)
    shade(ax2)
    keys(fig, handles)


def _phase_spans(records: Sequence[TickRecord], t: Array, dt: float) -> list[tuple[State, float, float]]:
    """(state, start, end) [s] of each run of ticks in one state; a tick covers one period."""
    spans: list[tuple[State, float, float]] = []
    k0 = 0
    for k in range(1, len(records) + 1):
        if k == len(records) or records[k].state is not records[k0].state:
            end = float(t[k]) if k < len(records) else float(t[-1]) + dt
            spans.append((records[k0].state, float(t[k0]), end))
            k0 = k
    return spans


def _phase_handles(phases: Sequence[tuple[State, float, float]]) -> list[Any]:
    from matplotlib.patches import Patch

    seen = dict.fromkeys(state for state, _, _ in phases)
    return [Patch(color=PHASE_COLORS.get(s, "#eeeeee"), label=s.value) for s in seen]


# ------------------------------------------------------------------------- the 3D path


def _box_faces(T: Array, size: Array) -> list[Array]:
    """The six faces (4 corners each, world frame) of a box of edge lengths ``size`` at pose T."""
    half = 0.5 * np.asarray(size, dtype=float)
    faces = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for s in (-1.0, 1.0):
            local = np.zeros((4, 3))
            local[:, a] = s * half[a]
            local[:, b] = np.array([-1, 1, 1, -1]) * half[b]
            local[:, c] = np.array([-1, -1, 1, 1]) * half[c]
            faces.append(local @ T[:3, :3].T + T[:3, 3])
    return faces


def _hole_squares(scene: SceneConfig) -> tuple[Array, Array]:
    """The hole's square outline at its entry and exit faces (4 corners each, world frame)."""
    axis = scene.hole_axis / np.linalg.norm(scene.hole_axis)
    # Two directions across the channel, in the hole frame: its unit axes other than the
    # insertion axis (the channel is square in those coordinates, as in scene.in_channel).
    e = np.eye(3)[int(np.argmin(np.abs(axis)))]
    u = e - (e @ axis) * axis
    u = u / np.linalg.norm(u)
    v = np.cross(axis, u)
    h = 0.5 * scene.hole_size
    square = np.array([h * (su * u + sv * v) for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    L = hole_half_length(scene)
    R, p = scene.T_s_hole[:3, :3], scene.T_s_hole[:3, 3]
    entry = (square - L * axis) @ R.T + p
    exit_ = (square + L * axis) @ R.T + p
    return entry, exit_


def _keyhole(face: Array, hole: Array) -> Array:
    """A face with a hole in it as one polygon: the face, a bridge, the hole the other way round
    (filled with either rule, the hole stays open; the bridge is not stroked)."""
    n = np.cross(face[1] - face[0], face[2] - face[1])
    m = np.cross(hole[1] - hole[0], hole[2] - hole[1])
    if float(n @ m) > 0:
        hole = hole[::-1]
    j = int(np.argmin(np.linalg.norm(hole - face[0], axis=1)))
    ring = np.roll(hole, -j, axis=0)
    return np.concatenate([face, face[:1], ring, ring[:1]])


def _on_face(face: Array, pts: Array) -> bool:
    n = np.cross(face[1] - face[0], face[3] - face[0])
    n = n / np.linalg.norm(n)
    return bool(np.all(np.abs((pts - face[0]) @ n) < 1e-6))


def _path_3d(fig: Any, records: Sequence[TickRecord], plan: Plan, scene: SceneConfig | None) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection  # type: ignore[import-untyped]

    # Painted in a fixed order, back to front as seen from the view below: matplotlib sorts whole
    # artists by one depth each, which puts the translucent box over the path in front of it.
    ax = fig.add_subplot(projection="3d", proj_type="ortho", computed_zorder=False)
    desired = np.array([r.reference.T_d[:3, 3] for r in records])
    actual = np.array([r.T[:3, 3] for r in records])
    handles: list[Any] = []
    # The actual path wide and pale under the desired one, dashed: both show where they agree.
    handles += ax.plot(*desired.T, color="tab:green", ls="--", lw=1.2, label="desired", zorder=5.1)
    handles += ax.plot(*actual.T, color="tab:purple", lw=2.6, alpha=0.5, label="actual", zorder=5)
    wp = np.array([w.T[:3, 3] for w in plan.waypoints])
    ax.scatter(*wp.T, color="k", s=14, depthshade=False, zorder=6)
    handles.append(Line2D([], [], color="k", marker="o", ls="", ms=4, label="waypoint"))
    base = np.zeros(3)
    ax.scatter(*base, color="k", marker="+", s=60, depthshade=False, zorder=6)
    handles.append(Line2D([], [], color="k", marker="+", ls="", ms=8, label="robot base, origin of {s}"))
    pts = [desired, actual, wp, base[None]]

    if scene is not None:
        cubes = (
            ("cube at the start", records[0].T_s_cube, "#f2b482", 0.45),
            ("cube at the end", records[-1].T_s_cube, "#d9661f", 0.8),
        )
        box = _box_faces(scene.T_s_box, scene.box_size)
        entry, exit_ = _hole_squares(scene)
        pts += [
            np.concatenate(box),
            *(np.concatenate(_box_faces(T, np.full(3, scene.cube_size))) for _, T, _, _ in cubes),
        ]
        lo, hi = _limits(np.concatenate(pts), scene.table_z)
        # The table fills the floor of the axes, at its height.
        table = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        table = np.column_stack([table, np.full(4, scene.table_z)])
        ax.add_collection3d(
            Poly3DCollection(
                [table], facecolor="#c8b89a", alpha=0.35, edgecolor="#8c7a5b", lw=0.8, label="table", zorder=1
            )
        )
        # The box, translucent, with the hole cut out of the faces it opens on.
        faces = [
            _keyhole(f, sq)
            if (sq := next((s for s in (entry, exit_) if _on_face(f, s)), None)) is not None
            else f
            for f in box
        ]
        ax.add_collection3d(
            Poly3DCollection(faces, facecolor="#7fa7c9", alpha=0.22, lw=0, label="box", zorder=2)
        )
        edges = [np.array([f[i], f[(i + 1) % 4]]) for f in box for i in range(4)]
        ax.add_collection3d(Line3DCollection(edges, colors="#3d6a91", lw=0.8, zorder=2))
        # The hole: the channel's four walls, entry to exit.
        walls = [np.array([entry[i], entry[(i + 1) % 4], exit_[(i + 1) % 4], exit_[i]]) for i in range(4)]
        ax.add_collection3d(
            Poly3DCollection(
                walls, facecolor="#2b3f52", alpha=0.45, edgecolor="#1b2733", lw=0.8, label="hole", zorder=3
            )
        )
        for label, T, color, alpha in cubes:
            ax.add_collection3d(
                Poly3DCollection(
                    _box_faces(T, np.full(3, scene.cube_size)),
                    facecolor=color,
                    alpha=alpha,
                    edgecolor="#6b3210",
                    lw=0.6,
                    label=label,
                    zorder=4,
                )
            )
        handles += [
            Patch(facecolor="#c8b89a", edgecolor="#8c7a5b", alpha=0.6, label="table"),
            Patch(facecolor="#7fa7c9", edgecolor="#3d6a91", alpha=0.5, label="box"),
            Patch(facecolor="#2b3f52", alpha=0.7, label="hole"),
            *(Patch(facecolor=c, alpha=a, edgecolor="#6b3210", label=lab) for lab, _, c, a in cubes),
        ]
    else:
        lo, hi = _limits(np.concatenate(pts), None)
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]))
    # Equal axes: a metre is as long along x, y and z (box aspect follows the limits).
    ax.set_aspect("equal")
    ax.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")
    ax.view_init(elev=24, azim=-62)
    # From this view the x axis ends where the y axis starts: drop the tick of each at that
    # corner, so their numbers do not run into each other.
    ax.xaxis.set_major_locator(MaxNLocator(nbins=6, prune="upper"))
    ax.yaxis.set_major_locator(MaxNLocator(nbins=6, prune="lower"))
    fig.legend(handles=handles, loc="outside right upper", fontsize=8)
    # Lay the figure out once, then freeze it: the labels are placed on the final projection.
    fig.canvas.draw()
    fig.set_layout_engine("none")
    _label_waypoints(fig, ax, plan, np.concatenate([desired, actual]))


def _limits(pts: Array, floor: float | None) -> tuple[Array, Array]:
    """Axis limits around ``pts`` with a margin; z starts at the table when there is one."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.08 * float(np.max(hi - lo)) + 0.005
    z_min = float(lo[2])
    lo, hi = lo - pad, hi + pad
    if floor is not None:
        lo[2] = min(floor, z_min)
    return lo, hi


def _label_waypoints(fig: Any, ax: Any, plan: Plan, path: Array) -> None:
    """One label per waypoint (coincident ones share it), each placed where it covers no other
    label, no waypoint and no legend, and as little of the path as can be."""
    from mpl_toolkits.mplot3d import proj3d  # type: ignore[import-untyped]

    groups: list[tuple[list[str], Array]] = []
    for w in plan.waypoints:
        p = w.T[:3, 3]
        for names, g in groups:
            if float(np.linalg.norm(p - g)) < _SAME_POINT:
                names.append(w.name)
                break
        else:
            groups.append(([w.name], p))
    if not groups:
        return
    renderer = fig.canvas.get_renderer()
    M = ax.get_proj()

    def project(p: Array) -> Array:
        x, y, _ = proj3d.proj_transform(p[:, 0], p[:, 1], p[:, 2], M)
        return np.column_stack([x, y])

    anchors = project(np.array([g for _, g in groups]))
    marks = ax.transData.transform(anchors)
    path_px = ax.transData.transform(project(path[:: max(1, len(path) // 400)]))
    legends = [leg.get_window_extent(renderer) for leg in fig.legends]
    frame = ax.get_window_extent(renderer)
    placed: list[Any] = []
    pt = fig.dpi / 72.0
    # Offsets to try [points], nearest first, eight directions each.
    candidates = [(r, a) for r in (5.0, 14.0, 26.0, 40.0) for a in range(0, 360, 45)]
    for (names, _), xy in zip(groups, anchors, strict=True):
        best: tuple[float, Any] | None = None
        for r, a in candidates:
            if best is not None and best[0] <= 0.05 * r:
                break  # nothing farther out can cost less
            dx, dy = r * math.cos(math.radians(a)), r * math.sin(math.radians(a))
            ha = "left" if dx > 1e-6 else "right" if dx < -1e-6 else "center"
            va = "bottom" if dy > 1e-6 else "top" if dy < -1e-6 else "center"
            ann = ax.annotate(
                " = ".join(names),
                xy=tuple(xy),
                xytext=(dx, dy),
                textcoords="offset points",
                ha=ha,
                va=va,
                fontsize=8,
                zorder=7,
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.75},
                arrowprops={"arrowstyle": "-", "lw": 0.6, "color": "0.35", "shrinkA": 0, "shrinkB": 2}
                if r > 10
                else None,
            )
            ann.set_in_layout(False)
            bb = ann.get_window_extent(renderer).padded(2 * pt)
            clash = (
                any(bb.overlaps(o) for o in placed)
                or any(bb.overlaps(lg) for lg in legends)
                or not (frame.contains(bb.x0, bb.y0) and frame.contains(bb.x1, bb.y1))
                or _covers(bb, marks)
            )
            cost = (1e6 if clash else 0.0) + _covered(bb, path_px) + 0.05 * r
            if best is None or cost < best[0]:
                if best is not None:
                    best[1].remove()
                best = (cost, ann)
            else:
                ann.remove()
        assert best is not None
        placed.append(best[1].get_window_extent(renderer).padded(2 * pt))


def _covers(bb: Any, marks: Array) -> bool:
    """Whether the box covers any waypoint marker (3 px around it)."""
    m = 3.0
    return bool(
        np.any(
            (marks[:, 0] > bb.x0 - m)
            & (marks[:, 0] < bb.x1 + m)
            & (marks[:, 1] > bb.y0 - m)
            & (marks[:, 1] < bb.y1 + m)
        )
    )


def _covered(bb: Any, px: Array) -> float:
    """How many path samples the box covers."""
    return float(np.sum((px[:, 0] > bb.x0) & (px[:, 0] < bb.x1) & (px[:, 1] > bb.y0) & (px[:, 1] < bb.y1)))
