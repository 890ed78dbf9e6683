"""The planner's dry run: the whole plan on a backend with the real controller and safety layer,
each segment judged against the planning bounds, and the failing segments mended until it passes.

A screw segment that fails is replaced by the joint-space path between its end IK solutions
(whose tool reference is that path's FK); a straight tool path that IK cannot continue from its
start to its end is replaced so before the first dry run (it would fail it). In the hole's
channel the line is kept and its joints are continued by IK instead, in more pieces each round.
A joint-space path that fails, and a segment that asks too much speed, is slowed down.

The rounds play at :data:`SEARCH_RATE_HZ` when the plan's rate is higher. When every segment's
reference velocity is continuous (:attr:`~myarm_hil.supervisor.trajectory.JointSegment.smooth`)
the verdict carries over to the higher rate: there the command changes by the reference's
acceleration times a shorter period and tracks closer. Otherwise (a step in the reference
velocity, which the acceleration limit clips the harder the shorter the period) the plan that
passed is confirmed by a dry run at its own rate.

The backend comes from a factory (:data:`BackendFactory`); the default is the in-process
``sim://`` backend opened through :func:`myarm_hil.backend.open_backend`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from myarm_hil.backend import Backend, Clock, Dynamics, SimClock, open_backend
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.errors import PlanError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.ik import ik_batch
from myarm_hil.kinematics.lie import Array, exp6, inv_T, log6
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.records import RunResult
from myarm_hil.supervisor.segments import LINE_PIECES, as_joint_path, cartesian_segment, rechain
from myarm_hil.supervisor.trajectory import JointSegment, PathSegment, Segment
from myarm_hil.task import STEPS

# The backend a dry run plays on: built (not connected) for the model, following the clock, with
# the arm at the given joint position [rad].
BackendFactory = Callable[[ArmModel, Clock, Array], Backend]
Build = Callable[[dict[str, PathSegment]], Plan]
Say = Callable[[str], None]

_MAX_ROUNDS = 10
# The rate the mending rounds play at when the plan's own is higher [Hz] (the shipped supervisor
# file's): a dry run's cost grows with the rate, the verdict of a smooth plan does not.
SEARCH_RATE_HZ = 20.0
# Samples of a straight tool path checked for a continuous joint path before the first dry
# run, and the largest joint step between two of them that is still continuous [rad].
_LINE_SAMPLES = 20
_LINE_JUMP = 0.5
# Newton steps from one sample to the next (a twentieth of the path takes 2–3 on the tests'
# scenes; the batch runs as long as its slowest row, and a row that needs more than this is
# breaking off: those stalled after 11–12 or had not converged after 30, the bound before).
_LINE_STEPS = 8
# Segments inside the hole's channel: their tool path must stay the straight line.
_IN_CHANNEL = frozenset(s.name for s in STEPS if s.in_channel)


def sim_backend(model: ArmModel, clock: Clock, q0: Array) -> Backend:
    """The default dry-run backend: the ideal simulator, ``sim://``, starting at ``q0`` [rad]."""
    return open_backend("sim://", model=model, clock=clock, q0=q0)


def model_backend(dynamics: Dynamics) -> BackendFactory:
    """The dry-run backend that plays ``dynamics`` (a backend's :attr:`~myarm_hil.backend.Backend.dynamics`):
    its ``model_url`` in simulated time, or the ideal simulator when it has none. A plan that
    passes on it promises what that backend's arm will do."""
    if not dynamics.model_url:
        return sim_backend
    url = dynamics.model_url

    def factory(model: ArmModel, clock: Clock, q0: Array) -> Backend:
        return open_backend(url, model=model, clock=clock, q0=q0)

    return factory


@dataclass
class Verdicts:
    """Per-segment outcome of a dry run, in the order the segments ran."""

    order: list[str]
    bad: dict[str, str]
    slow: dict[str, float]

    def first_failures(self) -> list[tuple[str, str]]:
        """The failures whose predecessor passed (errors carry into the segments after one)."""
        out, previous_bad = [], False
        for name in self.order:
            if name in self.bad and not previous_bad:
                out.append((name, self.bad[name]))
            previous_bad = name in self.bad
        return out


def judge(result: RunResult, cfg: SupervisorConfig, resolution: float = 0.0) -> Verdicts:
    """Each segment's statistics against the planning bounds: what failed and what asked too much
    speed (by how much over the velocity share); a fault fails the segment it ended. The joint
    margin is judged to the backend's ``resolution`` [rad] (:attr:`Dynamics.resolution`): a
    target held by feedback on readings in wire steps is a step either side of its waypoint."""
    bad: dict[str, str] = {}
    slow: dict[str, float] = {}
    for name, st in result.segment_stats.items():
        share = st.speed_share / cfg.velocity_share
        if share > 1.0:
            slow[name] = share
        if st.position_error > cfg.plan_max_position_error or st.rotation_error > cfg.plan_max_rotation_error:
            bad[name] = (
                f"tracking error {st.position_error * 1000:.2f} mm / {st.rotation_error * 1000:.1f} mrad"
            )
        elif st.min_margin < cfg.plan_min_joint_margin - resolution:
            bad[name] = f"joint margin {math.degrees(st.min_margin):.2f}°"
        elif st.interventions > 0:
            bad[name] = f"the safety layer changed {st.interventions} commands"
    order = list(result.segment_stats)
    if result.fault is not None and order:
        bad[order[-1]] = f"{result.fault.code}: {result.fault.message}"
    return Verdicts(order, bad, slow)


