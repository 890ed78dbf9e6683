"""``pymycobot://<device>``: Elephant's own library (pymycobot 4.0.7 ``MyArm``) behind the seam.

For side-by-side comparison with our driver and for people whose scripts already use it; never
on our hot path. Its failures come back as values (-1, None, empty lists); here each becomes a
typed error. Motion uses ``send_radians`` (the one motion call that does not block 0.5 s for an
acknowledgement) with the target clipped to the limits first; the gripper uses
``set_gripper_state`` for the same reason.
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np

from myarm_hil.backend import (
    BackendBase,
    Clock,
    Dynamics,
    JointCommand,
    JointLimits,
    JointState,
    UrlOptions,
    WallClock,
)
from myarm_hil.driver.backend import LEAD_PERIODS, VelocityEstimate, emulator_dynamics, streamed_target
from myarm_hil.driver.protocol import DEFAULT_FULL_SPEED, QUERY_TIME, SERVO_ACCEL
from myarm_hil.errors import BackendError, BackendNotFound, ConfigError, ConnectionFailed, LinkTimeout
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
    """The vendor library as a Backend (its joints move at most at the protocol's full speed)."""

    leads_by_period = True

    @property
    def dynamics(self) -> Dynamics:
        """The myArm's assumed model (as ``serial://`` without a measurement): pymycobot waits
        for each reply as our driver does, and streams the same led targets."""
        return emulator_dynamics(
            QUERY_TIME, DEFAULT_FULL_SPEED, SERVO_ACCEL, "pymycobot://: assumed, as serial:// unmeasured"
        )

    def __init__(self, device: str, model: ArmModel, *, clock: Clock | None = None, url: str = "") -> None:
        limits = JointLimits(model.q_min, model.q_max, np.full(model.n, DEFAULT_FULL_SPEED))
        super().__init__(url or f"pymycobot://{device}", model.n, limits)
        self.device = device
        self.model = model
        self.clock: Clock = clock if clock is not None else WallClock()
        self._arm: Any = None
        self._velocity = VelocityEstimate()
        self._gripper = 1.0

    @classmethod
    def from_url(cls, url: str, *, model: ArmModel, clock: Clock | None = None) -> PymycobotBackend:
        """``pymycobot://<device>`` (no options); ConfigError without a device or with an option."""
        options = UrlOptions(url, ())
        if not options.target:
            raise ConfigError("--backend", "url", url, "needs a device, e.g. pymycobot:///dev/ttyAMA0")
        return cls(options.target, model, clock=clock, url=url)

    def _connect(self) -> None:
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
        try:
            self._probe(self._arm)
        except BaseException:
            self._close()
            raise

    def _probe(self, arm: Any) -> None:
        arm.set_fresh_mode(1)
        mode = _value(arm.get_fresh_mode(), "get_fresh_mode")
        if mode != 1:
            raise BackendError(f"{self.url}: fresh mode reads back {mode} after setting 1")
        joints = range(1, self.n_joints + 1)
        lo = [_value(arm.get_joint_min_angle(j), f"get_joint_min_angle({j})") for j in joints]
        hi = [_value(arm.get_joint_max_angle(j), f"get_joint_max_angle({j})") for j in joints]
        configured = JointLimits(self.model.q_min, self.model.q_max, self.limits.dq_max)
        try:
            self.limits = configured.narrowed(np.radians(lo), np.radians(hi))
        except ValueError:
            raise BackendError(f"{self.url}: firmware and configured joint limits do not overlap") from None

    def _close(self) -> None:
        arm, self._arm = self._arm, None
        if arm is not None:
            try:
                arm.stop()
            finally:
                arm._serial_port.close()

    def _read(self) -> JointState:
        t = self.clock.now()  # the joints are sampled when the query arrives, as for our driver
        angles = _value(self._arm.get_angles(), "get_angles")
        if not isinstance(angles, list) or len(angles) != self.n_joints:
            raise BackendError(f"{self.url}: get_angles returned {angles!r}, not {self.n_joints} angles")
        q = np.radians(np.asarray(angles, dtype=np.float64))
        return JointState(q, self._velocity.update(t, q), self._gripper, t)

    def _write(self, command: JointCommand) -> None:
        # The same target as our driver streams (led on as far), clipped to the limits.
        target, speed = streamed_target(command, LEAD_PERIODS, DEFAULT_FULL_SPEED, SERVO_ACCEL, self.limits)
        self._arm.send_radians([float(x) for x in target], speed)

    def _hold(self) -> None:
        self._arm.stop()

    def _release_servos(self) -> None:
        self._arm.release_all_servos()  # no reply to wait for (the library returns None)

    def _engage_servos(self) -> None:
        # focus_all_servos: every servo holds where it is, as FOCUS_SERVO 0 does for our driver.
        self._arm.focus_all_servos()

    def _set_gripper(self, opening: float) -> None:
        self._arm.set_gripper_state(0 if opening >= 0.5 else 1, 50)
        self._gripper = opening
