"""Configuration: TOML files (stdlib tomllib) → frozen, validated dataclasses.

Three files: the robot model (:func:`load_robot` → :class:`~myarm_hil.kinematics.ArmModel`), the
scene (:func:`load_scene` → :class:`SceneConfig`) and the supervisor (:func:`load_supervisor` →
:class:`SupervisorConfig`). Files use degrees where a key says ``_deg``; everything loaded is SI
(m, rad, s). Every problem raises :class:`~myarm_hil.errors.ConfigError` naming the file, the key,
the value and what is allowed. Unknown keys are errors too: a typo must not silently fall back
to a default.
"""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.arm import ArmModel, ChainPoint
from myarm_hil.kinematics.lie import Array, make_T, rpy_to_R
from myarm_hil.task import STEP_NAMES

# The shipped files live inside the package, so an installed wheel finds its defaults from any
# directory; the checkout's config/ is a link to the same folder (one copy of each file).
DATA_DIR = Path(str(importlib.resources.files("myarm_hil") / "data"))
DEFAULT_ROBOT = DATA_DIR / "robot-report.toml"
DEFAULT_SCENE = DATA_DIR / "scene.toml"
DEFAULT_SUPERVISOR = DATA_DIR / "supervisor.toml"


def shipped_files() -> list[Path]:
    """The example files that ship with the package (robots, scenes, supervisor, Zenoh, systemd)."""
    return sorted(p for p in DATA_DIR.iterdir() if p.is_file())


_MISSING = object()


class _Table:
    """A TOML table being read: tracks the file and the dotted key for error messages."""

    def __init__(self, file: str, data: dict[str, Any], prefix: str = "") -> None:
        self.file = file
        self.data = data
        self.prefix = prefix
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def fail(self, name: str, value: object, allowed: str) -> ConfigError:
        return ConfigError(self.file, self.key(name), value, allowed)

    def raw(self, name: str, default: object = _MISSING) -> Any:
        self.used.add(name)
        if name in self.data:
            return self.data[name]
        if default is _MISSING:
            raise ConfigError(self.file, self.key(name), "<missing>", "this key is required")
        return default

    def table(self, name: str, *, required: bool = True) -> _Table:
        value = self.raw(name, _MISSING if required else {})
        if not isinstance(value, dict):
            raise self.fail(name, value, "must be a table")
        return _Table(self.file, value, f"{self.key(name)}.")

    def number(
        self,
        name: str,
        default: object = _MISSING,
        *,
        lo: float = -math.inf,
        hi: float = math.inf,
        lo_open: bool = False,
        unit: str = "",
    ) -> float:
        value = self.raw(name, default)
        return _number(self, name, value, lo, hi, lo_open, unit)

    def vector(self, name: str, n: int, default: object = _MISSING) -> Array:
        value = self.raw(name, default)
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(name, value, f"must be a list of {n} numbers")
        for i, x in enumerate(value):
            _number(self, f"{name}[{i}]", x, -math.inf, math.inf, False, "")
        return np.array(value, dtype=np.float64)

    def string(self, name: str, default: object = _MISSING, *, choices: tuple[str, ...]) -> str:
        value = self.raw(name, default)
        if value not in choices:
            raise self.fail(name, value, "must be one of " + ", ".join(repr(c) for c in choices))
        return str(value)

    def auto_or_number(self, name: str, default: object, *, lo: float, hi: float, unit: str) -> float | None:
        value = self.raw(name, default)
        if value == "auto":
            return None
        if isinstance(value, str):
            raise self.fail(name, value, f'must be "auto" or a number in [{lo}, {hi}] {unit}')
        return _number(self, name, value, lo, hi, False, unit)

    def finish(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.fail(extra[0], self.data[extra[0]], "unknown key (check its spelling)")


def _number(t: _Table, name: str, value: object, lo: float, hi: float, lo_open: bool, unit: str) -> float:
    rng = f"({lo}, {hi}]" if lo_open else f"[{lo}, {hi}]"
    allowed = f"must be a finite number in {rng}{' ' + unit if unit else ''}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise t.fail(name, value, allowed)
    x = float(value)
    if not math.isfinite(x) or x < lo or x > hi or (lo_open and x <= lo):
        raise t.fail(name, value, allowed)
    return x


def _read(path: str | Path, what: str) -> tuple[str, dict[str, Any]]:
    p = Path(path)
    name = str(p)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            name,
            "<file>",
            name,
            f"no such {what} file (give an existing path; `myarm-hil files` lists the shipped ones)",
        ) from None
    except OSError as exc:
        raise ConfigError(name, "<file>", name, f"the {what} file cannot be read ({exc.strerror})") from None
    try:
        return name, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(name, "<syntax>", str(exc), "the file is not valid TOML") from None


