"""myarm-hil: driver and supervisor for the Elephant Robotics myArm 300 Pi.

See DESIGN.md for the architecture; ``myarm-hil --help`` for the command line.
"""

__version__ = "0.1.0"
