"""The in-process rigs: our drivers wired to the emulators that stand in for the hardware.

This is the one module that imports both :mod:`myarm_hil.driver` and
:mod:`myarm_hil.sim_backend` (the drivers know no emulator, the emulators no driver beyond the
wire codecs). :func:`~myarm_hil.backend.open_backend` opens these URLs here:

- ``emulator://?query_delay=0.02&motion_ack=0&full_speed_deg_s=180``: our serial driver talking
  through a real pseudo-terminal to the firmware emulator, in the same process. Everything the
  real arm would exercise — framing, the link's timeouts and draining, the start-up probe,
  streamed targets — runs byte for byte. query_delay [s]: the emulated controller's time per
  query (the real one is reported at about 20 ms); motion_ack: whether it acknowledges motion
  frames; full_speed_deg_s: the joint speed at speed byte 100, for the emulator and the driver.
- ``can://virtual/<channel>``: the CAN backend on python-can's virtual bus with the DM motor
  emulator answering on it (``emulator=0``: a bare virtual bus, opened by the CAN backend itself).
"""

from __future__ import annotations

import contextlib
from typing import Any, Self

from myarm_hil.backend import Clock, UrlOptions
from myarm_hil.driver.backend import MyArmBackend, full_speed_option
from myarm_hil.driver.can_backend import CanArmBackend, EmulatorFactory
from myarm_hil.driver.link import SerialLink
from myarm_hil.errors import ArmError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array
from myarm_hil.sim_backend.dm_emulator import DmBusEmulator
from myarm_hil.sim_backend.emulator import FirmwareEmulator

_QUERY_DELAY = (0.0, 1.0)  # [s] what an emulator:// URL may ask for


class EmulatedArmBackend(MyArmBackend):
    """A :class:`MyArmBackend` whose other end is a :class:`FirmwareEmulator` on a pty (the
    driver's full speed is the emulator's)."""

    def __init__(
        self,
        emulator: FirmwareEmulator,
        model: ArmModel,
        *,
        clock: Clock | None = None,
        url: str = "emulator://",
        link_timeout: float | None = None,
    ) -> None:
        """``link_timeout`` [s]: how long the driver waits for a reply; by default a real arm's
        (0.1 s, or five query delays). Tests on a loaded machine give more: the emulator is a
        thread of this process, which the machine can hold past that."""
        self.emulator = emulator
        self._device = ""
        self._link_timeout = link_timeout
        link = SerialLink("<not started>")  # the pty is opened at connect
        super().__init__(link, model, clock=clock, full_speed=emulator.full_speed, url=url)

    @classmethod
    def from_url(
        cls, url: str, *, model: ArmModel, clock: Clock | None = None, link_timeout: float | None = None
    ) -> Self:
        """``emulator://?...`` (module docstring); ConfigError for an unknown option or a bad value.
        ``link_timeout``: see the constructor."""
        options = UrlOptions(url, ("query_delay", "motion_ack", "full_speed_deg_s"))
        # What the URL leaves out is the emulator's own default.
        given: dict[str, Any] = {
            "query_delay": options.number("query_delay", None, *_QUERY_DELAY, "s"),
            "motion_ack": options.flag("motion_ack", None),
        }
        emulator = FirmwareEmulator(
            model,
            full_speed=full_speed_option(options),
            **{key: value for key, value in given.items() if value is not None},
        )
        return cls(emulator, model, clock=clock, url=url, link_timeout=link_timeout)

    @property
    def simulated(self) -> bool:
        return True

    def truth(self) -> tuple[Array, Array]:
        return self.emulator.q, self.emulator.dq

    def _connect(self) -> None:
        if not self._device:
            self._device = self.emulator.serve_pty()
            wait = self._link_timeout or max(0.1, 5.0 * self.emulator.query_delay)
            self.link = SerialLink(self._device, timeout=wait)
            self.arm.link = self.link
        super()._connect()

    def reconnect(self) -> None:
        """Our end of the link anew over a fresh pty to the same emulator (replugging the cable:
        the arm keeps its state), then the start-up probe again (powers it on if it is off)."""
        with contextlib.suppress(ArmError):  # the old link may be gone: that is why we reconnect
            super()._close()
        self._connected = False
        self._device = ""
        self.connect()

    def report(self) -> dict[str, object]:
        em = self.emulator
        return {
            **super().report(),
            "emulator_targets": len(em.targets),
            "emulator_out_of_limit_targets": len(em.out_of_limit_targets),
            "emulator_commands": sum(em.commands.values()),
        }

    def _close(self) -> None:
        try:
            super()._close()
        finally:
            self.emulator.close()
            self._device = ""


class VirtualCanArm(CanArmBackend):
    """``can://virtual/<channel>``: a :class:`CanArmBackend` whose motors are a
    :class:`DmBusEmulator` on the same virtual bus, on the backend's clock."""

    @classmethod
    def from_url(
        cls,
        url: str,
        *,
        model: ArmModel,
        clock: Clock | None = None,
        emulator_factory: EmulatorFactory | None = None,
    ) -> Self:
        """As :meth:`CanArmBackend.from_url`, the emulator a :class:`DmBusEmulator` by default."""
        factory = emulator_factory if emulator_factory is not None else DmBusEmulator
        return super().from_url(url, model=model, clock=clock, emulator_factory=factory)
