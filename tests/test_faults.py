"""The fault matrix: one fault per row, on sim:// and on emulator:// (a real pty).

Every row runs the task, injects one fault at tick K0 (2 s into the approach, the arm moving),
and checks: the fault is detected within the row's number of ticks, with its code; the arm is
held (at rest soon after); no target outside the joint limits or the workspace ever reached the
backend; and after a reset (a reconnect where the link or the power went) a new run starts
from the measured position: its first command is that position, not a jump.
The terminal summary of a run that includes this file lists the measured detection of each
row (the README table's column; see conftest.py).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from myarm_hil.backend import Clock, SimClock, WallClock
from myarm_hil.config import SceneConfig, SupervisorConfig
from myarm_hil.kinematics.arm import ArmModel, fk
from myarm_hil.rigs import EmulatedArmBackend
from myarm_hil.sim_backend.kinematic import KinematicSim
from myarm_hil.supervisor.fsm import State
from myarm_hil.supervisor.loop import Supervisor
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.planner import make_move_plan, make_plan
from myarm_hil.supervisor.records import RunResult, TickRecord
from myarm_hil.supervisor.trajectory import Hold, Segment, Trajectory

K0 = 40
pytestmark = pytest.mark.timeout(120)
# Until its fault is injected, an emulator row waits this long for a reply and a tick [s]: the
# emulator is a thread of this process in wall time, and a machine that stops it past the real
# 0.1 s (a fresh-clone run saw it) faulted rows before their fault came. From the injection on,
# the row runs with the real link timeout and overrun limit, which it measures.
LOADED = 1.0


@pytest.fixture(scope="module")
def plan(model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> Plan:
    return make_plan(model, scene, cfg)


@dataclass
class Rig:
    kind: str  # "sim" | "emulator"
    backend: Any
    clock: Clock

    def inject(self, fault: str, **params: Any) -> None:
        if self.kind == "sim":
            self.backend.inject(fault, **params)
        else:
            self.backend.emulator.inject(fault, **params)

    def targets(self) -> list[np.ndarray]:
        if self.kind == "sim":
            return [q for _, q, _ in self.backend.targets]
        return [r.q for r in self.backend.emulator.targets]

    def out_of_limit(self) -> int:
        if self.kind == "sim":
            return int(self.backend.out_of_limit_targets)
        return len(self.backend.emulator.out_of_limit_targets)

    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The arm's own joint position and velocity (not through the link)."""
        if self.kind == "sim":
            q, dq = self.backend.truth()
            return q, dq
        em = self.backend.emulator
        return em.q, em.dq

    def wait(self, seconds: float) -> None:
        self.clock.sleep_until(self.clock.now() + seconds)

    def reset(self) -> None:
        """What `reset` does after a link or power fault: reconnect (the probe powers on)."""
        if self.kind == "sim":
            self.backend.close()
            self.backend.connect()
        else:
            self.backend.reconnect()


def make_rig(kind: str, model: ArmModel, q0: np.ndarray) -> Rig:
    if kind == "sim":
        clock: Clock = SimClock()
        backend: Any = KinematicSim(model, clock=clock, q0=q0)
    else:
        clock = WallClock()
        backend = EmulatedArmBackend.from_url("emulator://?query_delay=0.005", model=model, clock=clock)
    backend.connect()
    return Rig(kind, backend, clock)


@dataclass
class Row:
    name: str
    codes: set[str]
    within: int  # ticks from the injection to the fault
    inject: Callable[[Rig, Supervisor], None] | None = None
    at: int = K0
    plan: Callable[[Plan, ArmModel, SceneConfig, SupervisorConfig], Plan] | None = None
    cfg: dict[str, float] = field(default_factory=dict)
    backends: tuple[str, ...] = ("sim", "emulator")
    reconnect: bool = False
    phase: State | None = None  # count the detection from this state's start instead


def _stall(rig: Rig, sup: Supervisor) -> None:
    rig.stall_q = rig.true_state()[0].copy()  # type: ignore[attr-defined]
    if rig.kind == "sim":
        rig.wait(0.5)
    else:
        time.sleep(0.5)  # the supervisor's thread is stuck here, as in a real stall


