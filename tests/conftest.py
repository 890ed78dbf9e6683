"""Suite-wide options: hardware tests run only against a real arm named on the command line.

``pytest --hardware-url serial:///dev/ttyAMA0`` runs the tests marked ``hardware`` against it
(add ``--hardware-move`` to allow the ±2° wrist wiggle); without the option they are skipped.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import settings

from myarm_hil.config import SceneConfig, SupervisorConfig, load_robot, load_scene, load_supervisor
from myarm_hil.kinematics.arm import ArmModel

# The same examples on every run (CI included): a property test fails for a reason, not by luck.
settings.register_profile("myarm-hil", derandomize=True, database=None)
settings.load_profile("myarm-hil")


def pytest_configure(config: pytest.Config) -> None:
    # Before any test module is imported (some copy os.environ at import): no serve started by
    # the suite ever keeps its journal in the user's home.
    os.environ["XDG_STATE_HOME"] = tempfile.mkdtemp(prefix="myarm-hil-state-")


@pytest.fixture(autouse=True)
def _state_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    # serve keeps a journal under $XDG_STATE_HOME: each test its own, none in the user's home
    # (and no test sees an earlier test's interrupted task). Subprocesses inherit it.
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state")))


@pytest.fixture
def served() -> Iterator[tuple[Any, str]]:
    """A ``serve --fast`` on sim:// and its endpoint (tests/test_service.py's helpers)."""
    from test_service import finish, start_serve

    proc, endpoint = start_serve("--fast")
    try:
        yield proc, endpoint
    finally:
        finish(proc)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--hardware-url", default=None, help="backend URL of a real arm, e.g. serial:///dev/ttyAMA0"
    )
    parser.addoption(
        "--hardware-move", action="store_true", help="let hardware tests move the arm (±2° wiggle)"
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware-url"):
        return
    skip = pytest.mark.skip(reason="needs a real arm: pytest --hardware-url serial:///dev/ttyAMA0")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


# The default configuration files, loaded once (all frozen values).
@pytest.fixture(scope="session")
def model() -> ArmModel:
    return load_robot()


@pytest.fixture(scope="session")
def scene() -> SceneConfig:
    return load_scene()


@pytest.fixture(scope="session")
def cfg() -> SupervisorConfig:
    return load_supervisor()


def pytest_terminal_summary(terminalreporter: Any) -> None:
    """After the soak and the fault matrix ran: each cycle's figures, and the measured
    detection per fault row (the README table)."""
    soak = getattr(sys.modules.get("test_soak"), "LINES", None)
    if soak:
        terminalreporter.section("soak")
        for line in soak:
            terminalreporter.write_line(line)
    faults = sys.modules.get("test_faults")
    measured = getattr(faults, "MEASURED", None)
    if not measured:
        return
    terminalreporter.section("fault matrix: detection as measured")
    for name, by in measured.items():
        terminalreporter.write_line(
            f"| {name} | " + " | ".join(f"{k}: {v}" for k, v in sorted(by.items())) + " |"
        )
