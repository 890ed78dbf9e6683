"""The error tree of myarm-hil. Nothing in the package returns -1 or None for failure.

::

    ArmError
     ├── ConfigError                 a configuration file or value is wrong (names file, key, value, allowed)
     ├── KinematicsError             a maths request that has no answer (bad shape, non-finite input)
     ├── PlanError                   the task cannot be planned (names the waypoint / segment and why)
     │    └── UnreachableError       a waypoint has no IK solution inside the joint limits
     ├── BackendError                a backend failed
     │    ├── BackendNotFound        no backend for that URL scheme (also NotImplementedError)
     │    ├── ConnectionFailed       could not connect / the link went away
     │    ├── NotConnected           used before connect() or after close()
     │    ├── LinkTimeout            no answer in time (also TimeoutError)
     │    └── ProtocolError          a frame or value the wire protocol cannot carry, or a bad reply
     ├── SafetyViolation             a loop check held the arm (code, message; latched as a fault)
     ├── InvalidTransition           an FSM event that the current state does not accept
     └── NetworkError                Zenoh could not listen, connect or open a session
"""

from __future__ import annotations


class ArmError(Exception):
    """Root of every error raised by myarm-hil."""


class ConfigError(ArmError):
    """A configuration file or value is invalid.

    The message names the file, the key, the offending value and what is allowed.
    """

    def __init__(self, file: str, key: str, value: object, allowed: str) -> None:
        self.file = file
        self.key = key
        self.value = value
        self.allowed = allowed
        if key == "<file>":  # the file itself: its whole path once, never cut
            super().__init__(f"{file}: {allowed}")
            return
        shown = repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        super().__init__(f"{file}: {key} = {shown}: {allowed}")


class KinematicsError(ArmError):
    """A kinematics call got input it cannot work with (wrong shape, NaN, ...)."""


class PlanError(ArmError):
    """The task cannot be planned; ``where`` names the waypoint or segment, ``reason`` says why."""

    def __init__(self, where: str, reason: str) -> None:
        self.where = where
        self.reason = reason
        super().__init__(f"{where}: {reason}")


class AlreadyThere(PlanError):
    """A motion to where the arm already is: nothing to plan (a caller may take it as done)."""


class UnreachableError(PlanError):
    """A waypoint has no IK solution inside the joint limits (with the required margin)."""


class TargetError(ArmError):
    """A motion target that is not one (wrong shape, not finite, not a rigid pose, an unknown
    form); the message says what is allowed."""


class BackendError(ArmError):
    """A backend failed."""


class BackendNotFound(BackendError, NotImplementedError):
    """No backend is registered for that URL scheme, or its module cannot be imported."""


class ConnectionFailed(BackendError, ConnectionError):
    """The backend could not connect, or the link went away."""


class NotConnected(BackendError):
    """The backend was used before ``connect()`` or after ``close()``."""


class LinkTimeout(BackendError, TimeoutError):
    """The backend did not answer in time."""


class ProtocolError(BackendError):
    """A frame or value the wire protocol cannot carry, or a reply that does not decode."""


class SafetyViolation(ArmError):
    """A check inside a supervisor tick failed (a reading, the reference, the tracking): the arm
    is held. ``code`` is a stable machine-readable name, ``message`` says what was seen; the loop
    latches both, with the last tick records, as the run's fault
    (:class:`myarm_hil.supervisor.records.Fault`)."""

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        self.message = message
        super().__init__(f"{code}: {message}")


class InvalidTransition(ArmError):
    """The FSM got an event that its current state does not accept."""

    def __init__(self, state: str, event: str) -> None:
        self.state = state
        self.event = event
        super().__init__(f"event {event!r} is not accepted in state {state!r}")


class NetworkError(ArmError):
    """Zenoh could not listen, connect or open a session (names the endpoint and what to do)."""
