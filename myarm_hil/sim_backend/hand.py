"""A person's hand on a released arm, for the simulated backends (a fake that stands in for the
person who guides the arm in teach mode).

Each time the arm goes limp (its servos released: every one, or the first of them), the hand
takes the next joint pose of its script and moves the released joints there along a minimum-jerk
profile over ``move_time`` seconds of the arm's clock, starting where they are; then it holds them
there until the arm is engaged again. Once the script is used up the hand only holds the arm where
it is. A joint that is not released is not moved by the hand (its servo holds it); a released one
follows the hand, never a commanded target.

In-process, give the arm a :class:`Hand` (``KinematicSim.hand``, ``FirmwareEmulator.hand``,
``DmBusEmulator.hand``); for a command in another process, a file named by the backend URL's
``hand=FILE`` option (``sim://``, ``emulator://``, ``can://virtual/...``), read by
:func:`load_hand`::

    # The joint poses the hand guides the arm to, one per release, in order [deg].
    move_s = 2.0          # optional: how long each move takes [s]
    [[pose]]
    name = "grasp"        # optional, for the reader
    q_deg = [0, 30, 0, -60, 0, -90, 0]
    [[pose]]
    q_deg = [10, 40, 0, -50, 0, -80, 0]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from myarm_hil.config.reader import read_toml
from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.lie import Array

MOVE_TIME = 2.0  # [s] each move of the hand, unless its file says otherwise
_MOVE_TIME = (0.01, 60.0)  # [s] what a hand file may ask for


class Hand:
    """A scripted hand: ``poses`` [rad] (each (n,)), one taken per release, each reached over
    ``move_time`` [s]. ConfigError for an empty script, poses of different lengths or non-finite
    values, or a ``move_time`` out of its bounds."""

    def __init__(self, poses: Sequence[Sequence[float] | Array], move_time: float = MOVE_TIME) -> None:
        arrays = [np.array(q, dtype=np.float64) for q in poses]
        if not arrays:
            raise ConfigError("hand", "poses", [], "needs at least one joint pose")
        n = arrays[0].shape
        if any(a.ndim != 1 or a.shape != n or not np.all(np.isfinite(a)) for a in arrays):
            raise ConfigError("hand", "poses", "...", "every pose needs the same number of finite joints")
        if not (math.isfinite(move_time) and _MOVE_TIME[0] <= move_time <= _MOVE_TIME[1]):
            raise ConfigError("hand", "move_s", move_time, f"must be in [{_MOVE_TIME[0]}, {_MOVE_TIME[1]}] s")
        self.poses = arrays
        self.move_time = float(move_time)
        self.taken = 0  # how many poses the hand has taken (one per release)
        self._from: Array | None = None
        self._to: Array | None = None
        self._tau = 0.0  # time since the hand took the arm [s]

    @property
    def holding(self) -> bool:
        """True while the hand has the arm (between a release and the engage)."""
        return self._from is not None

    def grab(self, q: Array) -> None:
        """The arm went limp at ``q`` [rad]: the hand takes its next pose (or, the script used up,
        holds the arm at ``q``)."""
        q = np.array(q, dtype=np.float64)
        if q.shape != self.poses[0].shape:
            raise ConfigError("hand", "poses", f"{self.poses[0].size} joints", f"the arm has {q.size}")
        self._from = q
        if self.taken < len(self.poses):
            self._to = self.poses[self.taken]
            self.taken += 1
        else:
            self._to = q.copy()
        self._tau = 0.0

    def let_go(self) -> None:
        """The arm was engaged: the hand lets go."""
        self._from = self._to = None

    def advance(self, dt: float) -> None:
        """``dt`` [s] of the arm's time passes."""
        self._tau += max(dt, 0.0)

    def _phase(self) -> tuple[float, float]:
        """(s, ds/dt [1/s]) of the minimum-jerk profile now."""
        u = min(self._tau / self.move_time, 1.0)
        s = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
        ds = 30.0 * u * u * (1.0 - u) ** 2 / self.move_time
        return s, ds

    @property
    def q(self) -> Array:
        """Where the hand holds the joints now [rad]; ConfigError if it holds nothing."""
        if self._from is None or self._to is None:
            raise ConfigError("hand", "q", None, "the hand holds no arm (grab() first)")
        s, _ = self._phase()
        out: Array = self._from + s * (self._to - self._from)
        return out

    @property
    def dq(self) -> Array:
        """The joints' velocity as the hand moves them now [rad/s] (zero when it holds nothing)."""
        if self._from is None or self._to is None:
            return np.zeros_like(self.poses[0])
        _, ds = self._phase()
        out: Array = ds * (self._to - self._from)
        return out


def load_hand(path: str | Path, n_joints: int) -> Hand:
    """The hand a file describes (module docstring) for an arm of ``n_joints``; ConfigError naming
    the file and the key for anything missing, malformed or unknown."""
    _, top = read_toml(path, "hand")
    move_time = top.number("move_s", MOVE_TIME, lo=_MOVE_TIME[0], hi=_MOVE_TIME[1], unit="s")
    items = top.raw("pose")
    if not isinstance(items, list) or not items:
        raise top.fail("pose", items, "must be one or more [[pose]] tables, each with q_deg")
    poses = []
    for i, item in enumerate(items):
        t = top.sub("pose", i, item, "must be a table with q_deg")
        t.raw("name", "")  # for the reader only
        poses.append(np.radians(t.vector("q_deg", n_joints)))
        t.finish()
    top.finish()
    return Hand(poses, move_time)
