"""``myarm-hil teach``: the scene taught by hand instead of measured with a ruler.

The arm's servos are released (on real hardware only after the person confirms: the arm goes
limp), the person guides the tool to the grasp and presses Enter; the arm is held there and the
pose recorded; released again, the person guides the tool holding the cube into the hole's entry
and presses Enter; held and recorded. The servos are released for one pose at a time so that the
person can let go of the arm between the two (a released myArm falls under its own weight). The
scene is the base scene (``--scene``) with the cube and the hole those two poses give
(:mod:`myarm_hil.supervisor.teach`); it is written, loaded and planned from where the arm now is
(with the dry run on the backend's model). A problem names the taught pose at fault, and the
taught scene, with the recorded poses, is kept in ``OUT.rejected.toml``.

Enter records where the arm comes to rest: the arm is read until no joint has moved more than
:data:`REST_TOL` over :data:`REST_WINDOW` (at most :data:`REST_TIMEOUT`; otherwise it says so and
waits for Enter again), then the servos are engaged and the pose the arm is held at is recorded.
On a simulated backend this is also how the simulated person (``hand=FILE`` in the URL,
:mod:`myarm_hil.sim_backend.hand`) gets the time to move the arm before the pose is taken.

Ctrl-C at any point engages the servos where the arm is and exits 130; the end of input at a
prompt, 1; anything typed at a prompt but Enter, or any other error, one line and 2. The arm is
never left released.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from myarm_hil.backend import Backend, Clock, SimClock, WallClock, in_process, open_backend
from myarm_hil.config import (
    SceneConfig,
    SupervisorConfig,
    load_robot,
    load_scene,
    load_supervisor,
    with_poses,
)
from myarm_hil.errors import ArmError, ConfigError, PlanError
from myarm_hil.kinematics.arm import ArmModel, fk
from myarm_hil.kinematics.lie import Array, R_to_rpy
from myarm_hil.supervisor.dry_run import model_backend
from myarm_hil.supervisor.planner import make_plan
from myarm_hil.supervisor.teach import ENTRY, GRASP, taught_pose_at_fault, teach_scene

EXIT_INTERRUPTED = 130
# At rest: no joint moved more than REST_TOL [rad] over the last REST_WINDOW [s]; waited for at
# most REST_TIMEOUT [s] of the backend's clock.
REST_WINDOW = 0.4
REST_TOL = math.radians(0.1)
REST_TIMEOUT = 10.0
# Faster than this [rad/s] before the release, the arm is moving: teach does not release it.
MOVING = math.radians(1.0)

# (name, what the pose is, what the person is asked to do)
PROMPTS = (
    (
        "grasp",
        GRASP,
        "guide the tool to the grasp: the gripper around the cube as it will grip it, "
        "its axis into the cube's top",
    ),
    (
        "entry",
        ENTRY,
        "guide the tool, holding the cube as gripped, until the centre of the cube's leading "
        "face is on the hole's entry, the cube square in the hole",
    ),
)


class _Abort(Exception):
    """The session ends here: ``code`` to exit with, ``message`` the one line to say."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True, eq=False)
class Recorded:
    """One taught pose: the joints [rad] and the tool pose T_s_ee they give."""

    name: str
    q: Array
    T_s_ee: Array

    def describe(self) -> str:
        p, rpy = self.T_s_ee[:3, 3], np.degrees(R_to_rpy(self.T_s_ee[:3, :3]))
        return (
            f"tool at ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m, rpy ({rpy[0]:.1f}, {rpy[1]:.1f}, "
            f"{rpy[2]:.1f})°; joints {np.round(np.degrees(self.q), 2).tolist()}°"
        )

    def json(self) -> dict[str, object]:
        return {
            "q_deg": np.degrees(self.q).tolist(),
            "tool_position_m": self.T_s_ee[:3, 3].tolist(),
            "tool_rpy_deg": np.degrees(R_to_rpy(self.T_s_ee[:3, :3])).tolist(),
        }


def teach_command(args: argparse.Namespace) -> int:
    """``myarm-hil teach``: what the options ask for, then :func:`teach`."""
    out = sys.stderr if args.json else sys.stdout
    try:
        model = load_robot(args.robot)
        base = load_scene(args.scene)
        cfg = load_supervisor(args.config)
        out_path = _checked_out(args.out)
        clock: Clock = SimClock() if in_process(args.backend) else WallClock()
        backend = open_backend(args.backend, model=model, clock=clock)
    except ArmError as exc:
        return _fail(args.json, 2, f"myarm-hil: error: {exc}")
    return teach(
        backend,
        model,
        base,
        cfg,
        out_path,
        clock=clock,
        yes=args.yes,
        inp=sys.stdin,
        out=out,
        json_out=args.json,
    )


