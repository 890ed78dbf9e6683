"""Tests for the wire codec (myarm_hil.driver.protocol).

Five kinds of evidence:

* golden frames: example frames of the myArm serial protocol, recorded from pymycobot 4.0.7
  (the "doc" of the comments below);
* pymycobot 4.0.7 as a live oracle: its ``MyArm`` opens the slave side of a real pseudo-terminal
  and this file plays the Atom on the master side, so the bytes compared are the bytes pymycobot
  actually wrote to a serial port, and its decoders read the replies we send;
* properties of the streaming parser (hypothesis), over clean and hostile byte streams;
* the error contract: bad input to an encoder or a decoder raises ProtocolError, nothing else;
* round trips between the two ends: each request encoder (the driver's) against its decoder
  (the firmware's, the emulator's), and each reply encoder against the driver's decoder.

pymycobot is a test dependency only; the package never imports it.
"""

from __future__ import annotations

import importlib.metadata
import logging
import math
import os
import select
import struct
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from myarm_hil.driver.protocol import (
    Command,
    Frame,
    FrameParser,
    decode_angles,
    decode_angles_deg,
    decode_bytes7,
    decode_color_request,
    decode_error_information,
    decode_focus_servo_request,
    decode_gripper_state_request,
    decode_gripper_value_request,
    decode_int16s,
    decode_is_in_position_request,
    decode_joint_flag,
    decode_joint_limit,
    decode_joint_limit_deg,
    decode_joint_request,
    decode_release_all_servos_request,
    decode_release_servo_request,
    decode_send_angle_request,
    decode_send_angles_request,
    decode_set_fresh_mode_request,
    decode_set_joint_limit_request,
    decode_u8,
    decode_version,
    decode_voltages,
    encode_angles_reply,
    encode_bytes7_reply,
    encode_color,
    encode_encoders_reply,
    encode_focus_servo,
    encode_gripper_state,
    encode_gripper_value,
    encode_is_in_position_deg,
    encode_joint_flag_reply,
    encode_joint_limit_reply,
    encode_joint_query,
    encode_query,
    encode_release_all_servos,
    encode_release_servo,
    encode_send_angle,
    encode_send_angle_deg,
    encode_send_angles,
    encode_send_angles_deg,
    encode_servo_speeds_reply,
    encode_set_fresh_mode,
    encode_set_joint_limit_deg,
    encode_u8_reply,
    encode_version_reply,
    encode_voltages_reply,
    frame,
)
from myarm_hil.errors import ProtocolError

try:
    with warnings.catch_warnings():
        # pymycobot/__init__ imports every robot; myagvpro.py calls locale.getdefaultlocale().
        warnings.simplefilter("ignore", DeprecationWarning)
        from pymycobot import MyArm
    PYMYCOBOT_VERSION: str | None = importlib.metadata.version("pymycobot")
except ImportError:  # pragma: no cover - pymycobot is in the [test] extra
    MyArm = None
    PYMYCOBOT_VERSION = None

needs_pymycobot = pytest.mark.skipif(
    PYMYCOBOT_VERSION != "4.0.7",
    reason=f"the oracle is pymycobot 4.0.7 (found {PYMYCOBOT_VERSION})",
)

# Few examples where every one is a serial exchange; more where it is pure computation.
ORACLE = settings(max_examples=100, deadline=None, database=None)
PARSER = settings(max_examples=300, deadline=None, database=None)

# robot_info.RobotLimit["MyArm"], which pymycobot's calibration_parameters enforces [deg].
LIMITS_DEG = ((-160, 160), (-70, 115), (-170, 170), (-113, 75), (-170, 170), (-115, 115), (-180, 180))
# Values where int(x * 100) truncates one LSB below the decimal (0.29 -> 28, 1.15 -> 114, ...).
TRAPS = (0.29, 1.15, 4.35, 0.57, 2.01, 1.005, 0.07, 0.01, 0.0)


def _hex(text: str) -> bytes:
    return bytes.fromhex(text)


# ======================================================================== 1. golden frames

# send_angles([10.5, -20, 30, -40, 50, -60, 70.25], ...): the 14 angle bytes of the doc's example.
DOC_ANGLES = [10.5, -20, 30, -40, 50, -60, 70.25]
DOC_ANGLE_BYTES = "04 1A F8 30 0B B8 F0 60 13 88 E8 90 1B 71"

GOLDEN = [
    pytest.param(lambda: encode_query(Command.GET_ANGLES), "FE FE 02 20 FA", id="get_angles"),
    pytest.param(
        lambda: encode_send_angles_deg(DOC_ANGLES, 50),
        f"FE FE 11 22 {DOC_ANGLE_BYTES} 32 FA",
        id="send_angles",
    ),
    pytest.param(lambda: encode_send_angle_deg(2, -12.34, 30), "FE FE 06 21 02 FB 2E 1E FA", id="send_angle"),
    # The doc elides the middle ("FE FE 11 2A 00 04 1A … 1B 71 FA"); it is the angles above.
    pytest.param(
        lambda: encode_is_in_position_deg(DOC_ANGLES),
        f"FE FE 11 2A 00 {DOC_ANGLE_BYTES} FA",
        id="is_in_position",
    ),
    pytest.param(lambda: encode_set_fresh_mode(1), "FE FE 03 16 01 FA", id="set_fresh_mode"),
    pytest.param(lambda: encode_color(255, 0, 10), "FE FE 05 70 FF 00 0A FA", id="set_color"),
    pytest.param(lambda: encode_gripper_value(50, 60), "FE FE 04 67 32 3C FA", id="set_gripper_value"),
    pytest.param(lambda: encode_gripper_state(1, 60), "FE FE 04 66 01 3C FA", id="set_gripper_state"),
    pytest.param(
        lambda: encode_set_joint_limit_deg(Command.SET_JOINT_MIN, 2, -70),
        "FE FE 05 4C 02 FD 44 FA",
        id="set_joint_min",
    ),
    pytest.param(lambda: encode_release_servo(3), "FE FE 03 56 03 FA", id="release_servo"),
    pytest.param(lambda: encode_focus_servo(0), "FE FE 03 57 00 FA", id="focus_all_servos"),
    pytest.param(lambda: encode_release_all_servos(True), "FE FE 03 13 01 FA", id="release_all_servos(1)"),
    # jog_angle has no encoder of its own; the frame layer must still produce the doc's bytes.
    pytest.param(
        lambda: frame(Command.JOG_ANGLE, b"\x01\x01\x32"), "FE FE 05 30 01 01 32 FA", id="jog_angle"
    ),
]


@pytest.mark.parametrize(("make", "expected"), GOLDEN)
def test_golden_frame(make: Callable[[], bytes], expected: str) -> None:
    assert make().hex(" ").upper() == expected


def test_golden_is_in_position_matches_documented_ends() -> None:
    wire = encode_is_in_position_deg(DOC_ANGLES)
    assert wire.startswith(_hex("FE FE 11 2A 00 04 1A"))
    assert wire.endswith(_hex("1B 71 FA"))


