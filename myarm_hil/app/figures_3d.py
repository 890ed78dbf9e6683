"""The 3D figure of ``run --plots``: the tool's path in the scene, the waypoints labelled where
they cover the least (matplotlib's mplot3d, drawn off-screen like the others)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from myarm_hil.config import SceneConfig
from myarm_hil.kinematics.lie import Array
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.records import TickRecord
from myarm_hil.supervisor.scene import channel

# Waypoints closer than this share one label ("hover = lift") [m].
_SAME_POINT = 1e-3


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
    ch, R = channel(scene), scene.T_s_hole[:3, :3]
    entry = square @ R.T + ch.entry
    exit_ = square @ R.T + ch.exit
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


def path_3d(fig: Any, records: Sequence[TickRecord], plan: Plan, scene: SceneConfig | None) -> None:
    """The tool's desired and actual paths, the waypoints (labelled) and, with ``scene``, the
    table, the box, its hole and the cube, in equal axes on ``fig``."""
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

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
        lo, hi = _draw_scene(ax, scene, records, pts, handles)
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


def _draw_scene(
    ax: Any, scene: SceneConfig, records: Sequence[TickRecord], pts: list[Array], handles: list[Any]
) -> tuple[Array, Array]:
    """The table, the box with its hole and the cube at the start and the end, painted back to
    front; their keys go into ``handles``. The axis limits, around ``pts`` and the scene."""
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection  # type: ignore[import-untyped]

    cubes = (
        ("cube at the start", records[0].T_s_cube, "#f2b482", 0.45),
        ("cube at the end", records[-1].T_s_cube, "#d9661f", 0.8),
    )
    box = _box_faces(scene.T_s_box, scene.box_size)
    entry, exit_ = _hole_squares(scene)
    cube_faces = (np.concatenate(_box_faces(T, np.full(3, scene.cube_size))) for _, T, _, _ in cubes)
    lo, hi = _limits(np.concatenate([*pts, np.concatenate(box), *cube_faces]), scene.table_z)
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
    ax.add_collection3d(Poly3DCollection(faces, facecolor="#7fa7c9", alpha=0.22, lw=0, label="box", zorder=2))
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
    return lo, hi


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

    groups = _waypoint_groups(plan)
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
            ann = _annotate(ax, " = ".join(names), xy, r, a)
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


def _waypoint_groups(plan: Plan) -> list[tuple[list[str], Array]]:
    """The waypoints' names grouped by where they are (closer than ``_SAME_POINT``), with it."""
    groups: list[tuple[list[str], Array]] = []
    for w in plan.waypoints:
        p = w.T[:3, 3]
        for names, g in groups:
            if float(np.linalg.norm(p - g)) < _SAME_POINT:
                names.append(w.name)
                break
        else:
            groups.append(([w.name], p))
    return groups


def _annotate(ax: Any, text: str, xy: Array, r: float, a: float) -> Any:
    """A label ``r`` points from ``xy`` in direction ``a`` [deg], with a leader line when far."""
    dx, dy = r * math.cos(math.radians(a)), r * math.sin(math.radians(a))
    ha = "left" if dx > 1e-6 else "right" if dx < -1e-6 else "center"
    va = "bottom" if dy > 1e-6 else "top" if dy < -1e-6 else "center"
    ann = ax.annotate(
        text,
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
    return ann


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
