"""Hypothesis: round trips of headers and frames; random and mutated datagrams only ever
raise ProtocolError, and a rejection names the fault that was planted."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rinions.errors import ProtocolError
from rinions.formats import HEADER_SIZE, JOINT_COUNT, Command, Flag
from rinions.frame import PoseFrame

KEY = b"AbCdEfGhIjKlMnOp"
UUID = b"f9073e22-6148-ea6f-8906-8378bfe6d44b"


@pytest.fixture(scope="module")
def p(codec):
    """Every test here runs with the C codec and with the Python reference (conftest.py)."""
    return codec


names = st.binary(max_size=16).map(lambda b: b.replace(b"\0", b"a"))
u16 = st.integers(0, 0xFFFF)


@given(st.integers(0, 255), st.integers(0, 255), u16, names, names, u16, u16, u16)
def test_header_round_trip(p, com, rep, msec, key, uuid, port, num, tsz):
    h = p.Header(com, rep, msec, key, uuid, port, num, tsz)
    raw = p.encode_header(h)
    assert len(raw) == HEADER_SIZE and p.decode_header(raw) == h


finite = st.floats(-1e6, 1e6, width=32)


@st.composite
def frames(draw):
    f = PoseFrame()
    presence = draw(arrays(np.uint16, JOINT_COUNT, elements=st.integers(0, 3)))
    state = draw(st.sampled_from([0, Flag.TRACKING, Flag.TRACKING | Flag.AVATAR_TRAILER]))
    f.flags[:] = presence | state
    f.positions[:] = draw(arrays(np.float32, (JOINT_COUNT, 3), elements=finite))
    f.rotations[:] = draw(arrays(np.float32, (JOINT_COUNT, 4), elements=finite))
    return f


@settings(max_examples=60, deadline=None)
@given(frames(), st.booleans(), u16)
def test_frame_round_trip(p, frame, reserved, msec):
    raw = p.encode_transfer(KEY, UUID, 8100, msec, frame, reserved=reserved)
    h = p.decode_header(raw)
    assert h.tsz == len(raw) and h.msec == msec
    joints = p.decode_joints(raw, h.num)
    sent = np.flatnonzero(frame.valid | (np.isin(np.arange(34), p.RESERVED_JOINTS) & reserved))
    np.testing.assert_array_equal(joints.numbers, sent)
    assert joints.byte_size == len(raw) - HEADER_SIZE
    has_rot = (joints.modes & Flag.ROTATION) != 0
    np.testing.assert_array_equal(
        joints.rotations[has_rot], frame.rotations[joints.numbers[has_rot]].astype(np.float32)
    )


def decode_all(p, data: bytes) -> str | None:
    """Decode like a server loop does; return the rejection reason or None."""
    try:
        h, joints, log = p.decode_packet(data)
    except ProtocolError as exc:
        assert exc.reason in p.REASONS
        return exc.reason
    if joints is not None:
        assert np.all(joints.numbers < JOINT_COUNT)
        assert np.isfinite(joints.positions).all() and np.isfinite(joints.rotations).all()
    return None


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from([Command.TRANSFER, Command.TRANSFER_LOG, Command.LOG, Command.LOG_START]),
    st.binary(max_size=600),
    u16,
    u16,
)
def test_random_payloads_only_raise_protocol_error(p, command, payload, num, tsz):
    head = p.encode_header(p.Header(command, key=KEY, uuid=UUID, num=num % 64, tsz=tsz % 700))
    decode_all(p, head + payload)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_raise_protocol_error(p, data):
    decode_all(p, data)


@settings(max_examples=300, deadline=None)
@given(frames(), st.data())
def test_mutated_datagrams(p, frame, data):
    raw = bytearray(p.encode_transfer(KEY, UUID, 8100, 1, frame, reserved=True))
    n = data.draw(st.integers(1, 8))
    for _ in range(n):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    decode_all(p, bytes(raw[:cut]))


@settings(max_examples=100, deadline=None)
@given(frames(), st.data())
def test_planted_faults_get_their_reason(p, frame, data):
    frame.flags[0] = Flag.ROTATION  # at least one record
    raw = bytearray(p.encode_transfer(KEY, UUID, 8100, 1, frame))
    h = p.decode_header(raw)
    starts, off = [], HEADER_SIZE
    for _ in range(h.num):
        starts.append(off)
        (mode,) = struct.unpack_from("<H", raw, off)
        off += 4 + 12 * (mode & 1) + 16 * ((mode >> 1) & 1)
    rec = data.draw(st.sampled_from(starts))
    fault = data.draw(st.sampled_from(["bad_joint", "non_finite", "bad_mode", "runt", "num"]))
    if fault == "bad_joint":
        struct.pack_into("<H", raw, rec + 2, data.draw(st.integers(JOINT_COUNT, 0xFFFF)))
    elif fault == "non_finite":
        struct.pack_into("<f", raw, rec + 4, data.draw(st.sampled_from([np.nan, np.inf])))
    elif fault == "bad_mode":
        raw[rec] |= data.draw(st.sampled_from([0x04, 0x10, 0x40, 0x80]))
    elif fault == "runt":
        raw = raw[: data.draw(st.integers(0, HEADER_SIZE - 1))]
    else:
        struct.pack_into("!H", raw, 60, h.num + (len(raw) - HEADER_SIZE) // 16 + 1)
        fault = "num_too_large"
    if fault == "bad_mode":
        # a changed mode also changes the record size; either fault is detected
        assert decode_all(p, bytes(raw)) in ("bad_mode", "record_past_end")
    else:
        assert decode_all(p, bytes(raw)) == fault
