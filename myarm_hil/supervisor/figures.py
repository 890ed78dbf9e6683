"""The report's figures as PNG files (``run --plots DIR``), from the ticks of one run.

One file per figure of the report (task-spec §6): joint velocities with the saturation bound,
joint positions with their limits, tracking error, controller effort, condition number,
the safety layer's scale, the FSM timeline, the time-scaling profiles and the 3D path with
the waypoints. matplotlib is imported only here (``pip install 'myarm-hil[plots]'``) and
drawn off-screen (Agg).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from myarm_hil.config import SupervisorConfig
from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.loop import TickRecord
from myarm_hil.supervisor.plan import Plan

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
)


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


def write_figures(
    out_dir: str | Path,
    records: Sequence[TickRecord],
    plan: Plan,
    model: ArmModel,
    cfg: SupervisorConfig,
    *,
    final_state: State | None = None,
) -> list[Path]:
    """Write every figure of FIGURES into ``out_dir`` (made if missing); the paths written.

    ``final_state``: where the run ended (done, fault, stopped), which no tick records."""
    if not records:
        raise ConfigError("--plots", "records", 0, "the run has no ticks to plot")
    plt = _pyplot()
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError("--plots", "DIR", str(out), f"cannot be created ({exc.strerror})") from None
    t = np.array([r.t for r in records])
    t = t - t[0]
    q = np.degrees(np.array([r.measured.q for r in records]))
    dq = np.array([r.sent.dq for r in records])
    names = [f"J{i + 1}" for i in range(model.n)]
    bound = model.dq_max * cfg.velocity_share
    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    def shade_states(ax: Any) -> None:
        # Light bands per FSM state, so every plot reads against the task's phases.
        k0 = 0
        for k in range(1, len(records) + 1):
            if k == len(records) or records[k].state is not records[k0].state:
                if records[k0].state.value in ("transport", "retreat"):
                    ax.axvspan(t[k0], t[k - 1], color="0.92", zorder=0)
                k0 = k

    fig, ax = plt.subplots(figsize=(9, 4))
    for i in range(model.n):
        ax.plot(t, dq[:, i], label=names[i], lw=1.2)
    ax.axhline(float(np.max(bound)), color="r", ls="--", lw=1, label="bound")
    ax.axhline(-float(np.max(bound)), color="r", ls="--", lw=1)
    shade_states(ax)
    ax.set(xlabel="t [s]", ylabel="θ̇ [rad/s]", title="Joint velocities (commanded) and the saturation bound")
    ax.legend(ncol=8, fontsize=8, loc="upper right")
    save(fig, "joint_velocities")

    fig, axes = plt.subplots(model.n, 1, figsize=(9, 1.5 * model.n), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, q[:, i], lw=1.2)
        lo, hi = np.degrees(model.q_min[i]), np.degrees(model.q_max[i])
        ax.axhline(lo, color="r", ls="--", lw=1)
        ax.axhline(hi, color="r", ls="--", lw=1)
        ax.set_ylabel(f"{names[i]} [°]")
        span = hi - lo
        ax.set_ylim(lo - 0.05 * span, hi + 0.05 * span)
    axes[0].set_title("Joint positions and their limits")
    axes[-1].set_xlabel("t [s]")
    save(fig, "joint_positions")

    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(t, [r.position_error * 1000 for r in records], label="position [mm]")
    ax2 = ax.twinx()
    ax2.plot(t, [r.rotation_error * 1000 for r in records], color="tab:orange", label="orientation [mrad]")
    shade_states(ax)
    ax.set(xlabel="t [s]", ylabel="‖p_d − p‖ [mm]", title="Tracking error against the reference")
    ax2.set_ylabel("‖log(R_d Rᵀ)‖ [mrad]")
    fig.legend(loc="upper right", fontsize=8)
    save(fig, "tracking_error")

    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(t, np.linalg.norm(dq, axis=1))
    shade_states(ax)
    ax.set(xlabel="t [s]", ylabel="‖θ̇‖ [rad/s]", title="Controller effort")
    save(fig, "effort")

    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.semilogy(t, [r.control.cond for r in records])
    ax.axhline(cfg.cond_slow, color="tab:orange", ls="--", lw=1, label="slow down")
    ax.axhline(cfg.cond_stop, color="r", ls="--", lw=1, label="stop")
    shade_states(ax)
    ax.set(xlabel="t [s]", ylabel="cond(J)", title="Jacobian condition number")
    ax.legend(fontsize=8)
    save(fig, "condition_number")

    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(t, [r.sent.scale for r in records], label="safety scale")
    ax.plot(t, [r.speed for r in records], ls="--", label="playback speed")
    for k, r in enumerate(records):
        if r.sent.reasons:
            ax.plot(t[k], r.sent.scale, "rx")
    ax.set_ylim(-0.05, 1.1)
    ax.set(xlabel="t [s]", ylabel="factor", title="Safety layer: speed scale (x: a limit acted)")
    ax.legend(fontsize=8)
    save(fig, "safety_scale")

    order = [s for s in State]
    fig, ax = plt.subplots(figsize=(9, 3.5))
    levels = [order.index(r.state) for r in records]
    t_fsm = list(t)
    if final_state is not None:
        levels.append(order.index(final_state))
        t_fsm.append(t[-1] + cfg.dt)
    ax.step(t_fsm, levels, where="post")
    ax.set_yticks(range(len(order)), [s.value for s in order])
    ax.set(xlabel="t [s]", title="FSM state")
    save(fig, "fsm_states")

    fig, axes = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
    for ax, (label, values) in zip(
        axes,
        (
            ("s", [r.reference.s for r in records]),
            ("ṡ [1/s]", [r.reference.sd for r in records]),
            ("s̈ [1/s²]", [r.reference.sdd for r in records]),
        ),
        strict=True,
    ):
        ax.plot(t, values)
        ax.set_ylabel(label)
    axes[0].set_title(f"Time scaling ({cfg.time_scaling}) of each segment")
    axes[-1].set_xlabel("t [s]")
    save(fig, "time_scaling")

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    desired = np.array([r.reference.T_d[:3, 3] for r in records])
    actual = np.array([r.T[:3, 3] for r in records])
    ax.plot(*desired.T, "g--", lw=1.5, label="desired")
    ax.plot(*actual.T, "m", lw=1, label="actual")
    for w in plan.waypoints:
        ax.scatter(*w.T[:3, 3], color="k", s=12)
        ax.text(*w.T[:3, 3], f" {w.name}", fontsize=7)
    ax.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]", title="Tool path with the waypoints")
    ax.legend(fontsize=8)
    save(fig, "path_3d")
    return paths