# ------------------------------------------------------------------------------------ robot


def load_robot(path: str | Path = DEFAULT_ROBOT) -> ArmModel:
    """Read a robot file into an :class:`ArmModel` (screw axes 6×n rows [ω; v], M 4×4, SI)."""
    file, data = _read(path, "robot")
    top = _Table(file, data)
    r = top.table("robot")
    name = r.raw("name")
    if not isinstance(name, str) or not name:
        raise r.fail("name", name, "must be a non-empty string")
    axes = r.raw("screw_axes")
    if not isinstance(axes, list) or not 1 <= len(axes) <= 12:
        raise r.fail("screw_axes", axes, "must be a list of 1 to 12 rows [wx, wy, wz, vx, vy, vz]")
    n = len(axes)
    rows = []
    for i, row in enumerate(axes):
        if not isinstance(row, list) or len(row) != 6:
            raise r.fail(f"screw_axes[{i}]", row, "must be a row of 6 numbers [wx, wy, wz, vx, vy, vz]")
        vec = np.array(
            [_number(r, f"screw_axes[{i}][{j}]", x, -10, 10, False, "") for j, x in enumerate(row)]
        )
        w = float(np.linalg.norm(vec[:3]))
        if not (abs(w - 1.0) < 1e-6 or (w < 1e-9 and abs(np.linalg.norm(vec[3:]) - 1.0) < 1e-6)):
            raise r.fail(f"screw_axes[{i}]", row, "needs a unit rotation axis (or a unit prismatic v)")
        rows.append(vec)
    S = np.array(rows).T
    names = r.raw("joint_names")
    if not isinstance(names, list) or len(names) != n or not all(isinstance(x, str) for x in names):
        raise r.fail("joint_names", names, f"must be a list of {n} strings (one per screw axis)")
    q_min_deg, q_max_deg = r.vector("q_min_deg", n), r.vector("q_max_deg", n)
    bad = np.nonzero(q_min_deg >= q_max_deg)[0]
    if bad.size:
        i = int(bad[0])
        raise r.fail(
            f"q_max_deg[{i}]",
            r.data["q_max_deg"][i],
            f"must be above q_min_deg[{i}] = {q_min_deg[i]:g}",
        )
    q_min, q_max = np.radians(q_min_deg), np.radians(q_max_deg)
    dq_max = r.vector("dq_max", n)
    for i, x in enumerate(dq_max):
        if not 0.0 < x <= 10.0:
            raise r.fail(f"dq_max[{i}]", float(x), "must be in (0, 10] rad/s")
    home_deg = r.vector("home_q_deg", n)
    outside = np.nonzero((home_deg <= q_min_deg) | (home_deg >= q_max_deg))[0]
    if outside.size:
        i = int(outside[0])
        raise r.fail(
            f"home_q_deg[{i}]",
            r.data["home_q_deg"][i],
            f"must be strictly inside the joint limits ({q_min_deg[i]:g}, {q_max_deg[i]:g})",
        )
    home = np.radians(home_deg)
    tool = r.table("tool")
    M = make_T(rpy_to_R(*np.radians(tool.vector("rpy_deg", 3))), tool.vector("position", 3))
    tool.finish()
    links = r.table("links", required=False)
    radius = links.number("radius", 0.03, lo=0.0, hi=0.2, unit="m")
    chain = []
    items = links.raw("chain", [])
    if not isinstance(items, list):
        raise links.fail("chain", items, "must be a list of tables {name, joints, position}")
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            raise links.fail(f"chain[{i}]", item, "must be a table {name, joints, position}")
        c = _Table(file, item, f"{links.key('chain')}[{i}].")
        cname = c.raw("name")
        if not isinstance(cname, str):
            raise c.fail("name", cname, "must be a string")
        joints = c.number("joints", lo=0, hi=n)
        if joints != int(joints):
            raise c.fail("joints", joints, f"must be a whole number 0..{n}")
        chain.append(ChainPoint(cname, int(joints), c.vector("position", 3)))
        c.finish()
    links.finish()
    r.finish()
    top.raw("can", None)  # a CAN arm's motor table: read by load_can_arm
    top.finish()
    return ArmModel(
        name=name,
        screw_axes=S,
        M=M,
        q_min=q_min,
        q_max=q_max,
        dq_max=dq_max,
        home_q=home,
        joint_names=tuple(names),
        chain=tuple(chain),
        link_radius=radius,
        source=file,
    )