def test_si_wrappers_equal_the_degree_encoders_on_the_golden_values() -> None:
    q = [math.radians(a) for a in DOC_ANGLES]
    # radians -> degrees is not exact, so compare against the degrees that come back, not the doc.
    assert encode_send_angles(q, 50) == encode_send_angles_deg([math.degrees(x) for x in q], 50)
    assert encode_send_angle(2, math.radians(-12.34), 30) == encode_send_angle_deg(
        2, math.degrees(math.radians(-12.34)), 30
    )
    assert encode_send_angles([0.0] * 7, 1) == _hex("FE FE 11 22" + " 00" * 14 + " 01 FA")


def test_frame_layout_and_no_payload_queries() -> None:
    for cmd in Command:
        assert encode_query(cmd) == bytes((0xFE, 0xFE, 0x02, int(cmd), 0xFA))
    longest = frame(0x3E, bytes(range(28)))
    assert longest[:4] == _hex("FE FE 1E 3E") and longest[-1] == 0xFA and len(longest) == 33
    assert Frame(0x16, b"\x01").encode() == _hex("FE FE 03 16 01 FA")


# ==================================================================== 2. pymycobot as oracle


def _complete(buf: bytearray) -> bool:
    """One whole request (FE FE LEN …) has arrived."""
    return len(buf) >= 3 and len(buf) >= 3 + buf[2]


class PtyAtom:
    """pymycobot's MyArm on the slave side of a pseudo-terminal; this object plays the Atom.

    A thread reads the master side. ``exchange(call, reply)`` checks that nothing stray is
    pending, runs ``call(arm)`` and returns (the bytes pymycobot wrote, what the call returned),
    after checking that pymycobot waited exactly when a reply was expected. When ``reply``
    is given the thread writes it back as soon as the request is complete, which is what lets the
    commands that pymycobot waits on (send_angles, send_angle, set_gripper_value,
    is_in_position, every get_*/is_*) return at once instead of after its 0.5 s read timeout.
    """

    def __init__(self) -> None:
        assert MyArm is not None
        self._master, self._slave = os.openpty()
        self._cond = threading.Condition()
        self._rx = bytearray()
        self._reply: bytes | None = None
        self._stop = threading.Event()
        # MyArm's constructor configures the root logger when it has no handlers; undo that.
        root = logging.getLogger()
        handlers, level = list(root.handlers), root.level
        try:
            self.arm = MyArm(os.ttyname(self._slave))
        except BaseException:
            os.close(self._master)
            os.close(self._slave)
            raise
        finally:
            root.handlers[:] = handlers
            root.setLevel(level)
        self._thread = threading.Thread(target=self._serve, name="pty-atom", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.02)
            if not ready:
                continue
            data = os.read(self._master, 4096)
            with self._cond:
                self._rx += data
                if self._reply is not None and _complete(self._rx):
                    os.write(self._master, self._reply)
                    self._reply = None
                self._cond.notify_all()

    def exchange(self, call: Callable[[Any], Any], reply: bytes | None = None) -> tuple[bytes, Any]:
        port = self.arm._serial_port
        with self._cond:
            assert not self._rx, f"stray bytes from the previous call: {self._rx.hex(' ')}"
            self._reply = reply
        result = call(self.arm)
        with self._cond:
            assert self._cond.wait_for(lambda: _complete(self._rx), timeout=2.0), (
                f"pymycobot wrote an incomplete frame: {self._rx.hex(' ')}"
            )
            wire = bytes(self._rx)
            self._rx.clear()
            unsent = self._reply
            self._reply = None
        if reply is None:
            # pymycobot did not wait: it returns None at once (a wait would give -1 after 0.5 s).
            assert result is None
        else:
            assert unsent is None, "the reply was never sent"
            assert result != -1, "pymycobot did not accept the reply"
            assert port.in_waiting == 0, "pymycobot left part of the reply unread"
        return wire, result

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            self.arm._serial_port.close()
        finally:
            os.close(self._master)
            os.close(self._slave)


@pytest.fixture(scope="module")
def atom() -> Iterator[PtyAtom]:
    pty_atom = PtyAtom()
    try:
        yield pty_atom
    finally:
        pty_atom.close()


def _ack(cmd: Command) -> bytes:
    """An acknowledgement for a motion command (its format is undocumented; any 1-byte reply)."""
    return frame(cmd, b"\x01")


def angle_deg(joint: int) -> st.SearchStrategy[float]:
    """Angles pymycobot accepts for this joint: 2–4 decimals, truncation traps, the limits."""
    lo, hi = LIMITS_DEG[joint - 1]
    edges = [*TRAPS, *(-t for t in TRAPS), -0.0, lo, hi, lo + 0.01, hi - 0.01, lo + 0.005, hi - 0.005]
    return st.one_of(
        st.sampled_from([float(e) for e in edges]),
        st.builds(round, st.floats(lo, hi), st.integers(2, 4)),
        st.integers(lo, hi).map(float),
        st.integers(lo, hi),  # pymycobot takes ints too
    )


seven_angles = st.tuples(*(angle_deg(j) for j in range(1, 8))).map(list)
joint_and_angle = st.integers(1, 7).flatmap(lambda j: st.tuples(st.just(j), angle_deg(j)))
joint_and_int_limit = st.integers(1, 7).flatmap(
    lambda j: st.tuples(st.just(j), st.integers(*LIMITS_DEG[j - 1]))
)
speeds = st.integers(1, 100)
joints = st.integers(1, 7)
int16s = st.integers(-32768, 32767)


@needs_pymycobot
@ORACLE
@given(angles=seven_angles, speed=speeds)
def test_send_angles_matches_pymycobot(atom: PtyAtom, angles: list[float], speed: int) -> None:
    wire, _ = atom.exchange(lambda arm: arm.send_angles(angles, speed), _ack(Command.SEND_ANGLES))
    assert encode_send_angles_deg(angles, speed) == wire


@needs_pymycobot
@ORACLE
@given(ja=joint_and_angle, speed=speeds)
def test_send_angle_matches_pymycobot(atom: PtyAtom, ja: tuple[int, float], speed: int) -> None:
    joint, angle = ja
    wire, _ = atom.exchange(lambda arm: arm.send_angle(joint, angle, speed), _ack(Command.SEND_ANGLE))
    assert encode_send_angle_deg(joint, angle, speed) == wire


@needs_pymycobot
@ORACLE
@given(q=st.lists(st.floats(-3.1, 3.1), min_size=7, max_size=7), speed=speeds)
def test_send_angles_si_matches_pymycobot_send_radians(atom: PtyAtom, q: list[float], speed: int) -> None:
    # send_radians does not wait for a reply (unlike send_angles) and checks no limits.
    wire, _ = atom.exchange(lambda arm: arm.send_radians(q, speed))
    assert encode_send_angles(q, speed) == wire


@needs_pymycobot
@ORACLE
@given(angles=seven_angles)
def test_is_in_position_matches_pymycobot(atom: PtyAtom, angles: list[float]) -> None:
    wire, result = atom.exchange(
        lambda arm: arm.is_in_position(angles, 0), frame(Command.IS_IN_POSITION, b"\x01")
    )
    assert wire[4] == 0x00  # the flag comes first on MyArm
    assert encode_is_in_position_deg(angles) == wire
    assert result == 1


