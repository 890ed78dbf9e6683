"""The Damiao MIT-mode codec (myarm_hil.driver.damiao): golden frames worked out by hand from the
documented MIT-mode packing (see the module docstring of myarm_hil.driver.damiao), the scaling checked against
pymycobot's own DM_CAN functions (the vendor library as oracle), round trips, and one error
for every frame the codec cannot carry."""

from __future__ import annotations

import math
import struct
import warnings

import numpy as np
import pytest

with warnings.catch_warnings():
    # pymycobot/__init__ imports every robot; myagvpro.py calls locale.getdefaultlocale().
    warnings.simplefilter("ignore", DeprecationWarning)
    from pymycobot import DM_CAN

from myarm_hil.driver import damiao
from myarm_hil.driver.damiao import MODELS, Feedback, MitCommand, ParamOp, Rid, Special
from myarm_hil.errors import ProtocolError

DM4310, DM4340 = MODELS["DM4310"], MODELS["DM4340"]


# (model, command, frame): each field computed by hand, u = trunc((x − min)/span · (2^bits − 1)).
GOLDEN_MIT = [
    # q 0 → 32767.5 → 0x7FFF; dq 0 → 2047.5 → 0x7FF; kp = kd = 0; τ 0 → 0x7FF
    ("DM4310", MitCommand(0.0, 0.0, 0.0, 0.0, 0.0), "7f ff 7f f0 00 00 07 ff"),
    # q 1 → 35388.9 → 0x8A3C; dq −2 → 1638 → 0x666; kp 50 → 409.5 → 0x199; kd 1.5 → 1228.5 → 0x4CC;
    # τ 0.5 → 2084.06 → 0x824
    ("DM4340", MitCommand(1.0, -2.0, 50.0, 1.5, 0.5), "8a 3c 66 61 99 4c c8 24"),
    # everything out of range is clamped: q, kd, τ to the bottom, dq and kp to the top
    ("DM4310", MitCommand(-20.0, 99.0, 600.0, -1.0, -99.0), "00 00 ff ff ff 00 00 00"),
]


@pytest.mark.parametrize(("model", "cmd", "frame"), GOLDEN_MIT)
def test_mit_golden_frames(model: str, cmd: MitCommand, frame: str) -> None:
    assert damiao.encode_mit(cmd, MODELS[model]) == bytes.fromhex(frame)


def test_mit_frame_equals_the_documented_packing_of_pymycobots_integers() -> None:
    """pymycobot's float_to_uint gives the fields; the doc's shifts pack them; our frame is that."""
    rng = np.random.default_rng(3)
    for model in MODELS.values():
        for _ in range(200):
            q, dq, tau = rng.uniform(-1.2, 1.2, 3) * (model.pmax, model.vmax, model.tmax)
            kp, kd = rng.uniform(-0.1, 1.1) * 500.0, rng.uniform(-0.1, 1.1) * 5.0
            u = [
                int(DM_CAN.float_to_uint(q, -model.pmax, model.pmax, 16)),
                int(DM_CAN.float_to_uint(dq, -model.vmax, model.vmax, 12)),
                int(DM_CAN.float_to_uint(kp, 0, 500, 12)),
                int(DM_CAN.float_to_uint(kd, 0, 5, 12)),
                int(DM_CAN.float_to_uint(tau, -model.tmax, model.tmax, 12)),
            ]
            qu, dqu, kpu, kdu, tu = u
            first = [qu >> 8, qu & 0xFF, dqu >> 4, (dqu & 0xF) << 4 | kpu >> 8, kpu & 0xFF]
            expected = bytes([*first, kdu >> 4, (kdu & 0xF) << 4 | tu >> 8, tu & 0xFF])
            assert damiao.encode_mit(MitCommand(q, dq, kp, kd, tau), model) == expected


def test_scaling_equals_pymycobots() -> None:
    rng = np.random.default_rng(4)
    for x in rng.uniform(-15.0, 15.0, 2000).tolist():
        for bits in (12, 16):
            u = damiao.float_to_uint(x, -12.5, 12.5, bits)
            assert u == int(DM_CAN.float_to_uint(x, -12.5, 12.5, bits))
            # pymycobot returns float32
            assert damiao.uint_to_float(u, -12.5, 12.5, bits) == pytest.approx(
                float(DM_CAN.uint_to_float(np.uint16(u), -12.5, 12.5, bits)), abs=2e-6
            )


def test_mit_round_trip_is_within_one_step() -> None:
    rng = np.random.default_rng(5)
    for model in MODELS.values():
        for _ in range(100):
            cmd = MitCommand(
                *(rng.uniform(-1.0, 1.0, 2) * (model.pmax, model.vmax)),
                rng.uniform(0, 500.0),
                rng.uniform(0, 5.0),
                rng.uniform(-1.0, 1.0) * model.tmax,
            )
            back = damiao.decode_mit(damiao.encode_mit(cmd, model), model)
            steps = (
                (back.q, cmd.q, 2 * model.pmax / 65535),
                (back.dq, cmd.dq, 2 * model.vmax / 4095),
                (back.kp, cmd.kp, 500 / 4095),
                (back.kd, cmd.kd, 5 / 4095),
                (back.tau, cmd.tau, 2 * model.tmax / 4095),
            )
            for got, want, step in steps:
                assert want - step - 1e-12 <= got <= want + 1e-12  # truncation: at most one step below


