"""The C codec (rinions.net.codec_native, csrc/net/wire_codec.c) against the Python reference.

Both engines must give identical records, identical encoded bytes and identical
ProtocolError reasons on random, mutated and hand-made datagrams, datagram by datagram."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from conftest import require_c
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rinions.errors import ConfigError, ProtocolError
from rinions.formats import HEADER_SIZE, JOINT_COUNT, Command, Flag
from rinions.frame import PoseFrame
from rinions.net import codec as p
from rinions.net import codec_native

pytestmark = [
    pytest.mark.filterwarnings("ignore:invalid value encountered in cast"),
    pytest.mark.filterwarnings("ignore:overflow encountered in cast"),
]


@pytest.fixture(autouse=True, scope="module")
def _c_codec_built() -> None:
    require_c("codec")


KEY = b"AbCdEfGhIjKlMnOp"
UUID = b"f9073e22-6148-ea6f-8906-8378bfe6d44b"


def run(engine: str, name: str, *args, **kwargs):
    """The codec function ``name`` of ``engine``: its result, or the ProtocolError reason."""
    try:
        return getattr(p.for_engine(engine), name)(*args, **kwargs)
    except ProtocolError as exc:
        assert exc.reason in p.REASONS
        return ("error", exc.reason)


def same_joints(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return len(a) == len(b) and all(
        np.array_equal(getattr(a, f), getattr(b, f))
        and getattr(a, f).dtype == getattr(b, f).dtype
        and getattr(a, f).shape == getattr(b, f).shape
        for f in ("numbers", "modes", "positions", "rotations")
    )


def same_log(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return (a.name, a.laptime, a.ipaddr) == (b.name, b.laptime, b.ipaddr) and np.array_equal(
        a.angle_joints, b.angle_joints
    ) and np.array_equal(a.angles, b.angles)  # fmt: skip


def assert_same_decode(data: bytes, num: int | None = None) -> object:
    """Both engines agree on decode_packet (and decode_joints with ``num``)."""
    c = run("c", "decode_packet", data)
    py = run("python", "decode_packet", data)
    if isinstance(c, tuple) and c[0] == "error" or isinstance(py, tuple) and py[0] == "error":
        assert c == py
    else:
        assert c[0] == py[0] and same_joints(c[1], py[1]) and same_log(c[2], py[2])
    if num is not None and len(data) >= HEADER_SIZE:
        cj = run("c", "decode_joints", data, num)
        pj = run("python", "decode_joints", data, num)
        if isinstance(cj, tuple) or isinstance(pj, tuple):
            assert cj == pj
        else:
            assert same_joints(cj, pj)
    return c


# -- constants ------------------------------------------------------------------------------


def test_c_constants_match_the_formats():
    ffi, lib = codec_native.require()
    assert codec_native.check_constants(ffi, lib) == []
    assert codec_native.reported(ffi, lib) == codec_native.expected()


def test_the_engine_is_chosen_at_construction_with_one_vocabulary():
    assert p.Codec("python").engine == "python" and p.Codec("c").engine == "c"
    assert p.Codec("auto").engine == "c" == p.default.engine  # the core is built here
    assert p.for_engine("python") is p.for_engine("python")
    assert p.for_engine("auto") is p.for_engine("c")
    with pytest.raises(ConfigError, match="engine must be one of auto, c, python"):
        p.Codec("fortran")
    assert p.TransferEncoder(p.for_engine("python")).codec.engine == "python"


# -- decoding -------------------------------------------------------------------------------


def record(mode: int, joint: int, floats=(0.0,) * 7) -> bytes:
    n = 3 * bool(mode & 1) + 4 * bool(mode & 2)
    return struct.pack(f"<HH{n}f", mode, joint, *floats[:n])


def header(num: int, command: int = Command.TRANSFER, tsz: int = 0) -> bytes:
    return p.encode_header(p.Header(command, key=KEY, uuid=UUID, num=num, tsz=tsz))


@pytest.mark.parametrize(
    ("records", "num", "expected"),
    [
        ([], 0, None),
        ([record(3, 0)], 1, None),
        ([record(3, 0)], 3, "num_too_large"),
        ([record(3, 0)[:-4]], 1, "record_past_end"),
        ([record(3, 34)], 1, "bad_joint"),
        ([record(0x13, 0)], 1, "bad_mode"),
        ([record(0, 0) + bytes(16)], 1, "bad_mode"),
        ([record(2, 4, (np.nan, 0, 0, 1))], 1, "non_finite"),
        # precedence: a later fault of a higher rank wins over an earlier one
        ([record(2, 40), record(0x12, 1)], 2, "bad_mode"),
        ([record(2, 4, (np.inf, 0, 0, 1)), record(2, 40)], 2, "bad_joint"),
        ([record(0x12, 1), record(3, 1)[:-2]], 2, "record_past_end"),
        ([record(2, 1), record(1, 2), record(0xFF02, 33)], 3, None),  # high byte is free
        ([record(2, 1), b"trailing"], 1, None),
    ],
)
def test_hand_made_transfers(records, num, expected):
    data = header(num) + b"".join(records)
    got = assert_same_decode(data, num)
    if expected is None:
        assert not (isinstance(got, tuple) and got[0] == "error")
    else:
        assert got == ("error", expected)


@pytest.mark.parametrize("engine", p.ENGINES)
def test_negative_num_is_a_caller_error(engine):
    with pytest.raises(ValueError):
        run(engine, "decode_joints", header(0) + record(3, 0), -1)


@pytest.mark.parametrize(
    ("joint_part", "tail"),
    [
        (b"", b""),
        (record(2, 3) + record(3, 4), b""),
        (record(2, 3) + record(3, 4), p.encode_log_records(p.LogRecords(b"bob", 7))),
        (record(2, 3) + record(3, 4)[:-4], b""),  # past tsz
        (record(2, 3) + b"\0\0", b""),  # not whole slots
        (record(0, 3) + record(2, 3), b""),  # a 4-byte slot without presence
    ],
)
def test_transfer_log_joint_part_ends_exactly_at_tsz(joint_part, tail):
    data = header(8, Command.TRANSFER_LOG, HEADER_SIZE + len(joint_part)) + joint_part + tail
    assert_same_decode(data)
    assert_same_decode(data[: HEADER_SIZE + len(joint_part)])


finite32 = st.floats(-1e6, 1e6, width=32)


@st.composite
def frames(draw, weird: bool = False):
    f = PoseFrame()
    f.flags[:] = draw(arrays(np.uint16, JOINT_COUNT, elements=st.integers(0, 0xFFFF)))
    values = st.floats(allow_nan=True, allow_infinity=True, width=64) if weird else finite32
    f.positions[:] = draw(arrays(np.float64, (JOINT_COUNT, 3), elements=values))
    f.rotations[:] = draw(arrays(np.float64, (JOINT_COUNT, 4), elements=values))
    return f


commands = st.sampled_from(
    [Command.TRANSFER, Command.TRANSFER_LOG, Command.LOG, Command.LOG_START, Command.ALIVE]
)


@settings(max_examples=400, deadline=None)
@given(commands, st.binary(max_size=700), st.integers(0, 80), st.integers(0, 800))
def test_random_payloads_same_verdict(command, payload, num, tsz):
    data = header(num, command, tsz) + payload
    assert_same_decode(data, num)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.integers(0, 30))
def test_random_bytes_same_verdict(data, num):
    assert_same_decode(data, num)


@settings(max_examples=400, deadline=None)
@given(frames(), st.booleans(), st.sampled_from([Command.TRANSFER, Command.TRANSFER_LOG]),
       st.data())  # fmt: skip
def test_mutated_datagrams_same_verdict(frame, reserved, command, data):
    log = p.LogRecords(b"x", 5) if command == Command.TRANSFER_LOG else None
    raw = bytearray(p.encode_transfer(KEY, UUID, 1, 2, frame, reserved=reserved,
                                      command=command, log=log))  # fmt: skip
    num = p.decode_header(raw).num
    for _ in range(data.draw(st.integers(0, 6))):
        i = data.draw(st.integers(0, len(raw) - 1))
        kind = data.draw(st.sampled_from(["byte", "mode", "nan"]))
        if kind == "byte":
            raw[i] = data.draw(st.integers(0, 255))
        elif kind == "mode" and i + 2 <= len(raw):
            raw[i] ^= data.draw(st.sampled_from([0x01, 0x02, 0x04, 0x10, 0x80]))
        elif i + 4 <= len(raw):
            raw[i : i + 4] = struct.pack("<f", data.draw(st.sampled_from([np.nan, np.inf])))
    cut = data.draw(st.integers(0, len(raw)))
    delta = data.draw(st.integers(-3, 3))
    assert_same_decode(bytes(raw[:cut]), max(0, num + delta))
    assert_same_decode(bytes(raw), max(0, num + delta))


# -- encoding -------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(frames(weird=True), st.booleans(), st.integers(0, 59999), st.integers(0, 0xFFFF))
def test_encoders_write_identical_bytes(frame, reserved, msec, port):
    c = run("c", "encode_transfer", KEY, UUID, port, msec, frame, reserved=reserved)
    py = run("python", "encode_transfer", KEY, UUID, port, msec, frame, reserved=reserved)
    assert c == py
    for engine in ("c", "python"):  # an encoder of each engine, reused, gives the same bytes
        enc = p.for_engine(engine).encoder()
        for _ in range(2):
            got = bytes(enc.encode_into(KEY, UUID, port, msec, frame, reserved=reserved))
            assert got == py


def test_encoder_takes_the_fallback_for_other_array_shapes_and_types():
    frame = PoseFrame()
    frame.flags[:5] = Flag.ROTATION | Flag.POSITION
    frame.positions = np.array([1.0, 2.0, 3.0])  # broadcast to every joint, as before
    frame.rotations = frame.rotations.astype(np.float32)
    for flags in (frame.flags, frame.flags.astype(np.int64), frame.flags[::-1].copy()[::-1]):
        frame.flags = flags
        c = run("c", "encode_transfer", KEY, UUID, 1, 2, frame)
        assert c == run("python", "encode_transfer", KEY, UUID, 1, 2, frame)
    assert len(c) == HEADER_SIZE + 5 * 32


def test_bad_header_fields_raise_bad_field_with_both_engines():
    frame = PoseFrame()
    for engine in p.ENGINES:
        assert run(engine, "encode_transfer", KEY, UUID, 70000, 1, frame) == ("error", "bad_field")
        assert run(engine, "encode_transfer", KEY * 2, UUID, 1, 1, frame) == ("error", "bad_field")


def test_c_functions_refuse_small_buffers_and_bad_arguments():
    ffi, lib = codec_native.require()
    data = header(1) + record(3, 0)
    out = ffi.new("uint16_t[2]")
    dbl = ffi.new("double[8]")
    assert lib.rn_wire_decode_joints(data, len(data), 1, 0, out, out + 1, dbl, dbl + 3) == (
        lib.RN_WIRE_E_CAPACITY)  # fmt: skip
    assert lib.rn_wire_decode_joints(data, 10, 0, 0, out, out, dbl, dbl) == lib.RN_WIRE_E_RUNT
    flags = np.full(JOINT_COUNT, 3, np.uint16)
    pos, rot = np.zeros((JOINT_COUNT, 3)), np.zeros((JOINT_COUNT, 4))
    buf = ffi.new("unsigned char[]", 32 * JOINT_COUNT)
    args = (ffi.from_buffer("uint16_t[]", flags), ffi.from_buffer("double[]", pos),
            ffi.from_buffer("double[]", rot))  # fmt: skip
    count = ffi.new("int *")
    assert lib.rn_wire_encode_joints(*args, JOINT_COUNT, 0xFFFF, JOINT_COUNT, buf, 31, count) == (
        lib.RN_WIRE_E_CAPACITY)  # fmt: skip
    assert lib.rn_wire_encode_joints(*args, -1, 0xFFFF, 0, buf, 32, count) == (
        lib.RN_WIRE_E_ARGUMENT)  # fmt: skip
    assert lib.rn_wire_encode_joints(*args, JOINT_COUNT, 0xFFFF, 0, buf, 32 * 34, count) == 1088
    assert count[0] == JOINT_COUNT