@needs_pymycobot
@ORACLE
@given(mode=st.sampled_from([0, 1]))
def test_set_fresh_mode_matches_pymycobot(atom: PtyAtom, mode: int) -> None:
    wire, _ = atom.exchange(lambda arm: arm.set_fresh_mode(mode))
    assert encode_set_fresh_mode(mode) == wire


@needs_pymycobot
@ORACLE
@given(value=st.integers(0, 100), speed=speeds)
def test_set_gripper_value_matches_pymycobot(atom: PtyAtom, value: int, speed: int) -> None:
    wire, _ = atom.exchange(lambda arm: arm.set_gripper_value(value, speed), _ack(Command.SET_GRIPPER_VALUE))
    assert encode_gripper_value(value, speed) == wire


@needs_pymycobot
@ORACLE
@given(flag=st.sampled_from([0, 1, 254]), speed=speeds)
def test_set_gripper_state_matches_pymycobot(atom: PtyAtom, flag: int, speed: int) -> None:
    wire, _ = atom.exchange(lambda arm: arm.set_gripper_state(flag, speed))
    assert encode_gripper_state(flag, speed) == wire


@needs_pymycobot
@ORACLE
@given(rgb=st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)))
def test_set_color_matches_pymycobot(atom: PtyAtom, rgb: tuple[int, int, int]) -> None:
    wire, _ = atom.exchange(lambda arm: arm.set_color(*rgb))
    assert wire[3] == Command.SET_COLOR == 0x70
    assert encode_color(*rgb) == wire


@needs_pymycobot
@ORACLE
@given(ja=joint_and_int_limit, cmd=st.sampled_from([Command.SET_JOINT_MIN, Command.SET_JOINT_MAX]))
def test_set_joint_limit_matches_pymycobot(atom: PtyAtom, ja: tuple[int, int], cmd: Command) -> None:
    # Whole degrees only: pymycobot 4.0.7 raises TypeError for any float here (it feeds
    # ``angle * 10`` to _encode_int16, which iterates non-ints), even for -60.0.
    joint, limit = ja
    method = "set_joint_min" if cmd is Command.SET_JOINT_MIN else "set_joint_max"
    wire, _ = atom.exchange(lambda arm: getattr(arm, method)(joint, limit))
    assert encode_set_joint_limit_deg(cmd, joint, limit) == wire


@needs_pymycobot
@ORACLE
@given(joint=joints)
def test_per_joint_servo_commands_match_pymycobot(atom: PtyAtom, joint: int) -> None:
    wire, _ = atom.exchange(lambda arm: arm.release_servo(joint))
    assert encode_release_servo(joint) == wire
    wire, _ = atom.exchange(lambda arm: arm.focus_servo(joint))
    assert encode_focus_servo(joint) == wire


@needs_pymycobot
def test_focus_all_and_release_all_match_pymycobot(atom: PtyAtom) -> None:
    wire, _ = atom.exchange(lambda arm: arm.focus_all_servos())
    assert encode_focus_servo(0) == wire
    for ours, theirs in ((None, None), (False, 0), (True, 1)):
        wire, _ = atom.exchange(lambda arm, d=theirs: arm.release_all_servos(d))
        assert encode_release_all_servos(ours) == wire


# (pymycobot method, our command, reply payload or None when pymycobot does not wait).
# Reply payloads have the shape pymycobot's decoder expects (get_coords indexes 6 values);
# read_next_error gets a 1-byte reply because its 7-byte decoder calls the deprecated
# locale.getdefaultlocale() (an error under this suite's warning filter).
NO_PAYLOAD = [
    ("get_angles", Command.GET_ANGLES, bytes(14)),
    ("get_radians", Command.GET_ANGLES, bytes(14)),
    ("get_coords", Command.GET_COORDS, bytes(12)),
    ("get_angles_coords", Command.GET_ANGLES_COORDS, bytes(26)),
    ("get_encoders", Command.GET_ENCODERS, bytes(14)),
    ("get_servo_speeds", Command.GET_SERVO_SPEEDS, bytes(14)),
    ("get_servo_voltages", Command.GET_SERVO_VOLTAGES, bytes(7)),
    ("get_servo_temps", Command.GET_SERVO_TEMPS, bytes(7)),
    ("get_servo_status", Command.GET_SERVO_STATUS, bytes(7)),
    ("is_power_on", Command.IS_POWER_ON, b"\x01"),
    ("get_fresh_mode", Command.GET_FRESH_MODE, b"\x01"),
    ("get_system_version", Command.GET_SYSTEM_VERSION, b"\x0c"),
    ("get_basic_version", Command.GET_BASIC_VERSION, b"\x0c"),
    ("is_paused", Command.IS_PAUSED, b"\x00"),
    ("is_moving", Command.IS_MOVING, b"\x00"),
    ("is_all_servo_enable", Command.IS_ALL_SERVO_ENABLE, b"\x01"),
    ("is_controller_connected", Command.IS_CONTROLLER_CONNECTED, b"\x01"),
    ("get_error_information", Command.GET_ERROR_INFORMATION, b"\x00"),
    ("clear_error_information", Command.CLEAR_ERROR_INFORMATION, b"\x00"),
    ("read_next_error", Command.READ_NEXT_ERROR, b"\x00"),
    ("power_on", Command.POWER_ON, None),
    ("power_off", Command.POWER_OFF, None),
    ("pause", Command.PAUSE, None),
    ("resume", Command.RESUME, None),
    ("stop", Command.STOP, None),
]


@needs_pymycobot
@pytest.mark.parametrize(("method", "cmd", "reply"), NO_PAYLOAD, ids=[p[0] for p in NO_PAYLOAD])
def test_no_payload_request_matches_pymycobot(
    atom: PtyAtom, method: str, cmd: Command, reply: bytes | None
) -> None:
    wire, _ = atom.exchange(lambda arm: getattr(arm, method)(), None if reply is None else frame(cmd, reply))
    assert encode_query(cmd) == wire


PER_JOINT_QUERY = [
    ("get_joint_min_angle", Command.GET_JOINT_MIN_ANGLE),
    ("get_joint_max_angle", Command.GET_JOINT_MAX_ANGLE),
    ("is_servo_enable", Command.IS_SERVO_ENABLE),
    ("get_encoder", Command.GET_ENCODER),
]


@needs_pymycobot
@ORACLE
@given(joint=joints, value=int16s, state=st.integers(0, 255))
def test_per_joint_queries_and_replies_match_pymycobot(
    atom: PtyAtom, joint: int, value: int, state: int
) -> None:
    limit_reply = bytes((joint,)) + struct.pack(">h", value)
    for method, cmd in PER_JOINT_QUERY[:2]:
        wire, got = atom.exchange(lambda arm, m=method: getattr(arm, m)(joint), frame(cmd, limit_reply))
        assert encode_joint_query(cmd, joint) == wire
        assert decode_joint_limit_deg(limit_reply, joint) == got
    servo_reply = bytes((joint, state))
    wire, got = atom.exchange(
        lambda arm: arm.is_servo_enable(joint), frame(Command.IS_SERVO_ENABLE, servo_reply)
    )
    assert encode_joint_query(Command.IS_SERVO_ENABLE, joint) == wire
    assert decode_joint_flag(servo_reply, joint) == got
    encoder_reply = struct.pack(">h", value)
    wire, got = atom.exchange(lambda arm: arm.get_encoder(joint), frame(Command.GET_ENCODER, encoder_reply))
    assert encode_joint_query(Command.GET_ENCODER, joint) == wire
    assert decode_int16s(encoder_reply, 1, "encoder") == (got,)


