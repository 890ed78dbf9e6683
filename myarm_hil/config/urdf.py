"""A URDF robot → :class:`~myarm_hil.kinematics.ArmModel` (SI: m, rad, s), with its sidecar.

``robot.urdf`` is parsed with yourdfpy (the optional ``urdf`` extra). What a URDF does not say
comes from the sidecar ``robot.urdf.toml`` beside it (:func:`sidecar_path`), every key optional::

    [urdf]
    name = "my-arm"            # default: <robot name="...">
    base_link = "base_link"    # the base frame {s}; default: the URDF's root link
    tool_link = "tool0"        # default: the one link past every moving joint
    home_q_deg = [...]         # default: 0 where strictly inside a joint's limits, else its middle
    default_dq_max = 1.0       # rad/s, for a joint whose <limit> gives no velocity
    [urdf.tcp]                 # the tool point in tool_link's frame; default: its origin
    position = [0, 0, 0.075]
    rpy_deg = [0, 0, 0]
    [urdf.joints.NAME]         # replaces the URDF's: limits (a continuous joint needs them), speed
    q_min_deg = -180
    q_max_deg = 180
    dq_max = 1.5
    [urdf.links]               # as a robot TOML file's [robot.links]
    radius = 0.025             # default: ArmModel's
    chain = [...]              # default: the moving joints' origins (from the second) and the tool link's

The chain base_link → tool_link becomes the model: its revolute (or continuous) joints in order,
fixed joints composed into the next frame. What the model cannot represent is refused with one
ConfigError naming the file, the joint and what to do: a prismatic, floating or planar joint on
the chain, a mimic joint, a moving joint off the chain (a gripper's fingers, say), a continuous
joint without limits in the sidecar.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from myarm_hil.config.reader import Num, Table, field_defaults, read_toml
from myarm_hil.config.robot import DQ_MAX, RADIUS, chain_points
from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.arm import ArmModel, ChainPoint
from myarm_hil.kinematics.lie import Array, make_T
from myarm_hil.kinematics.screws import JointFrame, screw_axes

URDF_EXTRA = "pip install 'myarm-hil[urdf]'"
_MOVING = ("revolute", "continuous")
_MAX_JOINTS = 12  # as a robot TOML file's screw_axes


def sidecar_path(urdf: str | Path) -> Path:
    """The sidecar of ``robot.urdf``: ``robot.urdf.toml`` in the same folder."""
    p = Path(urdf)
    return p.with_name(p.name + ".toml")


@dataclass(frozen=True, eq=False)
class Sidecar:
    """What the sidecar says (None: the URDF's own or the documented default). SI."""

    file: str = "<none>"
    name: str | None = None
    base_link: str | None = None
    tool_link: str | None = None
    T_tool_tcp: Array = field(default_factory=lambda: np.eye(4))
    home_q_deg: Array | None = None
    # A joint whose <limit> has no velocity (or 0) [rad/s]: the owner of this default.
    default_dq_max: float = 1.0
    joints: dict[str, dict[str, float]] = field(default_factory=dict)  # q_min, q_max [rad], dq_max
    link_radius: float | None = None
    chain: tuple[ChainPoint, ...] | None = None
    # The Table of [urdf], kept to name its keys in later messages.
    table: Table | None = None


@dataclass(frozen=True, eq=False)
class UrdfChain:
    """The chain base → tool as the model sees it, for the viewer (:mod:`myarm_hil.app.urdf_view`)."""

    root_link: str
    base_link: str
    tool_link: str
    T_root_base: Array  # the base link in the root link's frame (fixed joints only)


def require_yourdfpy() -> Any:
    """``import yourdfpy``, or one ConfigError naming the extra."""
    try:
        import yourdfpy
    except ImportError:
        raise ConfigError(
            "--robot", "yourdfpy", "not installed", f"a .urdf robot needs the URDF extra: {URDF_EXTRA}"
        ) from None
    return yourdfpy


def load_urdf(path: str | Path) -> ArmModel:
    """Read ``path`` (a .urdf) and its sidecar into an :class:`ArmModel`.

    Raises ConfigError naming the file, the joint or key, and what is allowed.
    """
    model, _ = load_urdf_chain(path)
    return model


def load_urdf_chain(path: str | Path) -> tuple[ArmModel, UrdfChain]:
    """:func:`load_urdf`, and where the model's chain sits in the URDF's tree."""
    file = str(path)
    robot = _parse(Path(path))
    side = read_sidecar(sidecar_path(path))
    links = {link.name for link in robot.links}
    parent_joint = {j.child: j for j in robot.joints}
    roots = sorted(links - set(parent_joint))
    if len(roots) != 1:
        raise ConfigError(file, "<links>", roots, "a URDF is one tree: exactly one link with no parent joint")
    root = roots[0]
    base = _link(side, "base_link", side.base_link, links) or root
    tool = _link(side, "tool_link", side.tool_link, links) or _default_tool(file, robot, base, parent_joint)
    path_joints = _path(file, side, base, tool, parent_joint)
    on_chain = {j.name for j in path_joints}
    for j in robot.joints:
        if j.type != "fixed" and j.name not in on_chain:
            raise ConfigError(
                file,
                f"joint {j.name!r}",
                j.type,
                f"moves link {j.child!r} off the chain {base} → {tool}: the model is one serial chain; "
                "make that joint fixed, or choose a tool_link past it in " + sidecar_path(file).name,
            )
    # The chain at q = 0: each link's frame in the base frame, fixed joints composed.
    frames: list[JointFrame] = []
    T = np.eye(4)
    for j in path_joints:
        T = T @ _origin(j)
        if j.type != "fixed":
            frames.append(JointFrame(j.name, T.copy(), np.asarray(j.axis, dtype=np.float64)))
    if not frames:
        raise ConfigError(file, "<joints>", f"{base} → {tool}", "the chain has no revolute joint")
    if len(frames) > _MAX_JOINTS:
        raise ConfigError(file, "<joints>", len(frames), f"at most {_MAX_JOINTS} joints on the chain")
    moving = [j for j in path_joints if j.type != "fixed"]
    n = len(frames)
    q_min, q_max, dq_max = _limits(file, side, moving)
    d = field_defaults(ArmModel)
    model = ArmModel(
        name=side.name or robot.name or Path(file).stem,
        screw_axes=screw_axes(frames),
        M=T @ side.T_tool_tcp,
        q_min=q_min,
        q_max=q_max,
        dq_max=dq_max,
        home_q=_home(side, q_min, q_max, n),
        joint_names=tuple(f.name for f in frames),
        chain=side.chain if side.chain is not None else _default_chain(frames, tool, T),
        link_radius=d["link_radius"] if side.link_radius is None else side.link_radius,
        source=file,
    )
    for c in model.chain:
        if c.joints > n:
            raise ConfigError(side.file, "urdf.links.chain", c.name, f"joints must be 0..{n}")
    T_root_base = np.eye(4)
    link = base
    while link != root:
        j = parent_joint[link]
        if j.type != "fixed":
            raise ConfigError(
                file,
                f"joint {j.name!r}",
                j.type,
                f"moves base_link {base!r} against the URDF's root {root!r}: only fixed joints may "
                "lie above the base",
            )
        T_root_base = _origin(j) @ T_root_base
        link = j.parent
    return model, UrdfChain(root, base, tool, T_root_base)


def _parse(path: Path) -> Any:
    """The URDF's robot description (yourdfpy's), after a plain XML check: a malformed file gets
    its line and column here, not yourdfpy's own log lines."""
    file = str(path)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(
            file, "<file>", file, "no such robot file (give an existing .urdf or .toml path)"
        ) from None
    except OSError as exc:
        raise ConfigError(file, "<file>", file, f"the robot file cannot be read ({exc.strerror})") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ConfigError(file, "<syntax>", str(exc), "the file is not valid XML") from None
    if root.tag != "robot":
        raise ConfigError(file, "<root>", root.tag, "a URDF's root element is <robot>")
    for kind in ("link", "joint"):
        seen: set[str] = set()
        for el in root.iter(kind):
            name = el.get("name")
            if not name:
                raise ConfigError(file, f"<{kind}>", ET.tostring(el, encoding="unicode")[:60], "needs a name")
            if name in seen:
                raise ConfigError(file, f"{kind} {name!r}", name, f"{kind} names must be unique")
            seen.add(name)
    for el in root.iter("joint"):
        for end in ("parent", "child"):
            sub = el.find(end)
            if sub is None or not sub.get("link"):
                raise ConfigError(file, f"joint {el.get('name')!r}", f"<{end}>", f'needs <{end} link="..."/>')
            if sub.get("link") not in {x.get("name") for x in root.iter("link")}:
                raise ConfigError(
                    file,
                    f"joint {el.get('name')!r}",
                    sub.get("link"),
                    f"its {end} is not a link of this file",
                )
    yourdfpy = require_yourdfpy()
    try:
        urdf = yourdfpy.URDF.load(file, build_scene_graph=False, load_meshes=False)
    except Exception as exc:  # yourdfpy raises what its parser meets (ValueError, KeyError, ...)
        raise ConfigError(file, "<urdf>", str(exc), "yourdfpy cannot read this URDF") from None
    return urdf.robot


def _origin(j: Any) -> Array:
    return np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64)


