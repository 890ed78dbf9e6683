"""Teaching the scene: the cube's and the hole's poses from the tool poses a person guided the
released arm to (``myarm-hil teach``). Pure functions, SI units, poses in the world frame {s}.

The two taught poses are the inverses of how :mod:`~myarm_hil.supervisor.scene` derives the
task's tool poses, so that the plan of the taught scene puts the tool where the person did:

- *the grasp*: the tool where it grips the cube, ``T_s_ee = T_s_cube · T_cube_tool(yaw)``
  (:func:`~myarm_hil.supervisor.scene.grasp_pose`), so ``T_s_cube = T_s_ee · T_cube_tool(yaw)⁻¹``;
  of the cube's four turns about its axis (one cube), the one nearest the base scene's is written.
- *the hole's entry*: the tool holding the cube (as gripped at the grasp) with the centre of the
  cube's leading face on the hole's entry and the cube square in the hole: the task's place at
  depth 0 (:func:`tool_at_entry`, ``cube_in_hole(scene, 0, yaw) · T_cube_tool``). The insertion
  axis and the hole's turn about it come from the cube's orientation there (``R_hole_cube``);
  the channel is the line along that axis through the taught entry point, inside the base
  scene's box, and the hole's centre is written at the middle of it (anywhere on that segment
  gives the same channel).

The box, the table, the sizes and everything else stay the base scene's. A cube taught within
:data:`REST_HEIGHT` and :data:`REST_TILT` of lying flat on the table is put flat on it (a hand
cannot hold the tool to the tenth of a millimetre, and a cube a hair under the table would be
refused); the notes say by how much.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from myarm_hil import task
from myarm_hil.config import SceneConfig
from myarm_hil.errors import ArmError, ConfigError, PlanError
from myarm_hil.kinematics.lie import Array, exp3, inv_T, make_T, rot_z, rotation_angle
from myarm_hil.supervisor.scene import cube_in_hole

GRASP = "the grasp pose"
ENTRY = "the hole's entry pose"
# A taught cube this close to lying flat on the table is put on it [m, rad].
REST_HEIGHT = 0.005
REST_TILT = math.radians(5.0)
# A taught entry further than this from the base scene's box face is worth a note [m].
FACE_NOTE = 0.003
_TURNS = tuple(k * math.pi / 2 for k in range(4))  # the cube's and the square hole's symmetries


def T_cube_tool(scene: SceneConfig, yaw: float) -> Array:
    """The tool in the cube's frame at the grasp, turned by ``yaw`` [rad] about its axis."""
    return make_T(scene.R_cube_tool @ rot_z(yaw), scene.grasp_offset)


def tool_at_entry(scene: SceneConfig, grasp_yaw: float, place_yaw: float) -> Array:
    """T_s_ee at the hole's entry: holding the cube gripped at ``grasp_yaw`` [rad], turned by
    ``place_yaw`` [rad] in the hole, its leading face on the entry (the place at depth 0)."""
    return np.asarray(cube_in_hole(scene, 0.0, place_yaw) @ T_cube_tool(scene, grasp_yaw))


def _nearest(candidates: list[tuple[Array, float]], R_ref: Array) -> tuple[Array, float]:
    """The (T, yaw) whose rotation is nearest ``R_ref``."""
    return min(candidates, key=lambda c: rotation_angle(R_ref.T @ c[0][:3, :3]))


def cube_from_grasp(scene: SceneConfig, T_s_ee: Array) -> tuple[Array, float]:
    """(T_s_cube, grasp yaw [rad]) of the cube the tool grips at ``T_s_ee``: of its four turns,
    the one nearest the scene's cube orientation."""
    found = [(np.asarray(T_s_ee @ inv_T(T_cube_tool(scene, yaw))), yaw) for yaw in _TURNS]
    return _nearest(found, scene.T_s_cube[:3, :3])


def rest_on_table(scene: SceneConfig, T_s_cube: Array) -> tuple[Array, str | None]:
    """The cube put flat on the table when it is within :data:`REST_HEIGHT` of it and
    :data:`REST_TILT` of flat (its most vertical axis turned onto the vertical about its centre,
    its lowest face on the table), with a note saying by how much; else as it is, with a note
    when it floats above the table (under it, the scene loader refuses it)."""
    R, p = T_s_cube[:3, :3], T_s_cube[:3, 3]
    half = 0.5 * scene.cube_size
    k = int(np.argmax(np.abs(R[2, :])))
    u = R[:, k] * math.copysign(1.0, R[2, k])  # the cube axis nearest the vertical, upward
    tilt = math.acos(min(1.0, float(u[2])))
    gap = float(p[2] - np.abs(R[2, :]).sum() * half - scene.table_z)  # the lowest corner's height
    if tilt <= REST_TILT and abs(gap) <= REST_HEIGHT:
        w = np.cross(u, [0.0, 0.0, 1.0])
        s = float(np.linalg.norm(w))
        R_flat = exp3(w / s * math.atan2(s, float(u[2]))) @ R if s > 1e-12 else R
        T = make_T(R_flat, np.array([p[0], p[1], scene.table_z + half]))
        moved = (float(T[2, 3]) - float(p[2])) * 1000.0
        if abs(moved) < 0.05 and math.degrees(tilt) < 0.05:
            return T, None  # below what the note would show
        return T, (
            f"{GRASP}: the cube put flat on the table ({moved:+.1f} mm in height, "
            f"{math.degrees(tilt):.1f}° of tilt taken out)"
        )
    if gap > REST_HEIGHT:
        return T_s_cube, (
            f"{GRASP}: the cube's lowest corner is {gap * 1000:.1f} mm above the table "
            "(nothing holds it there: is the grasp right?)"
        )
    return T_s_cube, None