@needs_pymycobot
@ORACLE
@given(raw=st.lists(int16s, min_size=7, max_size=7))
def test_decode_angles_matches_pymycobot_get_angles(atom: PtyAtom, raw: list[int]) -> None:
    payload = struct.pack(">7h", *raw)
    reply = frame(Command.GET_ANGLES, payload)
    _, theirs = atom.exchange(lambda arm: arm.get_angles(), reply)
    assert decode_angles_deg(payload) == theirs
    assert FrameParser().feed(reply) == [Frame(Command.GET_ANGLES, payload)]
    # get_radians rounds to 3 decimals of a radian; ours keeps the exact hundredths of a degree.
    _, theirs_rad = atom.exchange(lambda arm: arm.get_radians(), reply)
    for ours, them in zip(decode_angles(payload), theirs_rad, strict=True):
        assert abs(ours - them) <= 0.0005 + 1e-12


@needs_pymycobot
@ORACLE
@given(value=st.integers(0, 255), method=st.sampled_from(["is_power_on", "get_fresh_mode", "is_moving"]))
def test_decode_u8_matches_pymycobot(atom: PtyAtom, value: int, method: str) -> None:
    cmd = {"is_power_on": Command.IS_POWER_ON, "get_fresh_mode": Command.GET_FRESH_MODE}.get(
        method, Command.IS_MOVING
    )
    _, theirs = atom.exchange(lambda arm: getattr(arm, method)(), frame(cmd, bytes((value,))))
    assert decode_u8(bytes((value,)), method) == theirs


# ================================================================ 3. parser robustness


def _feed(parser: FrameParser, stream: bytes, sizes: Sequence[int]) -> list[Frame]:
    """Feed ``stream`` in chunks whose sizes cycle through ``sizes``; check the bounded buffer."""
    out: list[Frame] = []
    pos = k = 0
    while pos < len(stream):
        n = sizes[k % len(sizes)]
        out += parser.feed(stream[pos : pos + n])
        assert parser.pending <= 32  # never more than one candidate frame (33 bytes) minus a byte
        pos += n
        k += 1
    return out


def _appear_in_order(found: Sequence[Frame], stream: bytes) -> bool:
    """Every found frame's bytes occur in the stream, contiguously, in order, without overlap."""
    pos = 0
    for f in found:
        at = stream.find(f.encode(), pos)
        if at < 0:
            return False
        pos = at + len(f.encode())
    return True


def _is_subsequence(needles: Sequence[Frame], haystack: Sequence[Frame]) -> bool:
    it = iter(haystack)
    return all(any(n == h for h in it) for n in needles)


def _could_hide(stream: bytes, start: int) -> bool:
    """Could a header candidate that begins before ``start`` hide the frame at ``start``?

    A candidate is ``FE FE LEN`` with 2 <= LEN <= 30 at some j < start. One that ends at or
    before ``start`` is harmless. One that reaches past ``start`` hides the frame if its footer
    position holds an FA (it may be accepted) or lies beyond the stream (the parser waits for
    it). Otherwise it is rejected and the search resumes one byte after j, so the parser still
    reaches ``start``, where the frame is valid.
    """
    for j in range(max(0, start - 33), start):
        if stream[j] != 0xFE or stream[j + 1] != 0xFE or not 2 <= stream[j + 2] <= 30:
            continue
        end = j + 3 + stream[j + 2]
        if end > start and (end > len(stream) or stream[end - 1] == 0xFA):
            return True
    return False


frames = st.builds(Frame, st.integers(0, 255), st.binary(max_size=28))
chunk_sizes = st.lists(st.integers(1, 37), min_size=1, max_size=6)
clean_garbage = st.binary(max_size=24).map(lambda b: b.replace(b"\xfe", b""))


def _truncated(t: tuple[Frame, int]) -> bytes:
    wire = t[0].encode()
    return wire[: min(t[1], len(wire) - 1)]


def _bad_footer(t: tuple[Frame, int]) -> bytes:
    return t[0].encode()[:-1] + bytes((t[1],))


def _len_off_by(t: tuple[Frame, int]) -> bytes:
    wire = t[0].encode()
    return wire[:2] + bytes(((wire[2] + t[1]) % 256,)) + wire[3:]


hostile_piece = st.one_of(
    st.binary(max_size=12),
    st.sampled_from([b"\xfe", b"\xfa", b"\xfe\xfe", b"\xfe\xfe\xfe", b"\xfe\xfe\xfe\xfe", b"\xfe\xfa"]),
    # LEN out of range: 0, 1, 31 … 255 (0xFE itself makes the tripled header)
    st.sampled_from([0, 1, *range(31, 256)]).map(lambda n: bytes((0xFE, 0xFE, n))),
    st.tuples(frames, st.integers(1, 32)).map(_truncated),
    st.tuples(frames, st.integers(0, 255).filter(lambda b: b != 0xFA)).map(_bad_footer),
    st.tuples(frames, st.sampled_from([-1, 1])).map(_len_off_by),
)
hostile_garbage = st.lists(hostile_piece, max_size=5).map(b"".join)


def _interleave(gaps: Sequence[bytes], sent: Sequence[Frame]) -> tuple[bytes, list[int]]:
    """gap0 + frame0 + gap1 + frame1 + … + gapN; also the start offset of every frame."""
    stream = bytearray()
    starts = []
    for gap, f in zip(gaps, sent, strict=False):
        stream += gap
        starts.append(len(stream))
        stream += f.encode()
    stream += gaps[len(sent)]
    return bytes(stream), starts


@PARSER
@given(
    sent=st.lists(frames, max_size=8),
    gaps=st.lists(clean_garbage, min_size=9, max_size=9),
    sizes=chunk_sizes,
)
def test_parser_finds_exactly_the_frames_between_fe_free_garbage(
    sent: list[Frame], gaps: list[bytes], sizes: list[int]
) -> None:
    stream, _ = _interleave(gaps, sent)
    parser = FrameParser()
    assert _feed(parser, stream, sizes) == sent
    assert parser.pending <= 2  # at most the start of a header that never came
    assert parser.dropped_bytes == sum(len(g) for g in gaps[: len(sent) + 1]) - parser.pending


