"""The arm in Rerun from its URDF: the viewer's own URDF loader draws the links (a user's meshes,
or the cylinders :mod:`myarm_hil.config.urdf_write` writes for a robot TOML file), and
``rerun.urdf`` computes each joint's transform as the arm moves.

Entities under ``<root>/world/robot/urdf``: the loader's geometry (``<robot name>/visual_geometries/…``),
``anchor`` (static: the URDF's root link in the world, the model's base frame {s}) and
``joints/<joint>`` (a fixed joint once, static; a moving one every sample). Frame names are the
URDF's link names, prefixed by the root (``robots.arm1.``) under one, so robots in one recording
stay apart;
the file the viewer reads is a copy in a temporary folder (link names prefixed, relative mesh
paths made absolute), kept while the view lives.
"""

from __future__ import annotations

import shutil
import tempfile
import weakref
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from myarm_hil.config.urdf import load_urdf_chain
from myarm_hil.config.urdf_write import urdf_text
from myarm_hil.errors import ArmError
from myarm_hil.kinematics.arm import ArmModel
from myarm_hil.kinematics.lie import Array, inv_T, quaternion_xyzw


class UrdfArm:
    """One robot's URDF view on a RecordingStream; :meth:`open` says why there is none."""

    def __init__(self, rr: Any, rec: Any, model: ArmModel, folder: str, path: Path, T_s_root: Array, p: str):
        self.rr, self.rec, self.model, self.p = rr, rec, model, p
        # The viewer's loader may read the copy after log_file_from_path returns: removed with the
        # view (or at exit), never before.
        weakref.finalize(self, shutil.rmtree, folder, ignore_errors=True)
        self.entity = f"{p}world/robot/urdf"
        self.tree = rr.urdf.UrdfTree.from_file_path(str(path))
        joints = {j.name: j for j in self.tree.joints()}
        self._moving = [joints[name] for name in model.joint_names]
        self._fixed = [j for j in joints.values() if j.name not in set(model.joint_names)]
        rec.log_file_from_path(path, entity_path_prefix=self.entity, static=True)
        rec.log(
            f"{self.entity}/anchor",
            rr.Transform3D(
                translation=T_s_root[:3, 3],
                quaternion=rr.Quaternion(xyzw=quaternion_xyzw(T_s_root[:3, :3])),
                parent_frame=f"tf#/{p}world",
                child_frame=self.tree.root_link().name,
            ),
            static=True,
        )
        for j in self._fixed:
            rec.log(f"{self.entity}/joints/{j.name}", j.compute_transform(0.0, clamp=False), static=True)

    @classmethod
    def open(cls, rr: Any, rec: Any, model: ArmModel, p: str) -> UrdfArm | str:
        """The view, or why it cannot be had (the caller keeps the line-strip arm alone)."""
        source = Path(model.source)
        folder = None
        try:
            if source.suffix.lower() == ".urdf":
                _, chain = load_urdf_chain(source)
                text, base_dir, T_s_root = (
                    source.read_text(encoding="utf-8"),
                    source.parent,
                    inv_T(chain.T_root_base),
                )
            else:
                text, base_dir, T_s_root = urdf_text(model), source.parent, np.eye(4)
            folder = tempfile.mkdtemp(prefix="myarm-urdf-")
            path = Path(folder) / (source.stem + ".urdf")
            # A frame name with no slash: the loader puts link names into entity paths too.
            path.write_text(viewer_copy(text, p.replace("/", "."), base_dir), encoding="utf-8")
            return cls(rr, rec, model, folder, path, T_s_root, p)
        except (ArmError, OSError, ET.ParseError, KeyError, RuntimeError, ValueError) as exc:
            if folder is not None:
                shutil.rmtree(folder, ignore_errors=True)
            return f"{type(exc).__name__}: {exc}"

    def update(self, q: Array) -> None:
        """Each moving joint's transform at q [rad] (the viewer places the links from them)."""
        for joint, x in zip(self._moving, q.tolist(), strict=True):
            self.rec.log(f"{self.entity}/joints/{joint.name}", joint.compute_transform(x, clamp=False))


def viewer_copy(text: str, prefix: str, base_dir: Path) -> str:
    """The URDF ``text`` with every link name (and reference to one) prefixed by ``prefix``, each
    relative mesh filename made absolute against ``base_dir`` (the copy lives elsewhere), each
    axis made unit and a ``<limit>``'s effort and velocity written where left out (what the
    viewer's parser needs to read it as yourdfpy does)."""
    root = ET.fromstring(text)
    if prefix:
        for link in root.iter("link"):
            link.set("name", prefix + link.get("name", ""))
        for joint in root.iter("joint"):
            for end in ("parent", "child"):
                el = joint.find(end)
                if el is not None:
                    el.set("link", prefix + el.get("link", ""))
    for axis in root.iter("axis"):  # rerun.urdf turns by a non-unit axis's length too
        xyz = np.array([float(x) for x in axis.get("xyz", "1 0 0").split()])
        if xyz.shape == (3,) and np.linalg.norm(xyz) > 0.0:
            axis.set("xyz", " ".join(repr(float(x)) for x in xyz / np.linalg.norm(xyz)))
    for limit in root.iter("limit"):
        for key in ("effort", "velocity"):  # optional to yourdfpy, required by the viewer's parser
            limit.set(key, limit.get(key, "0"))
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        if name and "://" not in name and not Path(name).is_absolute():
            mesh.set("filename", str((base_dir / name).resolve()))
    return ET.tostring(root, encoding="unicode")