def _link(side: Sidecar, key: str, name: str | None, links: set[str]) -> str | None:
    if name is not None and name not in links:
        assert side.table is not None
        raise side.table.fail(key, name, "must be a link of the URDF: " + ", ".join(sorted(links)))
    return name


def _default_tool(file: str, robot: Any, base: str, parent_joint: dict[str, Any]) -> str:
    """The one leaf link whose path from ``base`` holds every moving joint."""
    moving = {j.name for j in robot.joints if j.type != "fixed"}
    parents = {j.parent for j in robot.joints}
    fits = []
    for leaf in sorted({link.name for link in robot.links} - parents):
        names, link = set(), leaf
        while link != base and link in parent_joint:
            names.add(parent_joint[link].name)
            link = parent_joint[link].parent
        if link == base and moving <= names:
            fits.append(leaf)
    if len(fits) != 1:
        raise ConfigError(
            file,
            "<tool link>",
            fits,
            "cannot tell the tool link: name it as tool_link in " + sidecar_path(file).name,
        )
    return str(fits[0])


def _path(file: str, side: Sidecar, base: str, tool: str, parent_joint: dict[str, Any]) -> list[Any]:
    """The joints from ``base`` down to ``tool``, in order; each on the chain checked."""
    joints, link = [], tool
    while link != base:
        j = parent_joint.get(link)
        if j is None:
            why = f"is not below base_link {base!r}: choose links on one branch of the tree"
            if side.table is not None:
                raise side.table.fail("tool_link", tool, why)
            raise ConfigError(file, "tool_link", tool, why)
        joints.append(j)
        link = j.parent
    joints.reverse()
    for j in joints:
        if j.type not in ("fixed", *_MOVING):
            raise ConfigError(
                file,
                f"joint {j.name!r}",
                j.type,
                "the model's joints are revolute (or continuous, with limits in the sidecar) and "
                "fixed ones compose: make it one of those, or end the chain before it",
            )
        if j.mimic is not None:
            raise ConfigError(
                file,
                f"joint {j.name!r}",
                f"mimic {j.mimic.joint}",
                "a mimic joint has no place in the model's chain: make it fixed, or end the chain before it",
            )
    return joints


