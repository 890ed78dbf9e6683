"""The safety layer, as pure functions: the requested joint velocity in, the command actually
sent out, with the reasons it was changed (lerobot's "return the action actually sent").

Order of the limits, each on the output of the one before:
1. non-finite request → hold and a violation;
2. singularity: moving toward higher cond(J), the speed falls linearly from 1 at ``cond_slow``
   to 0 at ``cond_stop`` (MoveIt Servo); at ``cond_stop`` the arm is held (violation). Moving away
   from a singularity is never slowed: slowing there would keep the arm in it;
3. velocity: one common scale so that every |dq_i| ≤ dq_max_i: the direction is kept;
4. acceleration: the change from the previous command is scaled so that every
   |Δdq_i| ≤ ddq_max · dt;
5. joint position: no joint is commanded past its limit minus the margin; a joint already in
   the margin band may only move inward (per joint, ros2_control's saturation);
6. workspace on the predicted next pose: link points, tool and held cube above the table and
   outside the box (except, while inserting, through the hole channel), tool inside the
   workspace box. A predicted violation cannot be fixed by scaling: the arm is held and the
   result carries a violation, which the loop latches as a fault.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass

import numpy as np

from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.kinematics.arm import (
    ArmModel,
    condition_number,
    jacobian_from_transforms,
    joint_transforms,
)
from myarm_hil.kinematics.lie import Array, all_finite
from myarm_hil.supervisor.scene import box_distance, cube_points, in_box, in_channel


class Limit(enum.Enum):
    """Why the safety layer changed a command (Servo-like status codes)."""

    NON_FINITE = "non_finite"
    SINGULARITY_SLOW = "decelerate_for_singularity"
    SINGULARITY_HALT = "halt_for_singularity"
    VELOCITY = "velocity_limit"
    ACCELERATION = "acceleration_limit"
    JOINT_BOUND = "joint_bound"
    TABLE = "table"
    KEEP_OUT = "keep_out"
    WORKSPACE = "workspace"


@dataclass(frozen=True)
class Violation:
    """A limit the layer could not satisfy by scaling: the arm must be held."""

    code: str
    message: str


@dataclass(frozen=True, eq=False)
class SafetyResult:
    """The command actually sent: dq [rad/s], q_target = q + dq·dt [rad], why it changed.

    ``scale`` is the product of the direction-keeping speed factors (singularity, velocity);
    0 when the arm is held.
    """

    dq: Array
    q_target: Array
    reasons: tuple[Limit, ...]
    violation: Violation | None = None
    scale: float = 1.0


@dataclass(frozen=True, eq=False)
class SafetyContext:
    """Everything the geometric checks need: robot, scene, limits, tool and cube model."""

    model: ArmModel
    scene: SceneConfig
    cfg: SupervisorConfig
    tool_radius: float = 0.01
    cube_local: Array | None = None

    @staticmethod
    def build(model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> SafetyContext:
        return SafetyContext(model, scene, cfg, cube_local=cube_points(scene.cube_size))

    @functools.cached_property
    def body_layout(self) -> _BodyLayout:
        """Where :func:`body_points` samples the arm (fixed per model, built on first use)."""
        return _body_layout(self)


def _hold(q: Array, reasons: list[Limit], code: str, message: str) -> SafetyResult:
    return SafetyResult(np.zeros_like(q), q.copy(), tuple(reasons), Violation(code, message), 0.0)


def limit_command(
    ctx: SafetyContext,
    q: Array,
    dq_request: Array,
    dq_previous: Array,
    dt: float,
    *,
    cond_now: float,
    T_ee_cube: Array | None = None,
    allow_channel: bool = False,
) -> SafetyResult:
    """Turn a joint velocity request [rad/s] into the command actually sent."""
    model, cfg = ctx.model, ctx.cfg
    reasons: list[Limit] = []
    if not all_finite(dq_request):
        return _hold(q, [Limit.NON_FINITE], "non_finite", f"requested dq is not finite: {dq_request}")
    dq = np.array(dq_request, dtype=np.float64)
    scale = 1.0

    # 2. singularity (cond at the predicted pose tells approaching from leaving)
    P_next = joint_transforms(model, q + dq * dt)
    if cond_now >= cfg.cond_slow:
        cond_next = condition_number(jacobian_from_transforms(model, P_next))
        if cond_next > cond_now:
            s = singular_speed_scale(cond_now, cfg)
            if s == 0.0:
                return _hold(
                    q,
                    [Limit.SINGULARITY_HALT],
                    "singularity",
                    f"cond(J) = {cond_now:.0f} ≥ cond_stop = {cfg.cond_stop:.0f} and rising",
                )
            dq *= s
            scale *= s
            reasons.append(Limit.SINGULARITY_SLOW)

    # 3. velocity: one common scale keeps the direction
    ratio = float((abs(dq) / model.dq_max).max())
    if ratio > 1.0:
        dq /= ratio
        scale /= ratio
        reasons.append(Limit.VELOCITY)

    # 4. acceleration
    delta = dq - dq_previous
    worst = float(abs(delta).max()) / (cfg.ddq_max * dt)
    if worst > 1.0:
        dq = dq_previous + delta / worst
        reasons.append(Limit.ACCELERATION)

    # 5. joint position bounds, with the margin
    lo, hi = model.q_min + cfg.joint_margin, model.q_max - cfg.joint_margin
    q_next = q + dq * dt
    allowed_lo = np.minimum(lo, q)  # a joint already in the band may not go further out
    allowed_hi = np.maximum(hi, q)
    clipped = np.minimum(np.maximum(q_next, allowed_lo), allowed_hi)
    if (clipped != q_next).any():
        dq = (clipped - q) / dt
        q_next = clipped
        reasons.append(Limit.JOINT_BOUND)

    # 6. geometry of the predicted next pose
    if reasons:
        P_next = joint_transforms(model, q_next)
    problem = check_geometry(ctx, P_next, T_ee_cube, allow_channel)
    if problem is not None:
        limit, message = problem
        return _hold(q, [*reasons, limit], limit.value, message)
    return SafetyResult(dq, q_next, tuple(reasons), None, scale)


def check_geometry(
    ctx: SafetyContext,
    P: Array,
    T_ee_cube: Array | None,
    allow_channel: bool,
) -> tuple[Limit, str] | None:
    """(limit, message) for the first geometric violation of the pose with partial products P."""
    model, scene, cfg = ctx.model, ctx.scene, ctx.cfg
    T_ee = P[-1] @ model.M
    tcp = T_ee[:3, 3]
    P_arr, r_arr, labels = body_points(ctx, P)
    low = P_arr[:, 2] - r_arr < scene.table_z + cfg.clearance
    if low.any():
        i = int(np.argmax(low))
        return (
            Limit.TABLE,
            f"{labels[i]} {P_arr[i, 2] - r_arr[i]:.3f} m above the table (clearance {cfg.clearance} m)",
        )
    inside = in_box(scene.T_s_box, scene.box_size, P_arr, r_arr + cfg.clearance)
    if allow_channel and inside.any():
        inside &= ~in_channel(scene, P_arr, r_arr)
    if inside.any():
        i = int(np.argmax(inside))
        return Limit.KEEP_OUT, f"{labels[i]} at {np.round(P_arr[i], 3).tolist()} inside the box"
    wmin, wmax = np.array(cfg.workspace_min), np.array(cfg.workspace_max)
    if (tcp < wmin).any() or (tcp > wmax).any():
        return (
            Limit.WORKSPACE,
            f"tool at {np.round(tcp, 3).tolist()} outside the workspace {wmin.tolist()}…{wmax.tolist()}",
        )
    if T_ee_cube is not None and ctx.cube_local is not None:
        T_cube = T_ee @ T_ee_cube
        cp = ctx.cube_local @ T_cube[:3, :3].T + T_cube[:3, 3]
        # The cube rests on the table at the grasp: allow contact, not penetration (1 mm).
        if np.min(cp[:, 2]) < scene.table_z - 1e-3:
            return (
                Limit.TABLE,
                f"held cube {np.min(cp[:, 2]) - scene.table_z:.4f} m below the table",
            )
        if (cp < wmin - 1e-3).any() or (cp > wmax + 1e-3).any():  # resting on the table is inside
            return Limit.WORKSPACE, f"held cube outside the workspace {wmin.tolist()}…{wmax.tolist()}"
        inside_c = in_box(scene.T_s_box, scene.box_size, cp, cfg.clearance)
        if allow_channel and inside_c.any():
            inside_c &= ~in_channel(scene, cp, 0.0)
        if inside_c.any():
            i = int(np.argmax(inside_c))
            return Limit.KEEP_OUT, f"held cube point {np.round(cp[i], 3).tolist()} inside the box"
    return None


@dataclass(frozen=True, eq=False)
class _BodyLayout:
    """Where the sample points of :func:`body_points` sit, fixed per model: the anchors (chain
    points and the TCP) move with P[joints]; each sample is a fixed blend of two anchors."""

    joints: Array  # (a,) int: the partial product that moves each anchor
    local: Array  # (a, 4, 1): each anchor at q = 0, homogeneous
    blend: Array  # (k, a): sample = blend @ anchors
    radii: Array  # (k,)
    labels: tuple[str, ...]


def _body_layout(ctx: SafetyContext) -> _BodyLayout:
    model = ctx.model
    chain = model.chain
    a = len(chain) + 1  # the chain points, then the TCP
    joints = np.array([c.joints for c in chain] + [model.n])
    local = np.array([[*c.p0, 1.0] for c in chain] + [[*model.M[:3, 3], 1.0]])[:, :, None]
    rows: list[Array] = []
    radii: list[float] = []
    labels: list[str] = []

    def blend(i: int, j: int, f: float) -> Array:
        row = np.zeros(a)
        row[i] += 1.0 - f
        row[j] += f
        return row

    for i in range(len(chain) - 1):
        for k in range(4):
            rows.append(blend(i, i + 1, k / 4))
            radii.append(model.link_radius)
            labels.append(f"link {chain[i].name}-{chain[i + 1].name}")
    flange = len(chain) - 1 if chain else a - 1
    for k in range(5):
        rows.append(blend(flange, a - 1, k / 4))
        radii.append(ctx.tool_radius)
        labels.append("tool")
    return _BodyLayout(joints, local, np.array(rows), np.array(radii), tuple(labels))


def body_points(ctx: SafetyContext, P: Array) -> tuple[Array, Array, tuple[str, ...]]:
    """Sample points of the links (centre line, link radius) and the tool (tool radius) for the
    pose with partial products P: (points (k, 3) [m], radii (k,) [m], labels)."""
    layout = ctx.body_layout
    anchors = (np.asarray(P)[layout.joints] @ layout.local)[:, :3, 0]
    return layout.blend @ anchors, layout.radii, layout.labels


def body_clearance(ctx: SafetyContext, P: Array) -> float:
    """Smallest gap [m] between the links / tool and the table or the box, less the required
    clearance (negative: too close). The planner maximises it along the self-motion."""
    pts, radii, _ = body_points(ctx, P)
    scene = ctx.scene
    table = pts[:, 2] - radii - scene.table_z
    box = box_distance(scene.T_s_box, scene.box_size, pts) - radii
    return float(min(np.min(table), np.min(box))) - ctx.cfg.clearance


def singular_speed_scale(cond: float, cfg: SupervisorConfig) -> float:
    """Speed scale for a given condition number when approaching a singularity (0 … 1)."""
    if cond <= cfg.cond_slow:
        return 1.0
    if cond >= cfg.cond_stop or math.isinf(cond):
        return 0.0
    return (cfg.cond_stop - cond) / (cfg.cond_stop - cfg.cond_slow)
