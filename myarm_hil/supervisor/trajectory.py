"""SE(3) reference trajectories: time scalings, screw segments, via-point paths, holds.

A segment maps its local time t ∈ [0, duration] to a :class:`Reference`: the desired tool pose
T_d, its spatial twist V_d (closed form, not differenced), and a nominal joint configuration
for the controller's null-space term. Screw interpolation: T(s) = T_a · exp(log(T_a⁻¹ T_b) · s),
whose spatial twist is V_d = Ad(T(s)) · log(T_a⁻¹ T_b) · ṡ = Ad(T_a) · log(T_a⁻¹ T_b) · ṡ (a screw
is invariant under its own motion: Ad(exp(X u)) X = X), so each piece's twist direction is
computed once.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from myarm_hil.errors import PlanError
from myarm_hil.kinematics.lie import Array, adjoint, exp6, inv_T, log6

SCALINGS = ("cubic", "quintic")


def time_scaling(kind: str, t: float, T: float) -> tuple[float, float, float]:
    """(s, ṡ, s̈) at time t of a rest-to-rest scaling of duration T [s].

    cubic: s = 3τ² − 2τ³; quintic: s = 10τ³ − 15τ⁴ + 6τ⁵, zero acceleration at
    both ends. Outside [0, T] the scaling holds its end value with zero rates.
    """
    if kind not in SCALINGS:
        raise PlanError("time scaling", f"unknown kind {kind!r}; allowed: {', '.join(SCALINGS)}")
    if not T > 0.0:
        raise PlanError("time scaling", f"duration must be positive, got {T}")
    if t <= 0.0:
        return 0.0, 0.0, 0.0
    if t >= T:
        return 1.0, 0.0, 0.0
    tau = t / T
    if kind == "cubic":
        return (
            3 * tau**2 - 2 * tau**3,
            (6 * tau - 6 * tau**2) / T,
            (6 - 12 * tau) / T**2,
        )
    return (
        10 * tau**3 - 15 * tau**4 + 6 * tau**5,
        (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T,
        (60 * tau - 180 * tau**2 + 120 * tau**3) / T**2,
    )


def peak_rate(kind: str) -> float:
    """max ṡ · T of a scaling (1.5 cubic, 1.875 quintic): peak speed = distance · this / T."""
    rates = {"cubic": 1.5, "quintic": 1.875}
    if kind not in rates:
        raise PlanError("time scaling", f"unknown kind {kind!r}; allowed: {', '.join(SCALINGS)}")
    return rates[kind]


@dataclass(frozen=True, eq=False)
class Reference:
    """What the controller tracks at one instant.

    T_d: desired tool pose (4×4, space frame); V_d: its spatial twist [ω; v] [rad/s, m/s];
    q_nom / dq_nom: a nominal configuration and its rate, for the null space [rad, rad/s].
    """

    T_d: Array
    V_d: Array
    q_nom: Array
    dq_nom: Array
    segment: str
    s: float = 1.0
    sd: float = 0.0
    sdd: float = 0.0


@dataclass(frozen=True, eq=False)
class Segment:
    """A screw path through one or more poses, traversed with one time scaling.

    With two poses this is one screw motion. With more (FK samples of a joint-space
    path, see the planner) each consecutive pair is a screw piece, and the single scaling runs
    through all pieces without stopping at the inner ones. ``q_path`` holds the nominal joint
    configuration at each pose; between poses it is interpolated linearly.
    """

    name: str
    poses: tuple[Array, ...]
    q_path: tuple[Array, ...]
    duration: float
    scaling: str = "quintic"
    _screws: tuple[Array, ...] = field(default=(), repr=False)
    _twists: tuple[Array, ...] = field(default=(), repr=False)  # Ad(T_a) X per piece

    def __post_init__(self) -> None:
        if len(self.poses) < 2 or len(self.poses) != len(self.q_path):
            raise PlanError(self.name, "a segment needs ≥ 2 poses and one q per pose")
        if not self.duration > 0.0:
            raise PlanError(self.name, f"duration must be positive, got {self.duration}")
        if self.scaling not in SCALINGS:
            raise PlanError(
                self.name, f"unknown time scaling {self.scaling!r}; allowed: {', '.join(SCALINGS)}"
            )
        screws = tuple(log6(inv_T(a) @ b) for a, b in zip(self.poses[:-1], self.poses[1:], strict=True))
        object.__setattr__(self, "_screws", screws)
        twists = tuple(adjoint(a) @ X for a, X in zip(self.poses[:-1], screws, strict=True))
        object.__setattr__(self, "_twists", twists)

    @property
    def pieces(self) -> int:
        return len(self.poses) - 1

    @property
    def start(self) -> Array:
        return self.poses[0]

    @property
    def end(self) -> Array:
        return self.poses[-1]

    @property
    def end_q(self) -> Array:
        return self.q_path[-1]

    def _locate(self, t: float) -> tuple[float, float, float, int, float]:
        """(s, ṡ, s̈, piece j, position u ∈ [0, 1] along it) at local time t."""
        s, sd, sdd = time_scaling(self.scaling, t, self.duration)
        m = self.pieces
        x = s * m
        j = min(int(x), m - 1)
        return s, sd, sdd, j, x - j

    def sample(self, t: float) -> Reference:
        """The reference at local time t [s] (clamped to the segment)."""
        s, sd, sdd, j, u = self._locate(t)
        m = self.pieces
        T_d = self.poses[j] @ exp6(self._screws[j] * u)
        V_d = self._twists[j] * (sd * m)
        step = self.q_path[j + 1] - self.q_path[j]
        q_nom = self.q_path[j] + step * u
        dq_nom = step * (sd * m)
        return Reference(T_d, V_d, q_nom, dq_nom, self.name, s, sd, sdd)

    def twist(self, t: float) -> Array:
        """V_d alone at local time t (the controller's midpoint feed-forward)."""
        _, sd, _, j, _ = self._locate(t)
        return self._twists[j] * (sd * self.pieces)

    def with_duration(self, duration: float) -> Segment:
        return Segment(self.name, self.poses, self.q_path, duration, self.scaling)


@dataclass(frozen=True, eq=False)
class Hold:
    """Stay at one pose for ``duration`` [s] (V_d = 0)."""

    name: str
    pose: Array
    q: Array
    duration: float

    def __post_init__(self) -> None:
        if not self.duration >= 0.0:
            raise PlanError(self.name, f"hold duration must be ≥ 0, got {self.duration}")

    def sample(self, t: float) -> Reference:
        return Reference(self.pose, np.zeros(6), self.q, np.zeros_like(self.q), self.name)

    def twist(self, t: float) -> Array:
        return np.zeros(6)

    @property
    def end(self) -> Array:
        return self.pose

    @property
    def end_q(self) -> Array:
        return self.q


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Segments played one after the other; ``sample(t)`` for t from 0 to ``duration``."""

    segments: tuple[Segment | Hold, ...]
    _starts: tuple[float, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        if not self.segments:
            raise PlanError("trajectory", "needs at least one segment")
        starts, acc = [], 0.0
        for seg in self.segments:
            starts.append(acc)
            acc += seg.duration
        object.__setattr__(self, "_starts", tuple(starts))

    @property
    def duration(self) -> float:
        return self._starts[-1] + self.segments[-1].duration

    @property
    def end(self) -> Array:
        return self.segments[-1].end

    def locate(self, t: float) -> tuple[int, float]:
        """(index of the segment playing at t, its local time)."""
        i = bisect.bisect_right(self._starts, t) - 1
        i = max(0, min(i, len(self.segments) - 1))
        return i, t - self._starts[i]

    def sample(self, t: float) -> Reference:
        i, local = self.locate(t)
        return self.segments[i].sample(local)

    def twist(self, t: float) -> Array:
        """V_d alone at time t."""
        i, local = self.locate(t)
        return self.segments[i].twist(local)
