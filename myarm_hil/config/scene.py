"""The scene file → :class:`SceneConfig`: the table, the cube, the box and its hole, the grasp,
the task's motion distances and its segment durations (SI: m, rad, s; ``_deg`` keys in degrees).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from myarm_hil.config.reader import DEFAULT_SCENE, Num, Table, field_defaults, read_toml
from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.lie import Array, R_to_rpy, make_T, rpy_to_R
from myarm_hil.task import STEP_NAMES

# Nominal segment durations [s], by step; the planner stretches any that would ask too much speed.
_DURATIONS = {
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


@dataclass(frozen=True, eq=False, kw_only=True)
class SceneConfig:
    """The task scene, SI units, poses in the world (= robot base) frame {s}.

    ``insertion_depth`` is how far the cube's leading face goes past the hole's entry face
    [m]; None means "auto": the deepest the arm reaches with ``insertion_margin`` of joint
    margin. ``grasp_yaw`` / ``place_yaw`` [rad] pick the tool's rotation about its axis among
    the cube's 90° symmetries; None means "auto": the largest joint margin. The defaults are
    the ones a scene file may leave out.
    """

    source: str
    table_z: float = 0.0
    cube_size: float
    T_s_cube: Array
    T_s_box: Array
    box_size: Array
    T_s_hole: Array
    hole_size: float
    hole_axis: Array = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))
    R_hole_cube: Array = field(default_factory=lambda: rpy_to_R(*np.radians([90.0, 0.0, 0.0])))
    grasp_offset: Array = field(default_factory=lambda: np.array([0.0, 0.0, 0.005]))
    R_cube_tool: Array = field(default_factory=lambda: rpy_to_R(*np.radians([180.0, 0.0, 0.0])))
    grasp_yaw: float | None = None
    grasp_tolerance: float = 0.003
    hover_height: float = 0.12
    pregrasp_height: float = 0.04
    lift: float = 0.12
    depart_distance: float = 0.04
    # The report's 0 puts the cube's face on the box's, inside the keep-out clearance.
    semi_final_standoff: float = 0.005
    insertion_depth: float | None = None
    min_insertion_depth: float = 0.01
    insertion_margin: float = math.radians(2.0)
    retreat: float = 0.06
    place_yaw: float | None = None
    durations: dict[str, float] = field(default_factory=lambda: dict(_DURATIONS))


_TABLE_Z = Num("z", -1.0, 1.0, unit="m")
_CUBE_SIZE = Num("size", 0.005, 0.2, lo_open=True, unit="m")
_HOLE_SIZE = Num("size", 0.0, 0.5, lo_open=True, unit="m")
_TOLERANCE = Num("tolerance", 0.0, 0.02, lo_open=True, unit="m")
_MOTION = {
    "hover_height": Num("hover_height", 0.0, 0.5, unit="m"),
    "pregrasp_height": Num("pregrasp_height", 0.0, 0.3, unit="m"),
    "lift": Num("lift", 0.0, 0.5, lo_open=True, unit="m"),
    "depart_distance": Num("depart_distance", 0.0, 0.3, unit="m"),
    "semi_final_standoff": Num("semi_final_standoff", 0.0, 0.2, unit="m"),
    "min_insertion_depth": Num("min_insertion_depth", 0.0, 1.0, unit="m"),
    "insertion_margin": Num("insertion_margin_deg", 0.0, 45.0, unit="deg"),
    "retreat": Num("retreat", 0.0, 0.3, unit="m"),
}
_INSERTION_DEPTH = Num("insertion_depth", 0.0, 1.0, unit="m")
_DURATION = (0.05, 600.0)  # the bounds of every segment's duration [s]


def load_scene(path: str | Path = DEFAULT_SCENE) -> SceneConfig:
    """Read a scene file into a :class:`SceneConfig`.

    Raises ConfigError naming the file, the key, the value and what is allowed.
    """
    file, top = read_toml(path, "scene")
    d = field_defaults(SceneConfig)
    table = top.table("table")
    table_z = table.num(_TABLE_Z, d["table_z"])
    table.finish()
    cube = _cube(top.table("cube"))
    fields = {
        **cube,
        **_box(top.table("box")),
        **_hole(top.table("hole"), cube["cube_size"], d),
        **_grasp(top.table("grasp"), d),
        **_motion(top.table("motion"), d),
        "durations": _timing(top.table("timing", required=False), d["durations"]),
    }
    top.finish()
    _refuse_overlaps(file, table_z, fields)
    return SceneConfig(source=file, table_z=table_z, **fields)


# Objects may touch (the cube rests on the table); deeper than this [m] they overlap.
_OVERLAP_TOL = 1e-6


def _refuse_overlaps(file: str, table_z: float, f: dict[str, Any]) -> None:
    """The cube and the box apart and both on or above the table, and the hole's centre in the
    box (its channel is the axis line through that centre inside the box).

    Raises ConfigError naming both objects and by how much [mm] they overlap."""
    cube_half = np.full(3, 0.5 * f["cube_size"])
    objects = {"cube": (f["T_s_cube"], cube_half), "box": (f["T_s_box"], 0.5 * f["box_size"])}
    for name, (T, half) in objects.items():
        below = table_z - _lowest(T, half)
        if below > _OVERLAP_TOL:
            raise ConfigError(
                file,
                f"{name}.position",
                T[:3, 3].tolist(),
                f"the {name} is {below * 1000:.1f} mm under the table "
                f"(z = {table_z} m): the objects must not overlap",
            )
    depth = _obb_overlap(*objects["cube"], *objects["box"])
    if depth > _OVERLAP_TOL:
        raise ConfigError(
            file,
            "cube.position",
            f["T_s_cube"][:3, 3].tolist(),
            f"the cube overlaps the box by {depth * 1000:.1f} mm: the objects must not overlap",
        )
    T_s_box, c_hole = f["T_s_box"], f["T_s_hole"][:3, 3]
    if np.any(np.abs(T_s_box[:3, :3].T @ (c_hole - T_s_box[:3, 3])) > 0.5 * f["box_size"] + _OVERLAP_TOL):
        raise ConfigError(
            file, "hole.position", c_hole.tolist(), "must be inside the box (the hole goes through it)"
        )


def _lowest(T: Array, half: Array) -> float:
    """The lowest z [m] of a box of half-extents ``half`` at pose T."""
    return float(T[2, 3] - np.abs(T[2, :3]) @ half)


def _obb_overlap(T_a: Array, half_a: Array, T_b: Array, half_b: Array) -> float:
    """How deep two oriented boxes overlap [m]: the smallest overlap of their projections on the
    separating-axis candidates (both boxes' face normals and their cross products); ≤ 0 apart."""
    A, B = T_a[:3, :3], T_b[:3, :3]
    axes = [*A.T, *B.T, *(np.cross(a, b) for a in A.T for b in B.T)]
    d = T_b[:3, 3] - T_a[:3, 3]
    depth = math.inf
    for axis in axes:
        n = float(np.linalg.norm(axis))
        if n < 1e-9:  # parallel edges: the face normals already cover this direction
            continue
        u = axis / n
        reach = np.abs(A.T @ u) @ half_a + np.abs(B.T @ u) @ half_b
        depth = min(depth, float(reach - abs(d @ u)))
    return depth


def _pose(t: Table) -> Array:
    """``position`` [m] and ``rpy_deg`` (none where left out) as a 4×4 pose."""
    return make_T(t.rotation("rpy_deg", np.eye(3)), t.vector("position", 3))


def _cube(cube: Table) -> dict[str, Any]:
    out = {"cube_size": cube.num(_CUBE_SIZE), "T_s_cube": _pose(cube)}
    cube.finish()
    return out


def _box(box: Table) -> dict[str, Any]:
    box_size = box.vector("size", 3)
    for i, x in enumerate(box_size):
        if not 0.0 < x <= 2.0:
            raise box.fail(f"size[{i}]", float(x), "must be in (0, 2] m")
    out = {"box_size": box_size, "T_s_box": _pose(box)}
    box.finish()
    return out


def _hole(hole: Table, cube_size: float, d: dict[str, Any]) -> dict[str, Any]:
    T_s_hole = _pose(hole)
    hole_size = hole.num(_HOLE_SIZE)
    if hole_size < cube_size - 1e-9:
        raise hole.fail("size", hole_size, f"must be at least the cube size {cube_size} m")
    axis = hole.vector("axis", 3, d["hole_axis"])
    if abs(float(np.linalg.norm(axis)) - 1.0) > 1e-6:
        raise hole.fail("axis", axis.tolist(), "must be a unit vector (insertion direction, hole frame)")
    R_hole_cube = hole.rotation("cube_rpy_deg", d["R_hole_cube"])
    hole.finish()
    return {"T_s_hole": T_s_hole, "hole_size": hole_size, "hole_axis": axis, "R_hole_cube": R_hole_cube}


def _grasp(grasp: Table, d: dict[str, Any]) -> dict[str, Any]:
    out = {
        "grasp_offset": grasp.vector("offset", 3, d["grasp_offset"]),
        "R_cube_tool": grasp.rotation("tool_rpy_deg", d["R_cube_tool"]),
        "grasp_yaw": _yaw(grasp, "yaw_deg", d["grasp_yaw"]),
        "grasp_tolerance": grasp.num(_TOLERANCE, d["grasp_tolerance"]),
    }
    grasp.finish()
    return out


def _motion(mo: Table, d: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = mo.nums(_MOTION, d)
    hover, pregrasp = out["hover_height"], out["pregrasp_height"]
    if pregrasp > hover:
        raise mo.fail("pregrasp_height", pregrasp, f"must not exceed hover_height = {hover} m")
    depth = mo.auto_or_number(_INSERTION_DEPTH, d["insertion_depth"])
    min_depth = out["min_insertion_depth"]
    if depth is not None and depth < min_depth:
        raise mo.fail("insertion_depth", depth, f"must be at least min_insertion_depth = {min_depth} m")
    out["insertion_depth"] = depth
    out["place_yaw"] = _yaw(mo, "place_yaw_deg", d["place_yaw"])
    mo.finish()
    return out


def _timing(timing: Table, defaults: dict[str, float]) -> dict[str, float]:
    lo, hi = _DURATION
    durations = {k: timing.number(k, defaults[k], lo=lo, hi=hi, unit="s") for k in STEP_NAMES}
    timing.finish()
    return durations


def _yaw(t: Table, name: str, default: float | None) -> float | None:
    """``"auto"`` (None) or one of the cube's symmetries 0, 90, 180, 270 [deg], in radians."""
    if t.absent(name):
        return default
    value = t.raw(name)
    if value == "auto":
        return None
    if isinstance(value, bool) or value not in (0, 90, 180, 270):
        raise t.fail(name, value, 'must be "auto" or one of 0, 90, 180, 270 (the cube\'s symmetries)')
    return math.radians(float(value))


# ------------------------------------------------------------------------- writing poses back

_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_.-]+)\s*\]\s*(#.*)?$")
_POSE_KEY = re.compile(r"^(\s*)(position|rpy_deg)(\s*=\s*)(.*)$")
_ONE_LINE = re.compile(r"^\[[^\[\]]*\](\s*#.*)?\s*$")


def pose_lines(T: Array) -> dict[str, str]:
    """A pose's ``position`` [m] and ``rpy_deg`` as a scene file writes them (to the micrometre
    and the ten-thousandth of a degree)."""
    rpy = np.degrees(R_to_rpy(T[:3, :3]))
    return {
        "position": "[" + ", ".join(f"{round(float(x), 6) + 0.0:.6f}" for x in T[:3, 3]) + "]",
        "rpy_deg": "[" + ", ".join(f"{round(float(x), 4) + 0.0:.4f}" for x in rpy) + "]",
    }


def with_poses(text: str, file: str, poses: dict[str, Array]) -> str:
    """The scene file's ``text`` with the ``position`` and ``rpy_deg`` of each table named in
    ``poses`` (e.g. ``cube``, ``hole``: a 4×4 pose each) written anew, everything else (other
    keys, comments, order) as it was; ``rpy_deg`` is added after ``position`` where the table
    has none. ConfigError naming ``file`` and the key when a table or its ``position`` is missing
    or a pose key is not written on one line."""
    lines = text.splitlines()
    table = ""
    seen: dict[str, set[str]] = {name: set() for name in poses}
    position_at: dict[str, int] = {}
    for i, line in enumerate(lines):
        header = _HEADER.match(line)
        if header:
            table = header.group(1)
            continue
        key = _POSE_KEY.match(line)
        if table not in poses or key is None:
            continue
        indent, name, eq, value = key.groups()
        one = _ONE_LINE.match(value)
        if one is None:
            raise ConfigError(
                file, f"{table}.{name}", value, "teach rewrites it: write it on one line, [x, y, z]"
            )
        lines[i] = f"{indent}{name}{eq}{pose_lines(poses[table])[name]}{one.group(1) or ''}"
        seen[table].add(name)
        if name == "position":
            position_at[table] = i
    for name in poses:
        if "position" not in seen[name]:
            raise ConfigError(file, f"{name}.position", "<missing>", "teach writes the taught pose there")
    for name in sorted(position_at, key=position_at.__getitem__, reverse=True):
        if "rpy_deg" not in seen[name]:
            lines.insert(position_at[name] + 1, f"rpy_deg = {pose_lines(poses[name])['rpy_deg']}")
    return "\n".join(lines) + "\n"