def _nan_reference(plan: Plan, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> Plan:
    nan_pose = np.full((4, 4), math.nan)
    phases = dict(plan.phases)
    phases[State.TRANSPORT] = Trajectory((Hold("nan", nan_pose, np.full(model.n, math.nan), 1.0),))
    return dataclasses.replace(plan, phases=phases)


def _into_the_table(plan: Plan, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> Plan:
    # A plan corrupted after validation: J2 swings the arm down through the table.
    q_a = model.home_q.copy()
    q_b = q_a.copy()
    q_b[1] = model.q_max[1] - 0.05
    qs = tuple(q_a + (q_b - q_a) * (k / 8) for k in range(9))
    seg = Segment("into_table", tuple(fk(model, q) for q in qs), qs, 6.0, "quintic")
    return Plan({State.MOVE: Trajectory((seg,))}, (), None, q_a, cfg.rate_hz)


def _into_singularity(plan: Plan, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig) -> Plan:
    # Straight up (q = 0): cond(J) ≈ 4.5e6 there, the report's start.
    return make_move_plan(model, scene, cfg, model.home_q, np.zeros(model.n), name="zero", dry_run=False)


ROWS = [
    Row(
        "link closed mid-motion",
        {"backend"},
        2,
        lambda r, s: r.inject("disconnect" if r.kind == "sim" else "close"),
        reconnect=True,
    ),
    Row(
        "byte corruption 1e-3",
        {"backend", "encoder_jump", "tracking"},
        3,
        lambda r, s: r.inject("noise", count=2000, p=1e-3),
        backends=("emulator",),
        reconnect=True,
    ),
    Row(
        "byte corruption 1e-2",
        {"backend", "encoder_jump", "tracking"},
        3,
        lambda r, s: r.inject("noise", count=2000, p=1e-2),
        backends=("emulator",),
        reconnect=True,
    ),
    Row("dropped reply", {"backend"}, 1, lambda r, s: r.inject("drop")),
    Row(
        "reply later than its timeout",
        {"backend"},
        4,
        lambda r, s: r.inject("stale", count=10) if r.kind == "sim" else r.inject("delay", seconds=0.6),
    ),
    Row("wrong command byte", {"backend"}, 1, lambda r, s: r.inject("wrong_cmd"), backends=("emulator",)),
    Row(
        "power loss and return",
        {"backend", "tracking"},
        11,
        lambda r, s: r.inject("power_loss"),
        reconnect=True,
    ),
    Row("encoder glitch", {"encoder_jump"}, 1, lambda r, s: r.inject("glitch", offset=0.3)),
    Row("NaN in a reading", {"bad_reading"}, 1, lambda r, s: r.inject("nan"), backends=("sim",)),
    Row("NaN in the reference", {"non_finite"}, 1, None, plan=_nan_reference, phase=State.TRANSPORT),
    Row("supervisor stalled 0.5 s", {"overrun"}, 1, _stall),
    Row(
        "gripper does not close",
        {"gripper_timeout"},
        63,
        lambda r, s: r.inject("gripper_stuck"),
        at=0,
        phase=State.GRASP,
    ),
    Row(
        "motion into the table (plan corrupted)", {"table", "keep_out"}, 200, None, at=0, plan=_into_the_table
    ),
    Row("motion into a singular pose", {"singularity", "tracking"}, 200, None, at=0, plan=_into_singularity),
]
CASES = [pytest.param(row, kind, id=f"{kind}-{row.name}") for row in ROWS for kind in row.backends]
MEASURED: dict[str, dict[str, str]] = {}


def in_workspace(model: ArmModel, cfg: SupervisorConfig, q: np.ndarray) -> bool:
    p = fk(model, q)[:3, 3]
    return bool(
        np.all(p >= np.array(cfg.workspace_min) - 1e-9) and np.all(p <= np.array(cfg.workspace_max) + 1e-9)
    )


@pytest.mark.parametrize(("row", "kind"), CASES)
def test_fault_matrix(
    row: Row, kind: str, model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig, plan: Plan
) -> None:
    run_cfg = dataclasses.replace(cfg, **row.cfg) if row.cfg else cfg
    the_plan = row.plan(plan, model, scene, run_cfg) if row.plan else plan
    wall = kind == "emulator"
    rig = make_rig(kind, model, the_plan.q_start)
    real_wait = rig.backend.link.timeout if wall else 0.0  # the real arm's: what the row measures
    if wall:
        rig.backend.link.timeout = LOADED
    try:
        injected: dict[str, float] = {}
        box: list[Supervisor] = []
        records: list[TickRecord] = []

        def inject_at(rec: TickRecord) -> None:
            records.append(rec)
            if row.inject is not None and rec.k == row.at and "k" not in injected:
                injected["k"] = rec.k
                injected["t"] = rec.t
                if wall:  # the real timing from here on
                    box[0].cfg = run_cfg
                    rig.backend.link.timeout = real_wait
                row.inject(rig, box[0])

        sup_cfg = dataclasses.replace(run_cfg, overrun=LOADED) if wall else run_cfg
        sup = Supervisor(rig.backend, model, scene, sup_cfg, the_plan, clock=rig.clock, sinks=[inject_at])
        box.append(sup)
        result: RunResult = sup.run()
        assert result.fault is not None, f"{row.name}: the run ended {result.result} without a fault"
        assert result.fault.code in row.codes, result.fault
        k_inj = injected.get("k", -1)
        if row.phase is not None:  # the fault shows once that state starts
            start = next(tr.t for tr in result.transitions if tr.target is row.phase)
            k_inj = next(rec.k for rec in records if abs(rec.t - start) < 1e-9)
        detected_in = result.ticks - k_inj
        note = ""
        if row.name.startswith("byte corruption"):
            # Line noise hits at random: count from the last corrupted reply before the fault.
            # The end of the tick that latched the fault (its reading came during it).
            t_fault = (
                next(tr.t for tr in result.transitions if tr.target is State.FAULT) + rig.clock.t0 + cfg.dt
            )
            hits = [t for t, _, _ in rig.backend.emulator.fault_log if t <= t_fault]
            assert hits, "faulted before any reply was corrupted"
            detected_in = math.ceil((t_fault - hits[-1]) / cfg.dt)
            note = f" ({len(hits) - 1} earlier corrupted replies absorbed)"
        assert 0 < detected_in <= row.within, (row.name, detected_in, result.fault)
        MEASURED.setdefault(row.name, {})[kind] = f"{detected_in} ticks: {result.fault.code}{note}"
        # Held: at rest soon after (a backend whose link is gone halts on its own watchdog).
        if kind == "sim":
            rig.wait(0.5)
        else:
            time.sleep(0.5)
        q_now, dq_now = rig.true_state()
        assert float(np.max(np.abs(dq_now))) < 1e-6, dq_now
        if row.name.startswith("supervisor stalled"):
            # The backend halted by itself during the stall: at most one command's worth of motion.
            moved = float(np.max(np.abs(q_now - rig.stall_q)))  # type: ignore[attr-defined]
            fastest = max(float(np.max(np.abs(r.sent.dq))) for r in records[-3:])
            lead = (
                cfg.command_timeout
                if kind == "sim"
                else rig.backend.lead_seconds(np.full(model.n, fastest), cfg.dt) + 0.1
            )
            assert moved <= fastest * lead + 0.01, (moved, fastest)
        # Nothing unsafe ever reached the arm.
        assert rig.out_of_limit() == 0
        assert all(np.all(np.isfinite(q)) for q in rig.targets())
        assert all(in_workspace(model, cfg, q) for q in rig.targets())
        # Recovery: reset, then a new run from the measured position; its first command is
        # that position (plus at most one period of the new reference's motion).
        if row.reconnect or kind == "sim":
            rig.reset()
        else:
            rig.backend.hold()
        q_meas = rig.backend.read().q
        n_before = len(rig.targets())
        again = (
            make_move_plan(model, scene, cfg, q_meas, model.home_q, dry_run=False)
            if float(np.max(np.abs(q_meas - model.home_q))) > 1e-3
            else None
        )
        if again is not None:
            probe = Supervisor(rig.backend, model, scene, cfg, again, clock=rig.clock, max_time=0.3)
            probe.run()
            assert len(rig.targets()) > n_before, probe.fault
            first = rig.targets()[n_before]
            assert float(np.max(np.abs(first - q_meas))) < 0.02, (first, q_meas)
    finally:
        rig.backend.close()


def test_a_motion_into_the_table_or_the_box_is_refused_by_the_plan(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> None:
    from myarm_hil.errors import PlanError

    down = model.home_q.copy()
    down[1] = model.q_max[1] - 0.05  # J2 swings the arm down through the table
    with pytest.raises(PlanError) as info:
        make_move_plan(model, scene, cfg, model.home_q, down, name="home")
    assert "table" in str(info.value) and "the joint path to home" in str(info.value)
    into_box = model.home_q.copy()
    into_box[0] = model.q_max[0] - 0.05  # J1 swings the wrist through the box
    with pytest.raises(PlanError) as info:
        make_move_plan(model, scene, cfg, model.home_q, into_box, name="home")
    assert "inside the box" in str(info.value)


def test_from_inside_the_clearance_the_way_home_is_planned_and_runs(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> None:
    """A stop from speed can leave the arm inside the clearance of the table (the emulator's
    servos coast on a loaded machine): home must still be planned and driven from there."""
    from myarm_hil.errors import PlanError
    from myarm_hil.kinematics import ik
    from myarm_hil.kinematics.arm import joint_transforms
    from myarm_hil.kinematics.lie import make_T
    from myarm_hil.supervisor.safety import SafetyContext, body_clearance

    ctx = SafetyContext.build(model, scene, cfg)
    r = ik(model, make_T(np.diag([1.0, -1.0, -1.0]), np.array([0.15, 0.0, 0.011])), [model.home_q])
    assert r.ok
    q_in = r.q
    assert -cfg.clearance < body_clearance(ctx, joint_transforms(model, q_in)) < 0.0  # 2 mm of 3
    plan = make_move_plan(model, scene, cfg, q_in, model.home_q, dry_run=False)
    clock = SimClock()
    with KinematicSim(model, clock=clock, q0=q_in) as sim:
        result = Supervisor(sim, model, scene, cfg, plan, clock=clock).run()
        assert result.result == "done", result.fault
        assert float(np.max(np.abs(sim.truth()[0] - model.home_q))) < 1e-3
    # A start touching the table is no stop inside the clearance: refused where it starts.
    r = ik(model, make_T(np.diag([1.0, -1.0, -1.0]), np.array([0.15, 0.0, 0.005])), [q_in])
    assert r.ok and body_clearance(ctx, joint_transforms(model, r.q)) < -cfg.clearance
    with pytest.raises(PlanError, match=r"at 0 %: tool -0.005 m above the table"):
        make_move_plan(model, scene, cfg, r.q, model.home_q, dry_run=False)
    # A path that goes deeper from there is refused, one degree in.
    deeper = q_in.copy()
    deeper[1] += 0.05  # J2 forward: the tool down
    with pytest.raises(PlanError, match=r"at 33 %: tool -?0.00\d m above the table"):
        make_move_plan(model, scene, cfg, q_in, deeper, name="home", dry_run=False)


def test_a_scene_with_the_box_over_the_cube_is_refused_by_the_plan(
    model: ArmModel, scene: SceneConfig, cfg: SupervisorConfig
) -> None:
    from myarm_hil.errors import PlanError

    T_box = scene.T_s_box.copy()
    T_box[:3, 3] = [scene.T_s_cube[0, 3], scene.T_s_cube[1, 3], T_box[2, 3]]  # the box on the cube
    bad = dataclasses.replace(scene, T_s_box=T_box, T_s_hole=scene.T_s_hole)
    with pytest.raises(PlanError) as info:
        make_plan(model, bad, cfg, dry_run=False)
    assert "box" in str(info.value) or "table" in str(info.value), str(info.value)


@pytest.mark.parametrize("lead", [0.05, 0.1])
def test_the_emulated_arm_halts_by_itself_when_commands_stop(model: ArmModel, lead: float) -> None:
    # The serial backend's watchdog: each command is a position target `lead` seconds of motion
    # ahead, so with no fresh command the arm stops there (and brakes): no runaway.
    from myarm_hil.backend import JointCommand

    rig = make_rig("emulator", model, model.home_q)
    try:
        backend = rig.backend
        backend.lead_periods = lead / 0.05  # [s] → periods of the 20 Hz stream below
        q0 = backend.read().q
        dq = np.zeros(model.n)
        dq[0] = 0.5
        for _ in range(10):  # 0.5 s of streaming at 20 Hz
            q = backend.read().q
            backend.write(JointCommand(q, dq, 0.1, rig.clock.now(), period=0.05))
            time.sleep(0.05)
        q_last = backend.emulator.q
        time.sleep(1.0)  # the supervisor is gone
        em = backend.emulator
        assert float(np.max(np.abs(em.dq))) == 0.0
        overrun = float(em.q[0] - q_last[0])
        assert 0.0 <= overrun <= 0.5 * (lead + 0.05) + 0.01, overrun
        assert em.q[0] > q0[0] + 0.1  # it did move while commanded
    finally:
        rig.backend.close()
