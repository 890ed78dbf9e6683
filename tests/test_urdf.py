"""URDF in and out: the robot files round-tripped through URDF, a hand-written URDF against
yourdfpy's own forward kinematics, and bad URDFs refused by a real CLI subprocess."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

yourdfpy = pytest.importorskip("yourdfpy")

from myarm_hil import Arm  # noqa: E402
from myarm_hil.config import load_robot  # noqa: E402
from myarm_hil.config.urdf import load_urdf, sidecar_path  # noqa: E402
from myarm_hil.config.urdf_write import urdf_text, write_urdf  # noqa: E402
from myarm_hil.errors import ConfigError  # noqa: E402
from myarm_hil.kinematics.arm import ArmModel, ChainPoint, fk, fk_batch, link_points, space_jacobian  # noqa: E402
from myarm_hil.kinematics.lie import exp3, make_T, rpy_to_R  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
ROBOTS = ["robot-report.toml", "robot-vendor-urdf.toml", "robot-can-arm.toml"]
SAMPLES = 2000


def _configs(model: ArmModel, seed: int, m: int = SAMPLES) -> np.ndarray:
    return np.random.default_rng(seed).uniform(model.q_min, model.q_max, size=(m, model.n))


def _same_model(a: ArmModel, b: ArmModel) -> float:
    """The largest FK or J_s difference over random configurations; asserts the rest is equal."""
    assert b.name == a.name
    assert b.joint_names == a.joint_names
    np.testing.assert_allclose(b.q_min, a.q_min, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b.q_max, a.q_max, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b.dq_max, a.dq_max, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b.home_q, a.home_q, rtol=0, atol=1e-12)
    assert b.link_radius == a.link_radius
    assert [(c.name, c.joints) for c in b.chain] == [(c.name, c.joints) for c in a.chain]
    for ca, cb in zip(a.chain, b.chain, strict=True):
        np.testing.assert_allclose(cb.p0, ca.p0, rtol=0, atol=1e-15)
    Q = _configs(a, 7)
    err = float(np.max(np.abs(fk_batch(a, Q) - fk_batch(b, Q))))
    for q in Q[:300]:
        err = max(err, float(np.max(np.abs(space_jacobian(a, q) - space_jacobian(b, q)))))
        err = max(err, float(np.max(np.abs(link_points(a, q) - link_points(b, q)))))
    return err


@pytest.mark.parametrize("name", ROBOTS)
def test_a_robot_file_round_trips_through_urdf(name: str, tmp_path: Path) -> None:
    a = load_robot(ROOT / "config" / name)
    urdf, side = write_urdf(a, tmp_path / "arm.urdf")
    assert side == tmp_path / "arm.urdf.toml" == sidecar_path(urdf)
    b = load_robot(urdf)  # through the same door as --robot and Arm(robot=...)
    assert _same_model(a, b) <= 1e-12
    # Written again from the loaded model, the URDF is the same text: nothing drifts.
    assert urdf_text(b).split("\n", 3)[3] == urdf.read_text().split("\n", 3)[3]


def _random_model(rng: np.random.Generator, n: int) -> ArmModel:
    """A model with axes in every direction through points anywhere, a turned tool and a chain."""
    S, pts = [], []
    p = np.zeros(3)
    for _ in range(n):
        p = p + rng.uniform(-0.1, 0.15, 3)
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        S.append(np.concatenate((w, -np.cross(w, p))))
        pts.append(p.copy())
    lo = rng.uniform(-3.0, -0.2, n)
    hi = rng.uniform(0.2, 3.0, n)
    M = make_T(exp3(rng.normal(size=3)), p + rng.uniform(-0.1, 0.1, 3))
    chain = tuple(ChainPoint(f"c{i}", i + 1, pts[i] + rng.uniform(-0.02, 0.02, 3)) for i in range(n))
    return ArmModel(
        name="random-arm",
        screw_axes=np.array(S).T,
        M=M,
        q_min=lo,
        q_max=hi,
        dq_max=rng.uniform(0.5, 3.0, n),
        home_q=0.5 * (lo + hi),
        joint_names=tuple(f"j{i}" for i in range(n)),
        chain=chain,
        link_radius=0.02,
        source="random",
    )


@pytest.mark.parametrize("seed", range(6))
def test_a_model_with_axes_in_every_direction_round_trips(seed: int, tmp_path: Path) -> None:
    rng = np.random.default_rng(seed)
    a = _random_model(rng, int(rng.integers(3, 8)))
    urdf, _ = write_urdf(a, tmp_path / "r.urdf")
    assert _same_model(a, load_urdf(urdf)) <= 1e-12


# A 6-joint arm written by hand: joint frames turned every way, a world link above the base,
# fixed joints inside the chain, a non-unit axis, a continuous wrist (its limits in the sidecar),
# a fixed camera branch and a tool flange past the last joint; the TCP 9 cm out, turned.
HAND_URDF = """\
<?xml version="1.0"?>
<robot name="hand-arm">
  <link name="world"/>
  <link name="base_link"/>
  <link name="l1"/><link name="l2"/><link name="l2b"/><link name="l3"/><link name="l4"/>
  <link name="l5"/><link name="l6"/><link name="flange"/><link name="camera"/>
  <joint name="mount" type="fixed"><parent link="world"/><child link="base_link"/>
    <origin xyz="0.3 -0.2 0.05" rpy="0 0 0.4"/></joint>
  <joint name="j1" type="revolute"><parent link="base_link"/><child link="l1"/>
    <origin xyz="0 0 0.12" rpy="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" velocity="2.0" effort="10"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.02 0 0.08" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 2"/>
    <limit lower="-1.8" upper="1.6" velocity="1.5" effort="10"/></joint>
  <joint name="elbow_offset" type="fixed"><parent link="l2"/><child link="l2b"/>
    <origin xyz="0.21 0.01 0" rpy="0.1 -0.2 0.3"/></joint>
  <joint name="j3" type="revolute"><parent link="l2b"/><child link="l3"/>
    <origin xyz="0.0 0.03 -0.01" rpy="0 0.5 -0.7"/><axis xyz="0.6 0 0.8"/>
    <limit lower="-2.5" upper="2.5" effort="10"/></joint>
  <joint name="j4" type="revolute"><parent link="l3"/><child link="l4"/>
    <origin xyz="0.18 0 0.02" rpy="-1.2 0.3 2.0"/><axis xyz="1 0 0"/>
    <limit lower="-3.0" upper="3.0" velocity="3.0" effort="5"/></joint>
  <joint name="j5" type="revolute"><parent link="l4"/><child link="l5"/>
    <origin xyz="0.05 0.04 0" rpy="0.7 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" velocity="3.0" effort="5"/></joint>
  <joint name="camera_mount" type="fixed"><parent link="l3"/><child link="camera"/>
    <origin xyz="0.05 0.05 0.05" rpy="0 1 0"/></joint>
  <joint name="j6" type="continuous"><parent link="l5"/><child link="l6"/>
    <origin xyz="0 0 0.07" rpy="0.2 0.1 -0.4"/><axis xyz="0 0 -1"/>
    <limit velocity="4.0" effort="2"/></joint>
  <joint name="flange_joint" type="fixed"><parent link="l6"/><child link="flange"/>
    <origin xyz="0.01 0 0.03" rpy="3.141592653589793 0 0"/></joint>