def _fail(json_out: bool, code: int, line: str, result: str = "error", **extra: object) -> int:
    print(line, file=sys.stderr, flush=True)
    if json_out:
        result = "interrupted" if code == EXIT_INTERRUPTED else result
        print(json.dumps({"result": result, "error": line, **extra}))
    return code


def _checked_out(path: Path) -> Path:
    """``--out``: a file that can be written (its folder exists and is writable)."""
    if path.is_dir():
        raise ConfigError("teach", "--out", str(path), "is a folder: give the scene file to write")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ConfigError("teach", "--out", str(path), f"its folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise ConfigError("teach", "--out", str(path), f"its folder {folder} is not writable")
    return path


def rejected_path(out: Path) -> Path:
    """Where a taught scene that does not pass is kept: ``scene.rejected.toml`` beside ``scene.toml``."""
    return out.with_name(f"{out.stem}.rejected{out.suffix or '.toml'}")


def teach(
    backend: Backend,
    model: ArmModel,
    base: SceneConfig,
    cfg: SupervisorConfig,
    out_path: Path,
    *,
    clock: Clock,
    yes: bool,
    inp: TextIO,
    out: TextIO,
    json_out: bool = False,
) -> int:
    """The teach session on ``backend`` (not yet connected; closed at the end), the person at
    ``inp`` / ``out``; returns the exit code. The arm is never left released."""
    recorded: list[Recorded] = []
    try:
        with backend:
            try:
                return _session(backend, model, base, cfg, out_path, clock, yes, inp, out, json_out, recorded)
            finally:
                if backend.released:
                    backend.engage_servos()  # holds where the person left the arm
    except _Abort as exc:
        return _fail(json_out, exc.code, f"myarm-hil: teach: {exc.message}")
    except KeyboardInterrupt:
        return _fail(
            json_out, EXIT_INTERRUPTED, "myarm-hil: teach: interrupted: the servos hold the arm where it is"
        )
    except ArmError as exc:
        return _fail(json_out, 2, f"myarm-hil: error: {exc}")


def _say(out: TextIO, line: str) -> None:
    print(line, file=out, flush=True)


def _line(inp: TextIO, what: str) -> str:
    """The next line the person typed; _Abort at the end of input."""
    line = inp.readline()
    if not line:
        raise _Abort(1, f"end of input at {what}: the servos hold the arm where it is; nothing written")
    return line.strip()


def _session(
    backend: Backend,
    model: ArmModel,
    base: SceneConfig,
    cfg: SupervisorConfig,
    out_path: Path,
    clock: Clock,
    yes: bool,
    inp: TextIO,
    out: TextIO,
    json_out: bool,
    recorded: list[Recorded],
) -> int:
    if not backend.can_release:
        backend.release_servos()  # raises, saying that this backend cannot
    _require_rest(backend, clock, cfg.dt)
    if not backend.simulated and not yes:
        _say(
            out,
            f"teach on {backend.url}: releasing the servos makes the arm go limp, and its joints "
            "fall under their own weight unless you hold it.",
        )
        _say(out, "Hold the arm, then type yes to release it:")
        answer = _line(inp, "the confirmation")
        if answer.lower() != "yes":
            raise _Abort(1, f"not released (typed {answer!r}): type yes, or pass --yes, to release the arm")
    for k, (name, what, ask) in enumerate(PROMPTS, start=1):
        backend.release_servos()
        _say(out, f"[{k}/{len(PROMPTS)}] servos released: {ask}; hold it still and press Enter")
        while True:
            typed = _line(inp, f"the {name} prompt")
            if typed:
                raise _Abort(
                    2,
                    f"expected Enter at the {name} prompt, got {typed!r}: "
                    "the servos hold the arm where it is; nothing written",
                )
            if _settled(backend, clock, cfg.dt):
                break
            _say(out, f"the arm did not come to rest within {REST_TIMEOUT:g} s: hold it still, press Enter")
        backend.engage_servos()
        q = backend.read().q
        recorded.append(Recorded(name, q, fk(model, q)))
        _say(out, f"recorded {what}: {recorded[-1].describe()} (the servos hold the arm)")
    return _write_and_validate(backend, model, base, cfg, out_path, out, json_out, recorded)


def _require_rest(backend: Backend, clock: Clock, dt: float) -> None:
    """Two readings ``dt`` [s] apart: ArmError if any joint moves faster than :data:`MOVING`."""
    s0 = backend.read()
    clock.sleep_until(clock.now() + dt)
    s1 = backend.read()
    if s1.faults:
        raise ArmError(f"{backend.url}: the arm reports {', '.join(s1.faults)}: teach needs a healthy arm")
    speed = np.abs(s1.q - s0.q) / max(s1.t - s0.t, 1e-9)
    j = int(np.argmax(speed))
    if speed[j] > MOVING:
        raise ArmError(
            f"{backend.url}: the arm is moving (J{j + 1} at {math.degrees(speed[j]):.1f}°/s): "
            "teach releases the servos only with the arm at rest"
        )


def _settled(backend: Backend, clock: Clock, dt: float) -> bool:
    """Read every ``dt`` [s] until no joint has moved more than REST_TOL over REST_WINDOW: True;
    False after REST_TIMEOUT."""
    window: deque[tuple[float, Array]] = deque()
    t0 = clock.now()
    while clock.now() - t0 <= REST_TIMEOUT:
        s = backend.read()
        window.append((s.t, s.q))
        while window[0][0] < s.t - REST_WINDOW:
            window.popleft()
        qs = np.array([q for _, q in window])
        if s.t - t0 >= REST_WINDOW and float(np.max(np.ptp(qs, axis=0))) <= REST_TOL:
            return True
        clock.sleep_until(clock.now() + dt)
    return False


def _header(backend: Backend, base: SceneConfig, recorded: list[Recorded], notes: tuple[str, ...]) -> str:
    stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    lines = [
        f"# Taught by `myarm-hil teach` on {backend.url} at {stamp}: the cube from {GRASP}, the hole",
        f"# from {ENTRY}; everything else is {Path(base.source).name}'s. The recorded poses:",
    ]
    lines += [f"#   {r.name}: {r.describe()}" for r in recorded]
    lines += [f"# note: {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _write_and_validate(
    backend: Backend,
    model: ArmModel,
    base: SceneConfig,
    cfg: SupervisorConfig,
    out_path: Path,
    out: TextIO,
    json_out: bool,
    recorded: list[Recorded],
) -> int:
    """The taught scene written (first as ``OUT.rejected.toml``), loaded and planned from where
    the arm is; renamed to ``OUT`` when it passes."""
    rejected = rejected_path(out_path)
    grasp, entry = recorded
    record: dict[str, object] = {r.name: r.json() for r in recorded}
    try:
        taught = teach_scene(base, grasp.T_s_ee, entry.T_s_ee)
    except PlanError as exc:
        rejected.write_text(_header(backend, base, recorded, ()), encoding="utf-8")
        return _refused(json_out, exc, rejected, record)
    for note in taught.notes:
        _say(out, f"  note: {note}")
    poses = {"cube": taught.scene.T_s_cube, "hole": taught.scene.T_s_hole}
    text = with_poses(Path(base.source).read_text(encoding="utf-8"), base.source, poses)
    rejected.write_text(_header(backend, base, recorded, taught.notes) + text, encoding="utf-8")
    q_now = backend.read().q
    _say(out, f"validating: {rejected.name} loaded and planned from where the arm is now")
    try:
        scene = load_scene(rejected)
        plan = make_plan(
            model,
            scene,
            cfg,
            q_now,
            progress=lambda m: _say(out, f"  {m}"),
            backend_factory=model_backend(backend.dynamics),
        )
    except (ConfigError, PlanError) as exc:
        return _refused(json_out, exc, rejected, record)
    os.replace(rejected, out_path)
    c, h = scene.T_s_cube[:3, 3], scene.T_s_hole[:3, 3]
    _say(
        out,
        f"wrote {out_path}: cube at ({c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}) m, hole at "
        f"({h[0]:.4f}, {h[1]:.4f}, {h[2]:.4f}) m; the planner accepts it from here "
        f"(insertion depth {plan.task.depth * 1000:.1f} mm, {plan.duration:.1f} s of motion)",
    )
    if json_out:
        print(
            json.dumps(
                {
                    "result": "taught",
                    "scene": str(out_path),
                    "cube": _pose_json(scene.T_s_cube),
                    "hole": _pose_json(scene.T_s_hole),
                    "recorded": record,
                    "notes": list(taught.notes),
                    "insertion_depth_m": plan.task.depth,
                    "duration_s": plan.duration,
                }
            )
        )
    return 0


def _pose_json(T: Array) -> dict[str, object]:
    return {"position_m": T[:3, 3].tolist(), "rpy_deg": np.degrees(R_to_rpy(T[:3, :3])).tolist()}


def _refused(json_out: bool, exc: ConfigError | PlanError, rejected: Path, record: dict[str, object]) -> int:
    pose = taught_pose_at_fault(exc)
    return _fail(
        json_out,
        2,
        f"myarm-hil: teach: {pose} is the problem: {exc} (the taught scene and the recorded poses "
        f"are in {rejected}; the arm is held)",
        result="rejected",
        problem=pose,
        file=str(rejected),
        recorded=record,
    )
