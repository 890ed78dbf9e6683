"""myarm-hil: driver and supervisor for the Elephant Robotics myArm 300 Pi (7 joints).

It plans and runs a pick-and-place task (PoE kinematics, Newton–Raphson IK, SE(3) screw
trajectories, a task-space velocity controller, an FSM), and every command passes a safety layer
before it reaches a backend: the real arm over its serial protocol, an arm of Damiao CAN motors,
the firmware emulator or the in-process simulator. ``myarm-hil --help`` lists the commands; in the
source tree, README.md says how to use them and docs/design.md how the package is built.
"""

__version__ = "0.1.0"
