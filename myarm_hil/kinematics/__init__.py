"""Pure kinematics: Lie-group maths (:mod:`.lie`), the arm model (:mod:`.arm`) and its inverse
kinematics (:mod:`.ik`)."""

from myarm_hil.kinematics.arm import (
    ArmModel,
    ChainPoint,
    condition_number,
    fk,
    fk_jacobian,
    joint_margin,
    link_points,
    space_jacobian,
)
from myarm_hil.kinematics.ik import IKResult, IKStatus, ik

__all__ = [
    "ArmModel",
    "ChainPoint",
    "IKResult",
    "IKStatus",
    "condition_number",
    "fk",
    "fk_jacobian",
    "ik",
    "joint_margin",
    "link_points",
    "space_jacobian",
]
