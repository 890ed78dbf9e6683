"""Jogging from the keyboard (``myarm-hil monitor --robot-id ID --jog``): keys to jog messages.

A key moves the arm while it is held: each press streams its unitless jog message
(:mod:`myarm_hil.supervisor.jog`) on ``myarm/<id>/jog`` at :data:`STREAM_HZ` for
:data:`HOLD_S` after it, which covers a terminal's key-repeat delay; let go, and the stream
stops within that, the arm at rest one jog timeout and one period later. The space bar sends
``stop`` at once.

Keys (MoveIt Servo's keyboard example, without the arrow keys a pipe cannot carry):

- ``w``/``s``, ``a``/``d``, ``r``/``f``: the tool point along ±x, ±y, ±z of the frame;
- ``u``/``j``, ``i``/``k``, ``o``/``l``: turn about ±x, ±y, ±z of the frame;
- ``t``: the frame, base ↔ tool; ``1`` … ``7``: that joint, in the joint direction; ``-``: turn
  the joint direction round;
- space: stop; ``x`` or end of input: quit.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

STREAM_HZ = 20.0  # how often a held key's message is put [Hz]: twice the jog timeout's rate
HOLD_S = 0.6  # how long one press keeps streaming [s]: longer than a terminal's repeat delay

_LINEAR = {"w": (0, 1.0), "s": (0, -1.0), "a": (1, 1.0), "d": (1, -1.0), "r": (2, 1.0), "f": (2, -1.0)}
_ANGULAR = {"u": (3, 1.0), "j": (3, -1.0), "i": (4, 1.0), "k": (4, -1.0), "o": (5, 1.0), "l": (5, -1.0)}

HELP = (
    "jog: w/s a/d r/f move the tool along x y z, u/j i/k o/l turn it about x y z, "
    "t switches base/tool frame, 1-7 move a joint, - turns the joint direction round, "
    "space stops, x quits"
)


@dataclass
class KeyAction:
    """What one key does: a jog message to stream, a command to send, a note to print, or quit."""

    jog: dict[str, object] | None = None
    command: str = ""
    note: str = ""
    quit: bool = False


class KeyMap:
    """The keys' meaning, with the two toggles (the frame, the joint direction)."""

    def __init__(self, n_joints: int, frame: str = "base") -> None:
        self.n = n_joints
        self.frame = frame
        self.joint_sign = 1.0

    def action(self, key: str) -> KeyAction | None:
        """What ``key`` does; None for a key that does nothing (ignored)."""
        if key in _LINEAR or key in _ANGULAR:
            axis, sign = _LINEAR.get(key) or _ANGULAR[key]
            twist = [0.0] * 6
            twist[axis] = sign
            return KeyAction(jog={"twist": twist, "frame": self.frame})
        if key.isdigit() and 1 <= int(key) <= self.n:
            joints = [0.0] * self.n
            joints[int(key) - 1] = self.joint_sign
            return KeyAction(jog={"joints": joints})
        if key == "t":
            self.frame = "tool" if self.frame == "base" else "base"
            return KeyAction(note=f"jog: twists in the {self.frame} frame")
        if key == "-":
            self.joint_sign = -self.joint_sign
            return KeyAction(note=f"jog: joints {'+' if self.joint_sign > 0 else '-'}")
        if key == " ":
            return KeyAction(command="stop")
        if key in ("x", "\x03", "\x04"):  # x, Ctrl-C, Ctrl-D in a raw terminal
            return KeyAction(quit=True)
        return None


class JogStreamer:
    """Puts the held key's jog message at :data:`STREAM_HZ` until :data:`HOLD_S` after its last
    press (a thread of its own); :meth:`halt` stops the stream at once."""

    def __init__(
        self,
        put: Callable[[str], None],
        *,
        clock: Callable[[], float] = time.monotonic,
        thread: bool = True,
    ) -> None:
        self._put = put
        self._clock = clock
        self._lock = threading.Lock()
        self._message = ""
        self._until = 0.0
        self._stop = threading.Event()
        # Without the thread the owner calls tick() once a period (the tests, on a clock of theirs).
        self._thread = threading.Thread(target=self._run, name="jog-stream", daemon=True) if thread else None
        if self._thread is not None:
            self._thread.start()

    def press(self, message: dict[str, object]) -> None:
        """Stream ``message`` from now for :data:`HOLD_S` (a new key replaces the old one)."""
        text = json.dumps(message)
        with self._lock:
            self._message, self._until = text, self._clock() + HOLD_S
        self._put(text)  # at once: the first period of a press is not lost

    def halt(self) -> None:
        with self._lock:
            self._until = 0.0

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def tick(self) -> bool:
        """Put the held message once if its key is still held; True when it did."""
        with self._lock:
            text = self._message if self._clock() < self._until else ""
        if text:
            self._put(text)
        return bool(text)

    def _run(self) -> None:
        while not self._stop.wait(1.0 / STREAM_HZ):
            self.tick()