def dry_run(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    plan: Plan,
    backend_factory: BackendFactory,
) -> RunResult:
    """Run ``plan`` from its start on a fresh backend, in simulated time."""
    clock = SimClock()
    with backend_factory(model, clock, plan.q_start) as backend:
        return Supervisor(backend, model, scene, cfg, plan, clock=clock).run()


def refine(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    segments: dict[str, PathSegment],
    build: Build,
    notes: list[str],
    say: Say,
    backend_factory: BackendFactory,
    *,
    mend_once: frozenset[str] = frozenset(),
    lines: frozenset[str] = _IN_CHANNEL,
) -> Plan:
    """Dry-run the plan ``build(segments)`` and mend its segments until it passes; the notes gain
    what was mended. Raises PlanError when a segment cannot be mended or after too many rounds.
    The segments in ``lines`` (the hole's channel's, by default) keep their straight tool path:
    they are mended with more IK-continued pieces, never as a joint-space path.

    The segments in ``mend_once`` are mended once at most: when one fails again, the PlanError
    is raised at once (another candidate may do without more mending, which only adds pieces and
    time). Slowing a segment to the plan's speed bound is not mending and is always done.

    Above :data:`SEARCH_RATE_HZ` the rounds play at that rate. A plan that passes them with every
    reference smooth is taken; one with a step in a reference velocity is confirmed by a dry run
    at its own rate, mended further there (``mend_once`` no longer applies) if it must be."""
    nominal = {n: seg.duration for n, seg in segments.items()}
    refined: dict[str, str] = {}  # what was mended, for the notes
    # A straight tool path the joints cannot follow fails its dry run: mend it before the first.
    screws = {
        name: seg
        for name, seg in segments.items()
        if isinstance(seg, Segment) and seg.pieces == 1 and name not in lines
    }
    for name, why in _broken_lines(model, screws).items():
        longest = 4.0 * scene.durations.get(name, nominal[name])
        refined[name] = _mend(model, scene, cfg, segments, name, why, longest, _before(say), lines)
    run_cfg = cfg if cfg.rate_hz <= SEARCH_RATE_HZ else dataclasses.replace(cfg, rate_hz=SEARCH_RATE_HZ)
    resolution = backend_factory(model, SimClock(), build(segments).q_start).dynamics.resolution
    for round_ in range(_MAX_ROUNDS):
        result = dry_run(model, scene, run_cfg, build(segments), backend_factory)
        verdicts = judge(result, run_cfg, resolution)
        # Speed is judged on segments that track: a failing one asks for speed to catch up.
        slow = {n: min(f, 2.0) for n, f in verdicts.slow.items() if n in segments and n not in verdicts.bad}
        if not verdicts.bad and not slow and result.result == "done":
            at = "" if run_cfg is cfg else f" at {run_cfg.rate_hz:g} Hz"
            if run_cfg is not cfg and not all(seg.smooth for seg in segments.values()):
                say(f"dry run passed{at} (round {round_ + 1}): confirming at {cfg.rate_hz:g} Hz")
                run_cfg = cfg
                continue
            say(
                f"dry run passed{at} (round {round_ + 1}): peak {result.peak_position_error * 1000:.3f} mm, "
                f"{result.peak_rotation_error * 1000:.2f} mrad, min margin "
                f"{math.degrees(result.min_joint_margin):.1f}°"
            )
            if at:
                notes.append(
                    f"dry run{at}: every reference velocity is continuous, so its verdict holds at "
                    f"{cfg.rate_hz:g} Hz (the command changes less per period and tracks closer)"
                )
            notes.extend(f"{name}: {what}" for name, what in refined.items())
            for n, seg in segments.items():
                want = scene.durations.get(n, nominal[n])
                if seg.duration > want + 1e-9:
                    notes.append(f"{n}: stretched to {seg.duration:.1f} s (nominal {want:.1f} s)")
            return build(segments)
        for name, factor in slow.items():
            segments[name] = segments[name].with_duration(
                math.ceil(segments[name].duration * factor * 11.0) / 10.0
            )
        # Errors carry into the segments after the one that caused them: mend only failures
        # whose predecessor passed, then run again.
        said = _in_round(say, round_ + 1)
        for name, why in verdicts.first_failures():
            if name not in segments:
                raise PlanError(name, f"dry run: {why}")
            # At the confirming rate a failure is the rate's (a velocity step where pieces meet
            # is a larger acceleration the shorter the period): no candidate avoids it.
            if name in mend_once and name in refined and run_cfg.rate_hz <= SEARCH_RATE_HZ:
                raise PlanError(name, f"dry run: {why} (after mending it: {refined[name]})")
            longest = 4.0 * scene.durations.get(name, nominal[name])
            what = _mend(model, scene, cfg, segments, name, why, longest, said, lines)
            if what:
                refined[name] = what
    raise PlanError("dry run", f"still outside the bounds after {_MAX_ROUNDS} rounds")


