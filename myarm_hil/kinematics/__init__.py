"""Pure kinematics: Lie-group maths (:mod:`.lie`) and the arm model (:mod:`.arm`)."""

from myarm_hil.kinematics.arm import (
    ArmModel,
    ChainPoint,
    IKResult,
    IKStatus,
    condition_number,
    fk,
    fk_jacobian,
    ik,
    joint_margin,
    link_points,
    space_jacobian,
)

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
