"""The in-process rigs: our drivers wired to the emulators that stand in for the hardware.

This is the one module that imports both :mod:`myarm_hil.driver` and
:mod:`myarm_hil.sim_backend` (the drivers know no emulator, the emulators no driver beyond the
wire codecs). :func:`~myarm_hil.backend.open_backend` opens these URLs here:

- ``emulator://?query_delay=0.02&motion_ack=0&full_speed_deg_s=180&max_accel_deg_s2=600&pty=1&hand=FILE``:
  our serial driver talking through a real pseudo-terminal to the firmware emulator, in the
  same process. Everything the real arm would exercise — framing, the link's timeouts and
  draining, the start-up probe, streamed targets — runs byte for byte. query_delay [s]: the
  emulated controller's time per query (the real one is reported at about 20 ms); motion_ack:
  whether it acknowledges motion frames; full_speed_deg_s: the joint speed at speed byte 100,
  for the emulator and the driver; max_accel_deg_s2: the servos' acceleration. ``pty=0``: the
  same driver and firmware with the bytes handed over by direct calls instead of a pty
  (:class:`DirectLink`), on the clock the backend is given: in simulated time, the model of the
  arm that the planner's dry run plays (``EmulatedArmBackend.dynamics``).
- ``can://virtual/<channel>``: the CAN backend on python-can's virtual bus with the DM motor
  emulator answering on it (``emulator=0``: a bare virtual bus, opened by the CAN backend itself).

``hand=FILE`` (on both, and on ``sim://``): a :mod:`~myarm_hil.sim_backend.hand` file, the
person's hand that guides the released arm (``myarm-hil teach`` against an emulator).
"""

from __future__ import annotations

import contextlib
import math
from typing import Any, Self
from urllib.parse import urlencode

from myarm_hil.backend import Clock, Dynamics, UrlOptions, WallClock, in_process, parse_url
from myarm_hil.driver import protocol
from myarm_hil.driver.backend import MyArmBackend, emulator_dynamics, full_speed_option
from myarm_hil.driver.can_backend import CanArmBackend, EmulatorFactory
from myarm_hil.driver.can_config import CanArmConfig
from myarm_hil.driver.link import SerialLink
from myarm_hil.driver.protocol import Frame
from myarm_hil.errors import ArmError, ConfigError, LinkTimeout
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array
from myarm_hil.sim_backend.dm_emulator import DmBusEmulator
from myarm_hil.sim_backend.emulator import FirmwareEmulator
from myarm_hil.sim_backend.hand import load_hand

_QUERY_DELAY = (0.0, 1.0)  # [s] what an emulator:// URL may ask for
_MAX_ACCEL_DEG_S2 = (10.0, 100_000.0)


class DirectLink(SerialLink):
    """The serial link's requests and sends handed to a :class:`FirmwareEmulator` by direct
    calls, on ``clock``: a request waits (on that clock) for its reply's due time, or for the
    timeout when the reply is missing or late; retries as a serial link does."""

    def __init__(self, emulator: FirmwareEmulator, clock: Clock, *, timeout: float) -> None:
        super().__init__("direct://emulator", timeout=timeout)
        self.emulator = emulator
        self.clock = clock
        self._open = False
        self._frames = protocol.FrameParser()

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    @property
    def is_open(self) -> bool:
        return self._open

    def send(self, data: bytes) -> None:
        self.stats.sends += 1
        # A motion ACK is not waited for (the serial link drains it with the next request).
        self.stats.foreign_frames += len(self.emulator.exchange(data))

    def request(
        self, data: bytes, cmd: int, *, timeout: float | None = None, retries: int | None = None
    ) -> Frame:
        wait = self.timeouts.get(cmd, self.timeout) if timeout is None else timeout
        tries = 1 + (self.retries if retries is None else retries)
        for attempt in range(tries):
            if attempt:
                self.stats.retries += 1
            t0 = self.clock.now()
            self.stats.requests += 1
            for due, reply in self.emulator.exchange(data):
                frames = [fr for fr in self._frames.feed(reply) if fr.cmd == cmd]
                if frames and due <= t0 + wait:
                    self.clock.sleep_until(due)
                    self.stats.round_trip_s.append(due - t0)
                    if len(self.stats.round_trip_s) > 1000:
                        del self.stats.round_trip_s[:500]
                    return frames[-1]
            self.clock.sleep_until(t0 + wait)
            self.stats.timeouts += 1
        raise LinkTimeout(
            f"{self.url}: no reply to {protocol.command_name(cmd)} within {wait * 1000:.0f} ms "
            f"({tries} {'try' if tries == 1 else 'tries'})"
        )


