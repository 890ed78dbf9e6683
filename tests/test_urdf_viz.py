"""The Rerun view's URDF arm: real .rrd recordings read back, their link geometry present and their
joint transforms, composed from the world to the tool, where the model's FK puts the tool."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
yourdfpy = pytest.importorskip("yourdfpy")
from rerun.chunk import RrdReader  # noqa: E402

from myarm_hil.app.viz import Painter  # noqa: E402
from myarm_hil.config import DEFAULT_SCENE, DEFAULT_SUPERVISOR, load_robot, load_scene, load_supervisor  # noqa: E402
from myarm_hil.config.urdf import sidecar_path  # noqa: E402
from myarm_hil.kinematics.arm import ArmModel, fk  # noqa: E402
from myarm_hil.kinematics.lie import inv_T, make_T, quaternion_to_R, rpy_to_R  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
pytestmark = pytest.mark.timeout(180)


class Frames:
    """A recording's transforms: the static ones by child frame, the timed ones by child frame and
    tick; the entities and their components."""

    def __init__(self, path: Path) -> None:
        self.static: dict[str, tuple[str, np.ndarray]] = {}
        self.timed: dict[str, dict[int, tuple[str, np.ndarray]]] = defaultdict(dict)
        self.components: dict[str, set[str]] = defaultdict(set)
        self.tool: dict[int, np.ndarray] = {}
        for chunk in RrdReader(path).stream().to_chunks():
            b = chunk.to_record_batch()
            names = b.schema.names
            self.components[chunk.entity_path].update(n for n in names if ":" in n)
            if chunk.entity_path.endswith("world/tool") and "Transform3D:translation" in names:
                for k, t in zip(
                    b.column("tick").to_pylist(), b.column("Transform3D:translation").to_pylist(), strict=True
                ):
                    if t is not None:
                        self.tool[k] = np.array(t[0])
            if "Transform3D:child_frame" not in names:
                continue
            ticks = b.column("tick").to_pylist() if "tick" in names else [None] * b.num_rows
            cols = [b.column(n).to_pylist() for n in ("Transform3D:child_frame", "Transform3D:parent_frame")]
            trans = b.column("Transform3D:translation").to_pylist()
            quats = b.column("Transform3D:quaternion").to_pylist()
            for k, child, parent, t, q in zip(ticks, *cols, trans, quats, strict=True):
                for i in range(len(child)):
                    T = make_T(quaternion_to_R(q[i]), np.array(t[i]))
                    if chunk.is_static:
                        self.static[child[i]] = (parent[i], T)
                    else:
                        self.timed[child[i]][k] = (parent[i], T)

    def pose(self, frame: str, tick: int, world: str) -> np.ndarray:
        """The frame's pose in the implicit frame ``world`` at ``tick``, composed up the tree."""
        T = np.eye(4)
        while frame != world:
            parent, T_parent_frame = self.timed[frame][tick] if frame in self.timed else self.static[frame]
            T = T_parent_frame @ T
            frame = parent
        return T


