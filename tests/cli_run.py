"""``myarm-hil ARGS`` as a real process, for the tests that run the command line: one helper."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def cli_env() -> dict[str, str]:
    """The environment a CLI child runs in: this checkout first on its path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def run_cli(*args: str, stdin: str = "", timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    """``myarm-hil ARGS`` to completion (``stdin`` its input), from the checkout's root."""
    return subprocess.run(
        [sys.executable, "-m", "myarm_hil.cli", *args],
        cwd=ROOT,
        env=cli_env(),
        input=stdin,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