class EmulatedArmBackend(MyArmBackend):
    """A :class:`MyArmBackend` whose other end is a :class:`FirmwareEmulator` on a pty, or by
    direct calls (``direct``: :class:`DirectLink`, on the backend's clock); the driver's full
    speed is the emulator's."""

    def __init__(
        self,
        emulator: FirmwareEmulator,
        model: ArmModel,
        *,
        clock: Clock | None = None,
        url: str = "emulator://",
        link_timeout: float | None = None,
        direct: bool = False,
    ) -> None:
        """``link_timeout`` [s]: how long the driver waits for a reply; by default a real arm's
        (0.1 s, or five query delays). Tests on a loaded machine give more: the emulator is a
        thread of this process, which the machine can hold past that."""
        self.emulator = emulator
        self._device = ""
        self._link_timeout = link_timeout
        self.direct = direct
        link = SerialLink("<not started>")  # the pty is opened at connect
        super().__init__(
            link,
            model,
            clock=clock,
            full_speed=emulator.full_speed,
            query_time=emulator.query_delay,
            servo_accel=emulator.max_accel,
            url=url,
        )

    @classmethod
    def from_url(
        cls,
        url: str,
        *,
        model: ArmModel,
        clock: Clock | None = None,
        link_timeout: float | None = None,
        q0: Array | None = None,
    ) -> Self:
        """``emulator://?...`` (module docstring); ConfigError for an unknown option or a bad value.
        ``link_timeout``: see the constructor; ``q0`` [rad]: where the arm starts (a dry run
        starts where the arm is), else the robot's home."""
        options = UrlOptions(
            url, ("query_delay", "motion_ack", "full_speed_deg_s", "max_accel_deg_s2", "pty", "hand")
        )
        direct = not options.flag("pty", True)
        clock = clock if clock is not None else WallClock()
        accel = options.number("max_accel_deg_s2", None, *_MAX_ACCEL_DEG_S2, "°/s²")
        # What the URL leaves out is the emulator's own default.
        given: dict[str, Any] = {
            "query_delay": options.number("query_delay", None, *_QUERY_DELAY, "s"),
            "motion_ack": options.flag("motion_ack", None),
            "max_accel": None if accel is None else math.radians(accel),
            "q0": q0,
            "clock": clock.now if direct else None,
            "hand": load_hand(options.text("hand", ""), model.n) if "hand" in options else None,
        }
        emulator = FirmwareEmulator(
            model,
            full_speed=full_speed_option(options),
            **{key: value for key, value in given.items() if value is not None},
        )
        return cls(emulator, model, clock=clock, url=url, link_timeout=link_timeout, direct=direct)

    @property
    def simulated(self) -> bool:
        return True

    @property
    def dynamics(self) -> Dynamics:
        """The emulator's: each query takes ``query_delay``; the servos follow streamed position
        targets at ``max_accel``. Its model is the same driver and firmware by direct calls."""
        em = self.emulator
        return emulator_dynamics(em.query_delay, em.full_speed, em.max_accel, "emulator://: its settings")

    def truth(self) -> tuple[Array, Array]:
        return self.emulator.q, self.emulator.dq

    def _connect(self) -> None:
        if not self._device:
            wait = self._link_timeout or max(0.1, 5.0 * self.emulator.query_delay)
            if self.direct:
                self._device = "direct"
                self.link = DirectLink(self.emulator, self.clock, timeout=wait)
            else:
                self._device = self.emulator.serve_pty()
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
        """As :meth:`CanArmBackend.from_url`, the emulator a :class:`DmBusEmulator` by default;
        ``hand=FILE``: its hand (ConfigError with ``emulator=0``: no emulated arm to move)."""
        scheme, target, options = parse_url(url)
        hand_file = options.pop("hand", None)
        if hand_file is None:
            factory = emulator_factory if emulator_factory is not None else DmBusEmulator
            return super().from_url(url, model=model, clock=clock, emulator_factory=factory)
        if emulator_factory is not None or not in_process(url):
            raise ConfigError(
                "--backend", "hand", hand_file, "moves the motor emulator's arm: not with emulator=0"
            )
        hand = load_hand(hand_file, model.n)

        def with_hand(model: ArmModel, arm: CanArmConfig, *, channel: str, clock: Clock) -> DmBusEmulator:
            return DmBusEmulator(model, arm, channel=channel, clock=clock, hand=hand)

        bare = f"{scheme}://{target}" + (f"?{urlencode(options)}" if options else "")
        backend = super().from_url(bare, model=model, clock=clock, emulator_factory=with_hand)
        backend.url = url  # the URL as given, hand and all
        return backend
