"""Task frames (cube, box, hole, table) and the waypoints derived from them.

Nothing here is typed in: every waypoint follows from the scene file. The cube is attached
rigidly at the grasp, ``T_ee_cube = T_s_ee(grasp)⁻¹ · T_s_cube``, so the tool pose that puts the
cube on a goal pose is ``T_s_cube_goal · T_ee_cube⁻¹``.

Depth convention: ``depth`` is how far the cube's leading face is past the hole's entry face
along the insertion axis [m], the entry face being the box face the axis line through the hole
centre crosses first (:func:`channel`): 0 at the entrance, the cube size when centred in a
channel as long as the cube (the task's nominal goal), negative in front of the hole.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from myarm_hil.config import SceneConfig
from myarm_hil.errors import PlanError
from myarm_hil.kinematics.lie import Array, exp3, inv_T, make_T, rot_z

Mask = NDArray[np.bool_]


def insertion_axis(scene: SceneConfig) -> Array:
    """Unit insertion direction in the world frame."""
    return np.asarray(scene.T_s_hole[:3, :3] @ scene.hole_axis, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Channel:
    """The hole's channel: the insertion axis line through the hole centre, from the box face
    it enters by to the face it leaves by (world frame, m)."""

    axis: Array  # unit insertion direction
    entry: Array  # where the line enters the box
    exit: Array  # where it leaves it
    length: float  # |exit − entry| [m]
    normal: Array  # the entry face's unit normal, pointing into the box

    @property
    def midpoint(self) -> Array:
        return np.asarray(0.5 * (self.entry + self.exit))


# A hole centre this close to the box's surface [m] is on it (and its channel may be empty).
_ON_FACE = 1e-9


def channel(scene: SceneConfig) -> Channel:
    """The channel as the segment of the insertion axis inside the box: a slab intersection of
    the line through the hole centre with the box's three pairs of faces, in the box frame.

    Raises PlanError when the hole centre is outside the box (the scene loader refuses such a
    scene; one made in code may still have it, e.g. a box moved without its hole)."""
    a = insertion_axis(scene)
    R_s_box, c_box = scene.T_s_box[:3, :3], scene.T_s_box[:3, 3]
    origin = R_s_box.T @ (scene.T_s_hole[:3, 3] - c_box)
    d = R_s_box.T @ a
    half = 0.5 * scene.box_size
    t_in, t_out = -math.inf, math.inf
    normal = np.zeros(3)
    for i, (o, di, h) in enumerate(zip(origin.tolist(), d.tolist(), half.tolist(), strict=True)):
        if abs(di) < 1e-12:  # parallel to this pair of faces: inside the slab or never
            if abs(o) > h:
                t_in, t_out = math.inf, -math.inf
            continue
        t1, t2 = (-h - o) / di, (h - o) / di
        if min(t1, t2) > t_in:  # the entry face so far: its normal points along the axis's side
            t_in, normal = min(t1, t2), math.copysign(1.0, di) * R_s_box[:, i]
        t_out = min(t_out, max(t1, t2))
    centre = scene.T_s_hole[:3, 3]
    if not t_in - _ON_FACE <= 0.0 <= t_out + _ON_FACE:
        where = ", ".join(f"{x:.3f}" for x in centre)
        raise PlanError(
            "hole", f"its centre ({where}) m is outside the box: the hole must go through the box"
        )
    return Channel(a, centre + t_in * a, centre + t_out * a, t_out - t_in, normal)


def centred_depth(scene: SceneConfig) -> float:
    """The depth [m] that puts the cube centre on the channel's midpoint (the task's nominal goal)."""
    return 0.5 * channel(scene).length + 0.5 * scene.cube_size


def grasp_pose(scene: SceneConfig, yaw: float) -> Array:
    """Tool pose at the grasp, rotated by ``yaw`` [rad] about the tool axis."""
    T_cube_tool = make_T(scene.R_cube_tool @ rot_z(yaw), scene.grasp_offset)
    return np.asarray(scene.T_s_cube @ T_cube_tool)


def clear_depth(scene: SceneConfig, place_yaw: float, gap: float, ch: Channel | None = None) -> float:
    """The depth [m] (negative) at which the cube, turned by ``place_yaw`` [rad], is ``gap`` [m]
    in front of the entry face's plane at its nearest corner. For a channel square to the face
    that is ``-gap``; for an angled one the cube's leading face is not parallel to the box face,
    and one corner of it leads."""
    ch = channel(scene) if ch is None else ch
    R = cube_in_hole(scene, 0.0, place_yaw, ch)[:3, :3]
    lead = float((cube_points(scene.cube_size, per_edge=2) @ R.T @ ch.normal).max())
    # Corner k at depth D is at (D − size/2)·(a·n) + (R x_k)·n past the face plane; solve for −gap.
    return (-gap - lead) / float(ch.axis @ ch.normal) + 0.5 * scene.cube_size


def cube_in_hole(scene: SceneConfig, depth: float, place_yaw: float, ch: Channel | None = None) -> Array:
    """Cube pose with its leading face ``depth`` [m] past the entry face, turned by ``place_yaw``
    [rad] about the insertion axis (one of the cube's 90° symmetries in a square hole); ``ch``:
    the scene's :func:`channel`, when the caller has it."""
    ch = channel(scene) if ch is None else ch
    a = ch.axis
    centre = ch.entry + a * (depth - 0.5 * scene.cube_size)
    R = exp3(a * place_yaw) @ scene.T_s_hole[:3, :3] @ scene.R_hole_cube
    return make_T(R, centre)


@dataclass(frozen=True, eq=False)
class TaskPoses:
    """Every waypoint of the task for one choice of yaws and depth (tool poses in {s})."""

    grasp_yaw: float
    place_yaw: float
    depth: float
    T_ee_cube: Array
    T_s_cube_goal: Array
    T_s_cube_semi: Array
    tool: dict[str, Array]


def task_poses(scene: SceneConfig, grasp_yaw: float, place_yaw: float, depth: float) -> TaskPoses:
    """Derive the waypoints (hover … retreat) from the scene for the given choices."""
    T_grasp = grasp_pose(scene, grasp_yaw)
    T_ee_cube = inv_T(T_grasp) @ scene.T_s_cube
    T_cube_ee = inv_T(T_ee_cube)
    a = insertion_axis(scene)
    up = np.array([0.0, 0.0, 1.0])

    def shifted(T: Array, d: Array) -> Array:
        out = T.copy()
        out[:3, 3] += d
        return out

    ch = channel(scene)  # once: the three poses below all need it
    T_cube_goal = cube_in_hole(scene, depth, place_yaw, ch)
    semi = clear_depth(scene, place_yaw, scene.semi_final_standoff, ch)
    T_cube_semi = cube_in_hole(scene, semi, place_yaw, ch)
    T_semi = T_cube_semi @ T_cube_ee
    T_place = T_cube_goal @ T_cube_ee
    tool = {
        "hover": shifted(T_grasp, up * scene.hover_height),
        "pregrasp": shifted(T_grasp, up * scene.pregrasp_height),
        "grasp": T_grasp,
        "lift": shifted(T_grasp, up * scene.lift),
        "depart": shifted(T_semi, -a * scene.depart_distance),
        "semi_final": T_semi,
        "place": T_place,
        "retreat": shifted(T_place, -a * scene.retreat),
    }
    return TaskPoses(grasp_yaw, place_yaw, depth, T_ee_cube, T_cube_goal, T_cube_semi, tool)


# ------------------------------------------------------------------------- keep-out geometry


def cube_points(size: float, per_edge: int = 3) -> Array:
    """Points on the surface of a cube of edge ``size`` centred at the origin (its frame)."""
    g = np.linspace(-0.5, 0.5, per_edge) * size
    grid = np.array(list(itertools.product(g, g, g)))
    out: Array = grid[np.max(np.abs(grid), axis=1) >= 0.5 * size - 1e-12]
    return out


def _gap(local: Array, half: Array) -> Array:
    """Distance [m] of points in a box's frame (k, 3) to the box of half-extents ``half``."""
    outside = np.maximum(abs(local) - half, 0.0)
    d: Array = np.sqrt(np.einsum("ij,ij->i", outside, outside))
    return d


def _touches(d: Array, inflate: Array | float) -> Mask:
    """Balls of radius ``inflate`` at distance d that touch the box (inside or on it included)."""
    return np.asarray((d < inflate) | (d <= 0.0))


def off_axis(local: Array, axis: Array) -> Array:
    """Largest coordinate across the channel axis of points in the hole's frame (k, 3)."""
    across = local - (local @ axis)[:, None] * axis
    off: Array = abs(across).max(axis=1)
    return off


def box_distance(T_s_box: Array, size: Array, pts: Array) -> Array:
    """Distance [m] from each point (k, 3) to the box (0 inside)."""
    return _gap((pts - T_s_box[:3, 3]) @ T_s_box[:3, :3], 0.5 * size)


def in_box(T_s_box: Array, size: Array, pts: Array, inflate: Array | float) -> Mask:
    """Mask of points (k, 3) closer than ``inflate`` [m] (one value, or one per point) to the
    box, or inside it or on its surface: balls of that radius that touch the box."""
    return _touches(box_distance(T_s_box, size, pts), inflate)


def in_channel(scene: SceneConfig, pts: Array, radius: Array | float, tol: float = 1e-3) -> Mask:
    """Mask of points whose ball of ``radius`` fits in the hole's square channel (± tol)."""
    local = (pts - scene.T_s_hole[:3, 3]) @ scene.T_s_hole[:3, :3]
    # The channel is a square prism along the axis: |x| and |z| (hole frame) within half the size.
    lim = (0.5 * scene.hole_size + tol + 1e-12) - np.asarray(radius)
    return np.asarray(off_axis(local, scene.hole_axis) <= lim)


@dataclass(frozen=True, eq=False)
class KeepOut:
    """:func:`in_box` and :func:`in_channel` for one scene with their constants precomputed, for
    the safety layer's per-tick check: one product takes the points into the box frame and the
    hole frame at once. tests/test_safety.py checks it against the two functions."""

    R: Array  # (3, 6): [R_s_box | R_s_hole], points (k, 3) @ R − offset → box- and hole-frame coordinates
    offset: Array  # (6,)
    half_box: Array  # (3,)
    axis: Array  # the hole's insertion axis, hole frame
    channel_half: float  # half the hole size plus the tolerance

    @staticmethod
    def build(scene: SceneConfig, tol: float = 1e-3) -> KeepOut:
        R = np.concatenate((scene.T_s_box[:3, :3], scene.T_s_hole[:3, :3]), axis=1)
        offset = np.concatenate(
            (scene.T_s_box[:3, 3] @ scene.T_s_box[:3, :3], scene.T_s_hole[:3, 3] @ scene.T_s_hole[:3, :3])
        )
        return KeepOut(R, offset, 0.5 * scene.box_size, scene.hole_axis, 0.5 * scene.hole_size + tol + 1e-12)

    def inside(self, pts: Array, inflate: Array | float, channel_radius: Array | float | None) -> Mask:
        """in_box(pts, inflate), less the points in the channel (in_channel with ``channel_radius``)
        when that is given."""
        local = pts @ self.R - self.offset
        mask = _touches(_gap(local[:, :3], self.half_box), inflate)
        if channel_radius is None or not mask.any():
            return mask
        in_channel = off_axis(local[:, 3:], self.axis) <= self.channel_half - np.asarray(channel_radius)
        return np.asarray(mask & ~in_channel)


# ------------------------------------------------------------------------- the achieved insertion

# How far short of ``min_insertion_depth`` a measured depth may be [m]: the cube follows the
# tool, which tracks its reference to well under this, so a plan at the minimum is not refused.
DEPTH_TOLERANCE = 1e-4


@dataclass(frozen=True)
class Insertion:
    """Where a cube pose is in the channel (see :func:`measure_insertion`)."""

    depth: float  # how far the cube's leading point is past the entry face, along the axis [m]
    in_channel: bool  # across the axis within the channel (± tol), leading face in the box


def measure_insertion(scene: SceneConfig, T_s_cube: Array, tol: float = 1e-3) -> Insertion:
    """The insertion a cube at ``T_s_cube`` has achieved: the depth of its corner furthest along
    the axis past the channel's entry point (for a cube square to the axis, its leading face),
    and whether it is in the channel: every corner within the square section and the leading
    face past the entry and not past the exit (both ± ``tol`` [m])."""
    ch = channel(scene)
    corners = cube_points(scene.cube_size, per_edge=2) @ T_s_cube[:3, :3].T + T_s_cube[:3, 3]
    depth = float(((corners - ch.entry) @ ch.axis).max())
    across = bool(in_channel(scene, corners, 0.0, tol).all())
    return Insertion(depth, across and 0.0 < depth <= ch.length + tol)


def insertion_shortfall(scene: SceneConfig, achieved: Insertion) -> str | None:
    """Why ``achieved`` does not meet the scene's insertion rule (at least
    ``min_insertion_depth``, less :data:`DEPTH_TOLERANCE`, and in the channel), or None."""
    depth_mm, min_mm = achieved.depth * 1000, scene.min_insertion_depth * 1000
    if not achieved.in_channel:
        return f"cube not in the hole's channel (leading face {depth_mm:.1f} mm past the entry face)"
    if achieved.depth < scene.min_insertion_depth - DEPTH_TOLERANCE:
        return f"insertion depth {depth_mm:.1f} mm, below min_insertion_depth {min_mm:.1f} mm"
    return None
