"""KinematicSim: a joint-space integrator behind the Backend protocol (``sim://``).

Forward Euler θ ← θ + θ̇ Δt with clamping to the joint limits, as the report's simulator, with
what real servos add when asked: a first-order velocity lag, a command latency, and a watchdog
(a command expires after its ``valid_for``; then the joints stop). Time comes from a
:class:`~myarm_hil.backend.Clock`, so the same simulator runs in simulated or in real time.

URL: ``sim://?q0=home|zero|d1,d2,...(deg)&lag=S&latency=S&gripper_time=S``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from myarm_hil.backend import BackendBase, Clock, JointCommand, JointState, SimClock, parse_url
from myarm_hil.errors import BackendError, ConfigError, NotConnected
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array


@dataclass(frozen=True, eq=False)
class _Pending:
    t_effective: float
    dq: Array
    t_expires: float


class KinematicSim(BackendBase):
    """In-process kinematic arm. ``model`` gives the joint count and limits."""

    def __init__(
        self,
        model: ArmModel,
        *,
        clock: Clock | None = None,
        q0: Array | None = None,
        lag: float = 0.0,
        latency: float = 0.0,
        gripper_time: float = 0.5,
        url: str = "sim://",
    ) -> None:
        self.url = url
        self.model = model
        self.n_joints = model.n
        self.clock: Clock = clock if clock is not None else SimClock()
        q_init = model.home_q if q0 is None else np.asarray(q0, dtype=np.float64)
        if q_init.shape != (model.n,):
            raise BackendError(f"sim: q0 needs {model.n} values, got {q_init.shape}")
        self._q = np.clip(q_init, model.q_min, model.q_max)
        self._dq = np.zeros(model.n)
        self.lag = lag
        self.latency = latency
        self.gripper_time = gripper_time
        self._gripper = 1.0
        self._gripper_target = 1.0
        self._t = self.clock.now()
        self._queue: deque[_Pending] = deque()
        self._active: _Pending | None = None
        self._connected = False
        self.commands_received = 0

    @classmethod
    def from_url(cls, url: str, *, model: ArmModel, clock: Clock | None = None) -> KinematicSim:
        _, _, query = parse_url(url)
        allowed = {"q0", "lag", "latency", "gripper_time"}
        for key in query:
            if key not in allowed:
                raise ConfigError(
                    "--backend",
                    key,
                    query[key],
                    f"unknown sim:// option; allowed: {sorted(allowed)}",
                )
        q0: Array | None = None
        spec = query.get("q0", "home")
        if spec == "zero":
            q0 = np.zeros(model.n)
        elif spec != "home":
            try:
                q0 = np.radians([float(x) for x in spec.split(",")])
            except ValueError:
                raise ConfigError(
                    "--backend", "q0", spec, "must be home, zero or n comma-separated degrees"
                ) from None
            if q0.shape != (model.n,):
                raise ConfigError("--backend", "q0", spec, f"needs {model.n} comma-separated degrees")

        def seconds(key: str, default: float) -> float:
            try:
                x = float(query.get(key, default))
            except ValueError:
                raise ConfigError("--backend", key, query[key], "must be a number of seconds") from None
            if not (math.isfinite(x) and 0.0 <= x <= 10.0):
                raise ConfigError("--backend", key, x, "must be in [0, 10] s")
            return x

        return cls(
            model,
            clock=clock,
            q0=q0,
            lag=seconds("lag", 0.0),
            latency=seconds("latency", 0.0),
            gripper_time=seconds("gripper_time", 0.5),
            url=url,
        )

    # -- lifecycle
    def connect(self) -> None:
        self._t = self.clock.now()
        self._connected = True

    def close(self) -> None:
        # A reconnect must start from rest, never from the command written before the close.
        self._queue.clear()
        self._active = None
        self._dq = np.zeros(self.n_joints)
        self._connected = False

    def _need(self) -> None:
        if not self._connected:
            raise NotConnected(f"{self.url}: not connected (call connect() first)")

    # -- the Backend protocol
    def read(self) -> JointState:
        self._need()
        self._advance(self.clock.now())
        return JointState(self._q.copy(), self._dq.copy(), self._gripper, self._t)

    def write(self, command: JointCommand) -> None:
        self._need()
        now = self.clock.now()
        self._advance(now)
        dq = np.asarray(command.dq, dtype=np.float64)
        if dq.shape != (self.n_joints,) or not np.all(np.isfinite(dq)):
            raise BackendError(f"{self.url}: command dq must be {self.n_joints} finite numbers")
        self._queue.append(_Pending(now + self.latency, dq, now + self.latency + command.valid_for))
        self.commands_received += 1

    def hold(self) -> None:
        self._need()
        self._advance(self.clock.now())
        self._queue.clear()
        self._active = None
        self._dq = np.zeros(self.n_joints)

    def set_gripper(self, opening: float) -> None:
        self._need()
        if not (math.isfinite(opening) and 0.0 <= opening <= 1.0):
            raise BackendError(f"{self.url}: gripper opening must be in [0, 1], got {opening}")
        self._advance(self.clock.now())
        self._gripper_target = opening

    # -- integration
    def _advance(self, t: float) -> None:
        while True:
            # Commands that have become effective first: their expiry bounds this step.
            while self._queue and self._queue[0].t_effective <= self._t + 1e-12:
                self._active = self._queue.popleft()
            if self._t >= t - 1e-12:
                return
            t_next = t
            if self._queue:
                t_next = min(t_next, self._queue[0].t_effective)
            if self._active is not None and self._active.t_expires > self._t:
                t_next = min(t_next, self._active.t_expires)
            if self.lag > 0.0:  # the lag is integrated in sub-steps of at most 1 ms
                t_next = min(t_next, self._t + 1e-3)
            self._step(t_next - self._t)
            self._t = t_next

    def _step(self, h: float) -> None:
        target = np.zeros(self.n_joints)
        if self._active is not None and self._active.t_expires > self._t + 1e-12:
            target = self._active.dq
        if self.lag > 0.0:
            a = 1.0 - math.exp(-h / self.lag)
            dq_new = self._dq + (target - self._dq) * a
            q = self._q + 0.5 * (self._dq + dq_new) * h
        else:
            dq_new = target
            q = self._q + target * h
        clipped = np.clip(q, self.model.q_min, self.model.q_max)
        dq_new = np.where(clipped != q, 0.0, dq_new)
        self._q, self._dq = clipped, dq_new
        if self.gripper_time > 0.0:
            step = h / self.gripper_time
            self._gripper += float(np.clip(self._gripper_target - self._gripper, -step, step))
        else:
            self._gripper = self._gripper_target
