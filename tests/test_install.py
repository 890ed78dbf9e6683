"""The package as a wheel: built from the sources, installed outside the checkout, run from
another directory. The defaults (robot, scene, supervisor) must come from inside the package.

No download: the wheel is built with the test environment's setuptools (``--no-build-isolation``)
and installed ``--no-deps`` into a folder of its own; its dependencies are the test
environment's. ``.ci/run`` does the same into a clean virtual environment with its dependencies
from the registry.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DEFAULTS = ("robot-report.toml", "scene.toml", "supervisor.toml")


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(the wheel, the folder it is installed into), built from a copy of the sources."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    # A copy, so the build leaves no build/ or egg-info in the checkout.
    shutil.copytree(ROOT / "myarm_hil", src / "myarm_hil", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    dist, target = tmp / "dist", tmp / "site"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(dist), str(src)],
        check=True,
        timeout=600,
    )
    (wheel,) = dist.glob("myarm_hil-*.whl")
    subprocess.run(
        [*pip, "install", "--no-deps", "--no-index", "--target", str(target), str(wheel)],
        check=True,
        timeout=600,
    )
    return wheel, target


def _python(target: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(target)}
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )


def test_the_wheel_carries_the_shipped_files(installed: tuple[Path, Path]) -> None:
    wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in (*DEFAULTS, "robot-can-arm.toml", "zenoh-acl.json5", "myarm-hil.service"):
        assert f"myarm_hil/data/{name}" in names, sorted(n for n in names if "data" in n)


def test_the_installed_package_runs_the_task_from_another_directory(
    installed: tuple[Path, Path], tmp_path: Path
) -> None:
    _, target = installed
    where = _python(target, tmp_path, "-c", "import myarm_hil; print(myarm_hil.__file__)")
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(target), "the test ran the checkout, not the wheel"
    done = _python(target, tmp_path, "-m", "myarm_hil.cli", "run", "--backend", "sim://", "--json")
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.splitlines()[-1])["result"] == "done"


def test_a_script_loads_the_defaults_from_the_installed_package(
    installed: tuple[Path, Path], tmp_path: Path
) -> None:
    _, target = installed
    script = (
        "from myarm_hil.config import load_robot, load_scene, load_supervisor, DEFAULT_SCENE\n"
        "m = load_robot(); s = load_scene(); c = load_supervisor()\n"
        "print(m.name, m.n, c.rate_hz, DEFAULT_SCENE)\n"
    )
    out = _python(target, tmp_path, "-c", script)
    assert out.returncode == 0, out.stderr
    name, n, rate, scene = out.stdout.split()
    assert (name, n, float(rate)) == ("myarm300pi-report", "7", 20.0)
    assert Path(scene).is_relative_to(target)


def test_files_copies_the_shipped_files_for_editing_and_never_overwrites(
    installed: tuple[Path, Path], tmp_path: Path
) -> None:
    _, target = installed
    dest = tmp_path / "mine"
    first = _python(target, tmp_path, "-m", "myarm_hil.cli", "files", "--copy", str(dest))
    assert first.returncode == 0, first.stderr
    assert sorted(p.name for p in dest.iterdir()) == sorted(
        p.name for p in (target / "myarm_hil" / "data").iterdir()
    )
    (dest / "scene.toml").write_text("# mine\n")
    again = _python(target, tmp_path, "-m", "myarm_hil.cli", "files", "--copy", str(dest))
    assert again.returncode == 2
    assert again.stderr.count("\n") == 1 and "exists" in again.stderr, again.stderr
    assert (dest / "scene.toml").read_text() == "# mine\n"