# ------------------------------------------------------------------------------- CAN motors


@dataclass(frozen=True)
class CanMotor:
    """One joint's motor on the bus: ids, Damiao model, mounting and gains.

    motor angle = direction · joint angle + zero_offset [rad]; q_min / q_max: the joint's limits
    on this arm [rad], the model's where the table has none (the narrower of the two is used).
    """

    joint: str
    can_id: int
    master_id: int
    model: str
    direction: int
    zero_offset: float
    q_min: float
    q_max: float
    kp: float
    kd: float
    pmax: float  # the MIT ranges: position ±pmax [rad], velocity ±vmax [rad/s], torque ±tmax [N·m]
    vmax: float
    tmax: float


@dataclass(frozen=True)
class CanGripper:
    """The gripper's motor: its angle at opening 0 (closed) and 1 (open) [rad]."""

    can_id: int
    master_id: int
    model: str
    closed: float
    open: float
    kp: float
    kd: float
    pmax: float
    vmax: float
    tmax: float


@dataclass(frozen=True)
class CanArmConfig:
    """The ``[can]`` table of a robot file: the motor table and the bus settings."""

    motors: tuple[CanMotor, ...]
    gripper: CanGripper | None
    bitrate: int
    timeout: float  # how long a read waits for every motor's feedback [s]
    retries: int  # refresh requests re-sent to a motor that has not answered, within one read
    refresh: str  # "cc": Damiao's 0xCC status request; "resend": the last command again
    source: str