def _limits(file: str, side: Sidecar, moving: list[Any]) -> tuple[Array, Array, Array]:
    """q_min, q_max [rad] and dq_max [rad/s] per moving joint: the sidecar's, else the URDF's."""
    lo, hi, speed = [], [], []
    for j in moving:
        own = side.joints.get(j.name, {})
        lim = j.limit
        a = own.get("q_min", None if lim is None or j.type == "continuous" else lim.lower)
        b = own.get("q_max", None if lim is None or j.type == "continuous" else lim.upper)
        if a is None or b is None:
            what = "a continuous joint" if j.type == "continuous" else "a revolute joint without <limit>"
            raise ConfigError(
                file,
                f"joint {j.name!r}",
                j.type,
                f"{what} needs limits for the model: give q_min_deg and q_max_deg under "
                f"[urdf.joints.{j.name}] in {sidecar_path(file).name}",
            )
        if not (math.isfinite(a) and math.isfinite(b) and a < b):
            raise ConfigError(
                file, f"joint {j.name!r} limit", (a, b), "needs finite lower < upper [rad] (or the sidecar's)"
            )
        v = own.get("dq_max", None if lim is None or not lim.velocity else lim.velocity)
        if v is None:
            v = side.default_dq_max
        if not DQ_MAX.lo < v <= DQ_MAX.hi:
            raise ConfigError(
                file,
                f"joint {j.name!r} velocity",
                v,
                f"must be in ({DQ_MAX.lo:g}, {DQ_MAX.hi:g}] rad/s: set dq_max under [urdf.joints.{j.name}] "
                f"in {sidecar_path(file).name}",
            )
        lo.append(float(a))
        hi.append(float(b))
        speed.append(float(v))
    return np.array(lo), np.array(hi), np.array(speed)


