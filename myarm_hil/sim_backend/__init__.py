"""Backends without hardware: the in-process kinematic simulator (and, later, the emulator)."""
