"""Firmware emulator: the myArm 300 Pi base controller, answering its serial protocol byte for byte.

A :class:`FirmwareEmulator` serves the wire protocol (``FE FE LEN CMD payload FA``, see
``driver.protocol``, whose codec it uses for every payload) on a real pseudo-terminal
(:meth:`~FirmwareEmulator.serve_pty`) or on a loopback TCP socket
(:meth:`~FirmwareEmulator.serve_tcp`, for ``socket://HOST:PORT``). Behind it runs a joint-state
simulation in wall-clock time (``time.monotonic``), integrated lazily: the state is brought up
to date whenever a frame arrives or a property is read, so the reply pacing never blocks the
joints.

Servo model (SI inside, degrees only on the wire): every SEND_ANGLES / SEND_ANGLE target moves
each joint on its own time-optimal trapezoid toward it, at ``speed/100 · full_speed`` [rad/s]
(for SEND_ANGLES scaled per joint by its share of the largest move, so the joints arrive together)
with acceleration ``max_accel`` [rad/s²], exactly (piecewise constant acceleration, no
integration error, whatever the read pattern). Targets are clamped to the firmware limits (the
model's until SET_JOINT_MIN/MAX changes them). Fresh mode 1: the newest target replaces the
current one; fresh mode 0: targets queue and run one after the other (the next starts when
every joint is at rest on the current one). STOP and PAUSE brake at ``max_accel``; a released
servo (RELEASE_SERVO / RELEASE_ALL_SERVOS / POWER_OFF) stops where it is and ignores targets
until it is focused (or powered) again, and then holds its measured position.

Replies: queries are answered ``query_delay`` [s] after they arrive (the real controller takes
about 20 ms per read), and the controller, single-threaded like the real one, reads the next
frame only after that. Motion commands (SEND_ANGLE(S), SET_GRIPPER_VALUE) get an ACK frame
(same CMD, payload ``01``) after the same delay, only when ``motion_ack`` is set. Unknown or
unsupported commands are ignored and counted (:attr:`FirmwareEmulator.ignored`); malformed
payloads too (:attr:`FirmwareEmulator.malformed`).

Records, for tests: every target received (:attr:`~FirmwareEmulator.targets`, SI, with its
time and whether it was outside the model limits), :attr:`~FirmwareEmulator.out_of_limit_targets`
and a counter of every command (:attr:`~FirmwareEmulator.commands`).

Faults (:meth:`~FirmwareEmulator.inject`) apply to the next ``count`` replies (query answers and
ACKs): ``drop``, ``corrupt``, ``delay``, ``wrong_cmd``, ``garbage``, ``close``, ``noise``,
``glitch``; ``power_loss`` cuts the power and ``gripper_stuck`` jams the gripper at once.

The modules: ``servo`` (the trapezoid profile and the servos' state), ``firmware`` (the command
table and its handlers), ``faults``, ``transport`` (pty and TCP links, the serving thread) and
``device`` (:class:`FirmwareEmulator`, tying them together). The command line, ``myarm-hil
emulate``, is ``myarm_hil.cli_emulate``.
"""

from myarm_hil.sim_backend.emulator.device import FirmwareEmulator
from myarm_hil.sim_backend.emulator.faults import FAULT_KINDS
from myarm_hil.sim_backend.emulator.firmware import TargetRecord
from myarm_hil.sim_backend.emulator.servo import profile_step

__all__ = ["FAULT_KINDS", "FirmwareEmulator", "TargetRecord", "profile_step"]
