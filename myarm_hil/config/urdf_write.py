"""An :class:`~myarm_hil.kinematics.ArmModel` → a URDF and its sidecar (``myarm-hil urdf``).

Loading the two back (:func:`myarm_hil.config.urdf.load_urdf`) gives the same model: the joint
limits and speeds in each ``<limit>``, the name, home, link radius and chain in the sidecar,
every number written with all its digits. Only the standard library is needed (no yourdfpy).

The frames: every link frame is parallel to the base frame at q = 0 (so each ``<axis>`` is the
screw's ω as it is), and joint i sits at the point of its axis nearest the first chain point it
moves (:func:`~myarm_hil.kinematics.screws.axis_points`). Each link is drawn as a cylinder of
the model's link radius from its joint to the next (the base link's from its origin to the
first joint, the last link's to the tool point); a fixed joint carries the tool point, link
``tcp``, at M.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from myarm_hil.config.urdf import sidecar_path
from myarm_hil.errors import ConfigError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array, R_to_rpy, exp3
from myarm_hil.kinematics.screws import axis_points, pitch

BASE_LINK = "base_link"
TOOL_LINK = "tcp"
_NO_PITCH = 1e-9  # |ω · v| [m/rad] below which a screw is a pure rotation (a URDF revolute joint)


def _num(x: float) -> str:
    return repr(float(x))  # the shortest text that reads back as the same float


def _nums(xs: Array | list[float] | tuple[float, ...]) -> str:
    return " ".join(_num(x) for x in xs)


def check_writable(model: ArmModel) -> None:
    """ConfigError unless every joint is a rotation about a line (what a URDF revolute joint is)."""
    S = model.screw_axes
    for i in range(model.n):
        w = float(np.linalg.norm(S[:3, i]))
        p = float(pitch(S[:, i : i + 1])[0])
        if abs(w - 1.0) > 1e-9 or abs(p) > _NO_PITCH:
            raise ConfigError(
                model.source,
                f"screw_axes[{i}]",
                S[:, i].tolist(),
                "a URDF joint here is revolute about a line: a unit ω with v ⊥ ω (no prismatic or "
                "helical joint)",
            )


def urdf_text(model: ArmModel) -> str:
    """The model as URDF XML (see the module's docstring for the frames and the geometry)."""
    check_writable(model)
    n = model.n
    pts = axis_points(model)
    robot = ET.Element("robot", name=model.name)
    robot.append(
        ET.Comment(
            f" written by myarm-hil from {Path(model.source).name}; the home pose, link radius and chain "
            "are in the sidecar beside it (this file's name + .toml). Effort is not modelled: 0. "
        )
    )
    ends = [np.zeros(3), *pts, model.M[:3, 3]]  # the link frames' origins, base first, then the TCP
    link_names = [BASE_LINK] + [f"link{i + 1}" for i in range(n)]
    for k, name in enumerate(link_names):
        link = ET.SubElement(robot, "link", name=name)
        _cylinder(link, ends[k + 1] - ends[k], model.link_radius)
    ET.SubElement(robot, "link", name=TOOL_LINK)
    for i in range(n):
        j = ET.SubElement(robot, "joint", name=model.joint_names[i], type="revolute")
        ET.SubElement(j, "parent", link=link_names[i])
        ET.SubElement(j, "child", link=link_names[i + 1])
        ET.SubElement(j, "origin", xyz=_nums(ends[i + 1] - ends[i]), rpy="0 0 0")
        ET.SubElement(j, "axis", xyz=_nums(model.screw_axes[:3, i]))
        ET.SubElement(
            j,
            "limit",
            lower=_num(model.q_min[i]),
            upper=_num(model.q_max[i]),
            velocity=_num(model.dq_max[i]),
            effort="0",
        )
    tcp_joint = "tcp_joint"
    while tcp_joint in model.joint_names:
        tcp_joint += "_"
    j = ET.SubElement(robot, "joint", name=tcp_joint, type="fixed")
    ET.SubElement(j, "parent", link=link_names[-1])
    ET.SubElement(j, "child", link=TOOL_LINK)
    ET.SubElement(j, "origin", xyz=_nums(model.M[:3, 3] - ends[n]), rpy=_nums(R_to_rpy(model.M[:3, :3])))
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def _cylinder(link: ET.Element, d: Array, radius: float) -> None:
    """A cylinder of ``radius`` from the link's origin along ``d`` (its frame), none if d ≈ 0."""
    length = float(np.linalg.norm(d))
    if length < 1e-9 or radius <= 0.0:
        return
    u = d / length
    # A URDF cylinder lies along its frame's z: turn z onto u (about z × u), centre it halfway.
    angle = math.atan2(float(np.linalg.norm(u[:2])), float(u[2]))
    axis = np.array([-u[1], u[0], 0.0])
    R = np.eye(3) if angle < 1e-12 else exp3(axis / np.linalg.norm(axis) * angle)
    visual = ET.SubElement(link, "visual")
    ET.SubElement(visual, "origin", xyz=_nums(0.5 * d), rpy=_nums(R_to_rpy(R)))
    geometry = ET.SubElement(visual, "geometry")
    ET.SubElement(geometry, "cylinder", radius=_num(radius), length=_num(length))
    material = ET.SubElement(visual, "material", name="myarm-link")
    ET.SubElement(material, "color", rgba="0.85 0.85 0.88 1")


def sidecar_text(model: ArmModel) -> str:
    """The sidecar that :func:`urdf_text`'s URDF needs to load back as ``model``."""
    home = _list(np.degrees(model.home_q))
    chain = ",\n".join(
        f"  {{ name = {_toml_str(c.name)}, joints = {c.joints}, position = [{_list(c.p0)}] }}"
        for c in model.chain
    )
    text = (
        f"# The sidecar of the URDF written from {Path(model.source).name} (README, URDF robots):\n"
        "# what a URDF does not say.\n"
        "[urdf]\n"
        f"name = {_toml_str(model.name)}\n"
        f'base_link = "{BASE_LINK}"\n'
        f'tool_link = "{TOOL_LINK}"\n'
        f"home_q_deg = [{home}]\n"
        "\n[urdf.links]\n"
        f"radius = {_num(model.link_radius)}\n"
    )
    # An empty chain is what a sidecar without one means too: the joints' origins would be taken.
    return text + (f"chain = [\n{chain}\n]\n" if model.chain else "chain = []\n")


def _list(xs: Array) -> str:
    return ", ".join(_num(x) for x in xs)


def _toml_str(s: str) -> str:
    """A TOML basic string (JSON's escapes are TOML's for these)."""
    return json.dumps(s, ensure_ascii=False)


def write_urdf(model: ArmModel, path: str | Path) -> tuple[Path, Path]:
    """Write ``path`` (the URDF) and its sidecar beside it; both paths back."""
    urdf, side = Path(path), sidecar_path(path)
    text, side_text = urdf_text(model), sidecar_text(model)
    try:
        urdf.write_text(text, encoding="utf-8")
        side.write_text(side_text, encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(urdf), "<file>", str(urdf), f"cannot be written ({exc.strerror})") from None
    return urdf, side