def load_can_arm(path: str | Path, model: ArmModel) -> CanArmConfig:
    """Read the ``[can]`` motor table of a robot file, checked against ``model`` (one motor per
    joint, in joint order; ids unique; limits within the model's and the motor's range)."""
    from myarm_hil.driver.damiao import MODELS, PARAM_ID

    file, data = _read(path, "robot")
    top = _Table(file, data)
    if "can" not in data:
        raise ConfigError(
            file,
            "can",
            "<missing>",
            "a CAN arm needs a [can] table with its motors (the shipped example: --robot "
            f"{DATA_DIR / 'robot-can-arm.toml'})",
        )
    c = top.table("can")
    bitrate = c.number("bitrate", 1_000_000, lo=10_000, hi=1_000_000, unit="bit/s")
    timeout = c.number("timeout", 0.01, lo=0.0, hi=1.0, lo_open=True, unit="s")
    retries = c.number("retries", 1, lo=0, hi=10)
    if retries != int(retries):
        raise c.fail("retries", retries, "must be a whole number 0..10")
    refresh = c.string("refresh", "cc", choices=("cc", "resend"))
    items = c.raw("motors")
    if not isinstance(items, list) or len(items) != model.n:
        raise c.fail(
            "motors", items, f"must be a list of {model.n} motor tables, one per joint of {model.name}"
        )
    seen: dict[int, str] = {}

    def ids(t: _Table, what: str) -> tuple[int, int]:
        out = []
        for key in ("can_id", "master_id"):
            v = t.number(key, lo=0, hi=PARAM_ID - 1)
            if v != int(v):
                raise t.fail(key, v, "must be a whole number (an 11-bit CAN id, 0x7FF is reserved)")
            if int(v) in seen:
                raise t.fail(key, int(v), f"is already used by {seen[int(v)]}")
            seen[int(v)] = what
            out.append(int(v))
        return out[0], out[1]

    def motor_model(t: _Table) -> str:
        return t.string("model", choices=tuple(MODELS))

    def ranges(t: _Table, name: str) -> tuple[float, float, float]:
        # The MIT ranges are motor registers: the model's as shipped, or the table's.
        m = MODELS[name]
        return (
            t.number("pmax", m.pmax, lo=0.1, hi=100.0, unit="rad"),
            t.number("vmax", m.vmax, lo=0.1, hi=500.0, unit="rad/s"),
            t.number("tmax", m.tmax, lo=0.1, hi=500.0, unit="N·m"),
        )

    motors = []
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            raise c.fail(f"motors[{i}]", item, "must be a table {joint, can_id, master_id, model, ...}")
        t = _Table(file, item, f"{c.key('motors')}[{i}].")
        joint = t.raw("joint", model.joint_names[i])
        if joint != model.joint_names[i]:
            raise t.fail(
                "joint", joint, f"must be {model.joint_names[i]!r}: motors are listed in joint order"
            )
        can_id, master_id = ids(t, f"motors[{i}]")
        name = motor_model(t)
        direction = t.number("direction", 1)
        if direction not in (1, -1):
            raise t.fail("direction", direction, "must be 1 or -1")
        zero = math.radians(t.number("zero_offset_deg", 0.0, lo=-720.0, hi=720.0, unit="deg"))
        lo_deg = math.degrees(float(model.q_min[i]))
        hi_deg = math.degrees(float(model.q_max[i]))
        q_lo = math.radians(
            t.number("q_min_deg", lo_deg, lo=lo_deg, hi=hi_deg, unit="deg (within the robot's)")
        )
        q_hi = math.radians(
            t.number("q_max_deg", hi_deg, lo=lo_deg, hi=hi_deg, unit="deg (within the robot's)")
        )
        if q_lo >= q_hi:
            raise t.fail("q_max_deg", math.degrees(q_hi), f"must be above q_min_deg = {math.degrees(q_lo):g}")
        pmax, vmax, tmax = ranges(t, name)
        ends = [direction * q + zero for q in (q_lo, q_hi)]
        if max(abs(x) for x in ends) > pmax:
            raise t.fail(
                "zero_offset_deg" if "pmax" not in t.data else "pmax",
                math.degrees(zero) if "pmax" not in t.data else pmax,
                f"the joint's range {np.round(np.degrees([q_lo, q_hi]), 1).tolist()}° needs motor angles "
                f"{np.round(ends, 3).tolist()} rad: outside the ±{pmax} rad position range",
            )
        kp = t.number("kp", lo=0.0, hi=500.0, lo_open=True, unit="N·m/rad")
        kd = t.number("kd", lo=0.0, hi=5.0, unit="N·m·s/rad")
        t.finish()
        motors.append(
            CanMotor(
                joint, can_id, master_id, name, int(direction), zero, q_lo, q_hi, kp, kd, pmax, vmax, tmax
            )
        )
    gripper = None
    if "gripper" in c.data:
        g = c.table("gripper")
        can_id, master_id = ids(g, "the gripper")
        name = motor_model(g)
        pmax, vmax, tmax = ranges(g, name)
        closed = g.number("closed_rad", lo=-pmax, hi=pmax, unit="rad")
        opened = g.number("open_rad", lo=-pmax, hi=pmax, unit="rad")
        if closed == opened:
            raise g.fail("open_rad", opened, "must differ from closed_rad")
        kp = g.number("kp", lo=0.0, hi=500.0, lo_open=True, unit="N·m/rad")
        kd = g.number("kd", lo=0.0, hi=5.0, unit="N·m·s/rad")
        g.finish()
        gripper = CanGripper(can_id, master_id, name, closed, opened, kp, kd, pmax, vmax, tmax)
    c.finish()
    top.raw("robot", None)
    top.finish()
    return CanArmConfig(tuple(motors), gripper, int(bitrate), timeout, int(retries), refresh, file)


