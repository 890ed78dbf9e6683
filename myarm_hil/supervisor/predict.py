"""Where the arm will be when the next command takes effect: a Smith predictor over the
backend's :class:`~myarm_hil.backend.Dynamics`.

A reading is old by the time the command computed from it acts: a serial query answers ~20 ms
after it sampled the joints, and a command may act only after a latency. Over that time the arm
goes on moving under the commands already sent, which the loop knows. The predictor carries the
reading forward through a model of the joints' response to those commands — a first-order
velocity lag, or a position servo's acceleration bound — so the controller's feedback acts on
the predicted configuration against the reference at the time the command takes effect, and
corrects only what the model did not predict. It is open loop in velocity (the model's velocity
follows the commands alone) and closed loop in position (every prediction starts from a fresh
reading).

:func:`lag_command` inverts the lag over one period: the command whose response averages the
wanted velocity over the period it governs.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from myarm_hil.backend import Dynamics
from myarm_hil.kinematics.lie import Array


def response(v0: Array, u: Array, h: float, lag: float, max_accel: float) -> tuple[Array, Array]:
    """(Δq [rad], v [rad/s]) of joints at velocity ``v0`` driven by the constant command ``u``
    for ``h`` [s]: a first-order lag of time constant ``lag`` [s], or (``lag`` = 0) a velocity
    that moves toward ``u`` at ``max_accel`` [rad/s²] at most (``inf``: at once)."""
    if h <= 0.0:
        return np.zeros_like(u), v0
    if lag > 0.0:
        e = math.exp(-h / lag)
        return u * h + (v0 - u) * (lag * (1.0 - e)), u + (v0 - u) * e
    if math.isinf(max_accel):
        return u * h, u
    # Each joint ramps at max_accel for t1 ≤ h, then holds u.
    gap = u - v0
    t1 = np.minimum(np.abs(gap) / max_accel, h)
    v1 = v0 + np.sign(gap) * max_accel * t1
    return 0.5 * (v0 + v1) * t1 + v1 * (h - t1), v1


def lag_command(v_want: Array, v_now: Array, period: float, lag: float) -> Array:
    """The command [rad/s] that makes a first-order lag (``lag`` [s]) starting at ``v_now``
    average ``v_want`` over ``period`` [s]: u = (v_want − β v_now)/(1 − β), β = (lag/period)(1 −
    e^(−period/lag)), the mean over the period of the step response's remainder."""
    if lag <= 0.0 or period <= 0.0:
        return v_want
    beta = (lag / period) * (1.0 - math.exp(-period / lag))
    out: Array = (v_want - beta * v_now) / (1.0 - beta)
    return out


class Predictor:
    """The joints' modelled velocity, driven by the commands as they are written, and the
    position a reading will have moved to by a later time."""

    def __init__(self, dynamics: Dynamics, n: int) -> None:
        self.dynamics = dynamics
        self.latency = dynamics.latency
        self._lag = dynamics.lag
        self._accel = dynamics.max_accel
        self._t = -math.inf  # the time the model's velocity is at
        self._v = np.zeros(n)
        self._u = np.zeros(n)  # the command in force at _t
        self._pending: deque[tuple[float, Array]] = deque()  # (when it acts, command)

    def written(self, t: float, dq: Array) -> None:
        """A command ``dq`` [rad/s] went out at ``t`` [s] (a hold: zeros); it acts after the
        latency."""
        if math.isinf(self._t):
            self._t = t
        self._pending.append((t + self.latency, dq))

    def _pieces(self, t0: float, t1: float) -> list[tuple[float, Array]]:
        """(duration, command) of the pieces between ``t0`` and ``t1`` [s], from the command in
        force at ``t0`` (which must be ≥ the model's time) on."""
        out: list[tuple[float, Array]] = []
        t, u = t0, self._u
        for t_act, dq in self._pending:
            if t_act >= t1:
                break
            if t_act > t:
                out.append((t_act - t, u))
                t = t_act
            u = dq
        out.append((t1 - t, u))
        return out

    def _advance(self, t: float) -> None:
        """The model's velocity brought up to ``t`` [s] (no later than the reading's time)."""
        if t <= self._t:
            return
        while self._pending and self._pending[0][0] <= t:
            t_act, dq = self._pending.popleft()
            if t_act > self._t:
                _, self._v = response(self._v, self._u, t_act - self._t, self._lag, self._accel)
                self._t = t_act
            self._u = dq
        _, self._v = response(self._v, self._u, t - self._t, self._lag, self._accel)
        self._t = t

    def predict(self, q: Array, t_q: float, t: float) -> tuple[Array, Array]:
        """(position [rad], velocity [rad/s]) at ``t`` [s] of joints read at ``q`` at ``t_q``,
        moved on by the commands written since."""
        if math.isinf(self._t):  # nothing written yet: the arm is at rest
            return q, self._v
        self._advance(t_q)
        q_out, v = q, self._v
        for h, u in self._pieces(max(t_q, self._t), t):
            dq, v = response(v, u, h, self._lag, self._accel)
            q_out = q_out + dq
        return q_out, v
