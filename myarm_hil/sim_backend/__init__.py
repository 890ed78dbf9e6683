"""Backends without hardware: the kinematic simulator (``sim://``), the myArm firmware emulator
and the Damiao motor emulator."""
