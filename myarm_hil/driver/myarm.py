"""MyArm: a typed client for the myArm 300 Pi base controller, in SI units (rad, rad/s).

Every query returns a value or raises (``LinkTimeout``, ``ProtocolError``); nothing returns -1
or None. Motion commands are written without waiting: the firmware's acknowledgement, if it
sends one, is drained by the next query.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from myarm_hil.driver import protocol as p
from myarm_hil.driver.link import SerialLink
from myarm_hil.driver.protocol import Command
from myarm_hil.kinematics.lie import Array


@dataclass(frozen=True)
class ServoHealth:
    """Per-servo readings: voltage [V], temperature [°C], status bits (0 = healthy)."""

    voltages: tuple[float, ...]
    temperatures: tuple[int, ...]
    status: tuple[int, ...]

    @property
    def healthy(self) -> bool:
        return not any(self.status)


class MyArm:
    """The controller's commands as typed methods. ``link`` must be open."""

    def __init__(self, link: SerialLink) -> None:
        self.link = link

    def _query(self, data: bytes, cmd: Command, retries: int | None = None) -> bytes:
        return self.link.request(data, cmd, retries=retries).payload

    def _ask(self, cmd: Command, retries: int | None = None) -> bytes:
        return self._query(p.encode_query(cmd), cmd, retries)

    def _flag(self, cmd: Command, retries: int | None = None) -> int:
        return p.decode_u8(self._ask(cmd, retries), f"{p.command_name(cmd)} reply")

    # -- identity
    def system_version(self) -> float:
        """Firmware version (the wire carries it ×10)."""
        return p.decode_version(self._ask(Command.GET_SYSTEM_VERSION), "get-system-version reply")

    def basic_version(self) -> float:
        return p.decode_version(self._ask(Command.GET_BASIC_VERSION), "get-basic-version reply")

    def error_information(self) -> int:
        """0 = no error; 1–7 joint over its limit (the controller's codes)."""
        return p.decode_error_information(self._ask(Command.GET_ERROR_INFORMATION))

    # -- power and servos
    def power_on(self) -> None:
        self.link.send(p.encode_query(Command.POWER_ON))

    def power_off(self) -> None:
        self.link.send(p.encode_query(Command.POWER_OFF))

    def is_powered(self, *, retries: int | None = None) -> bool:
        return self._flag(Command.IS_POWER_ON, retries) == 1

    def release_all_servos(self) -> None:
        self.link.send(p.encode_release_all_servos())

    def focus_all_servos(self) -> None:
        self.link.send(p.encode_focus_servo(0))

    def release_servo(self, joint: int) -> None:
        self.link.send(p.encode_release_servo(joint))

    def focus_servo(self, joint: int) -> None:
        self.link.send(p.encode_focus_servo(joint))

    def all_servos_enabled(self) -> bool:
        return self._flag(Command.IS_ALL_SERVO_ENABLE) == 1

    # -- fresh mode
    def set_fresh_mode(self, mode: int) -> None:
        """1 = the newest target replaces the current one (streaming); 0 = targets queue."""
        self.link.send(p.encode_set_fresh_mode(mode))

    def fresh_mode(self) -> int:
        return self._flag(Command.GET_FRESH_MODE)

    # -- joints
    def angles(self, *, retries: int | None = None) -> Array:
        """Joint positions [rad] (``retries``: the link's own count unless given)."""
        return np.array(p.decode_angles(self._ask(Command.GET_ANGLES, retries)))

    def send_angles(self, q: Array, speed: int) -> None:
        """Joint targets [rad] at ``speed`` percent of the controller's full speed (1–100)."""
        self.link.send(p.encode_send_angles([float(x) for x in q], speed))

    def stop(self) -> None:
        self.link.send(p.encode_query(Command.STOP))

    def pause(self) -> None:
        self.link.send(p.encode_query(Command.PAUSE))

    def resume(self) -> None:
        self.link.send(p.encode_query(Command.RESUME))

    def is_moving(self) -> bool:
        return self._flag(Command.IS_MOVING) == 1

    def joint_limits(self, n: int = p.N_JOINTS) -> tuple[Array, Array]:
        """The firmware's joint limits (q_min, q_max) [rad], read in its 0.1° units."""
        lo: list[float] = []
        hi: list[float] = []
        for j in range(1, n + 1):
            for cmd, out in ((Command.GET_JOINT_MIN_ANGLE, lo), (Command.GET_JOINT_MAX_ANGLE, hi)):
                out.append(p.decode_joint_limit(self._query(p.encode_joint_query(cmd, j), cmd), j))
        return np.array(lo), np.array(hi)

    # -- health
    def servo_health(self) -> ServoHealth:
        def seven(cmd: Command) -> tuple[int, ...]:
            return p.decode_bytes7(self._ask(cmd), f"{p.command_name(cmd)} reply")

        return ServoHealth(
            p.decode_voltages(self._ask(Command.GET_SERVO_VOLTAGES)),
            seven(Command.GET_SERVO_TEMPS),
            seven(Command.GET_SERVO_STATUS),
        )

    # -- gripper and LED
    def set_gripper_state(self, closed: bool, speed: int = 50) -> None:
        self.link.send(p.encode_gripper_state(1 if closed else 0, speed))

    def set_gripper_value(self, value: int, speed: int = 50) -> None:
        """Opening 0 (closed) … 100 (open)."""
        self.link.send(p.encode_gripper_value(value, speed))

    def gripper_value(self, *, retries: int | None = None) -> int:
        """Opening 0–100 (GET_GRIPPER_VALUE; pymycobot 4.0.7 no longer exposes it)."""
        return self._flag(Command.GET_GRIPPER_VALUE, retries)

    def set_color(self, r: int, g: int, b: int) -> None:
        self.link.send(p.encode_color(r, g, b))