</robot>
"""
HAND_SIDECAR = """\
[urdf]
base_link = "base_link"
tool_link = "flange"
default_dq_max = 1.25
[urdf.tcp]
position = [0.0, 0.02, 0.09]
rpy_deg = [10, -20, 30]
[urdf.joints.j6]
q_min_deg = -270
q_max_deg = 270
"""


@pytest.fixture
def hand(tmp_path: Path) -> Path:
    path = tmp_path / "hand.urdf"
    path.write_text(HAND_URDF)
    sidecar_path(path).write_text(HAND_SIDECAR)
    return path


def test_a_hand_written_urdf_matches_yourdfpys_forward_kinematics(hand: Path) -> None:
    model = load_robot(hand)
    assert model.name == "hand-arm"
    assert model.joint_names == ("j1", "j2", "j3", "j4", "j5", "j6")
    np.testing.assert_allclose(model.dq_max, [2.0, 1.5, 1.25, 3.0, 3.0, 4.0])  # j3: the default
    np.testing.assert_allclose(np.degrees(model.q_min[-1]), -270)
    np.testing.assert_allclose(model.home_q, 0.0)  # q = 0 is inside every joint's limits
    # yourdfpy's own scene graph, as independent as a second parser gets: our PoE FK must agree.
    ref = yourdfpy.URDF.load(str(hand), load_meshes=False)
    T_tool_tcp = make_T(rpy_to_R(*np.radians([10, -20, 30])), np.array([0.0, 0.02, 0.09]))
    Q = _configs(model, 3, 400)
    err = 0.0
    for q in Q:
        ref.update_cfg(dict(zip(model.joint_names, q, strict=True)))
        T_ref = ref.get_transform("flange", "base_link") @ T_tool_tcp
        err = max(err, float(np.max(np.abs(fk(model, q) - T_ref))))
    assert err <= 1e-12
    # The joint origins make the safety layer's centre line: j2 … j6, then the flange (the tool).
    assert [c.name for c in model.chain] == ["j2", "j3", "j4", "j5", "j6", "flange"]
    for q in Q[:50]:
        ref.update_cfg(dict(zip(model.joint_names, q, strict=True)))
        pts = link_points(model, q, samples_per_link=1)[:-1]  # the TCP last
        for p, link in zip(pts, ["l2", "l3", "l4", "l5", "l6", "flange"], strict=True):
            np.testing.assert_allclose(p, ref.get_transform(link, "base_link")[:3, 3], rtol=0, atol=1e-12)


def test_the_hand_written_urdf_round_trips_through_our_writer(hand: Path, tmp_path: Path) -> None:
    a = load_robot(hand)
    urdf, _ = write_urdf(a, tmp_path / "out.urdf")
    assert _same_model(a, load_robot(urdf)) <= 1e-12


def test_without_a_sidecar_the_tool_is_the_chains_end_and_defaults_apply(tmp_path: Path) -> None:
    path = tmp_path / "bare.urdf"
    path.write_text(
        HAND_URDF.replace('type="continuous"', 'type="revolute"')
        .replace('<limit velocity="4.0" effort="2"/>', '<limit lower="0.1" upper="2" effort="2"/>')
        .replace('<link name="camera"/>', "")
        .replace(
            '<joint name="camera_mount" type="fixed"><parent link="l3"/><child link="camera"/>\n'
            '    <origin xyz="0.05 0.05 0.05" rpy="0 1 0"/></joint>',
            "",
        )
    )
    model = load_robot(path)
    ref = yourdfpy.URDF.load(str(path), load_meshes=False)
    ref.update_cfg(np.zeros(6))
    # base: the root link (world), tool: the flange, no TCP offset; j6 cannot rest at 0: its middle.
    np.testing.assert_allclose(model.M, ref.get_transform("flange", "world"), atol=1e-15)
    assert model.home_q[-1] == pytest.approx(1.05) and model.dq_max[-1] == 1.0


def test_a_urdf_robot_drives_the_python_api(tmp_path: Path) -> None:
    a = load_robot(ROOT / "config" / "robot-report.toml")
    urdf, _ = write_urdf(a, tmp_path / "report.urdf")
    with Arm("sim://", robot=urdf) as arm:
        assert arm.model.joint_names == a.joint_names
        np.testing.assert_allclose(arm.tool_pose, fk(a, a.home_q), atol=1e-12)


def _prismatic(text: str) -> str:
    return text.replace('<joint name="j4" type="revolute">', '<joint name="j4" type="prismatic">')


BAD = {
    "prismatic": (_prismatic(HAND_URDF), HAND_SIDECAR, ["joint 'j4'", "'prismatic'", "revolute"]),
    "floating": (
        HAND_URDF.replace('<joint name="j5" type="revolute">', '<joint name="j5" type="floating">'),
        HAND_SIDECAR,
        ["joint 'j5'", "'floating'"],
    ),
    "branch": (
        HAND_URDF.replace('name="camera_mount" type="fixed"', 'name="camera_mount" type="revolute"').replace(
            '<origin xyz="0.05 0.05 0.05" rpy="0 1 0"/></joint>',
            '<origin xyz="0.05 0.05 0.05" rpy="0 1 0"/><limit lower="-1" upper="1" velocity="1"/></joint>',
        ),
        HAND_SIDECAR,
        ["joint 'camera_mount'", "off the chain base_link → flange", "make that joint fixed"],
    ),
    "continuous": (
        HAND_URDF,
        HAND_SIDECAR.split("[urdf.joints.j6]")[0],
        ["joint 'j6'", "continuous", "[urdf.joints.j6]", "bad.urdf.toml"],
    ),
    "mimic": (
        HAND_URDF.replace('<axis xyz="1 0 0"/>', '<axis xyz="1 0 0"/><mimic joint="j3"/>'),
        HAND_SIDECAR,
        ["joint 'j4'", "mimic"],
    ),
    "xml": (HAND_URDF.replace("</robot>", "</robo>"), HAND_SIDECAR, ["not valid XML", "line"]),
    "tool": (
        HAND_URDF,
        HAND_SIDECAR.replace('tool_link = "flange"', 'tool_link = "camera"').replace(
            'base_link = "base_link"', 'base_link = "l4"'
        ),
        ["bad.urdf.toml: urdf.tool_link", "'camera'", "not below base_link 'l4'"],
    ),
    "link": (HAND_URDF, HAND_SIDECAR.replace('"flange"', '"flang"'), ["urdf.tool_link", "'flang'", "flange"]),
    "limit": (
        HAND_URDF.replace('<limit lower="-2.0" upper="2.0" velocity="3.0" effort="5"/>', ""),
        HAND_SIDECAR,
        ["joint 'j5'", "without <limit>", "q_min_deg"],
    ),
}


def test_bad_urdfs_are_refused_by_the_cli_in_one_line(tmp_path: Path) -> None:
    procs = {}
    for case, (text, side, _) in BAD.items():
        folder = tmp_path / case
        folder.mkdir()
        (folder / "bad.urdf").write_text(text)
        (folder / "bad.urdf.toml").write_text(side)
        procs[case] = subprocess.Popen(
            [sys.executable, "-m", "myarm_hil.cli", "plan", "--robot", str(folder / "bad.urdf")],
            cwd=ROOT,
            env=ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    for case, proc in procs.items():
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, (case, err)
        assert out == "" and err.count("\n") == 1 and "Traceback" not in err, (case, err)
        assert err.startswith("myarm-hil: error: "), (case, err)
        for part in [*BAD[case][2]]:
            assert part in err, (case, part, err)
        assert "bad.urdf" in err, (case, err)


def test_without_yourdfpy_a_urdf_robot_names_the_extra(hand: Path) -> None:
    code = (
        "import sys; sys.modules['yourdfpy'] = None\n"
        "from myarm_hil.cli import main\n"
        f"sys.exit(main(['plan', '--robot', {str(hand)!r}]))"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
    assert "pip install 'myarm-hil[urdf]'" in res.stderr


def test_the_urdf_command_writes_both_files_and_checks_them(tmp_path: Path) -> None:
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "myarm_hil.cli",
            "urdf",
            "--robot",
            "config/robot-vendor-urdf.toml",
            "--out",
            str(tmp_path / "vendor.urdf"),
        ],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "vendor.urdf").is_file() and (tmp_path / "vendor.urdf.toml").is_file()
    assert "loaded back: the same model" in res.stdout
    # The written URDF is one yourdfpy reads, with the cylinders between the joints.
    ref = yourdfpy.URDF.load(str(tmp_path / "vendor.urdf"), load_meshes=False)
    assert ref.actuated_joint_names == list(
        load_robot(ROOT / "config" / "robot-vendor-urdf.toml").joint_names
    )
    radii = {v.geometry.cylinder.radius for link in ref.robot.links for v in link.visuals}
    assert radii == {0.025}
    bad = subprocess.run(
        [sys.executable, "-m", "myarm_hil.cli", "urdf", "--out", str(tmp_path / "x.xml")],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 2 and "NAME.urdf" in bad.stderr and bad.stderr.count("\n") == 1


def test_a_helical_screw_is_refused_by_the_writer() -> None:
    a = load_robot(ROOT / "config" / "robot-report.toml")
    S = a.screw_axes.copy()
    S[5, 0] = 0.01  # a pitch: v no longer ⊥ ω
    helical = ArmModel(
        **{
            **{
                f: getattr(a, f)
                for f in (
                    "name",
                    "M",
                    "q_min",
                    "q_max",
                    "dq_max",
                    "home_q",
                    "joint_names",
                    "chain",
                    "link_radius",
                )
            },
            "screw_axes": S,
            "source": "helical.toml",
        }
    )
    with pytest.raises(ConfigError, match=r"screw_axes\[0\].*no prismatic or helical"):
        urdf_text(helical)
    assert math.isfinite(float(np.max(a.screw_axes)))
