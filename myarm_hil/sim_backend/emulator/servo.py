"""The servo model: time-optimal trapezoid profiles, and the arm's servos as the controller drives them.

SI throughout (rad, rad/s, rad/s², s). :func:`profile_step` is exact (piecewise constant
acceleration, no integration error), so :class:`Servos` can be brought up to date lazily by any
time step, whatever the read pattern. :class:`Gripper` is a constant-speed opening.
"""

from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

from myarm_hil.kinematics.lie import Array
from myarm_hil.sim_backend.hand import Hand

log = logging.getLogger(__name__)

BoolArray = NDArray[np.bool_]

EPS_Q = 1e-9  # [rad] "at the target"
EPS_V = 1e-9  # [rad/s] "at rest"


def _next_segment(q: float, v: float, x: float, vmax: float, a: float) -> tuple[float, float, bool]:
    """The next constant-acceleration piece of the time-optimal move from (q, v) to rest at x.

    Returns ``(duration [s], acceleration [rad/s²], lands)``; ``lands`` means the piece ends at
    rest exactly on ``x``. At rest on the target the duration is infinite.
    """
    e = x - q
    if abs(e) <= EPS_Q and abs(v) <= EPS_V:
        return math.inf, 0.0, False
    if e > 0.0:
        s = 1.0
    elif e < 0.0:
        s = -1.0
    else:
        s = -1.0 if v > 0.0 else 1.0
    d, u = e * s, v * s  # distance to go (≥ 0) and speed toward the target
    if u < -EPS_V:  # moving away: brake (that is, accelerate toward the target) to rest
        return -u / a, s * a, False
    u = max(u, 0.0)
    stop = u * u / (2.0 * a)
    if stop > d + EPS_Q:  # cannot stop in time: brake to rest, come back afterwards
        return u / a, -s * a, False
    if u > vmax + EPS_V:  # faster than the (new) speed: slow down to it
        return (u - vmax) / a, -s * a, False
    if d - stop <= EPS_Q:  # on the braking curve: land on the target
        if u <= EPS_V or d <= 0.0:
            return 0.0, 0.0, True
        return 2.0 * d / u, -s * u * u / (2.0 * d), True
    if u < vmax - EPS_V:  # accelerate until vmax or until braking must start
        t_brake = (-u + math.sqrt(u * u / 2.0 + a * d)) / a
        return min(t_brake, (vmax - u) / a), s * a, False
    return (d - stop) / u, 0.0, False  # cruise to the braking point


def profile_step(
    q: float, v: float, x: float, vmax: float, a: float, dt: float
) -> tuple[float, float, float]:
    """Advance one servo ``dt`` [s] along its time-optimal move to rest at ``x`` [rad].

    ``v`` [rad/s] is the current velocity, ``vmax`` > 0 [rad/s] the speed limit, ``a`` > 0
    [rad/s²] the acceleration limit. Returns ``(q, v, t_rest)``: the new state and the time [s]
    within ``dt`` at which the servo came to rest on ``x`` (``math.inf`` if it has not). Exact:
    stepping by ``dt₁`` then ``dt₂`` equals one step of ``dt₁ + dt₂`` (up to rounding). With
    ``dt = math.inf`` it runs to the end and ``t_rest`` is the time the move takes.
    """
    t = 0.0
    for _ in range(32):
        T, acc, lands = _next_segment(q, v, x, vmax, a)
        if math.isinf(T):  # at rest within EPS_Q of the target: sit exactly on it
            return x, 0.0, t
        tau = min(T, dt - t)
        q += v * tau + 0.5 * acc * tau * tau
        v += acc * tau
        t += tau
        if tau >= T and lands:
            q, v = x, 0.0
        if t >= dt:
            at_rest = abs(x - q) <= EPS_Q and abs(v) <= EPS_V
            return q, v, (t if at_rest else math.inf)
    # Only reachable through rounding trouble; the profile always converges in a few pieces.
    log.debug("servo profile did not converge from q=%r v=%r to x=%r; snapping", q, v, x)
    return x, 0.0, t