def _home(side: Sidecar, q_min: Array, q_max: Array, n: int) -> Array:
    if side.home_q_deg is None:
        # q = 0 is the URDF's own reference pose; where a joint cannot rest there, its middle.
        return np.where((q_min < 0.0) & (q_max > 0.0), 0.0, 0.5 * (q_min + q_max))
    assert side.table is not None
    if len(side.home_q_deg) != n:
        raise side.table.fail("home_q_deg", side.home_q_deg.tolist(), f"must be a list of {n} numbers")
    home = np.radians(side.home_q_deg)
    outside = np.nonzero((home <= q_min) | (home >= q_max))[0]
    if outside.size:
        i = int(outside[0])
        raise side.table.fail(
            f"home_q_deg[{i}]",
            float(side.home_q_deg[i]),
            f"must be strictly inside joint {i + 1}'s limits ({math.degrees(q_min[i]):g}, "
            f"{math.degrees(q_max[i]):g}) deg",
        )
    return np.asarray(home)


def _default_chain(frames: list[JointFrame], tool: str, T_s_tool: Array) -> tuple[ChainPoint, ...]:
    """The joints' origins from the second on (the first's never moves: it stands on the base),
    and the tool link's origin; a point where the one before it is, left out."""
    pts = [ChainPoint(f.name, i, f.T_s_joint[:3, 3].copy()) for i, f in enumerate(frames) if i > 0]
    pts.append(ChainPoint(tool, len(frames), T_s_tool[:3, 3].copy()))
    out: list[ChainPoint] = []
    for p in pts:
        if out and float(np.linalg.norm(p.p0 - out[-1].p0)) < 1e-9:
            out[-1] = ChainPoint(out[-1].name, max(out[-1].joints, p.joints), out[-1].p0)
            continue
        out.append(p)
    return tuple(out)


_DQ_DEFAULT = Num("default_dq_max", DQ_MAX.lo, DQ_MAX.hi, lo_open=True, unit="rad/s")
_LIMIT_DEG = 360.0  # a joint limit in the sidecar, either way from 0


def read_sidecar(path: Path) -> Sidecar:
    """The sidecar at ``path``, or the defaults when there is none."""
    if not path.is_file():
        return Sidecar()
    file, top = read_toml(path, "URDF sidecar")
    u = top.table("urdf")
    name = u.raw("name", None)
    if name is not None and (not isinstance(name, str) or not name):
        raise u.fail("name", name, "must be a non-empty string")
    base, tool = (_string(u, k) for k in ("base_link", "tool_link"))
    tcp = u.table("tcp", required=False)
    T_tool_tcp = make_T(tcp.rotation("rpy_deg", np.eye(3)), tcp.vector("position", 3, (0.0, 0.0, 0.0)))
    tcp.finish()
    home = None if u.absent("home_q_deg") else _list(u, "home_q_deg")
    d = field_defaults(Sidecar)
    dq_default = u.num(_DQ_DEFAULT, d["default_dq_max"])
    joints: dict[str, dict[str, float]] = {}
    jt = u.table("joints", required=False)
    for jname in list(jt.data):
        one = jt.table(jname)
        own: dict[str, float] = {}
        for key, spec in (("q_min", "q_min_deg"), ("q_max", "q_max_deg")):
            if not one.absent(spec):
                own[key] = math.radians(one.number(spec, lo=-_LIMIT_DEG, hi=_LIMIT_DEG, unit="deg"))
        if not one.absent(DQ_MAX.key):
            own["dq_max"] = one.num(DQ_MAX)
        one.finish()
        joints[jname] = own
    jt.finish()
    links = u.table("links", required=False)
    radius = None if links.absent(RADIUS.key) else links.num(RADIUS)
    chain = None if links.absent("chain") else chain_points(links, _MAX_JOINTS)
    links.finish()
    u.finish()
    top.finish()
    return Sidecar(file, name, base, tool, T_tool_tcp, home, dq_default, joints, radius, chain, u)


def _string(t: Table, key: str) -> str | None:
    value = t.raw(key, None)
    if value is not None and (not isinstance(value, str) or not value):
        raise t.fail(key, value, "must be a link name (a non-empty string)")
    return value


def _list(t: Table, key: str) -> Array:
    value = t.raw(key)
    if not isinstance(value, list):
        raise t.fail(key, value, "must be a list of numbers, one per joint")
    return t.vector(key, len(value))
