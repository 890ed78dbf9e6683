"""``emulator://``: our serial driver talking through a real pseudo-terminal to the firmware
emulator, in the same process. Everything the real arm would exercise — framing, the link's
timeouts and draining, the start-up probe, streamed targets — runs byte for byte.

URL: ``emulator://?query_delay=0.02&motion_ack=0&full_speed_deg_s=180`` (query_delay [s]: the
emulated controller's time per query; the real one is reported at about 20 ms).
"""

from __future__ import annotations

import contextlib
import math
from typing import Self

from myarm_hil.backend import Clock, parse_url
from myarm_hil.driver.backend import MyArmBackend
from myarm_hil.driver.link import SerialLink
from myarm_hil.driver.protocol import DEFAULT_FULL_SPEED
from myarm_hil.errors import ArmError, ConfigError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.sim_backend.emulator import FirmwareEmulator


class EmulatedArmBackend(MyArmBackend):
    """A :class:`MyArmBackend` whose other end is a :class:`FirmwareEmulator` on a pty."""

    def __init__(
        self,
        emulator: FirmwareEmulator,
        model: ArmModel,
        *,
        clock: Clock | None = None,
        full_speed: float = DEFAULT_FULL_SPEED,
        url: str = "emulator://",
    ) -> None:
        self.emulator = emulator
        self._device = ""
        super().__init__(SerialLink("<not started>"), model, clock=clock, full_speed=full_speed, url=url)

    @classmethod
    def from_url(cls, url: str, *, model: ArmModel, clock: Clock | None = None) -> Self:
        _, _, query = parse_url(url)
        allowed = {"query_delay", "motion_ack", "full_speed_deg_s"}
        for key in query:
            if key not in allowed:
                raise ConfigError(
                    "--backend", key, query[key], f"unknown emulator:// option; allowed: {sorted(allowed)}"
                )
        try:
            delay = float(query.get("query_delay", 0.02))
            ack = query.get("motion_ack", "0") in ("1", "true", "yes")
            full = math.radians(float(query.get("full_speed_deg_s", math.degrees(DEFAULT_FULL_SPEED))))
        except ValueError as exc:
            raise ConfigError("--backend", "emulator://", url, f"options must be numbers ({exc})") from None
        if not (0.0 <= delay <= 1.0):
            raise ConfigError("--backend", "query_delay", delay, "must be in [0, 1] s")
        emulator = FirmwareEmulator(model, query_delay=delay, motion_ack=ack, full_speed=full)
        return cls(emulator, model, clock=clock, full_speed=full, url=url)

    def connect(self) -> None:
        if not self._device:
            self._device = self.emulator.serve_pty()
            self.link = SerialLink(self._device, timeout=max(0.1, 5.0 * self.emulator.query_delay))
            self.arm.link = self.link
        super().connect()

    def reconnect(self) -> None:
        """Our end of the link anew over a fresh pty to the same emulator (replugging the cable:
        the arm keeps its state), then the start-up probe again (powers it on if it is off)."""
        with contextlib.suppress(ArmError):  # the old link may be gone: that is why we reconnect
            MyArmBackend.close(self)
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

    def close(self) -> None:
        try:
            super().close()
        finally:
            self.emulator.close()
            self._device = ""