def _in_round(say: Say, n: int) -> Say:
    return lambda message: say(f"dry run round {n}: {message}")


def _before(say: Say) -> Say:
    return lambda message: say(f"before the dry run: {message}")


def _broken_lines(model: ArmModel, lines: dict[str, Segment]) -> dict[str, str]:
    """The segments among ``lines`` whose screw path IK cannot continue (at :data:`_LINE_SAMPLES`
    points, each from the one before, all segments in one batch) to its end without a jump,
    with where it breaks off (a joint pressed against its limit or a branch change, which the
    controller cannot track either)."""
    names = list(lines)
    if not names:
        return {}
    T_a = np.array([lines[n].poses[0] for n in names])
    X = np.array([log6(inv_T(lines[n].poses[0]) @ lines[n].poses[-1]) for n in names])
    Q = np.array([lines[n].q_path[0] for n in names])
    step = np.zeros_like(Q)  # each line's last joint step, the predictor of its next
    broken: dict[str, str] = {}
    alive = np.arange(len(names))
    for k in range(1, _LINE_SAMPLES + 1):
        targets = np.array([T_a[i] @ exp6(X[i] * (k / _LINE_SAMPLES)) for i in alive])
        # Seeded from the solution before plus its step (the samples are equally spaced along
        # the screw): Newton then converges in 2 steps where it took 3 from the solution alone.
        # The targets are screw samples and the seeds finite: nothing to check.
        seeds = np.minimum(np.maximum(Q[alive] + step[alive], model.q_min), model.q_max)
        r = ik_batch(model, targets, seeds, max_iterations=_LINE_STEPS, check=False)
        jump = np.max(np.abs(r.q - Q[alive]), axis=1)
        ok = r.converged & (jump <= _LINE_JUMP)
        for i in alive[~ok]:
            broken[names[i]] = (
                f"the joints cannot follow the straight tool path past {100 * (k - 1) / _LINE_SAMPLES:.0f} %"
            )
        step[alive[ok]] = r.q[ok] - Q[alive[ok]]
        Q[alive[ok]] = r.q[ok]
        alive = alive[ok]
        if not len(alive):
            break
    return {n: broken[n] for n in names if n in broken}


def _mend(
    model: ArmModel,
    scene: SceneConfig,
    cfg: SupervisorConfig,
    segments: dict[str, PathSegment],
    name: str,
    why: str,
    longest: float,
    say: Say,
    lines: frozenset[str] = _IN_CHANNEL,
) -> str:
    """Mend the segment ``name`` that failed for ``why``: a screw path becomes the joint-space
    path between its ends; in ``lines`` (the hole's channel's, see :func:`refine`) the line is
    cut into more pieces continued by IK;
    a joint-space path, or a line with as many pieces as allowed, is slowed down (to ``longest``
    [s] at most). Says which; returns what was mended for the notes ('' when only slowed).
    Raises PlanError when the segment can be neither mended nor slowed."""
    seg = segments[name]
    in_channel = name in lines and isinstance(seg, Segment)
    if isinstance(seg, JointSegment) or (in_channel and seg.pieces >= cfg.plan_max_via_points):
        if seg.duration < longest:
            segments[name] = seg.with_duration(seg.duration * 1.5)
            say(f"{name}: {why}; slower ({segments[name].duration:.1f} s)")
            return ""
        detail = f"{seg.pieces} intermediate waypoints and " if in_channel else ""
        raise PlanError(name, f"dry run: {why} even with {detail}{seg.duration:.1f} s")
    if in_channel:
        # In the hole's channel the tool path must stay a line: mend the joints, not the
        # path (a joint-space path would swing the tool into the box walls).
        pieces = LINE_PIECES if seg.pieces == 1 else 2 * seg.pieces
        say(f"{name}: {why}; {pieces} IK-continued pieces of the line")
        ends = Segment(
            name, (seg.poses[0], seg.poses[-1]), (seg.q_path[0], seg.q_path[-1]), seg.duration, seg.scaling
        )
        segments[name] = cartesian_segment(model, ends, pieces, cfg.plan_min_joint_margin)
        rechain(model, scene, cfg, segments, name)
        return f"{pieces} pieces of the straight tool path, their joints continued by IK"
    segments[name] = as_joint_path(model, cfg, seg)
    say(f"{name}: {why}; the joint-space path between its ends")
    return "the joint-space path between its waypoints' solutions (the straight tool path is not followed)"