def chord(scene: SceneConfig, point: Array, axis: Array) -> tuple[float, float]:
    """(t_in, t_out) [m]: where the line ``point + t·axis`` enters and leaves the scene's box;
    PlanError at the hole's entry pose when it misses the box."""
    R_s_box, c_box = scene.T_s_box[:3, :3], scene.T_s_box[:3, 3]
    o, d, half = R_s_box.T @ (point - c_box), R_s_box.T @ axis, 0.5 * scene.box_size
    t_in, t_out = -math.inf, math.inf
    for oi, di, h in zip(o.tolist(), d.tolist(), half.tolist(), strict=True):
        if abs(di) < 1e-12:
            if abs(oi) > h:
                t_in, t_out = math.inf, -math.inf
            continue
        t1, t2 = (-h - oi) / di, (h - oi) / di
        t_in, t_out = max(t_in, min(t1, t2)), min(t_out, max(t1, t2))
    if not t_in < t_out:
        where = ", ".join(f"{x:.3f}" for x in point)
        raise PlanError(
            ENTRY,
            f"the line along the taught insertion axis through the taught entry point ({where}) m "
            "misses the box: the hole must go through the base scene's box",
        )
    return t_in, t_out


def hole_from_entry(scene: SceneConfig, grasp_yaw: float, T_s_ee: Array) -> tuple[Array, float]:
    """(T_s_hole, how far the taught entry point is in front of the box's entry face [m],
    negative inside it) from the tool at the hole's entry ``T_s_ee``, holding the cube gripped
    at ``grasp_yaw`` [rad]; the hole's turn about its axis, of the four, nearest the scene's.
    PlanError at the entry pose when the channel's line misses the box."""
    T_s_cube = T_s_ee @ inv_T(T_cube_tool(scene, grasp_yaw))
    R_cube, c_cube = T_s_cube[:3, :3], T_s_cube[:3, 3]
    # The cube in the hole is R_s_cube = R_s_hole · exp(axis·yaw) · R_hole_cube.
    found = [
        (make_T(R_cube @ scene.R_hole_cube.T @ exp3(-scene.hole_axis * yaw), np.zeros(3)), yaw)
        for yaw in _TURNS
    ]
    T_hole, _ = _nearest(found, scene.T_s_hole[:3, :3])
    a = T_hole[:3, :3] @ scene.hole_axis
    entry = c_cube + a * 0.5 * scene.cube_size  # the leading face's centre
    t_in, t_out = chord(scene, entry, a)
    T_hole[:3, 3] = entry + a * 0.5 * (t_in + t_out)
    return T_hole, t_in


@dataclass(frozen=True, eq=False)
class TaughtScene:
    """The base scene with the taught cube and hole (``scene``; its ``source`` the base's),
    the grasp yaw the person used [rad], and what was adjusted or is worth knowing (``notes``)."""

    scene: SceneConfig
    grasp_yaw: float
    notes: tuple[str, ...]


def teach_scene(base: SceneConfig, T_s_grasp: Array, T_s_entry: Array) -> TaughtScene:
    """The scene whose cube and hole put the task's grasp at ``T_s_grasp`` and its entry at
    ``T_s_entry`` (tool poses, 4×4); PlanError naming the taught pose that cannot give one."""
    T_cube, yaw = cube_from_grasp(base, T_s_grasp)
    T_cube, rest = rest_on_table(base, T_cube)
    T_hole, in_front = hole_from_entry(base, yaw, T_s_entry)
    notes = [rest] if rest else []
    if abs(in_front) > FACE_NOTE:
        where = "in front of" if in_front > 0 else "inside"
        notes.append(
            f"{ENTRY}: the cube's leading face was {abs(in_front) * 1000:.1f} mm {where} the box's "
            "face (the box is the base scene's: is it where the scene says?)"
        )
    scene = replace(base, T_s_cube=T_cube, T_s_hole=T_hole)
    return TaughtScene(scene, yaw, tuple(notes))


def taught_pose_at_fault(exc: ArmError) -> str:
    """Which taught pose an error of the written scene's loader or of the planner is about:
    :data:`GRASP`, :data:`ENTRY`, or a phrase for neither."""
    if isinstance(exc, ConfigError):
        key = exc.key.split(".")[0]
        return {"cube": GRASP, "hole": ENTRY}.get(key, "neither taught pose (the base scene)")
    if isinstance(exc, PlanError):
        if exc.where in (GRASP, ENTRY):
            return exc.where
        name = exc.where.split()[0] if exc.where else ""
        if name in task.STEP_NAMES and not task.step(name).joint_space:
            return ENTRY if task.step(name).by_hole else GRASP
        if exc.where == "hole":
            return ENTRY
    return "neither taught pose alone (the way from the start, home or between them)"