@PARSER
@given(
    sent=st.lists(frames, max_size=6),
    gaps=st.lists(hostile_garbage, min_size=7, max_size=7),
    sizes=chunk_sizes,
)
def test_parser_survives_hostile_garbage(sent: list[Frame], gaps: list[bytes], sizes: list[int]) -> None:
    stream, starts = _interleave(gaps, sent)
    parser = FrameParser()
    found = _feed(parser, stream, sizes)  # must not raise
    # Nothing fabricated: each frame is a contiguous run of the stream, in stream order.
    assert _appear_in_order(found, stream)
    # Every sent frame that no earlier candidate header can hide is found, in order.
    guaranteed = [f for f, s in zip(sent, starts, strict=True) if not _could_hide(stream, s)]
    assert _is_subsequence(guaranteed, found)
    # Every byte is accounted for: dropped, in a frame, or held back.
    assert parser.dropped_bytes + sum(len(f.encode()) for f in found) + parser.pending == len(stream)
    # Chunking changes nothing.
    whole = FrameParser()
    assert whole.feed(stream) == found
    assert (whole.dropped_bytes, whole.bad_frames, whole.pending) == (
        parser.dropped_bytes,
        parser.bad_frames,
        parser.pending,
    )


@PARSER
@given(
    stream=st.lists(
        st.one_of(st.sampled_from([0xFE, 0xFA, 0x02, 0x03, 0x1E, 0x1F, 0x00]), st.integers(0, 255)),
        max_size=300,
    ).map(bytes),
    sizes=chunk_sizes,
)
def test_parser_never_raises_or_fabricates_on_arbitrary_bytes(stream: bytes, sizes: list[int]) -> None:
    parser = FrameParser()
    found = _feed(parser, stream, sizes)
    assert _appear_in_order(found, stream)
    assert all(len(f.payload) <= 28 and 0 <= f.cmd <= 255 for f in found)
    assert parser.dropped_bytes + sum(len(f.encode()) for f in found) + parser.pending == len(stream)


@PARSER
@given(f=frames)
def test_parser_yields_a_frame_only_with_its_last_byte(f: Frame) -> None:
    wire = f.encode()
    parser = FrameParser()
    for i, byte in enumerate(wire):
        got = parser.feed(bytes((byte,)))
        assert got == ([f] if i == len(wire) - 1 else [])
    assert parser.pending == 0


def test_half_frame_waits_for_the_rest() -> None:
    wire = encode_send_angles_deg(DOC_ANGLES, 50)
    parser = FrameParser()
    assert parser.feed(wire[:10]) == []
    assert parser.pending == 10
    assert parser.feed(wire[10:]) == [Frame(Command.SEND_ANGLES, wire[4:-1])]
    assert parser.pending == 0
    assert parser.dropped_bytes == 0 and parser.bad_frames == 0


@pytest.mark.parametrize("bad_len", [0, 1, 31, 255])
def test_len_out_of_range_is_skipped(bad_len: int) -> None:
    valid = encode_set_fresh_mode(1)
    for junk in (bytes((0xFE, 0xFE, bad_len)), bytes((0xFE, 0xFE, bad_len, 0x20, 0xFA))):
        parser = FrameParser()
        assert parser.feed(junk + valid) == [Frame(Command.SET_FRESH_MODE, b"\x01")]
        assert parser.bad_frames >= 1
        assert parser.dropped_bytes == len(junk)


def test_bad_footer_is_rejected_and_the_next_frame_found() -> None:
    valid = encode_query(Command.GET_ANGLES)
    parser = FrameParser()
    assert parser.feed(_hex("FE FE 03 16 01 00") + valid) == [Frame(Command.GET_ANGLES)]
    assert parser.bad_frames == 1


def test_truncated_frame_then_valid_frame() -> None:
    # The cut send_angles announces 20 bytes; the parser cannot reject it before 20 bytes exist,
    # so the valid frame that follows is held back until enough filler proves the footer wrong.
    cut = encode_send_angles_deg(DOC_ANGLES, 50)[:6]
    valid = encode_query(Command.IS_POWER_ON)
    parser = FrameParser()
    assert parser.feed(cut + valid) == []
    assert parser.feed(bytes(9)) == [Frame(Command.IS_POWER_ON)]
    assert parser.bad_frames == 1


def test_tripled_header_and_fe_fa_inside_the_payload() -> None:
    parser = FrameParser()
    assert parser.feed(_hex("FE FE FE 03 16 01 FA")) == [Frame(0x16, b"\x01")]
    assert parser.feed(_hex("FE FE FE FE FE 02 20 FA")) == [Frame(0x20)]
    inner = b"\xfe\xfe\xfa\xfe\xfa\xfa"
    assert parser.feed(frame(0x53, inner)) == [Frame(0x53, inner)]


def test_reset_drops_a_partial_frame() -> None:
    wire = encode_send_angles_deg(DOC_ANGLES, 50)
    assert 0xFE not in wire[7:]
    parser = FrameParser()
    assert parser.feed(wire[:7]) == []
    assert parser.pending == 7
    parser.reset()
    assert parser.pending == 0
    assert parser.dropped_bytes == 7
    # The tail alone is no frame, and the next whole frame is found.
    assert parser.feed(wire[7:]) == []
    assert parser.feed(wire) == [Frame(Command.SEND_ANGLES, wire[4:-1])]


def test_documented_get_angles_reply_parses() -> None:
    payload = struct.pack(">7h", 1050, -2000, 3000, -4000, 5000, -6000, 7025)
    reply = _hex("FE FE 10 20") + payload + b"\xfa"
    (got,) = FrameParser().feed(reply)
    assert got == Frame(Command.GET_ANGLES, payload)
    assert decode_angles_deg(got.payload) == DOC_ANGLES


# ========================================================== 4. encoders reject bad input

ANGLES = [0.0] * 7


def _with(index: int, value: float) -> list[float]:
    angles = list(ANGLES)
    angles[index] = value
    return angles


