"""``pymycobot://<device>``: Elephant's own library (pymycobot 4.0.7 ``MyArm``) behind the seam.

For side-by-side comparison with our driver and for people whose scripts already use it; never
on our hot path. Its failures come back as values (-1, None, empty lists); here each becomes a
typed error. Motion uses ``send_radians`` (the one motion call that does not block 0.5 s for an
acknowledgement) with the target clipped to the limits first; the gripper uses
``set_gripper_state`` for the same reason.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

import numpy as np

from myarm_hil.backend import BackendBase, Clock, JointCommand, JointState, VelocityEstimate, WallClock
from myarm_hil.driver.backend import DEFAULT_LEAD
from myarm_hil.driver.protocol import DEFAULT_FULL_SPEED, speed_percent
from myarm_hil.errors import (
    BackendError,
    BackendNotFound,
    ConfigError,
    ConnectionFailed,
    LinkTimeout,
    NotConnected,
)
from myarm_hil.kinematics.arm import ArmModel


def _value(result: Any, what: str) -> Any:
    # pymycobot signals failure with -1, None or an empty list instead of raising.
    if (
        result is None
        or (isinstance(result, int) and result == -1)
        or (isinstance(result, list) and not result)
    ):
        raise LinkTimeout(f"pymycobot {what}: no valid reply (the library returned {result!r})")
    return result


class PymycobotBackend(BackendBase):
    """The vendor library as a Backend."""

    def __init__(self, device: str, model: ArmModel, *, clock: Clock | None = None, url: str = "") -> None:
        self.url = url or f"pymycobot://{device}"
        self.device = device
        self.model = model
        self.n_joints = model.n
        self.clock: Clock = clock if clock is not None else WallClock()
        self.q_min, self.q_max = model.q_min.copy(), model.q_max.copy()
        self._arm: Any = None
        self._velocity = VelocityEstimate()
        self._gripper = 1.0

    @classmethod
    def from_url(cls, url: str, *, model: ArmModel, clock: Clock | None = None) -> PymycobotBackend:
        device = url[len("pymycobot://") :].partition("?")[0]
        if not device:
            raise ConfigError("--backend", "url", url, "needs a device, e.g. pymycobot:///dev/ttyAMA0")
        return cls(device, model, clock=clock, url=url)

    def connect(self) -> None:
        try:
            module = importlib.import_module("pymycobot")
        except ImportError:
            raise BackendNotFound(
                "pymycobot:// needs the vendor library: pip install pymycobot==4.0.7"
            ) from None
        try:
            self._arm = module.MyArm(self.device, "115200")
        except Exception as exc:  # the library raises serial and OS errors of every kind
            raise ConnectionFailed(f"pymycobot cannot open {self.device}: {exc}") from exc
        arm = self._arm
        arm.set_fresh_mode(1)
        mode = _value(arm.get_fresh_mode(), "get_fresh_mode")
        if mode != 1:
            self.close()
            raise BackendError(f"{self.url}: fresh mode reads back {mode} after setting 1")
        lo = [
            _value(arm.get_joint_min_angle(j), f"get_joint_min_angle({j})")
            for j in range(1, self.n_joints + 1)
        ]
        hi = [
            _value(arm.get_joint_max_angle(j), f"get_joint_max_angle({j})")
            for j in range(1, self.n_joints + 1)
        ]
        self.q_min = np.maximum(self.model.q_min, np.radians(lo))
        self.q_max = np.minimum(self.model.q_max, np.radians(hi))

    def close(self) -> None:
        arm, self._arm = self._arm, None
        if arm is not None:
            try:
                arm.stop()
            finally:
                arm._serial_port.close()

    def _need(self) -> Any:
        if self._arm is None:
            raise NotConnected(f"{self.url}: not connected (call connect() first)")
        return self._arm

    def read(self) -> JointState:
        angles = _value(self._need().get_angles(), "get_angles")
        if not isinstance(angles, list) or len(angles) != self.n_joints:
            raise BackendError(f"{self.url}: get_angles returned {angles!r}, not {self.n_joints} angles")
        q = np.radians(np.asarray(angles, dtype=np.float64))
        t = self.clock.now()
        return JointState(q, self._velocity.update(t, q), self._gripper, t)

    def write(self, command: JointCommand) -> None:
        arm = self._need()
        q = np.asarray(command.q, dtype=np.float64)
        if q.shape != (self.n_joints,) or not np.all(np.isfinite(q)):
            raise BackendError(f"{self.url}: command must be {self.n_joints} finite targets")
        # The same target as our driver streams (one more period of lead), clipped to the limits.
        target = np.clip(q + np.asarray(command.dq) * DEFAULT_LEAD, self.q_min, self.q_max)
        arm.send_radians(
            [float(x) for x in target], speed_percent(np.asarray(command.dq), DEFAULT_FULL_SPEED)
        )

    def hold(self) -> None:
        self._need().stop()

    def set_gripper(self, opening: float) -> None:
        if not (math.isfinite(opening) and 0.0 <= opening <= 1.0):
            raise BackendError(f"{self.url}: gripper opening must be in [0, 1], got {opening}")
        self._need().set_gripper_state(0 if opening >= 0.5 else 1, 50)
        self._gripper = opening
