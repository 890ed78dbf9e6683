"""THE SEAM between the supervisor and whatever moves the joints.

The supervisor sees only :class:`Backend` (a Protocol, checked by mypy) and the values
:class:`JointState` / :class:`JointCommand`, in SI units. Backends are chosen by URL through
:func:`open_backend`, which imports the implementing module lazily from :data:`BACKENDS`
(python-can's name → "module:Class" table), so the supervisor never imports a hardware library.

A command is valid for ``valid_for`` seconds only: a backend that hears nothing newer halts by
itself (MoveIt Servo's incoming_command_timeout, the UR RTDE watchdog).
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Protocol, Self, runtime_checkable
from urllib.parse import parse_qsl, urlsplit

import numpy as np

from myarm_hil.errors import BackendNotFound, ConfigError
from myarm_hil.kinematics.lie import Array


@dataclass(frozen=True, eq=False)
class JointState:
    """What a backend measured.

    q: joint positions [rad]; dq: joint velocities [rad/s]; gripper: opening, 0 closed … 1 open;
    t: time of the measurement [s] on the backend's clock; faults: active backend faults
    (empty when healthy).
    """

    q: Array
    dq: Array
    gripper: float
    t: float
    faults: tuple[str, ...] = ()

    @property
    def healthy(self) -> bool:
        return not self.faults


@dataclass(frozen=True, eq=False)
class JointCommand:
    """A streamed joint command.

    q: position target [rad] (where dq leads in one period, for position-streaming hardware);
    dq: the joint velocity that produced it [rad/s]; valid_for: how long it may be applied [s];
    t: when it was issued [s], on the backend's clock; period: the control period of the stream
    [s] (the next command is due this much later: a backend that leads its position target
    derives how far from it).
    """

    q: Array
    dq: Array
    valid_for: float
    t: float
    period: float


@runtime_checkable
class Backend(Protocol):
    """What the supervisor needs from a backend."""

    url: str
    n_joints: int

    def connect(self) -> None: ...
    def close(self) -> None: ...
    def read(self) -> JointState: ...
    def write(self, command: JointCommand) -> None: ...
    def hold(self) -> None: ...
    def set_gripper(self, opening: float) -> None: ...
    def __enter__(self) -> Self: ...
    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None: ...


class BackendBase:
    """Shared plumbing for backends: ``with backend:`` connects and closes (a backend need not
    inherit it; anything with the Backend protocol's methods is a backend)."""

    def connect(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


@dataclass
class VelocityEstimate:
    """Joint velocity [rad/s] by differencing successive position readings."""

    _last: tuple[float, Array] | None = None

    def update(self, t: float, q: Array) -> Array:
        dq = np.zeros_like(q)
        if self._last is not None and t > self._last[0]:
            dq = (q - self._last[1]) / (t - self._last[0])
        self._last = (t, q)
        return dq

    def reset(self) -> None:
        self._last = None


class Clock(Protocol):
    """Time source of the loop and the simulator [s]."""

    def now(self) -> float: ...
    def sleep_until(self, t: float) -> None: ...


@dataclass
class SimClock:
    """Simulated time: ``sleep_until`` jumps there at once (runs faster than real time)."""

    t: float = 0.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


@dataclass
class WallClock:
    """Monotonic wall time from the moment it was made."""

    t0: float = field(default_factory=time.monotonic)

    def now(self) -> float:
        return time.monotonic() - self.t0

    def sleep_until(self, t: float) -> None:
        delay = t - self.now()
        if delay > 0.0:
            time.sleep(delay)


BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("myarm_hil.sim_backend.kinematic", "KinematicSim"),
    "serial": ("myarm_hil.driver.backend", "MyArmBackend"),
    "emulator": ("myarm_hil.sim_backend.emulated", "EmulatedArmBackend"),
    "pymycobot": ("myarm_hil.driver.vendor", "PymycobotBackend"),
    "can": ("myarm_hil.driver.can_backend", "CanArmBackend"),
}


def parse_url(url: str) -> tuple[str, str, dict[str, str]]:
    """(scheme, path, query) of a backend URL such as ``sim://?lag=0.02``."""
    parts = urlsplit(url)
    if not parts.scheme:
        # A bare device name is the commonest slip: say the URL that opens it.
        looks_serial = url.startswith("/dev/") or url.upper().startswith("COM") or url.startswith("tty")
        device = url if not url.startswith("tty") else f"/dev/{url}"
        hint = f"; for a serial port: serial://{device}" if looks_serial else ""
        raise ConfigError("--backend", "url", url, f"must look like scheme://..., e.g. sim://{hint}")
    return parts.scheme, parts.netloc + parts.path, dict(parse_qsl(parts.query, keep_blank_values=True))


def in_process(url: str) -> bool:
    """Whether everything behind ``url`` lives in this process and follows the clock it is given
    (``sim://``, and ``can://virtual/...`` with its motor emulator): such a run may use
    simulated time. Anything with hardware, a pty or another process behind it runs in wall time."""
    scheme, path, query = parse_url(url)
    if scheme == "sim":
        return True
    emulated = query.get("emulator", "1") not in ("0", "false", "no")
    return scheme == "can" and path.startswith("virtual/") and emulated


def open_backend(url: str, **kwargs: Any) -> Backend:
    """Build (not connect) the backend for ``url``; ``kwargs`` go to its ``from_url``."""
    scheme, _, _ = parse_url(url)
    if scheme not in BACKENDS:
        raise BackendNotFound(
            f"no backend for {url!r}; known schemes: {', '.join(s + '://' for s in BACKENDS)}"
        )
    module_name, class_name = BACKENDS[scheme]
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except ImportError as exc:
        raise BackendNotFound(f"backend {scheme}:// cannot be imported: {exc}") from None
    backend: Backend = cls.from_url(url, **kwargs)
    return backend
