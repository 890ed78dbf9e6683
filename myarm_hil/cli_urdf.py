"""``myarm-hil urdf``: the robot model (a robot TOML file or a .urdf) written as a URDF with its
sidecar (:mod:`myarm_hil.config.urdf_write`), then loaded back and compared when yourdfpy is
there (the ``urdf`` extra)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from myarm_hil.config import load_robot
from myarm_hil.config.urdf import URDF_EXTRA, load_urdf
from myarm_hil.config.urdf_write import write_urdf
from myarm_hil.errors import ArmError
from myarm_hil.kinematics.arm import ArmModel, fk_batch

CHECK_SAMPLES = 200  # random configurations inside the limits the written file is checked at
CHECK_TOLERANCE = 1e-9  # [m] and [-]: the written numbers carry every digit, so ~1e-15 is usual


def urdf_command(args: argparse.Namespace) -> int:
    model = load_robot(args.robot)
    out: Path = args.out if args.out is not None else Path(f"{model.name}.urdf")
    if out.suffix.lower() != ".urdf":
        raise ArmError(f"--out {out}: name the file NAME.urdf (its sidecar is NAME.urdf.toml)")
    if out.resolve() == Path(args.robot).resolve():
        raise ArmError(f"--out {out}: is the robot file itself; write to another file")
    urdf, side = write_urdf(model, out)
    print(f"wrote {urdf} and its sidecar {side}")
    try:
        back = load_urdf(urdf)
    except ArmError as exc:
        if "yourdfpy" not in str(exc):
            raise
        print(f"not loaded back to check it: {URDF_EXTRA}")
        return 0
    err = max_fk_difference(model, back)
    if err > CHECK_TOLERANCE:
        raise ArmError(f"{urdf}: loaded back, its FK differs by {err:.3g} (a bug: please report it)")
    print(f"loaded back: the same model (FK within {err:.1e} over {CHECK_SAMPLES} configurations)")
    return 0


def max_fk_difference(a: ArmModel, b: ArmModel, samples: int = CHECK_SAMPLES) -> float:
    """The largest entry of FK_a(q) − FK_b(q) over ``samples`` seeded configurations in a's limits."""
    Q = np.random.default_rng(0).uniform(a.q_min, a.q_max, size=(samples, a.n))
    return float(np.max(np.abs(fk_batch(a, Q) - fk_batch(b, Q))))