# ------------------------------------------------------------------------------------ scene


@dataclass(frozen=True, eq=False)
class SceneConfig:
    """The task scene, SI units, poses in the world (= robot base) frame {s}.

    ``insertion_depth`` is how far the cube's leading face goes past the hole's entry face
    [m]; None means "auto": the deepest the arm reaches with ``insertion_margin`` of joint
    margin. ``grasp_yaw`` / ``place_yaw`` [rad] pick the tool's rotation about its axis among
    the cube's 90° symmetries; None means "auto": the largest joint margin.
    """

    source: str
    table_z: float
    cube_size: float
    T_s_cube: Array
    T_s_box: Array
    box_size: Array
    T_s_hole: Array
    hole_size: float
    hole_axis: Array
    R_hole_cube: Array
    grasp_offset: Array
    R_cube_tool: Array
    grasp_yaw: float | None
    grasp_tolerance: float
    hover_height: float
    pregrasp_height: float
    lift: float
    depart_distance: float
    semi_final_standoff: float
    insertion_depth: float | None
    min_insertion_depth: float
    insertion_margin: float
    retreat: float
    place_yaw: float | None
    durations: dict[str, float]


def load_scene(path: str | Path = DEFAULT_SCENE) -> SceneConfig:
    """Read a scene file into a :class:`SceneConfig`."""
    file, data = _read(path, "scene")
    top = _Table(file, data)
    table = top.table("table")
    table_z = table.number("z", 0.0, lo=-1.0, hi=1.0, unit="m")
    table.finish()

    cube = top.table("cube")
    cube_size = cube.number("size", lo=0.005, hi=0.2, lo_open=True, unit="m")
    T_s_cube = make_T(rpy_to_R(*np.radians(cube.vector("rpy_deg", 3, [0, 0, 0]))), cube.vector("position", 3))
    cube.finish()

    box = top.table("box")
    box_size = box.vector("size", 3)
    for i, x in enumerate(box_size):
        if not 0.0 < x <= 2.0:
            raise box.fail(f"size[{i}]", float(x), "must be in (0, 2] m")
    T_s_box = make_T(rpy_to_R(*np.radians(box.vector("rpy_deg", 3, [0, 0, 0]))), box.vector("position", 3))
    box.finish()

    hole = top.table("hole")
    T_s_hole = make_T(rpy_to_R(*np.radians(hole.vector("rpy_deg", 3, [0, 0, 0]))), hole.vector("position", 3))
    hole_size = hole.number("size", lo=0.0, hi=0.5, lo_open=True, unit="m")
    if hole_size < cube_size - 1e-9:
        raise hole.fail("size", hole_size, f"must be at least the cube size {cube_size} m")
    axis = hole.vector("axis", 3, [0, 1, 0])
    if abs(float(np.linalg.norm(axis)) - 1.0) > 1e-6:
        raise hole.fail("axis", axis.tolist(), "must be a unit vector (insertion direction, hole frame)")
    R_hole_cube = rpy_to_R(*np.radians(hole.vector("cube_rpy_deg", 3, [90, 0, 0])))
    hole.finish()

    grasp = top.table("grasp")
    grasp_offset = grasp.vector("offset", 3, [0, 0, 0.005])
    R_cube_tool = rpy_to_R(*np.radians(grasp.vector("tool_rpy_deg", 3, [180, 0, 0])))
    grasp_yaw = _yaw(grasp, "yaw_deg")
    grasp_tolerance = grasp.number("tolerance", 0.003, lo=0.0, hi=0.02, lo_open=True, unit="m")
    grasp.finish()

    mo = top.table("motion")
    hover = mo.number("hover_height", 0.12, lo=0.0, hi=0.5, unit="m")
    pregrasp = mo.number("pregrasp_height", 0.04, lo=0.0, hi=0.3, unit="m")
    if pregrasp > hover:
        raise mo.fail("pregrasp_height", pregrasp, f"must not exceed hover_height = {hover} m")
    lift = mo.number("lift", 0.12, lo=0.0, hi=0.5, lo_open=True, unit="m")
    depart = mo.number("depart_distance", 0.04, lo=0.0, hi=0.3, unit="m")
    standoff = mo.number("semi_final_standoff", 0.0, lo=0.0, hi=0.2, unit="m")
    depth = mo.auto_or_number("insertion_depth", "auto", lo=0.0, hi=1.0, unit="m")
    min_depth = mo.number("min_insertion_depth", 0.01, lo=0.0, hi=1.0, unit="m")
    if depth is not None and depth < min_depth:
        raise mo.fail("insertion_depth", depth, f"must be at least min_insertion_depth = {min_depth} m")
    margin = math.radians(mo.number("insertion_margin_deg", 2.0, lo=0.0, hi=45.0, unit="deg"))
    retreat = mo.number("retreat", 0.06, lo=0.0, hi=0.3, unit="m")
    place_yaw = _yaw(mo, "place_yaw_deg")
    mo.finish()

    timing = top.table("timing", required=False)
    defaults = {
        "home": 4.0,
        "hover": 4.0,
        "pregrasp": 2.0,
        "grasp": 1.5,
        "lift": 2.0,
        "depart": 6.0,
        "semi_final": 2.0,
        "place": 2.0,
        "retreat": 2.0,
        "return": 5.0,
    }
    durations = {k: timing.number(k, defaults[k], lo=0.05, hi=600.0, unit="s") for k in STEP_NAMES}
    timing.finish()
    top.finish()
    return SceneConfig(
        source=file,
        table_z=table_z,
        cube_size=cube_size,
        T_s_cube=T_s_cube,
        T_s_box=T_s_box,
        box_size=box_size,
        T_s_hole=T_s_hole,
        hole_size=hole_size,
        hole_axis=axis,
        R_hole_cube=R_hole_cube,
        grasp_offset=grasp_offset,
        R_cube_tool=R_cube_tool,
        grasp_yaw=grasp_yaw,
        grasp_tolerance=grasp_tolerance,
        hover_height=hover,
        pregrasp_height=pregrasp,
        lift=lift,
        depart_distance=depart,
        semi_final_standoff=standoff,
        insertion_depth=depth,
        min_insertion_depth=min_depth,
        insertion_margin=margin,
        retreat=retreat,
        place_yaw=place_yaw,
        durations=durations,
    )