BAD_ENCODES = [
    pytest.param(lambda: encode_send_angles_deg(ANGLES[:6], 50), id="6 angles"),
    pytest.param(lambda: encode_send_angles_deg([*ANGLES, 0.0], 50), id="8 angles"),
    pytest.param(lambda: encode_is_in_position_deg(ANGLES[:6]), id="is_in_position 6 angles"),
    pytest.param(lambda: encode_send_angles_deg(_with(3, math.nan), 50), id="NaN"),
    pytest.param(lambda: encode_send_angles_deg(_with(0, math.inf), 50), id="inf"),
    pytest.param(lambda: encode_send_angle_deg(1, math.nan, 50), id="send_angle NaN"),
    pytest.param(lambda: encode_is_in_position_deg(_with(6, -math.inf)), id="is_in_position -inf"),
    pytest.param(lambda: encode_send_angles_deg(_with(2, 400.0), 50), id="+400 deg"),
    pytest.param(lambda: encode_send_angles_deg(_with(2, -400.0), 50), id="-400 deg"),
    pytest.param(lambda: encode_send_angles_deg(_with(2, 327.68), 50), id="327.68 deg"),
    pytest.param(lambda: encode_send_angle_deg(4, -400.0, 50), id="send_angle -400 deg"),
    pytest.param(lambda: encode_is_in_position_deg(_with(1, 400.0)), id="is_in_position 400 deg"),
    pytest.param(lambda: encode_send_angles([0.0] * 6, 50), id="SI 6 angles"),
    pytest.param(lambda: encode_send_angles([math.nan] * 7, 50), id="SI NaN"),
    pytest.param(lambda: encode_send_angle(1, 7.0, 50), id="SI 7 rad"),
    pytest.param(lambda: encode_send_angles_deg(ANGLES, 0), id="speed 0"),
    pytest.param(lambda: encode_send_angles_deg(ANGLES, 101), id="speed 101"),
    pytest.param(lambda: encode_send_angles_deg(ANGLES, 50.0), id="speed float"),
    pytest.param(lambda: encode_send_angles_deg(ANGLES, True), id="speed bool"),
    pytest.param(lambda: encode_send_angle_deg(1, 0.0, 0), id="send_angle speed 0"),
    pytest.param(lambda: encode_send_angle_deg(1, 0.0, 101), id="send_angle speed 101"),
    pytest.param(lambda: encode_gripper_state(1, 0), id="gripper_state speed 0"),
    pytest.param(lambda: encode_gripper_value(50, 101), id="gripper_value speed 101"),
    pytest.param(lambda: encode_gripper_value(50, 60.0), id="gripper_value speed float"),
    pytest.param(lambda: encode_send_angle_deg(0, 0.0, 50), id="joint 0"),
    pytest.param(lambda: encode_send_angle_deg(8, 0.0, 50), id="joint 8"),
    pytest.param(lambda: encode_joint_query(Command.GET_JOINT_MIN_ANGLE, 0), id="joint query 0"),
    pytest.param(lambda: encode_joint_query(Command.IS_SERVO_ENABLE, 8), id="joint query 8"),
    pytest.param(lambda: encode_release_servo(0), id="release_servo 0"),
    pytest.param(lambda: encode_release_servo(8), id="release_servo 8"),
    pytest.param(lambda: encode_focus_servo(8), id="focus_servo 8"),
    pytest.param(lambda: encode_focus_servo(-1), id="focus_servo -1"),
    pytest.param(lambda: encode_set_joint_limit_deg(Command.SET_JOINT_MAX, 8, 10), id="joint limit joint 8"),
    pytest.param(
        lambda: encode_set_joint_limit_deg(Command.SET_JOINT_MIN, 2, math.nan), id="joint limit NaN"
    ),
    pytest.param(
        lambda: encode_set_joint_limit_deg(Command.SET_JOINT_MIN, 2, 3276.8), id="joint limit int16"
    ),
    pytest.param(lambda: encode_set_joint_limit_deg(Command.SEND_ANGLE, 2, 10), id="joint limit wrong cmd"),
    pytest.param(lambda: encode_gripper_value(101, 50), id="gripper 101"),
    pytest.param(lambda: encode_gripper_value(-1, 50), id="gripper -1"),
    pytest.param(lambda: encode_gripper_state(2, 50), id="gripper flag 2"),
    pytest.param(lambda: encode_gripper_state(10, 50), id="gripper flag 10"),
    pytest.param(lambda: encode_set_fresh_mode(2), id="fresh mode 2"),
    pytest.param(lambda: encode_set_fresh_mode(-1), id="fresh mode -1"),
    pytest.param(lambda: encode_set_fresh_mode(True), id="fresh mode bool"),
    pytest.param(lambda: encode_color(256, 0, 0), id="red 256"),
    pytest.param(lambda: encode_color(0, 256, 0), id="green 256"),
    pytest.param(lambda: encode_color(0, 0, 256), id="blue 256"),
    pytest.param(lambda: encode_color(0, -1, 0), id="green -1"),
    pytest.param(lambda: frame(0x3E, bytes(29)), id="payload 29"),
    pytest.param(lambda: frame(256), id="cmd 256"),
    pytest.param(lambda: frame(-1), id="cmd -1"),
]


@pytest.mark.parametrize("make", BAD_ENCODES)
def test_encoder_rejects_bad_input(make: Callable[[], bytes]) -> None:
    with pytest.raises(ProtocolError):
        make()


def test_encoder_accepts_the_edges() -> None:
    assert encode_send_angles_deg(_with(0, 327.67), 100)[4:6] == struct.pack(">h", 32767)
    assert encode_send_angles_deg(_with(0, -327.68), 1)[4:6] == struct.pack(">h", -32768)
    assert encode_send_angle_deg(7, 0.29, 1) == _hex("FE FE 06 21 07 00 1C 01 FA")  # truncated: 28
    assert encode_send_angle_deg(1, -4.35, 1) == _hex("FE FE 06 21 01 FE 4E 01 FA")  # -434
    assert len(frame(0x3E, bytes(28))) == 33
    assert encode_color(0, 255, 0) == _hex("FE FE 05 70 00 FF 00 FA")
    assert encode_gripper_state(254, 100) == _hex("FE FE 04 66 FE 64 FA")


def test_gripper_flag_float_raises_protocol_error() -> None:
    with pytest.raises(ProtocolError):
        encode_gripper_state(1.0, 50)  # type: ignore[arg-type]


def test_gripper_flag_bool_raises_protocol_error() -> None:
    with pytest.raises(ProtocolError):
        encode_gripper_state(True, 50)


@pytest.mark.parametrize("value", [256, -1])
def test_release_all_servos_out_of_byte_raises_protocol_error(value: int) -> None:
    with pytest.raises(ProtocolError):
        encode_release_all_servos(value)  # type: ignore[arg-type]


# =================================================================== 5. decoders


BAD_DECODES = [
    pytest.param(lambda: decode_angles_deg(bytes(12)), id="angles 12 bytes"),
    pytest.param(lambda: decode_angles_deg(bytes(13)), id="angles 13 bytes"),
    pytest.param(lambda: decode_angles_deg(bytes(16)), id="angles 16 bytes"),
    pytest.param(lambda: decode_angles_deg(b""), id="angles empty"),
    pytest.param(lambda: decode_angles(bytes(12)), id="radians 12 bytes"),
    pytest.param(lambda: decode_angles(bytes(15)), id="radians 15 bytes"),
    pytest.param(lambda: decode_u8(b"", "flag"), id="u8 empty"),
    pytest.param(lambda: decode_u8(b"\x01\x02", "flag"), id="u8 2 bytes"),
    pytest.param(lambda: decode_joint_limit_deg(b"\x02\xf9", 2), id="limit 2 bytes"),
    pytest.param(lambda: decode_joint_limit_deg(b"\x02\xf9\xf2\x00", 2), id="limit 4 bytes"),
    pytest.param(lambda: decode_joint_flag(b"\x01", 1), id="flag 1 byte"),
    pytest.param(lambda: decode_joint_flag(b"\x01\x01\x01", 1), id="flag 3 bytes"),
    pytest.param(lambda: decode_joint_flag(b"\x02\x01", 1), id="flag other joint"),
    pytest.param(lambda: decode_bytes7(bytes(6), "temps"), id="bytes7 6 bytes"),
    pytest.param(lambda: decode_bytes7(bytes(8), "temps"), id="bytes7 8 bytes"),
    pytest.param(lambda: decode_int16s(bytes(3), 1, "encoder"), id="int16s 3 bytes"),
    pytest.param(lambda: decode_int16s(bytes(24), 13, "angles+coords"), id="int16s 24 for 13"),
]


@pytest.mark.parametrize("decode", BAD_DECODES)
def test_decoder_rejects_wrong_length(decode: Callable[[], object]) -> None:
    with pytest.raises(ProtocolError):
        decode()


