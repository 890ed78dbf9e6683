"""The run's figures as PNG files (``run --plots DIR``), from the ticks of one run.

One file per figure: joint velocities (commanded and measured) with the saturation bound, joint
positions (measured and commanded) with their limits, the commanded joint accelerations (with
the safety layer's bound) beside the jerks, tracking error, controller effort, condition number,
the safety layer's scale beside the playback speed, the FSM timeline, the time-scaling profiles,
the 3D path in the scene (table, box, hole, cube) with the waypoints, and the gripper opening.
Time plots are shaded by task phase, with a key; every figure is stamped with the backend, the
control rate, the date and how the run ended. matplotlib is imported only here and in
:mod:`myarm_hil.app.figures_3d` (the 3D path; ``pip install 'myarm-hil[plots]'``) and drawn
off-screen (Agg).
"""

from __future__ import annotations

import datetime
import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from myarm_hil.app.figures_3d import path_3d
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.records import TickRecord
from myarm_hil.supervisor.safety import Limit

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FIGURES = (
    "joint_velocities",
    "joint_positions",
    "joint_accelerations",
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
    t = np.array([r.t for r in records])
    t = t - t[0]
    cv = _Canvas(plt, {}, t, _phase_spans(records, t, cfg.dt), stamp)
    figs = cv.figs
    try:
        _draw(cv, records, plan, model, cfg, scene, final_state)
    except BaseException:
        for fig in figs.values():  # pyplot holds every figure until it is closed
            plt.close(fig)
        raise
    return figs


@dataclass
class _Canvas:
    """What every figure of one run shares: pyplot, the figures drawn so far (by name, in the
    order of FIGURES), the time axis from the first tick [s], the phase bands and the stamp."""

    plt: Any
    figs: dict[str, Figure]
    t: Array
    phases: list[tuple[State, float, float]]
    stamp: str

    def figure(self, name: str, title: str, size: tuple[float, float]) -> Any:
        fig = self.plt.figure(figsize=size, dpi=_DPI, layout="constrained")
        foot = _FOOTER / size[1]
        fig.get_layout_engine().set(rect=(0.0, foot, 1.0, 1.0 - foot))
        fig.suptitle(title, fontsize=12)
        fig.text(0.006, 0.25 * foot, self.stamp, fontsize=7.5, color="0.35", ha="left", va="bottom")
        self.figs[name] = fig
        return fig

    def shade(self, ax: Any) -> None:
        # Light bands per phase, so every time plot reads against the task's phases.
        for state, t0, t1 in self.phases:
            ax.axvspan(
                t0, t1, color=PHASE_COLORS.get(state, "#eeeeee"), zorder=0, lw=0, gid=f"phase:{state.value}"
            )

    def keys(self, fig: Any, handles: Sequence[Any], labels: Sequence[str] | None = None) -> None:
        # One column on the right: the lines, then the key to the shading.
        if handles:
            fig.legend(handles=list(handles), labels=labels, loc="outside right upper", fontsize=8)
        fig.legend(
            handles=_phase_handles(self.phases),
            loc="outside right lower",
            fontsize=8,
            title="phase (shaded)",
            title_fontsize=8,
        )

    def per_joint(
        self,
        model: ArmModel,
        name: str,
        title: str,
        lines: tuple[tuple[Array, str], tuple[Array, str]],
        limits: tuple[Array, Array, str],
        ylabel: str,
        key_labels: Sequence[str] | None = None,
    ) -> None:
        # One row per joint: the main line wide and pale, the other thin and dashed over it (where
        # they agree both stay visible), its two limits dotted, the rows' scale set by the limits.
        t = self.t
        (main, main_label), (other, other_label) = lines
        lo, hi, limit_label = limits
        fig = self.figure(name, title, (10, 1.15 * model.n + 1.6))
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
            ax.set_ylabel(f"J{i + 1}", rotation=0, ha="right", va="center")
            self.shade(ax)
        fig.supylabel(ylabel, fontsize=10)
        axes[-1].set_xlabel("t [s]")
        self.keys(fig, axes[0].get_lines()[:3], key_labels)


def _draw(
    cv: _Canvas,
    records: Sequence[TickRecord],
    plan: Plan,
    model: ArmModel,
    cfg: SupervisorConfig,
    scene: SceneConfig | None,
    final_state: State | None,
) -> None:
    """Draw every figure into ``cv.figs``, in the order of FIGURES."""
    _joints(cv, records, model, cfg)
    _joint_accelerations(cv, records, model, cfg)
    _tracking_error(cv, records)
    _effort(cv, records)
    _condition_number(cv, records, cfg)
    _safety_scale(cv, records)
    _fsm_states(cv, records, cfg, final_state)
    _time_scaling(cv, records, cfg)
    fig = cv.figure(
        "path_3d",
        "Tool path in the scene, with the waypoints" if scene is not None else "Tool path with the waypoints",
        (10, 7.6),
    )
    path_3d(fig, records, plan, scene)
    _gripper(cv, records)


def _joints(cv: _Canvas, records: Sequence[TickRecord], model: ArmModel, cfg: SupervisorConfig) -> None:
    """Joint velocities (with the bound) and positions (with the limits), one row per joint."""
    bound = cfg.joint_speed_bound(model.dq_max)
    dq_cmd = np.array([r.sent.dq for r in records])
    dq_meas = np.array([r.measured.dq for r in records])
    cv.per_joint(
        model,
        "joint_velocities",
        "Joint velocities: commanded (sent after the safety layer) and measured",
        ((dq_cmd, "commanded"), (dq_meas, "measured")),
        (-bound, bound, "bound"),
        "θ̇ [rad/s]",
        ["commanded", "measured", f"bound ±{cfg.velocity_share:g}·θ̇_max"],
    )
    cv.per_joint(
        model,
        "joint_positions",
        "Joint positions: measured, with the commanded target and the joint limits",
        (
            (np.degrees(np.array([r.measured.q for r in records])), "measured"),
            (np.degrees(np.array([r.sent.q_target for r in records])), "commanded target"),
        ),
        (np.degrees(model.q_min), np.degrees(model.q_max), "joint limit"),
        "θ [°]",
    )


def command_derivatives(records: Sequence[TickRecord]) -> tuple[Array, Array]:
    """The commanded joint accelerations [rad/s²] and jerks [rad/s³], (ticks, joints) each, by
    the rule of :class:`~myarm_hil.supervisor.records.RunStats` (whose maxima the summary
    reports). Row k is that of tick k's command: the first acceleration is the step from rest
    (zero, one tick spacing before the first command), the first jerk 0 (nothing is assumed
    before the rest); a run of one tick has none (zeros)."""
    dq = np.array([r.sent.dq for r in records])
    t = np.array([r.t for r in records])
    acc = np.zeros_like(dq)
    jerk = np.zeros_like(dq)
    if len(records) < 2:
        return acc, jerk
    h = np.diff(t)
    h = np.concatenate(([h[0]], h))  # the rest, one spacing before the first command
    acc = np.diff(dq, axis=0, prepend=np.zeros((1, dq.shape[1]))) / h[:, None]
    jerk[1:] = np.diff(acc, axis=0) / (0.5 * (h[1:] + h[:-1]))[:, None]
    return acc, jerk


def _joint_accelerations(
    cv: _Canvas, records: Sequence[TickRecord], model: ArmModel, cfg: SupervisorConfig
) -> None:
    """The commanded acceleration (with the safety layer's bound) and jerk, one row per joint:
    each step's value at the tick whose command made it."""
    t = cv.t
    acc, jerk = command_derivatives(records)
    a_max, j_max = float(np.max(np.abs(acc))), float(np.max(np.abs(jerk)))
    fig = cv.figure(
        "joint_accelerations",
        f"Commanded joint acceleration (largest {a_max:.2f} rad/s², bound ±{cfg.ddq_max:g}) "
        f"and jerk (largest {j_max:.1f} rad/s³)",
        (12, 1.15 * model.n + 1.6),
    )
    axes = fig.subplots(model.n, 2, sharex=True)
    # The bound is far above a nominal run's accelerations: each row's scale is set by its
    # lines, the bound drawn only where it falls inside.
    for i, (ax, ax_j) in enumerate(axes):
        ax.plot(t, acc[:, i], color="tab:blue", lw=1.2, label="acceleration")
        ax.axhline(cfg.ddq_max, color="r", ls=":", lw=1.2, label="bound")
        ax.axhline(-cfg.ddq_max, color="r", ls=":", lw=1.2, label="_bound")
        ax_j.plot(t, jerk[:, i], color="tab:purple", lw=1.0, label="jerk")
        for a, values in ((ax, acc[:, i]), (ax_j, jerk[:, i])):
            top = max(float(np.max(np.abs(values))), 1e-6)
            a.set_ylim(-1.15 * top, 1.15 * top)
            cv.shade(a)
        ax.set_ylabel(f"J{i + 1}", rotation=0, ha="right", va="center")
    axes[0][0].set_title("acceleration θ̈ [rad/s²]", fontsize=10)
    axes[0][1].set_title("jerk [rad/s³]", fontsize=10)
    axes[-1][0].set_xlabel("t [s]")
    axes[-1][1].set_xlabel("t [s]")
    handles = [axes[0][0].get_lines()[0], axes[0][0].get_lines()[1], axes[0][1].get_lines()[0]]
    cv.keys(fig, handles, ["acceleration", f"bound ±θ̈_max = ±{cfg.ddq_max:g} rad/s²", "jerk"])


def _tracking_error(cv: _Canvas, records: Sequence[TickRecord]) -> None:
    t = cv.t
    fig = cv.figure("tracking_error", "Tracking error: measured tool pose against the reference", (10, 4.4))
    ax = fig.subplots()
    (l1,) = ax.plot(t, [r.position_error * 1000 for r in records], color="tab:blue", label="position [mm]")
    ax2 = ax.twinx()
    (l2,) = ax2.plot(
        t, [r.rotation_error * 1000 for r in records], color="tab:orange", label="orientation [mrad]"
    )
    cv.shade(ax)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("‖p_d − p‖ [mm]", color="tab:blue")
    ax2.set_ylabel("‖log(R_d Rᵀ)‖ [mrad]", color="tab:orange")
    ax.set_ylim(bottom=0.0)
    ax2.set_ylim(bottom=0.0)
    cv.keys(fig, [l1, l2])


def _effort(cv: _Canvas, records: Sequence[TickRecord]) -> None:
    t = cv.t
    dq_cmd = np.array([r.sent.dq for r in records])
    dq_meas = np.array([r.measured.dq for r in records])
    fig = cv.figure("effort", "Controller effort: norm of the joint velocities", (10, 4.0))
    ax = fig.subplots()
    ax.plot(t, np.linalg.norm(dq_cmd, axis=1), color="tab:blue", lw=2.2, alpha=0.55, label="commanded")
    ax.plot(t, np.linalg.norm(dq_meas, axis=1), color="k", lw=0.8, ls="--", label="measured")
    cv.shade(ax)
    ax.set(xlabel="t [s]", ylabel="‖θ̇‖ [rad/s]")
    ax.set_ylim(bottom=0.0)
    cv.keys(fig, ax.get_lines())


def _condition_number(cv: _Canvas, records: Sequence[TickRecord], cfg: SupervisorConfig) -> None:
    fig = cv.figure("condition_number", "Jacobian condition number and the singularity thresholds", (10, 4.0))
    ax = fig.subplots()
    ax.semilogy(cv.t, [r.control.cond for r in records], color="tab:blue", label="cond(J)")
    ax.axhline(cfg.cond_slow, color="tab:orange", ls="--", lw=1, label="slow down")
    ax.axhline(cfg.cond_stop, color="r", ls="--", lw=1, label="stop")
    cv.shade(ax)
    ax.set(xlabel="t [s]", ylabel="cond(J)")
    cv.keys(fig, ax.get_lines())


def _safety_scale(cv: _Canvas, records: Sequence[TickRecord]) -> None:
    # Two axes: the scale and the speed are both 1 through a nominal run, one would hide the other.
    t = cv.t
    fig = cv.figure(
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
        cv.shade(a)
    ax2.set_xlabel("t [s]")
    cv.keys(fig, handles)


def _fsm_states(
    cv: _Canvas, records: Sequence[TickRecord], cfg: SupervisorConfig, final_state: State | None
) -> None:
    order = list(State)
    fig = cv.figure("fsm_states", "FSM state", (10, 4.0))
    ax = fig.subplots()
    levels = [order.index(r.state) for r in records]
    t_fsm = list(cv.t)
    if final_state is not None:
        levels.append(order.index(final_state))
        t_fsm.append(cv.t[-1] + cfg.dt)
    ax.step(t_fsm, levels, where="post", color="tab:blue")
    ax.set_yticks(range(len(order)), [s.value for s in order])
    ax.grid(axis="y", color="0.9")
    ax.set(xlabel="t [s]")


def _time_scaling(cv: _Canvas, records: Sequence[TickRecord], cfg: SupervisorConfig) -> None:
    fig = cv.figure("time_scaling", f"Time scaling ({cfg.time_scaling}) of each segment", (10, 6.4))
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
        ax.plot(cv.t, values, color="tab:blue")
        ax.set_ylabel(label)
        cv.shade(ax)
    axes[-1].set_xlabel("t [s]")
    cv.keys(fig, [])


def _gripper(cv: _Canvas, records: Sequence[TickRecord]) -> None:
    t = cv.t
    fig = cv.figure("gripper", "Gripper opening (as the backend reports it) and the cube held", (10, 4.6))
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
    cv.shade(ax)
    cv.shade(ax2)
    cv.keys(fig, handles)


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
