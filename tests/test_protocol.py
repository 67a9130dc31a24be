"""The UDP codec against the spec's tables (5.2-5.5, Appendix A), round trips and the
strict-decoding error reasons."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from rinions.errors import ProtocolError
from rinions.formats import HEADER_SIZE, Command, Flag, Reply
from rinions.frame import PoseFrame
from rinions.net import codec as wire

KEY = b"AbCdEfGhIjKlMnOp"
UUID = b"f9073e22-6148-ea6f-8906-8378bfe6d44b"


@pytest.fixture(scope="module")
def p(codec):
    """Every test here runs with the C codec and with the Python reference (conftest.py)."""
    return codec


def reason(data, fn) -> str:
    with pytest.raises(ProtocolError) as info:
        fn(data)
    return info.value.reason


# -- header -----------------------------------------------------------------------------


def test_header_bytes_match_the_offset_table(p):
    h = p.Header(Command.TRANSFER, Reply.OK, 0x1234, KEY, UUID, 0x2345, 0x0102, 0x01F8)
    raw = p.encode_header(h)
    assert len(raw) == 64
    assert raw[0] == 0x04 and raw[1] == 0x01
    assert raw[2:4] == b"\x12\x34"  # msec network order
    assert raw[4:20] == KEY and raw[20] == 0  # key + NUL
    assert raw[21:57] == UUID and raw[57] == 0  # uuid + NUL
    assert raw[58:60] == b"\x23\x45"  # port network order
    assert raw[60:62] == b"\x01\x02"  # num network order
    assert raw[62:64] == b"\x01\xf8"  # tsz network order
    assert p.decode_header(raw) == h


def test_alive_rate_request_is_little_endian(p):
    raw = p.alive(KEY, UUID, 8100, 100)
    assert raw[0] == Command.ALIVE
    assert raw[62:64] == struct.pack("<H", 100)
    assert raw[58:60] == struct.pack("!H", 8100)
    assert p.decode_header(raw).tsz == 100


@pytest.mark.parametrize(
    ("raw", "command", "key", "uuid", "port"),
    [
        (wire.login("NSL_TEST_GROUP_LONG_NAME"), Command.LOGIN, b"NSL_TEST_GROUP_L", b"", 0),
        (wire.regist(KEY, UUID), Command.REGIST, KEY, UUID, 0),
        (wire.delete(KEY, UUID, 8100), Command.DELETE, KEY, UUID, 8100),
        (wire.logout(KEY, UUID, 8100), Command.LOGOUT, KEY, UUID, 8100),
        (wire.server_delete(KEY, UUID), Command.DELETE, KEY, UUID, 0),
    ],
)
def test_control_messages_follow_field_usage_table(p, raw, command, key, uuid, port):
    h = p.decode_header(raw)
    assert len(raw) == HEADER_SIZE
    assert (h.command, h.reply, h.key, h.uuid, h.port, h.num, h.tsz, h.msec) == (
        command, 0, key, uuid, port, 0, 0, 0,
    )  # fmt: skip


def test_reply_echoes_header_with_changes(p):
    req = p.decode_header(p.login("NSL_TEST"))
    out = p.decode_header(p.reply(req, Reply.OK, key=KEY, port=8201))
    assert (out.command, out.reply, out.key, out.port) == (Command.LOGIN, Reply.OK, KEY, 8201)


def test_patch_reply_keeps_every_other_byte(p):
    raw = bytes(range(64))
    out = p.patch_reply(raw + b"tail", Reply.FORBIDDEN)
    assert out == raw[:1] + b"\x03" + raw[2:]
    out = p.patch_reply(raw, Reply.OK, key=KEY, port=8205)
    assert out[4:20] == KEY and out[20] == 0 and out[58:60] == b"\x20\x0d"
    assert out[21:58] == raw[21:58] and out[60:] == raw[60:]


def test_header_runt_and_bad_fields(p):
    assert reason(b"\x01" * 63, p.decode_header) == "runt"
    with pytest.raises(ProtocolError) as info:
        p.encode_header(p.Header(Command.LOGIN, key=b"x" * 17))
    assert info.value.reason == "bad_field"
    with pytest.raises(ProtocolError):
        p.encode_header(p.Header(Command.TRANSFER, port=70000))


def test_key_field_without_nul_is_cut_to_16(p):
    raw = bytearray(p.regist(KEY, UUID))
    raw[20] = ord("Z")  # the original does not guarantee the NUL
    assert p.decode_header(bytes(raw)).key == KEY


# -- joint records ----------------------------------------------------------------------

ROT15 = [0, 1, 2, 3, 4, 10, 11, 12, 13, 15, 16, 17, 18, 20, 21]


def paper_frame() -> PoseFrame:
    """15 joints sending rotations, a position on the root only (the paper's example)."""
    f = PoseFrame()
    f.flags[ROT15] = Flag.ROTATION | Flag.TRACKING | Flag.AVATAR_TRAILER
    f.flags[0] |= Flag.POSITION
    f.positions[0] = (0.25, -0.5, 1.0)
    f.rotations[ROT15] = (0.5, 0.5, 0.5, 0.5)
    return f


def test_paper_example_is_504_bytes_and_exact(p):
    raw = p.encode_transfer(KEY, UUID, 8100, 59999, paper_frame(), reserved=True)
    assert len(raw) == 504
    h = p.decode_header(raw)
    assert (h.num, h.tsz, h.msec, h.port) == (19, 504, 59999, 8100)
    # root record: mode, joint 0, 3 x f32 position, 4 x f32 rotation
    mode = Flag.POSITION | Flag.ROTATION | Flag.TRACKING | Flag.AVATAR_TRAILER
    assert raw[64:96] == struct.pack("<HH3f4f", mode, 0, 0.25, -0.5, 1.0, 0.5, 0.5, 0.5, 0.5)
    # second record: rotation only, joint 1
    mode = Flag.ROTATION | Flag.TRACKING | Flag.AVATAR_TRAILER
    assert raw[96:116] == struct.pack("<HH4f", mode, 1, 0.5, 0.5, 0.5, 0.5)
    # the 4 reserved records close the datagram, 32 bytes each, joints 30..33
    for i, joint in enumerate(range(30, 34)):
        rec = raw[376 + 32 * i : 408 + 32 * i]
        assert struct.unpack("<HH", rec[:4]) == (Flag.POSITION | Flag.ROTATION, joint)
    joints = p.decode_joints(raw, h.num)
    assert list(joints.numbers) == ROT15 + [30, 31, 32, 33]
    assert joints.byte_size == 504 - 64


def test_encode_decode_round_trip_and_apply(p):
    f = paper_frame()
    f.flags[5] = Flag.POSITION
    f.positions[5] = (1.5, 2.5, -3.5)
    raw = p.encode_transfer(KEY, UUID, 1, 2, f)
    joints = p.decode_joints(raw, p.decode_header(raw).num)
    out = joints.apply_to(PoseFrame())
    np.testing.assert_array_equal(out.flags, f.flags)
    np.testing.assert_allclose(out.positions[f.valid & ((f.flags & 1) != 0)],
                               f.positions[f.valid & ((f.flags & 1) != 0)], rtol=1e-6)  # fmt: skip
    np.testing.assert_allclose(out.rotations[ROT15], f.rotations[ROT15], rtol=1e-6)
    assert len(raw) == 64 + 32 + 14 * 20 + 16


def test_encoder_buffer_is_reused_and_consistent(p):
    enc = p.TransferEncoder()
    a = enc.encode(KEY, UUID, 1, 2, paper_frame(), reserved=True)
    empty = enc.encode(KEY, UUID, 1, 2, PoseFrame())
    b = enc.encode(KEY, UUID, 1, 2, paper_frame(), reserved=True)
    assert a == b and len(empty) == 64 and p.decode_header(empty).num == 0


def with_record(mode: int, joint: int, floats=(0.0,) * 7, num: int = 1) -> bytes:
    h = wire.encode_header(wire.Header(Command.TRANSFER, key=KEY, uuid=UUID, num=num))
    n = 3 * bool(mode & 1) + 4 * bool(mode & 2)
    return h + struct.pack(f"<HH{n}f", mode, joint, *floats[:n])


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (b"\x04" * 10, "runt"),
        (with_record(3, 0, num=3), "num_too_large"),
        (with_record(3, 0)[:-4], "record_past_end"),
        (with_record(3, 0, num=2), "record_past_end"),
        (with_record(3, 34), "bad_joint"),
        (with_record(0x13, 0), "bad_mode"),
        (with_record(0, 0) + bytes(16), "bad_mode"),
        (with_record(2, 4, (np.nan, 0, 0, 1)), "non_finite"),
        (with_record(1, 4, (np.inf, 0, 0)), "non_finite"),
    ],
)
def test_each_bad_transfer_has_its_reason(p, data, expected):
    assert reason(data, p.decode_packet) == expected


