"""Screw axes from joint frames and back: the maths of URDF in and out (pure functions, SI).

A URDF places each revolute joint by a frame (its pose in the parent link at q = 0) and an axis
in that frame; the PoE model needs the space-frame screw S = [ω; v] with ω = R · axis and
v = −ω × p (R, p: the joint frame's pose in the base frame at q = 0). Back the other way, a
screw fixes only a line: :func:`axis_points` chooses the point on each line where a joint frame
looks right in a viewer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from myarm_hil.errors import KinematicsError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array


@dataclass(frozen=True, eq=False)
class JointFrame:
    """A revolute joint at q = 0: ``T_s_joint`` (4×4) its frame in the base frame {s} [m],
    ``axis`` (3,) its rotation axis in that frame (any length but zero)."""

    name: str
    T_s_joint: Array
    axis: Array


def screw_axes(frames: Sequence[JointFrame]) -> Array:
    """(6, n) space-frame screw axes, rows [ω; v]: ω = R · axis/|axis|, v = −ω × p."""
    cols = []
    for f in frames:
        norm = float(np.linalg.norm(f.axis))
        if not norm > 1e-12:
            raise KinematicsError(f"joint {f.name!r} has a zero axis")
        w = f.T_s_joint[:3, :3] @ (np.asarray(f.axis, dtype=np.float64) / norm)
        w = w / np.linalg.norm(w)  # R is a rotation up to rounding: keep |ω| = 1 exactly enough
        cols.append(np.concatenate((w, -np.cross(w, f.T_s_joint[:3, 3]))))
    return np.array(cols, dtype=np.float64).reshape(-1, 6).T


def pitch(S: Array) -> Array:
    """Per screw (6, n), ω · v: zero for a pure rotation about a line [m/rad]."""
    return np.asarray(np.einsum("ij,ij->j", S[:3], S[3:]))


def axis_points(model: ArmModel) -> Array:
    """(n, 3) [m]: on each joint's axis (at q = 0), the point nearest the first chain point that
    joint moves (the tool point when no chain point is past it): a joint drawn there sits at the
    start of the link it turns, so links drawn between consecutive points follow the arm's centre
    line. Needs unit-ω screws (revolute joints)."""
    S = model.screw_axes
    anchors = [(c.joints, c.p0) for c in model.chain] + [(model.n, model.M[:3, 3])]
    out = np.zeros((model.n, 3))
    for i in range(model.n):
        w, v = S[:3, i], S[3:, i]
        on_axis = np.cross(w, v)  # the point of the line nearest the origin, for v = −ω × p
        ref = next(p0 for joints, p0 in anchors if joints > i)
        out[i] = on_axis + w * float(w @ (ref - on_axis))
    return out