def _yaw(t: _Table, name: str) -> float | None:
    value = t.raw(name, "auto")
    if value == "auto":
        return None
    if isinstance(value, bool) or value not in (0, 90, 180, 270):
        raise t.fail(name, value, 'must be "auto" or one of 0, 90, 180, 270 (the cube\'s symmetries)')
    return math.radians(float(value))


# ------------------------------------------------------------------------------- supervisor


@dataclass(frozen=True)
class SupervisorConfig:
    """Loop, controller, safety and planning settings (SI units)."""

    source: str = "<defaults>"
    rate_hz: float = 20.0
    command_timeout: float = 0.1
    settle_time: float = 1.0
    gripper_timeout: float = 3.0
    pause_ramp: float = 0.3
    overrun: float = 0.1
    max_tracking_position: float = 0.02
    max_tracking_rotation: float = 0.2
    kp_rotation: float = 2.5
    kp_translation: float = 4.0
    damping_max: float = 0.05
    damping_sigma: float = 0.02
    null_gain: float = 2.0
    time_scaling: str = "quintic"
    discretization: str = "midpoint"
    joint_margin: float = math.radians(1.0)
    velocity_share: float = 0.8
    ddq_max: float = 8.0
    cond_slow: float = 150.0
    cond_stop: float = 400.0
    workspace_min: tuple[float, float, float] = (-0.35, -0.35, 0.0)
    workspace_max: tuple[float, float, float] = (0.35, 0.35, 0.65)
    clearance: float = 0.003
    plan_min_joint_margin: float = math.radians(2.0)
    plan_max_position_error: float = 0.001
    plan_max_rotation_error: float = 0.01
    plan_max_via_points: int = 64

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate_hz

    def joint_speed_bound(self, dq_max: Array) -> Array:
        """The joint speeds a plan may ask for [rad/s]: ``velocity_share`` of each limit."""
        return np.asarray(dq_max * self.velocity_share, dtype=np.float64)