def test_trailing_bytes_after_records_are_allowed(p):
    data = with_record(2, 4, (0, 0, 0, 1)) + b"extension"
    assert list(p.decode_joints(data, 1).numbers) == [4]


# -- log records ------------------------------------------------------------------------


def test_log_records_layout_and_round_trip(p):
    log = p.LogRecords(b"Rinions_User", 1234, np.array([1, 12]), np.array([0.5, -1.25]))
    raw = p.encode_log_records(log)
    assert raw[:20] == struct.pack("<HH16s", 0x10, 20, b"Rinions_User")
    assert raw[20:28] == struct.pack("<HHI", 0x80, 8, 1234)
    assert raw[28:44] == struct.pack("<HHfHHf", 0x04, 1, 0.5, 0x04, 12, -1.25)
    pkt = p.encode_transfer(KEY, UUID, 1, 2, paper_frame(), command=Command.TRANSFER_LOG, log=log)
    h = p.decode_header(pkt)
    assert h.num == 15 + 4 and h.tsz == len(pkt) - len(raw)
    pkt = p.append_ipaddr(pkt, "192.168.1.20")
    assert pkt[-17:] == struct.pack("<HH", 0x40, 17) + b"192.168.1.20\0"
    h, joints, got = p.decode_packet(pkt)
    assert h.num == 20 and len(joints) == 15
    assert got.name == b"Rinions_User" and got.laptime == 1234 and got.ipaddr == b"192.168.1.20"
    assert list(got.angle_joints) == [1, 12] and list(got.angles) == [0.5, -1.25]
    # forwarded TRANSFER_LOG (cut to tsz) still decodes
    _, joints, none = p.decode_packet(pkt[: h.tsz])
    assert len(joints) == 15 and none is None


def test_log_start_and_bad_log_records(p):
    start = p.encode_header(p.Header(Command.LOG_START, key=KEY, uuid=UUID, num=1))
    name = struct.pack("<HH16s", 0x10, 20, b"bob")
    assert p.decode_packet(start + name)[2].name == b"bob"
    zero = struct.pack("<HH16s", 0x10, 0, b"bob")  # length 0: the original looped forever
    assert reason(start + zero, p.decode_packet) == "bad_log_record"
    assert (
        reason(start + struct.pack("<HH", 0x20, 8) + bytes(4), p.decode_packet) == "bad_log_record"
    )
    assert reason(start + name[:10], p.decode_packet) == "record_past_end"
    tlog = p.encode_header(p.Header(Command.TRANSFER_LOG, key=KEY, uuid=UUID, num=0, tsz=900))
    assert reason(tlog, p.decode_packet) == "bad_tsz"