def _payload_of(reply_hex: str) -> Frame:
    (got,) = FrameParser().feed(_hex(reply_hex))
    return got


def test_documented_joint_limit_reply() -> None:
    got = _payload_of("FE FE 05 4A 02 F9 F2 FA")
    assert got.cmd == Command.GET_JOINT_MIN_ANGLE
    assert decode_joint_limit_deg(got.payload, 2) == -155.0
    with pytest.raises(ProtocolError):
        decode_joint_limit_deg(got.payload, 3)


def test_documented_replies_decode() -> None:
    assert decode_u8(_payload_of("FE FE 03 12 01 FA").payload, "is_power_on") == 1
    assert decode_int16s(_payload_of("FE FE 04 3B 08 07 FA").payload, 1, "encoder") == (2055,)
    assert decode_joint_flag(_payload_of("FE FE 04 50 01 01 FA").payload, 1) == 1
    assert decode_u8(_payload_of("FE FE 03 65 64 FA").payload, "gripper value") == 100
    assert decode_bytes7(bytes(range(7)), "temps") == (0, 1, 2, 3, 4, 5, 6)


@PARSER
@given(raw=st.lists(int16s, min_size=7, max_size=7))
def test_radians_decode_matches_degrees(raw: list[int]) -> None:
    payload = struct.pack(">7h", *raw)
    degrees = decode_angles_deg(payload)
    assert degrees == [v / 100 for v in raw]
    assert decode_angles(payload) == [math.radians(d) for d in degrees]


@PARSER
@given(angles=seven_angles, speed=speeds)
def test_encode_then_decode_round_trips_to_the_truncated_hundredth(angles: list[float], speed: int) -> None:
    (got,) = FrameParser().feed(encode_send_angles_deg(angles, speed))
    assert got.payload[-1] == speed
    back = decode_angles_deg(got.payload[:-1])
    for a, b in zip(angles, back, strict=True):
        assert b == int(a * 100) / 100
        assert abs(a - b) < 0.01 + 1e-9


# ============================================= 6. the firmware's end: round trips both ways

# Every int16 the wire carries, in degrees: hundredths (angles) and tenths (joint limits).
centidegs = st.integers(-32768, 32767).map(lambda k: k / 100)
decidegs = st.integers(-32768, 32767).map(lambda k: k / 10)
wire_angles = st.one_of(
    centidegs, st.floats(-327.68, 327.67), st.sampled_from([*TRAPS, *(-t for t in TRAPS)])
)


def _wire_deg(deg: float) -> float:
    """What the wire carries for ``deg``: hundredths, truncated toward zero."""
    return int(deg * 100) / 100


@PARSER
@given(angles=st.lists(wire_angles, min_size=7, max_size=7), speed=speeds)
def test_send_angles_request_round_trips(angles: list[float], speed: int) -> None:
    (got,) = FrameParser().feed(encode_send_angles_deg(angles, speed))
    q, speed_back = decode_send_angles_request(got.payload)
    assert speed_back == speed
    assert q == [math.radians(_wire_deg(a)) for a in angles]
    # The SI encoder's bytes decode to the same radians as its degree twin's.
    (si,) = FrameParser().feed(encode_send_angles(q, speed))
    assert decode_send_angles_request(si.payload)[0] == pytest.approx(q, abs=math.radians(0.01))


@PARSER
@given(joint=joints, angle=wire_angles, speed=speeds)
def test_send_angle_request_round_trips(joint: int, angle: float, speed: int) -> None:
    (got,) = FrameParser().feed(encode_send_angle_deg(joint, angle, speed))
    assert decode_send_angle_request(got.payload) == (joint, math.radians(_wire_deg(angle)), speed)
    (si,) = FrameParser().feed(encode_send_angle(joint, math.radians(angle), speed))
    j, q, s = decode_send_angle_request(si.payload)
    assert (j, s) == (joint, speed) and abs(math.degrees(q) - angle) < 0.01 + 1e-9


@PARSER
@given(angles=st.lists(wire_angles, min_size=7, max_size=7))
def test_is_in_position_request_round_trips(angles: list[float]) -> None:
    (got,) = FrameParser().feed(encode_is_in_position_deg(angles))
    assert decode_is_in_position_request(got.payload) == [math.radians(_wire_deg(a)) for a in angles]


@PARSER
@given(joint=joints, limit=st.one_of(decidegs, st.floats(-3276.8, 3276.7)), upper=st.booleans())
def test_set_joint_limit_request_round_trips(joint: int, limit: float, upper: bool) -> None:
    cmd = Command.SET_JOINT_MAX if upper else Command.SET_JOINT_MIN
    (got,) = FrameParser().feed(encode_set_joint_limit_deg(cmd, joint, limit))
    assert got.cmd == cmd
    assert decode_set_joint_limit_request(got.payload) == (joint, math.radians(int(limit * 10) / 10))


def test_small_requests_round_trip_over_their_whole_range() -> None:
    def payload(wire: bytes) -> bytes:
        (got,) = FrameParser().feed(wire)
        return got.payload

    for joint in range(1, 8):
        for cmd in (Command.GET_JOINT_MIN_ANGLE, Command.GET_JOINT_MAX_ANGLE, Command.IS_SERVO_ENABLE):
            assert decode_joint_request(payload(encode_joint_query(cmd, joint))) == joint
        assert decode_release_servo_request(payload(encode_release_servo(joint))) == joint
    for joint in range(8):  # 0 = every servo
        assert decode_focus_servo_request(payload(encode_focus_servo(joint))) == joint
    for mode, back in ((None, None), (0, 0), (1, 1), (False, 0), (True, 1)):
        assert decode_release_all_servos_request(payload(encode_release_all_servos(mode))) == back
    for mode in (0, 1):
        assert decode_set_fresh_mode_request(payload(encode_set_fresh_mode(mode))) == mode
    for flag in (0, 1, 254):
        for speed in (1, 100):
            assert decode_gripper_state_request(payload(encode_gripper_state(flag, speed))) == flag
    for value in range(101):
        assert decode_gripper_value_request(payload(encode_gripper_value(value, 50))) == value
    for rgb in ((0, 0, 0), (255, 255, 255), (255, 0, 10), (1, 128, 254)):
        assert decode_color_request(payload(encode_color(*rgb))) == rgb


def test_coordinate_is_in_position_request_decodes_to_none() -> None:
    assert decode_is_in_position_request(b"\x01" + bytes(12)) is None


