"""The Python API: an arm opened by backend URL, moved from a script.

>>> from myarm_hil import Arm
>>> with Arm("sim://") as arm:
...     result = arm.move_j(arm.q + [0.35, 0, 0, 0, 0, 0, 0])
...     result.result
'done'

Each motion is what the command line and the service do: planned from the measured position,
dry-run on the backend's model (:attr:`~myarm_hil.backend.Backend.dynamics`), then played by the
supervisor loop, every command through the safety layer. A target the planner refuses raises the
CLI's error (:class:`~myarm_hil.errors.PlanError`, :class:`~myarm_hil.errors.UnreachableError`)
before anything moves; a motion that ends in a fault raises :class:`MotionFailed` with the run's
result, the arm held. SI units: rad, m, s.

In-process backends (``sim://``, ``emulator://?pty=0``, ``can://virtual/...``) run in simulated
time unless ``realtime=True``; every other backend runs in wall time.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Self

import numpy as np

from myarm_hil.backend import Backend, Clock, JointState, SimClock, WallClock, in_process, open_backend
from myarm_hil.config import (
    DEFAULT_ROBOT,
    DEFAULT_SCENE,
    DEFAULT_SUPERVISOR,
    SceneConfig,
    SupervisorConfig,
    load_robot,
    load_scene,
    load_supervisor,
)
from myarm_hil.errors import ArmError, BackendError
from myarm_hil.kinematics.arm import ArmModel, fk
from myarm_hil.kinematics.lie import Array
from myarm_hil.supervisor.dry_run import model_backend
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.records import RunResult
from myarm_hil.supervisor.targets import MotionTarget, joint_target, parse_target, plan_motion, pose_target

__all__ = ["Arm", "MotionFailed"]

# How close to its commanded opening [0 closed … 1 open] the gripper counts as there.
_GRIPPER_TOL = 0.02


class MotionFailed(ArmError):
    """A motion that ended in a fault or a stop; ``result`` is its :class:`RunResult`."""

    def __init__(self, message: str, result: RunResult) -> None:
        super().__init__(message)
        self.result = result


class Arm:
    """One arm behind a backend URL, as a context manager (``with Arm(url) as arm:``).

    ``robot``, ``scene``, ``config``: the robot, scene and supervisor files (the shipped ones by
    default, as on the command line); ``realtime``: run an in-process backend in wall time;
    ``rate_hz``: the control rate instead of the supervisor file's.
    Connecting powers the arm up and reads it; leaving the ``with`` holds it and closes the link.
    """

    def __init__(
        self,
        backend: str = "sim://",
        *,
        robot: str | Path = DEFAULT_ROBOT,
        scene: str | Path = DEFAULT_SCENE,
        config: str | Path = DEFAULT_SUPERVISOR,
        realtime: bool = False,
        rate_hz: float | None = None,
    ) -> None:
        self.model: ArmModel = load_robot(robot)
        self.scene: SceneConfig = load_scene(scene)
        self.cfg: SupervisorConfig = load_supervisor(config, rate_hz=rate_hz)
        self.clock: Clock = WallClock() if realtime or not in_process(backend) else SimClock()
        self.backend: Backend = open_backend(backend, model=self.model, clock=self.clock)
        self._running: Supervisor | None = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Self:
        self.backend.connect()
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            self.backend.hold()
        except ArmError:
            pass  # the link may be what failed: closing is still right
        finally:
            self.backend.close()

    # ------------------------------------------------------------------ state
    def state(self) -> JointState:
        """A fresh reading: joint positions [rad] and velocities [rad/s], the gripper's opening
        (0 closed … 1 open), its time [s]."""
        return self.backend.read()

    @property
    def q(self) -> Array:
        """The joint positions now [rad]."""
        return self.state().q

    @property
    def tool_pose(self) -> Array:
        """The tool's pose now, T_s_ee (4×4, the base frame, m)."""
        return fk(self.model, self.state().q)

    @property
    def moving(self) -> bool:
        """True while a motion runs (in another thread than the one asking)."""
        with self._lock:
            return self._running is not None

    # ------------------------------------------------------------------ motions
    def move_j(self, q: Sequence[float] | Array, *, timeout: float | None = None) -> RunResult:
        """Move to the joint target ``q`` [rad] along a joint-space path (around the table and
        the box for home), planned and dry-run as ``serve``'s ``home`` is; block until it is
        there (at most ``timeout`` seconds of motion, by default the supervisor's). Raises
        TargetError for a malformed target, PlanError / UnreachableError before motion,
        MotionFailed after a fault."""
        name = "home" if np.array_equal(np.asarray(q), self.model.home_q) else "move"
        return self._move(joint_target(self.model, q, name=name), timeout)

    def move_l(self, T: Array, *, timeout: float | None = None) -> RunResult:
        """Move the tool in a straight line (one screw motion: position and orientation
        together) to the pose ``T`` (4×4, the base frame, m), the joints continued by IK from
        the arm's configuration; block until it is there. Raises UnreachableError (no solution
        on this branch within the margin) or PlanError (the joints cannot follow the line, it
        crosses the table or the box, or the dry run fails) before motion, MotionFailed after a
        fault."""
        return self._move(pose_target(T, path="line"), timeout)

    def move(self, target: Mapping[str, object], *, timeout: float | None = None) -> RunResult:
        """Move to a target given as ``serve``'s ``move`` payload and the CLI's ``--target``:
        ``{"q": [...]}`` [rad], ``{"q_deg": [...]}``, or ``{"pose": {"position": [x, y, z],
        "rpy_deg": [r, p, y]}, "path": "joint" | "line"}`` (see
        :mod:`myarm_hil.supervisor.targets`)."""
        return self._move(parse_target(target, self.model), timeout)

    def _move(self, target: MotionTarget, timeout: float | None) -> RunResult:
        self._require_engaged()
        plan = plan_motion(
            self.model,
            self.scene,
            self.cfg,
            self.state().q,
            target,
            backend_factory=model_backend(self.backend.dynamics),
        )
        return self._play(plan, timeout)

    def home(self, *, timeout: float | None = None) -> RunResult:
        """Move to the robot file's home configuration (:meth:`move_j`)."""
        return self.move_j(self.model.home_q, timeout=timeout)

    def run_task(self, *, timeout: float | None = None) -> RunResult:
        """Plan the pick-and-place task of the scene from the measured position and run it to
        ``done`` (MotionFailed otherwise)."""
        self._require_engaged()
        plan = make_plan(
            self.model,
            self.scene,
            self.cfg,
            self.state().q,
            backend_factory=model_backend(self.backend.dynamics),
        )
        return self._play(plan, timeout)

    def gripper(self, opening: float, *, timeout: float = 3.0) -> float:
        """Move the gripper to ``opening`` (0 closed … 1 open) and wait until it reads there, at
        most ``timeout`` [s]; returns the opening read. BackendError when it does not get there
        (a stuck gripper), the arm held."""
        self.backend.set_gripper(opening)
        t_end = self.clock.now() + timeout
        while True:
            got = self.state().gripper
            if abs(got - opening) <= _GRIPPER_TOL:
                return got
            if self.clock.now() >= t_end:
                self.backend.hold()
                raise BackendError(f"the gripper reads {got:.2f}, not {opening:.2f}, after {timeout:g} s")
            self.clock.sleep_until(self.clock.now() + self.cfg.dt)

    @property
    def released(self) -> bool:
        """True while the servos are released (:meth:`release_servos`)."""
        return self.backend.released

    def release_servos(self) -> None:
        """Let the arm go limp for a person to guide it (teach mode); ``q`` and ``tool_pose``
        go on reading it, and every motion is refused until :meth:`engage_servos`. ArmError
        while a motion runs; BackendError on a backend that cannot release."""
        with self._lock:
            if self._running is not None:
                raise ArmError("a motion is running: stop it before releasing the servos")
            self.backend.release_servos()

    def engage_servos(self) -> None:
        """Hold the arm again where it is (after :meth:`release_servos`; nothing otherwise)."""
        self.backend.engage_servos()

    def _require_engaged(self) -> None:
        if self.backend.released:
            raise ArmError("the servos are released: engage_servos() before a motion")

    def stop(self, *, immediate: bool = False) -> None:
        """Stop the motion that is running (from another thread): decelerate along the path and
        hold, or with ``immediate`` hold at the next tick. The motion's call raises MotionFailed
        (result ``stopped``). Nothing running: the arm is held where it is."""
        with self._lock:
            sup = self._running
        if sup is not None:
            sup.request_stop(immediate=immediate)
        else:
            self.backend.hold()

    def _play(self, plan: Plan, timeout: float | None) -> RunResult:
        sup = Supervisor(
            self.backend, self.model, self.scene, self.cfg, plan, clock=self.clock, max_time=timeout
        )
        with self._lock:
            self._require_engaged()  # again: released from another thread while planning
            self._running = sup
        try:
            result = sup.run()
        finally:
            with self._lock:
                self._running = None
        if result.result != "done":
            why = result.fault.summary()["message"] if result.fault is not None else result.result
            raise MotionFailed(f"the motion ended {result.result}: {why}", result)
        return result
