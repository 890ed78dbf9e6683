"""The robot file's ``[robot]`` table → :class:`~myarm_hil.kinematics.ArmModel` (SI: m, rad, s).

The file writes angles in degrees where a key says ``_deg``. A ``[can]`` table beside it (a CAN
arm's motors) is read by :func:`myarm_hil.driver.can_config.load_can_arm`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from myarm_hil.config.reader import DEFAULT_ROBOT, Num, Table, check_number, field_defaults, read_toml
from myarm_hil.kinematics.arm import ArmModel, ChainPoint
from myarm_hil.kinematics.lie import Array, make_T

RADIUS = Num("radius", 0.0, 0.2, unit="m")
DQ_MAX = Num("dq_max", 0.0, 10.0, lo_open=True, unit="rad/s")


def load_robot(path: str | Path = DEFAULT_ROBOT) -> ArmModel:
    """Read a robot file into an :class:`ArmModel` (screw axes 6×n rows [ω; v], M 4×4, SI): a
    robot TOML file, or a ``.urdf`` with its sidecar (:mod:`myarm_hil.config.urdf`).

    Raises ConfigError naming the file, the key, the value and what is allowed.
    """
    if Path(path).suffix.lower() == ".urdf":
        from myarm_hil.config.urdf import load_urdf

        return load_urdf(path)
    file, top = read_toml(path, "robot")
    r = top.table("robot")
    name = r.raw("name")
    if not isinstance(name, str) or not name:
        raise r.fail("name", name, "must be a non-empty string")
    S = _screw_axes(r)
    n = S.shape[1]
    names = r.raw("joint_names")
    if not isinstance(names, list) or len(names) != n or not all(isinstance(x, str) for x in names):
        raise r.fail("joint_names", names, f"must be a list of {n} strings (one per screw axis)")
    q_min_deg, q_max_deg = _joint_limits(r, n)
    dq_max = r.vector("dq_max", n)
    for i, x in enumerate(dq_max):
        if not DQ_MAX.lo < x <= DQ_MAX.hi:
            raise r.fail(f"dq_max[{i}]", float(x), f"must be in ({DQ_MAX.lo:g}, {DQ_MAX.hi:g}] rad/s")
    home_deg = r.vector("home_q_deg", n)
    outside = np.nonzero((home_deg <= q_min_deg) | (home_deg >= q_max_deg))[0]
    if outside.size:
        i = int(outside[0])
        raise r.fail(
            f"home_q_deg[{i}]",
            r.data["home_q_deg"][i],
            f"must be strictly inside the joint limits ({q_min_deg[i]:g}, {q_max_deg[i]:g})",
        )
    tool = r.table("tool")
    M = make_T(tool.rotation("rpy_deg"), tool.vector("position", 3))
    tool.finish()
    d = field_defaults(ArmModel)
    links = r.table("links", required=False)
    radius = links.num(RADIUS, d["link_radius"])
    chain = d["chain"] if links.absent("chain") else chain_points(links, n)
    links.finish()
    r.finish()
    top.raw("can", None)  # a CAN arm's motor table: read by load_can_arm
    top.finish()
    return ArmModel(
        name=name,
        screw_axes=S,
        M=M,
        q_min=np.radians(q_min_deg),
        q_max=np.radians(q_max_deg),
        dq_max=dq_max,
        home_q=np.radians(home_deg),
        joint_names=tuple(names),
        chain=chain,
        link_radius=radius,
        source=file,
    )


def _screw_axes(r: Table) -> Array:
    """The ``screw_axes`` rows as a 6×n matrix, each a unit rotation axis (or a unit prismatic v)."""
    axes = r.raw("screw_axes")
    if not isinstance(axes, list) or not 1 <= len(axes) <= 12:
        raise r.fail("screw_axes", axes, "must be a list of 1 to 12 rows [wx, wy, wz, vx, vy, vz]")
    rows = []
    for i, row in enumerate(axes):
        if not isinstance(row, list) or len(row) != 6:
            raise r.fail(f"screw_axes[{i}]", row, "must be a row of 6 numbers [wx, wy, wz, vx, vy, vz]")
        vec = np.array(
            [check_number(r, f"screw_axes[{i}][{j}]", x, -10, 10, False, "") for j, x in enumerate(row)]
        )
        w = float(np.linalg.norm(vec[:3]))
        if not (abs(w - 1.0) < 1e-6 or (w < 1e-9 and abs(np.linalg.norm(vec[3:]) - 1.0) < 1e-6)):
            raise r.fail(f"screw_axes[{i}]", row, "needs a unit rotation axis (or a unit prismatic v)")
        rows.append(vec)
    return np.array(rows).T


def _joint_limits(r: Table, n: int) -> tuple[Array, Array]:
    """``q_min_deg`` and ``q_max_deg`` [deg], each minimum below its maximum."""
    q_min_deg, q_max_deg = r.vector("q_min_deg", n), r.vector("q_max_deg", n)
    bad = np.nonzero(q_min_deg >= q_max_deg)[0]
    if bad.size:
        i = int(bad[0])
        raise r.fail(
            f"q_max_deg[{i}]",
            r.data["q_max_deg"][i],
            f"must be above q_min_deg[{i}] = {q_min_deg[i]:g}",
        )
    return q_min_deg, q_max_deg


def chain_points(links: Table, n: int) -> tuple[ChainPoint, ...]:
    """The ``chain`` list of centre-line points (each moved by 0..n joints)."""
    items = links.raw("chain")
    if not isinstance(items, list):
        raise links.fail("chain", items, "must be a list of tables {name, joints, position}")
    chain = []
    for i, item in enumerate(items):
        c = links.sub("chain", i, item, "must be a table {name, joints, position}")
        cname = c.raw("name")
        if not isinstance(cname, str):
            raise c.fail("name", cname, "must be a string")
        joints = c.whole(Num("joints", 0, n), None, f"must be a whole number 0..{n}")
        chain.append(ChainPoint(cname, joints, c.vector("position", 3)))
        c.finish()
    return tuple(chain)