def test_a_run_records_the_arm_from_its_urdf_and_moves_its_joints(tmp_path: Path) -> None:
    rrd = tmp_path / "run.rrd"
    res = subprocess.run(
        [sys.executable, "-m", "myarm_hil.cli", "run", "--rerun", f"save:{rrd}", "--json"],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=150,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    ticks = json.loads(res.stdout.strip().splitlines()[-1])["ticks"]
    f = Frames(rrd)
    model = load_robot(ROOT / "config" / "robot-report.toml")
    # The written URDF's cylinders, drawn by the viewer's loader under world/robot/urdf.
    cylinders = [e for e, c in f.components.items() if "Cylinders3D:radii" in c]
    assert cylinders and all(
        e.startswith(f"/world/robot/urdf/{model.name}/visual_geometries/") for e in cylinders
    )
    assert len(cylinders) == 5  # base, and the four links between distinct joint points and the TCP
    # Every joint moved, every tick; composed from the world, they put the TCP where the tool is.
    assert sorted(f.timed) == [f"link{i + 1}" for i in range(model.n)]
    for c in f.timed:
        assert sorted(f.timed[c]) == list(range(ticks))
        quats = {tuple(np.round(T[:3, :3].ravel(), 9)) for _, T in f.timed[c].values()}
        assert len(quats) > 10, c  # it turned
    for k in range(0, ticks, 37):
        T = f.pose("tcp", k, "tf#/world")
        np.testing.assert_allclose(T[:3, 3], f.tool[k], atol=2e-6)  # float32 transforms in the file


STL = (
    "solid tetra\n"
    + "".join(
        f"facet normal 0 0 0\nouter loop\n{v}endloop\nendfacet\n"
        for v in (
            "vertex 0 0 0\nvertex 0.05 0 0\nvertex 0 0.05 0\n",
            "vertex 0 0 0\nvertex 0 0 0.05\nvertex 0.05 0 0\n",
            "vertex 0 0 0\nvertex 0 0.05 0\nvertex 0 0 0.05\n",
            "vertex 0.05 0 0\nvertex 0 0 0.05\nvertex 0 0.05 0\n",
        )
    )
    + "endsolid tetra\n"
)


def test_a_urdf_robots_own_mesh_is_drawn_under_a_robot_root(tmp_path: Path) -> None:
    from test_urdf import HAND_SIDECAR, HAND_URDF

    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "l3.stl").write_text(STL)
    urdf = tmp_path / "hand.urdf"
    urdf.write_text(
        HAND_URDF.replace(
            '<link name="l3"/>',
            '<link name="l3"><visual><geometry><mesh filename="meshes/l3.stl"/></geometry></visual></link>',
        )
    )
    sidecar_path(urdf).write_text(HAND_SIDECAR)
    model = load_robot(urdf)
    rrd = tmp_path / "hand.rrd"
    rec = rr.RecordingStream("myarm-hil-test")
    rec.save(str(rrd))
    pt = Painter(rec, model, load_scene(DEFAULT_SCENE), load_supervisor(DEFAULT_SUPERVISOR), root="robots/a")
    pt.static_scene()
    Q = np.random.default_rng(5).uniform(model.q_min, model.q_max, size=(6, model.n))
    for k, q in enumerate(Q):
        pt.time(tick=k, sim_time=0.05 * k)
        pt.arm(q, fk(model, q), 0.0)
    rec.flush()
    rec.disconnect()
    f = Frames(rrd)
    mesh = "/robots/a/world/robot/urdf/hand-arm/visual_geometries/robots.a.l3/visual_0"
    assert "Asset3D:blob" in f.components[mesh]  # the user's mesh, found from the copy's absolute path
    assert not any("TextLog:text" in c for e, c in f.components.items() if e.endswith("events"))
    # The base link sits at the world's origin (the URDF's own root link, "world", above it).
    T_tool_tcp = make_T(rpy_to_R(*np.radians([10, -20, 30])), np.array([0.0, 0.02, 0.09]))
    for k, q in enumerate(Q):
        T = f.pose("robots.a.flange", k, "tf#/robots/a/world")
        np.testing.assert_allclose(T, fk(model, q) @ inv_T(T_tool_tcp), atol=2e-6)


def test_a_model_no_urdf_can_hold_keeps_the_centre_line_and_says_why(tmp_path: Path) -> None:
    a = load_robot(ROOT / "config" / "robot-report.toml")
    S = a.screw_axes.copy()
    S[5, 0] = 0.01  # a pitch: no URDF joint is a screw
    fields = ("name", "M", "q_min", "q_max", "dq_max", "home_q", "joint_names", "chain", "link_radius")
    helical = ArmModel(**{f: getattr(a, f) for f in fields}, screw_axes=S, source="helical.toml")
    rrd = tmp_path / "helical.rrd"
    rec = rr.RecordingStream("myarm-hil-test")
    rec.save(str(rrd))
    pt = Painter(rec, helical, load_scene(DEFAULT_SCENE), load_supervisor(DEFAULT_SUPERVISOR))
    pt.static_scene()
    pt.time(tick=0, sim_time=0.0)
    pt.arm(helical.home_q, fk(helical, helical.home_q), 1.0)
    rec.flush()
    rec.disconnect()
    f = Frames(rrd)
    assert "LineStrips3D:strips" in f.components["/world/robot/links"]
    assert not any("/urdf" in e for e in f.components)
    texts = [
        t
        for b in RrdReader(rrd).stream().to_chunks()
        if b.entity_path == "/events"
        for t in b.to_record_batch().column("TextLog:text").to_pylist()
    ]
    assert any("no URDF view" in str(t) and "screw_axes[0]" in str(t) for t in texts), texts