class Servos:
    """The arm's servos as the controller drives them: targets, fresh mode, pause, power.

    Args:
        q0: (n,) initial positions [rad], inside ``[q_min, q_max]``.
        q_min, q_max: (n,) the firmware's joint limits [rad] (changed by :meth:`set_limit`).
        full_speed: initial speed limit of every joint [rad/s].
        max_accel: acceleration limit [rad/s²], also the braking rate.
        fresh_mode: 1 = the newest target replaces the current one, 0 = targets queue.
        powered: start powered, every servo focused (holding).

    A released servo (or every servo, unpowered) stops where it is and ignores targets; once
    focused (or powered) again it holds its measured position. A :attr:`hand`, when given, takes
    the arm when its first servo is released and moves the released ones (a person guiding the
    arm); it lets go when every servo is focused again. Targets here are already
    clamped to the firmware limits by the caller.
    """

    def __init__(
        self,
        q0: Array,
        q_min: Array,
        q_max: Array,
        *,
        full_speed: float,
        max_accel: float,
        fresh_mode: int,
        powered: bool,
    ) -> None:
        n = len(q0)
        self.q_min = np.array(q_min, dtype=np.float64)
        self.q_max = np.array(q_max, dtype=np.float64)
        self.q = np.clip(np.array(q0, dtype=np.float64), self.q_min, self.q_max)
        self.v = np.zeros(n)
        self.x = self.q.copy()  # active target [rad]
        self.vmax = np.full(n, float(full_speed))  # active speed limits [rad/s]
        self.max_accel = float(max_accel)
        self.queue: deque[tuple[Array, Array]] = deque()
        self.powered = bool(powered)
        self.focused = np.full(n, True)
        self.fresh_mode = int(fresh_mode)
        self.paused = False
        self._resume: tuple[Array, Array] | None = None  # the target a RESUME goes back to
        self.hand: Hand | None = None

    # ------------------------------------------------------------------ state

    def holding(self) -> BoolArray:
        """(n,) bool: the servo holds and follows targets (powered and focused)."""
        return self.focused & self.powered

    def moving(self) -> bool:
        held = self.holding()
        busy = (np.abs(self.v) > EPS_V) | (np.abs(self.x - self.q) > EPS_Q)
        queued = bool(self.queue) and not self.paused
        return bool(np.any(busy & held)) or (queued and bool(np.any(held)))

    def clip(self, q: Array) -> Array:
        """``q`` [rad] clamped to the firmware limits."""
        return np.clip(q, self.q_min, self.q_max)

    def last_target(self) -> tuple[Array, Array]:
        """The target a new single-joint one is merged into (the last queued, else the current)."""
        if self.fresh_mode == 0 and self.queue:
            x, vmax = self.queue[-1]
        elif self.paused and self._resume is not None:
            x, vmax = self._resume
        else:
            x, vmax = self.x, self.vmax
        return x.copy(), vmax.copy()

    # ------------------------------------------------------------------ time

    def advance(self, dt: float) -> None:
        """Move every servo on by ``dt`` [s] (exactly), starting queued targets as each ends."""
        held = self.holding()
        while True:
            if self.queue and not self.paused and np.any(held):
                t_arrive = max(
                    profile_step(self.q[i], self.v[i], self.x[i], self.vmax[i], self.max_accel, math.inf)[2]
                    for i in np.flatnonzero(held)
                )
                if t_arrive <= dt:
                    self._step(t_arrive, held)
                    dt -= t_arrive
                    x, vmax = self.queue.popleft()
                    self.x = np.where(held, x, self.q)
                    self.vmax = vmax.copy()
                    continue
            self._step(dt, held)
            return

    def _step(self, h: float, held: BoolArray) -> None:
        # Never past a limit, but a joint left outside a limit moved by set_limit is not
        # teleported: the bound is widened to where it already is.
        lo, hi = np.minimum(self.q_min, self.q), np.maximum(self.q_max, self.q)
        hand = self.hand if self.hand is not None and self.hand.holding else None
        if hand is not None:
            hand.advance(h)
            q_hand, dq_hand = hand.q, hand.dq
        for i in range(len(self.q)):
            if hand is not None and not self.focused[i]:  # the person's hand moves it
                self.q[i], self.v[i] = q_hand[i], dq_hand[i]
                self.x[i] = self.q[i]
            elif held[i]:
                if h > 0.0:
                    self.q[i], self.v[i], _ = profile_step(
                        self.q[i], self.v[i], self.x[i], self.vmax[i], self.max_accel, h
                    )
            else:
                self.v[i] = 0.0
                self.x[i] = self.q[i]
        clipped = np.clip(self.q, lo, hi)
        self.v = np.where(clipped != self.q, 0.0, self.v)
        self.q = clipped

    # ------------------------------------------------------------------ commands

    def set_target(self, x: Array, vmax: Array) -> None:
        """Fresh mode 1: replace the current target; 0: queue it. ``x`` [rad], ``vmax`` [rad/s]."""
        if self.paused:
            if self.fresh_mode == 1:
                self._resume = (x, vmax)
                self.queue.clear()
            else:
                self.queue.append((x, vmax))
            return
        if self.fresh_mode == 1:
            self.queue.clear()
            self.x = np.where(self.holding(), x, self.q)
            self.vmax = vmax
        else:
            self.queue.append((x, vmax))

    def _brake(self) -> None:
        """Brake at ``max_accel`` to the nearest stopping point within the limits."""
        x = self.q + np.sign(self.v) * self.v**2 / (2.0 * self.max_accel)
        self.x = np.where(self.holding(), self.clip(x), self.q)
        self.vmax = np.maximum(self.vmax, np.abs(self.v))

    def pause(self) -> None:
        if not self.paused:
            self._resume = (self.x.copy(), self.vmax.copy())
            self._brake()
            self.paused = True

    def resume(self) -> None:
        if self.paused:
            self.paused = False
            if self._resume is not None:
                x, vmax = self._resume
                self.x = np.where(self.holding(), self.clip(x), self.q)
                self.vmax = vmax
            self._resume = None

    def stop(self) -> None:
        self.queue.clear()
        self.paused = False
        self._resume = None
        self._brake()

    def power_on(self) -> None:
        if not self.powered:
            self.x = self.q.copy()
            self.v[:] = 0.0
        self.powered = True
        self.focused[:] = True

    def cut_power(self) -> None:
        """POWER_OFF or a power failure: everything stops where it is, targets are forgotten."""
        self.powered = False
        self.v[:] = 0.0
        self.x = self.q.copy()
        self.queue.clear()
        self.paused = False
        self._resume = None

    def release(self, joints: slice) -> None:
        was_focused = bool(np.all(self.focused))
        self.focused[joints] = False
        self.v[joints] = 0.0
        self.x[joints] = self.q[joints]
        if self.hand is not None and was_focused and not np.all(self.focused):
            self.hand.grab(self.q)

    def focus(self, joints: slice) -> None:
        """Focus (hold) ``joints``; a newly focused one holds where it is."""
        newly = ~self.focused[joints]
        self.x[joints] = np.where(newly, self.q[joints], self.x[joints])
        self.v[joints] = np.where(newly, 0.0, self.v[joints])
        self.focused[joints] = True
        if self.hand is not None and np.all(self.focused):
            self.hand.let_go()

    def set_limit(self, i: int, value: float, *, upper: bool) -> None:
        """Joint ``i`` (0-based) gets the firmware limit ``value`` [rad]; raises ValueError if it
        would cross the other limit."""
        if (upper and value <= self.q_min[i]) or (not upper and value >= self.q_max[i]):
            raise ValueError(f"J{i + 1} limit {math.degrees(value):.1f} deg would cross the other limit")
        (self.q_max if upper else self.q_min)[i] = value
        # A move in progress ends at the new limit; a joint at rest holds where it is, even
        # outside the new range (the next target, clamped, brings it back inside).
        on_the_move = self.holding() & (np.abs(self.x - self.q) > EPS_Q)
        self.x = np.where(on_the_move, self.clip(self.x), self.x)
        self.queue = deque((self.clip(x), v) for x, v in self.queue)
        if self._resume is not None:
            self._resume = (self.clip(self._resume[0]), self._resume[1])


class Gripper:
    """The gripper's opening, 0 (closed) … 100 (open), moving at a constant rate to its target.

    ``stroke_time`` [s] is the time of a full 0 ↔ 100 stroke. A stuck gripper ignores commands.
    """

    def __init__(self, stroke_time: float) -> None:
        self.stroke_time = stroke_time
        self.value = 100.0
        self.target = 100.0
        self.stuck = False

    def advance(self, dt: float) -> None:
        step = dt * 100.0 / self.stroke_time
        self.value += float(np.clip(self.target - self.value, -step, step))

    def command(self, target: float) -> None:
        """Move toward ``target`` (0–100) unless stuck."""
        if not self.stuck:
            self.target = target
