"""A plan made on a thread of its own: planning takes seconds, and the service loop keeps
answering commands and publishing meanwhile (mode ``planning``)."""

from __future__ import annotations

import threading
from collections.abc import Callable

from myarm_hil.errors import ArmError
from myarm_hil.supervisor.plan import Plan
from myarm_hil.supervisor.targets import MotionTarget


class PlanJob:
    """A plan asked for (``motion``: ``task``, ``home`` or ``move`` to ``target``); :meth:`start`
    makes it."""

    def __init__(self, motion: str, target: MotionTarget | None = None) -> None:
        self.motion = motion
        self.target = target
        self.cancelled = False  # a stop or a fault came first: the plan is thrown away
        self.plan: Plan | None = None
        self.error = ""  # why no plan could be made (an ArmError's message)
        self._thread: threading.Thread | None = None

    @property
    def started(self) -> bool:
        return self._thread is not None

    @property
    def finished(self) -> bool:
        return self._thread is not None and not self._thread.is_alive()

    def start(self, make: Callable[[], Plan]) -> None:
        def work() -> None:
            try:
                self.plan = make()
            except ArmError as exc:
                self.error = str(exc)

        self._thread = threading.Thread(target=work, name="planner", daemon=True)
        self._thread.start()