BAD_REQUESTS = [
    pytest.param(lambda: decode_send_angles_request(bytes(14)), id="send_angles no speed"),
    pytest.param(lambda: decode_send_angles_request(bytes(16)), id="send_angles 16 bytes"),
    pytest.param(lambda: decode_send_angle_request(b"\x01\x00\x00"), id="send_angle 3 bytes"),
    pytest.param(lambda: decode_send_angle_request(b"\x00\x00\x00\x32"), id="send_angle joint 0"),
    pytest.param(lambda: decode_send_angle_request(b"\x08\x00\x00\x32"), id="send_angle joint 8"),
    pytest.param(lambda: decode_is_in_position_request(b""), id="is_in_position empty"),
    pytest.param(lambda: decode_is_in_position_request(b"\x02" + bytes(14)), id="is_in_position flag 2"),
    pytest.param(lambda: decode_is_in_position_request(b"\x00" + bytes(13)), id="is_in_position short"),
    pytest.param(lambda: decode_is_in_position_request(b"\x01" + bytes(14)), id="is_in_position coords 15"),
    pytest.param(lambda: decode_joint_request(b""), id="joint query empty"),
    pytest.param(lambda: decode_joint_request(b"\x00"), id="joint query 0"),
    pytest.param(lambda: decode_joint_request(b"\x01\x01"), id="joint query 2 bytes"),
    pytest.param(lambda: decode_release_servo_request(b"\x08"), id="release_servo 8"),
    pytest.param(lambda: decode_release_servo_request(b"\x01\x00\x00"), id="release_servo 3 bytes"),
    pytest.param(lambda: decode_focus_servo_request(b"\x08"), id="focus_servo 8"),
    pytest.param(lambda: decode_release_all_servos_request(b"\x00\x00"), id="release_all 2 bytes"),
    pytest.param(lambda: decode_set_fresh_mode_request(b"\x02"), id="fresh mode 2"),
    pytest.param(lambda: decode_set_fresh_mode_request(b""), id="fresh mode empty"),
    pytest.param(lambda: decode_set_joint_limit_request(b"\x01\x00"), id="joint limit 2 bytes"),
    pytest.param(lambda: decode_set_joint_limit_request(b"\x09\x00\x00"), id="joint limit joint 9"),
    pytest.param(lambda: decode_gripper_state_request(b"\x00"), id="gripper state 1 byte"),
    pytest.param(lambda: decode_gripper_value_request(b"\x65\x32"), id="gripper value 101"),
    pytest.param(lambda: decode_gripper_value_request(b"\x32\x32\x32\x32"), id="gripper value 4 bytes"),
    pytest.param(lambda: decode_color_request(b"\x00\x00"), id="color 2 bytes"),
]


@pytest.mark.parametrize("decode", BAD_REQUESTS)
def test_request_decoder_rejects_what_the_firmware_cannot_use(decode: Callable[[], object]) -> None:
    with pytest.raises(ProtocolError):
        decode()


@PARSER
@given(raw=st.lists(int16s, min_size=7, max_size=7))
def test_angles_reply_round_trips_every_int16(raw: list[int]) -> None:
    # A reading of whole hundredths (what a target sent on the wire becomes) reads back exactly.
    payload = encode_angles_reply([math.radians(k / 100) for k in raw])
    assert decode_angles_deg(payload) == [k / 100 for k in raw]
    assert decode_angles(payload) == [math.radians(k / 100) for k in raw]


@PARSER
@given(q=st.lists(st.floats(-10.0, 10.0), min_size=7, max_size=7))
def test_angles_reply_truncates_toward_zero_and_saturates(q: list[float]) -> None:
    back = decode_angles_deg(encode_angles_reply(q))
    for x, b in zip(q, back, strict=True):
        deg = math.degrees(x)
        if deg >= 327.67:
            assert b == 327.67
        elif deg <= -327.68:
            assert b == -327.68
        else:
            assert abs(b) <= abs(deg) + 1e-6 and abs(deg - b) < 0.01 + 1e-6  # toward zero
            assert b == 0.0 or math.copysign(1.0, b) == math.copysign(1.0, deg)


def test_angles_reply_edges() -> None:
    edges = [0.0, -0.0, math.radians(327.67), math.radians(-327.68), 1e3, -1e3, math.radians(-0.009)]
    assert decode_angles_deg(encode_angles_reply(edges)) == [0.0, 0.0, 327.67, -327.68, 327.67, -327.68, 0.0]
    # The truncation traps come back as sent: float noise is rounded off before truncating.
    traps = [0.29, -1.15, 4.35, -0.57, 2.01, -0.07, 0.01]
    assert decode_angles_deg(encode_angles_reply([math.radians(d) for d in traps])) == traps


@PARSER
@given(joint=joints, raw=int16s)
def test_joint_limit_reply_round_trips(joint: int, raw: int) -> None:
    payload = encode_joint_limit_reply(joint, math.radians(raw / 10))
    assert decode_joint_limit_deg(payload, joint) == raw / 10
    assert decode_joint_limit(payload, joint) == math.radians(raw / 10)


def test_joint_limit_reply_saturates() -> None:
    assert decode_joint_limit_deg(encode_joint_limit_reply(3, 1e4), 3) == 3276.7
    assert decode_joint_limit_deg(encode_joint_limit_reply(3, -1e4), 3) == -3276.8
    assert decode_joint_limit_deg(encode_joint_limit_reply(2, math.radians(-70.05)), 2) == -70.0


def test_one_byte_replies_round_trip_over_their_whole_range() -> None:
    for value in range(256):
        assert decode_u8(encode_u8_reply(value, "flag"), "flag") == value
        assert decode_version(encode_version_reply(value / 10), "version") == value / 10
        assert decode_error_information(encode_u8_reply(value, "error")) == value
    for bad in (-1, 256):
        with pytest.raises(ProtocolError):
            encode_u8_reply(bad, "flag")
    with pytest.raises(ProtocolError):
        encode_version_reply(25.6)
    for joint in range(1, 8):
        for state in (0, 1, 255):
            assert decode_joint_flag(encode_joint_flag_reply(joint, state), joint) == state


def test_seven_byte_replies_round_trip() -> None:
    for values in ([0] * 7, [255] * 7, list(range(7)), [34] * 7):
        assert decode_bytes7(encode_bytes7_reply(values, "temps"), "temps") == tuple(values)
        volts = [v / 10 for v in values]
        assert decode_voltages(encode_voltages_reply(volts)) == tuple(volts)
    with pytest.raises(ProtocolError):
        encode_bytes7_reply([0] * 6, "temps")
    with pytest.raises(ProtocolError):
        encode_voltages_reply([25.6] * 7)


@PARSER
@given(q=st.lists(st.floats(-60.0, 60.0), min_size=7, max_size=7))
def test_encoder_and_speed_replies_round_trip_in_counts(q: list[float]) -> None:
    def counts(c: int) -> int:
        return max(-32768, min(32767, c))

    per_rad = 4096 / (2 * math.pi)
    encoders = tuple(counts(2048 + int(x * per_rad)) for x in q)
    assert decode_int16s(encode_encoders_reply(q), 7, "encoders") == encoders
    assert decode_int16s(encode_encoders_reply(q[:1]), 1, "encoder") == encoders[:1]
    speeds = tuple(counts(int(abs(x) * per_rad)) for x in q)
    assert decode_int16s(encode_servo_speeds_reply(q), 7, "speeds") == speeds


def test_encoder_reply_edges() -> None:
    half_turn = math.pi
    assert decode_int16s(encode_encoders_reply([0.0, half_turn, -half_turn, 1e3, -1e3]), 5, "enc") == (
        2048,
        4096,
        0,
        32767,
        -32768,
    )
    assert decode_int16s(encode_servo_speeds_reply([-half_turn, 1e3]), 2, "speeds") == (2048, 32767)