def test_feedback_golden_frame_both_ways() -> None:
    # state 1 (enabled) << 4 | id 3 = 0x13; q 0.5 → 34078.2 → 0x851E; dq −1 → 1979.25 → 0x7BB;
    # τ 2 → 2457 → 0x999; 40 °C, 35 °C
    fb = Feedback(1, 3, 0.5, -1.0, 2.0, 40, 35)
    frame = damiao.encode_feedback(fb, DM4310)
    assert frame == bytes.fromhex("13 85 1e 7b b9 99 28 23")
    back = damiao.decode_feedback(frame, DM4310)
    assert (back.state, back.motor, back.t_mos, back.t_rotor) == (1, 3, 40, 35)
    assert back.ok
    assert back.q == pytest.approx(0.5, abs=25 / 65535)
    assert back.dq == pytest.approx(-1.0, abs=60 / 4095)
    assert back.tau == pytest.approx(2.0, abs=20 / 4095)


def test_feedback_error_states_are_named() -> None:
    frame = damiao.encode_feedback(Feedback(0xB, 5, 0.0, 0.0, 0.0, 90, 40), DM4340)
    assert frame[0] == 0xB5
    fb = damiao.decode_feedback(frame, DM4340)
    assert not fb.ok
    assert damiao.state_name(fb.state) == "MOS over-temperature"
    assert damiao.state_name(0) == "disabled"
    assert damiao.state_name(0x7) == "error 0x7"


def test_special_frames() -> None:
    assert damiao.special(Special.ENABLE) == bytes.fromhex("ff ff ff ff ff ff ff fc")
    assert damiao.special(Special.DISABLE) == bytes.fromhex("ff ff ff ff ff ff ff fd")
    assert damiao.special(Special.SET_ZERO) == bytes.fromhex("ff ff ff ff ff ff ff fe")
    assert damiao.special(Special.CLEAR_ERROR) == bytes.fromhex("ff ff ff ff ff ff ff fb")
    for kind in Special:
        assert damiao.special_kind(damiao.special(kind)) is kind
    assert damiao.special_kind(bytes.fromhex("ff ff ff ff ff ff ff fa")) is None  # an MIT frame
    assert damiao.special_kind(damiao.encode_mit(MitCommand(0, 0, 0, 0), DM4310)) is None


def test_parameter_frames() -> None:
    # control mode (RID 10, an integer register) = 1 (MIT) for motor 3: uint32 LE
    mode = damiao.param_frame(3, ParamOp.WRITE, Rid.CONTROL_MODE, 1)
    assert mode == bytes.fromhex("03 00 55 0a 01 00 00 00")
    assert damiao.param_frame(0x103, ParamOp.REFRESH) == bytes.fromhex("03 01 cc 00 00 00 00 00")
    assert damiao.param_frame(3, ParamOp.READ, 21) == bytes.fromhex("03 00 33 15 00 00 00 00")
    # a float register: float32 LE
    pmax = damiao.param_frame(3, ParamOp.WRITE, 21, 12.5)
    assert pmax == bytes.fromhex("03 00 55 15") + struct.pack("<f", 12.5)
    r = damiao.decode_param(damiao.param_reply(3, ParamOp.WRITE, Rid.CONTROL_MODE, 1))
    assert (r.can_id, r.op, r.rid, r.value) == (3, ParamOp.WRITE, Rid.CONTROL_MODE, 1.0)
    r = damiao.decode_param(damiao.param_reply(0x12, ParamOp.READ, 21, 12.5))
    assert (r.can_id, r.rid, r.value) == (0x12, 21, 12.5)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: damiao.encode_mit(MitCommand(math.nan, 0, 0, 0), DM4310), "not finite"),
        (lambda: damiao.encode_mit(MitCommand(0, math.inf, 0, 0), DM4310), "not finite"),
        (lambda: damiao.decode_mit(b"\x00" * 7, DM4310), "8 data bytes"),
        (lambda: damiao.decode_feedback(b"\x00" * 9, DM4310), "8 data bytes"),
        (lambda: damiao.decode_param(b""), "8 data bytes"),
        (lambda: damiao.encode_feedback(Feedback(16, 1, 0, 0, 0, 0, 0), DM4310), "out of range"),
        (lambda: damiao.encode_feedback(Feedback(1, 1, 0, 0, 0, 300, 0), DM4310), "out of range"),
        (lambda: damiao.param_frame(0x800, ParamOp.REFRESH), "11-bit"),
        (lambda: damiao.param_frame(1, ParamOp.READ, 256), "byte"),
        (lambda: damiao.param_frame(1, ParamOp.WRITE, Rid.CONTROL_MODE, 1.5), "uint32"),
        (lambda: damiao.param_frame(1, ParamOp.WRITE, Rid.CONTROL_MODE, math.inf), "uint32"),
        (lambda: damiao.param_frame(1, ParamOp.WRITE, 21, math.nan), "float32"),
    ],
)
def test_what_the_codec_cannot_carry_raises_protocol_error(call: object, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        call()  # type: ignore[operator]