def load_supervisor(
    path: str | Path = DEFAULT_SUPERVISOR, *, rate_hz: float | None = None
) -> SupervisorConfig:
    """Read a supervisor file into a :class:`SupervisorConfig`; ``rate_hz`` overrides the file."""
    file, data = _read(path, "supervisor")
    top = _Table(file, data)
    d = SupervisorConfig()
    lp = top.table("loop", required=False)
    rate = lp.number("rate_hz", d.rate_hz, lo=1.0, hi=1000.0, unit="Hz")
    timeout = lp.number("command_timeout_s", d.command_timeout, lo=0.001, hi=1.0, unit="s")
    settle = lp.number("settle_time_s", d.settle_time, lo=0.0, hi=10.0, unit="s")
    gripper_timeout = lp.number("gripper_timeout_s", d.gripper_timeout, lo=0.1, hi=60.0, unit="s")
    pause_ramp = lp.number("pause_ramp_s", d.pause_ramp, lo=0.0, hi=5.0, unit="s")
    overrun = lp.number("overrun_s", d.overrun, lo=0.001, hi=5.0, unit="s")
    lp.finish()
    c = top.table("controller", required=False)
    kp_r = c.number("kp_rotation", d.kp_rotation, lo=0.0, hi=100.0, unit="1/s")
    kp_t = c.number("kp_translation", d.kp_translation, lo=0.0, hi=100.0, unit="1/s")
    # The usable rates: a period shorter than the command timeout (or the backend halts between
    # ticks), and k·dt < 1 for both gains (or every tick overshoots).
    lowest = max(1.0 / timeout, kp_r, kp_t)
    why = (
        f"command_timeout_s = {timeout:g} s needs a period shorter than it"
        if lowest == 1.0 / timeout
        else f"a gain of {max(kp_r, kp_t):g} 1/s needs k·dt < 1"
    )
    usable = f"must be above {lowest:g} Hz and at most 1000 Hz with {file} ({why})"
    if rate_hz is not None:
        if not (math.isfinite(rate_hz) and lowest < rate_hz <= 1000.0):
            raise ConfigError("--rate", "rate_hz", rate_hz, usable)
        rate = rate_hz
    # The file's own rate against the file's own timeout and gains: blame the key that was edited.
    if 1.0 / rate >= timeout:
        raise ConfigError(
            file,
            "loop.command_timeout_s",
            timeout,
            f"must be longer than the control period 1/rate_hz = {1.0 / rate:.3f} s, or the "
            "backend halts between ticks",
        )
    for name, k in (("kp_rotation", kp_r), ("kp_translation", kp_t)):
        if k / rate >= 1.0:
            raise c.fail(name, k, f"must be below rate_hz = {rate} (k·dt ≥ 1 overshoots every tick)")
    lam = c.number("damping_max", d.damping_max, lo=0.0, hi=1.0, unit="")
    sigma = c.number("damping_sigma", d.damping_sigma, lo=0.0, hi=1.0, unit="")
    null_gain = c.number("null_gain", d.null_gain, lo=0.0, hi=50.0, unit="1/s")
    scaling = c.string("time_scaling", d.time_scaling, choices=("cubic", "quintic"))
    discretization = c.string("discretization", d.discretization, choices=("midpoint", "euler"))
    c.finish()
    li = top.table("limits", required=False)
    margin = math.radians(li.number("joint_margin_deg", 1.0, lo=0.0, hi=20.0, unit="deg"))
    share = li.number("velocity_share", d.velocity_share, lo=0.0, hi=1.0, lo_open=True)
    ddq = li.number("ddq_max", d.ddq_max, lo=0.0, hi=1000.0, lo_open=True, unit="rad/s²")
    cond_slow = li.number("cond_slow", d.cond_slow, lo=1.0, hi=1e9, unit="")
    cond_stop = li.number("cond_stop", d.cond_stop, lo=1.0, hi=1e9, unit="")
    max_track_p = li.number(
        "max_tracking_position_m", d.max_tracking_position, lo=0.0, hi=1.0, lo_open=True, unit="m"
    )
    max_track_r = li.number(
        "max_tracking_rotation_rad", d.max_tracking_rotation, lo=0.0, hi=3.2, lo_open=True, unit="rad"
    )
    if cond_stop <= cond_slow:
        raise li.fail("cond_stop", cond_stop, f"must be above cond_slow = {cond_slow}")
    li.finish()
    ws = top.table("workspace", required=False)
    wmin = ws.vector("min", 3, list(d.workspace_min))
    wmax = ws.vector("max", 3, list(d.workspace_max))
    bad = np.nonzero(wmin >= wmax)[0]
    if bad.size:
        i = int(bad[0])
        raise ws.fail(f"max[{i}]", float(wmax[i]), f"must be above min[{i}] = {wmin[i]}")
    clearance = ws.number("clearance", d.clearance, lo=0.0, hi=0.1, unit="m")
    ws.finish()
    pl = top.table("plan", required=False)
    pmargin = math.radians(pl.number("min_joint_margin_deg", 2.0, lo=0.0, hi=45.0, unit="deg"))
    pe = pl.number("max_position_error", d.plan_max_position_error, lo=0.0, hi=1.0, lo_open=True, unit="m")
    re = pl.number("max_rotation_error", d.plan_max_rotation_error, lo=0.0, hi=3.0, lo_open=True, unit="rad")
    via = pl.number("max_via_points", d.plan_max_via_points, lo=1, hi=1024)
    if via != int(via):
        raise pl.fail("max_via_points", via, "must be a whole number in [1, 1024]")
    pl.finish()
    top.finish()
    return SupervisorConfig(
        source=file,
        rate_hz=rate,
        command_timeout=timeout,
        settle_time=settle,
        gripper_timeout=gripper_timeout,
        pause_ramp=pause_ramp,
        overrun=overrun,
        max_tracking_position=max_track_p,
        max_tracking_rotation=max_track_r,
        kp_rotation=kp_r,
        kp_translation=kp_t,
        damping_max=lam,
        damping_sigma=sigma,
        null_gain=null_gain,
        time_scaling=scaling,
        discretization=discretization,
        joint_margin=margin,
        velocity_share=share,
        ddq_max=ddq,
        cond_slow=cond_slow,
        cond_stop=cond_stop,
        workspace_min=(float(wmin[0]), float(wmin[1]), float(wmin[2])),
        workspace_max=(float(wmax[0]), float(wmax[1]), float(wmax[2])),
        clearance=clearance,
        plan_min_joint_margin=pmargin,
        plan_max_position_error=pe,
        plan_max_rotation_error=re,
        plan_max_via_points=int(via),
    )
