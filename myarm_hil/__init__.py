"""myarm-hil: driver and supervisor for the Elephant Robotics myArm 300 Pi (7 joints).

It plans and runs a pick-and-place task (PoE kinematics, Newton–Raphson IK, SE(3) screw
trajectories, a task-space velocity controller, an FSM), and every command passes a safety layer
before it reaches a backend: the real arm over its serial protocol, an arm of Damiao CAN motors,
the firmware emulator or the in-process simulator. ``myarm-hil --help`` lists the commands; in the
source tree, README.md says how to use them and docs/design.md how the package is built. From
Python: ``with myarm_hil.Arm("sim://") as arm: arm.move_j(q)`` (:mod:`myarm_hil.api`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"
__all__ = ["Arm", "MotionFailed", "__version__"]

if TYPE_CHECKING:
    from myarm_hil.api import Arm, MotionFailed


def __getattr__(name: str) -> Any:
    # The Python API on first use: ``import myarm_hil.cli`` (and every submodule) stays light.
    if name in ("Arm", "MotionFailed"):
        from myarm_hil import api

        return getattr(api, name)
    raise AttributeError(f"module 'myarm_hil' has no attribute {name!r}")
