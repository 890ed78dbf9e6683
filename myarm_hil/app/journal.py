"""The service's journal: the motion running and the last result, in one small JSON file kept
across restarts (``$XDG_STATE_HOME/myarm-hil/<id>.json``), so a restart reports a task cut
short as ``interrupted``.

A journal that cannot be read or written costs the history, never the service: it is logged
and the service goes on.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)


def default_journal(robot_id: str) -> Path:
    """``$XDG_STATE_HOME/myarm-hil/<robot_id>.json`` (``~/.local/state`` without it)."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "myarm-hil" / f"{robot_id}.json"


class Journal:
    """One robot's journal file: ``{"robot_id", "running", "last_result"}``."""

    def __init__(self, path: Path, robot_id: str) -> None:
        self.path = path
        self.robot_id = robot_id

    def recover(self) -> dict[str, object] | None:
        """The last result the file holds; a motion it says is running was cut short (the
        service went down under it): that motion, ``interrupted``, which is written back."""
        try:
            entry = json.loads(self.path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:  # a broken journal costs the history, not the service
            log.warning("journal %s unreadable: %s", self.path, exc)
            return None
        if not isinstance(entry, dict):
            return None
        last, running = entry.get("last_result"), entry.get("running")
        if not isinstance(running, dict):
            return last if isinstance(last, dict) else None
        interrupted: dict[str, object] = {**running, "result": "interrupted"}
        log.warning(
            "journal: the %s started at %s was interrupted", running.get("motion"), running.get("started")
        )
        self.write(None, interrupted)
        return interrupted

    def write(self, running: dict[str, object] | None, last_result: dict[str, object] | None) -> None:
        """Atomically (a reader or a crash sees the old entry or the new, never half)."""
        entry = {"robot_id": self.robot_id, "running": running, "last_result": last_result}
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(entry), encoding="utf-8")
            os.replace(tmp, self.path)
        except OSError as exc:  # a read-only disk must not stop the arm's service
            log.warning("journal %s not written: %s", self.path, exc)
