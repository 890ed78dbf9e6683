"""A motion outside the task, a joint target or a tool pose, and its plan.

The Python API (``Arm.move_j``, ``Arm.move_l``), the service's ``move`` command and the CLI's
``move`` all come here: one reader of a target and one planner of it, so the three accept the
same targets and refuse the others with the same messages.

A target as JSON (the service's payload, the CLI's ``--target``), one of:

- ``{"q": [7 numbers]}`` joint positions [rad], or ``{"q_deg": [...]}`` [deg];
- ``{"pose": {"position": [x, y, z], "rpy_deg": [r, p, y]}}``: the tool's pose in the base frame
  [m]; the orientation as ``rpy_deg`` or ``rpy`` [rad] (fixed-axis x-y-z, as URDF) or
  ``quat_xyzw``; ``"path": "joint"`` (the default: to an IK solution from the arm's branch,
  along a joint-space path) or ``"line"`` (the tool in a straight line, position and
  orientation together).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import TargetError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array, make_T, quaternion_to_R, rpy_to_R
from myarm_hil.supervisor.dry_run import BackendFactory, sim_backend
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_line_plan, make_move_plan, reach

PATHS = ("joint", "line")
_KEYS = ("q", "q_deg", "pose", "path")
_ORIENTATIONS = ("rpy_deg", "rpy", "quat_xyzw")
_ORTHONORMAL_TOL = 1e-6  # how far RᵀR of a given pose may be from I (rounded entries pass)


@dataclass(frozen=True, eq=False)
class JointTarget:
    """Joint positions to move to [rad], along a joint-space path."""

    q: Array
    name: str = "move"


@dataclass(frozen=True, eq=False)
class PoseTarget:
    """A tool pose to move to, ``T_s_ee`` (4×4, the base frame, m); ``path`` is ``joint`` (to
    an IK solution, along a joint-space path) or ``line`` (the tool in a straight line)."""

    T_s_ee: Array
    path: str = "joint"
    name: str = "move"


MotionTarget = JointTarget | PoseTarget


def joint_target(model: ArmModel, q: object, *, name: str = "move", what: str = "q") -> JointTarget:
    """A checked :class:`JointTarget`: ``model.n`` finite numbers [rad]."""
    arr = _numbers(q, model.n, what, "joint positions [rad]")
    return JointTarget(arr, name)


def pose_target(T: object, *, path: str = "joint", name: str = "move") -> PoseTarget:
    """A checked :class:`PoseTarget`: a finite 4×4 rigid transform and a known path."""
    if path not in PATHS:
        raise TargetError(f'"path" must be one of {", ".join(PATHS)}, got {path!r}')
    try:
        arr = np.array(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise TargetError(f"a pose must be a 4×4 matrix of numbers, got {shown(T)}") from None
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise TargetError(f"a pose must be a finite 4×4 matrix, got shape {arr.shape}")
    R = arr[:3, :3]
    rigid = np.allclose(R.T @ R, np.eye(3), atol=_ORTHONORMAL_TOL) and np.linalg.det(R) > 0.0
    if not rigid or not np.array_equal(arr[3], (0.0, 0.0, 0.0, 1.0)):
        raise TargetError("a pose must be a rigid transform: an orthonormal rotation, last row 0 0 0 1")
    return PoseTarget(arr, path, name)


def parse_target(args: Mapping[str, object], model: ArmModel) -> MotionTarget:
    """The target of a JSON object (the module docstring's forms); TargetError says what is
    wrong and what is allowed."""
    unknown = sorted(set(args) - set(_KEYS) - {"timeout_s"})
    if unknown:
        raise TargetError(f"unknown key {unknown[0]!r}; a target has one of q, q_deg, pose (and path)")
    given = [k for k in ("q", "q_deg", "pose") if k in args]
    if len(given) != 1:
        raise TargetError(
            'give exactly one of "q" [rad], "q_deg" [deg] or "pose" '
            '({"position": [x, y, z] m, "rpy_deg": [r, p, y]})'
            + (f"; got {', '.join(given)}" if given else "")
        )
    path = args.get("path", "joint")
    if given[0] != "pose":
        if "path" in args and path != "joint":
            raise TargetError('a joint target moves along a joint path: "path" may only be "joint"')
        if given[0] == "q":
            return joint_target(model, args["q"])
        return JointTarget(np.radians(_numbers(args["q_deg"], model.n, "q_deg", "joint positions [deg]")))
    if not isinstance(path, str):
        raise TargetError(f'"path" must be one of {", ".join(PATHS)}, got {shown(path)}')
    return pose_target(_pose(args["pose"]), path=path)


def plan_motion(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    q_start: Array,
    target: MotionTarget,
    *,
    backend_factory: BackendFactory = sim_backend,
    progress: Callable[[str], None] | None = None,
) -> Plan:
    """The plan of one motion from ``q_start`` [rad] to ``target``, dry-run on
    ``backend_factory``'s backend: a joint target or a pose's IK solution along a joint-space path
    (:func:`~myarm_hil.supervisor.planner.make_move_plan`), a pose with ``path="line"`` along the
    tool's straight line (:func:`~myarm_hil.supervisor.planner.make_line_plan`). Raises
    UnreachableError or PlanError before motion, as the planner does."""
    q_start = np.asarray(q_start, dtype=np.float64)
    if isinstance(target, PoseTarget):
        if target.path == "line":
            name = "move_l" if target.name == "move" else target.name
            return make_line_plan(
                model,
                scene,
                cfg,
                q_start,
                target.T_s_ee,
                name=name,
                progress=progress,
                backend_factory=backend_factory,
            )
        q_goal = reach(model, cfg, target.T_s_ee, q_start, target.name)
    else:
        q_goal = target.q
    return make_move_plan(
        model,
        scene,
        cfg,
        q_start,
        q_goal,
        name=target.name,
        progress=progress,
        backend_factory=backend_factory,
    )


def _pose(obj: object) -> Array:
    """T_s_ee of a ``{"position": ..., <orientation>: ...}`` object."""
    if not isinstance(obj, Mapping):
        raise TargetError(
            f'"pose" must be an object {{"position": [x, y, z], "rpy_deg": [r, p, y]}}, got {shown(obj)}'
        )
    unknown = sorted(set(obj) - {"position", *_ORIENTATIONS})
    if unknown:
        raise TargetError(f"pose: unknown key {unknown[0]!r}; allowed: position, {', '.join(_ORIENTATIONS)}")
    if "position" not in obj:
        raise TargetError('pose: "position" [x, y, z] (m, the base frame) is required')
    p = _numbers(obj["position"], 3, "pose.position", "m")
    said = [k for k in _ORIENTATIONS if k in obj]
    if len(said) != 1:
        raise TargetError(f"pose: give exactly one orientation of {', '.join(_ORIENTATIONS)}")
    key = said[0]
    if key == "quat_xyzw":
        quat = _numbers(obj[key], 4, "pose.quat_xyzw", "a quaternion x, y, z, w")
        norm = float(np.linalg.norm(quat))
        if not math.isclose(norm, 1.0, abs_tol=1e-3):
            raise TargetError(f"pose.quat_xyzw must be a unit quaternion, its norm is {norm:.4f}")
        R = quaternion_to_R((quat / norm).tolist())
    else:
        rpy = _numbers(obj[key], 3, f"pose.{key}", "roll, pitch, yaw")
        R = rpy_to_R(*(np.radians(rpy) if key == "rpy_deg" else rpy))
    return make_T(R, p)


def _numbers(value: object, n: int, what: str, unit: str) -> Array:
    arr = finite_numbers(value, n)
    if arr is None:
        raise TargetError(f'"{what}" must be {n} finite numbers ({unit}), got {shown(value)}')
    return arr


def finite_numbers(value: object, n: int) -> Array | None:
    """``value`` as ``n`` finite floats (a list of JSON numbers, or an array), else None (a
    string, a bool, the wrong count, NaN): the callers say what was wanted."""
    ok = isinstance(value, Sequence | np.ndarray) and not isinstance(value, str | bytes)
    if not ok:
        return None
    items = list(value)  # type: ignore[call-overload]
    if len(items) != n or not all(
        isinstance(x, int | float | np.floating | np.integer) and not isinstance(x, bool) for x in items
    ):
        return None
    arr = np.array(items, dtype=np.float64)
    return arr if np.all(np.isfinite(arr)) else None


def shown(value: object) -> str:
    """``repr(value)``, cut to 80 characters for a message."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
