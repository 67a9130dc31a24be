"""The C header and rinions/formats.py must state the same numbers, and both the spec's."""

from __future__ import annotations

import re
from pathlib import Path

from rinions import formats
from rinions._native import ffi, lib

CSRC = Path(__file__).resolve().parents[1] / "csrc"


def test_segment_names_match_c_and_spec_order() -> None:
    names = [ffi.string(lib.rj_segment_name(i)).decode() for i in range(formats.JOINT_COUNT)]
    assert names == list(formats.SEGMENT_NAMES)
    assert ffi.string(lib.rj_segment_name(lib.RJ_INDEX_SEGMENT)).decode() == "AnimationIndex"
    assert lib.rj_segment_name(lib.RJ_SEGMENT_COUNT) == ffi.NULL
    assert names[0] == "mPelvis" and names[33] == "Avatar" and names[19] == "mFingertipRight"
    assert len(names) == 34


def test_sizes_and_offsets_match() -> None:
    pairs = {
        "RJ_JOINT_COUNT": formats.JOINT_COUNT,
        "RJ_CHANNEL_COUNT": formats.CHANNEL_COUNT,
        "RJ_VIEWER_CHANNEL_COUNT": formats.VIEWER_CHANNEL_COUNT,
        "RJ_LOCAL_CHANNEL": formats.LOCAL_CHANNEL,
        "RJ_FIRST_NETWORK_CHANNEL": formats.FIRST_NETWORK_CHANNEL,
        "RJ_LAST_NETWORK_CHANNEL": formats.LAST_NETWORK_CHANNEL,
        "RJ_RECORD_SIZE": formats.RECORD_SIZE,
        "RJ_INDEX_RECORD_SIZE": formats.INDEX_RECORD_SIZE,
        "RJ_UUID_LENGTH": formats.UUID_LENGTH,
        "RJ_SEGMENT_SIZE": formats.SEGMENT_SIZE,
        "RJ_INDEX_SEGMENT_SIZE": formats.INDEX_SEGMENT_SIZE,
        "RJ_REC_OFF_FLAGS": formats.REC_OFF_FLAGS,
        "RJ_REC_OFF_NUMBER": formats.REC_OFF_NUMBER,
        "RJ_REC_OFF_SEQ": formats.REC_OFF_SEQ,
        "RJ_REC_OFF_POSITION": formats.REC_OFF_POSITION,
        "RJ_REC_OFF_ROTATION": formats.REC_OFF_ROTATION,
    }
    for c_name, value in pairs.items():
        assert getattr(lib, c_name) == value, c_name
    assert ffi.sizeof("rj_record") == formats.RECORD_SIZE == formats.RECORD_STRUCT.size
    assert ffi.offsetof("rj_record", "flags") == formats.REC_OFF_FLAGS
    assert ffi.offsetof("rj_record", "number") == formats.REC_OFF_NUMBER
    assert ffi.offsetof("rj_record", "seq") == formats.REC_OFF_SEQ
    assert ffi.offsetof("rj_record", "position") == formats.REC_OFF_POSITION
    assert ffi.offsetof("rj_record", "rotation") == formats.REC_OFF_ROTATION
    assert formats.INDEX_RECORD_STRUCT.size == formats.INDEX_RECORD_SIZE


def test_spec_sizes() -> None:
    # spec 1.1: 1408/880 bytes created by Rinions, 1344/840 mapped by the viewer
    assert (formats.SEGMENT_SIZE, formats.INDEX_SEGMENT_SIZE) == (1408, 880)
    assert (formats.VIEWER_SEGMENT_SIZE, formats.VIEWER_INDEX_SEGMENT_SIZE) == (1344, 840)
    assert len(formats.VIEWER_JOINTS) == 19


def test_flag_bits_match() -> None:
    for flag in formats.Flag:
        assert getattr(lib, f"RJ_FLAG_{flag.name}") == flag.value, flag.name
    assert formats.Flag.TRACKING == 0x0100 and formats.Flag.AVATAR_TRAILER == 0x2000


def test_every_header_define_is_declared_for_cffi() -> None:
    header = (CSRC / "shm_joint.h").read_text()
    cdef = (CSRC / "shm_joint.cdef").read_text()
    defined = set(re.findall(r"^#define (RJ_\w+) ", header, re.M))
    declared = set(re.findall(r"^#define (RJ_\w+) \.\.\.", cdef, re.M))
    assert defined == declared
    for fn in re.findall(r"^\w[\w *]*?\b(rj_\w+)\(", header, re.M):
        assert fn + "(" in cdef, fn


def test_other_c_cores_use_the_same_numbers() -> None:
    assert lib.RN_SOLVER_JOINTS == formats.JOINT_COUNT
    assert lib.RN_WIRE_JOINT_COUNT == formats.JOINT_COUNT
    assert lib.RN_WIRE_HEADER_SIZE == formats.HEADER_SIZE
    assert lib.RN_WIRE_MAX_RECORD == formats.RESERVED_RECORD_SIZE


def test_client_receive_path_uses_the_same_numbers() -> None:
    """csrc/net_rx.c reads the UDP header by its own offsets: they must be the formats'."""
    assert lib.RN_RX_KEY_LENGTH == formats.KEY_LENGTH
    assert lib.RN_RX_UUID_LENGTH == formats.UUID_LENGTH
    assert lib.RN_RX_REMOTES == formats.LAST_NETWORK_CHANNEL - formats.FIRST_NETWORK_CHANNEL + 1
    assert lib.RN_RX_SLOT == lib.RN_FANOUT_SLOT  # what the relay forwards fits
    defines = _private_defines("net_rx.c", "RX_")
    assert defines == {
        "RX_OFF_COM": formats.HDR_OFF_COM, "RX_OFF_MSEC": formats.HDR_OFF_MSEC,
        "RX_OFF_KEY": formats.HDR_OFF_KEY, "RX_OFF_UUID": formats.HDR_OFF_UUID,
        "RX_OFF_NUM": formats.HDR_OFF_NUM, "RX_TRANSFER": formats.Command.TRANSFER,
        "RX_MINUTE": formats.MINUTE_CLOCK_MODULO, "RX_BATCH": defines["RX_BATCH"],
    }  # fmt: skip
    header = (CSRC / "net" / "net_rx.h").read_text()
    cdef = (CSRC / "net" / "net_rx.cdef").read_text()
    assert set(re.findall(r"^#define (RN_RX_\w+) ", header, re.M)) == set(
        re.findall(r"^#define (RN_RX_\w+) \.\.\.", cdef, re.M)
    )
    for fn in re.findall(r"^\w[\w *]*?\b(rn_rx_\w+)\(", header, re.M):
        assert fn + "(" in cdef, fn


def test_relay_fast_path_uses_the_same_numbers() -> None:
    """csrc/relay_path.c reads the UDP header by its own offsets: they must be the formats'."""
    assert lib.RN_RELAY_KEY_LENGTH == formats.KEY_LENGTH
    assert lib.RN_RELAY_UUID_LENGTH == formats.UUID_LENGTH
    assert _private_defines("relay_path.c", "RP_") == {
        "RP_OFF_COM": formats.HDR_OFF_COM, "RP_OFF_KEY": formats.HDR_OFF_KEY,
        "RP_OFF_UUID": formats.HDR_OFF_UUID, "RP_OFF_PORT": formats.HDR_OFF_PORT,
        "RP_HEADER_SIZE": formats.HEADER_SIZE, "RP_TRANSFER": formats.Command.TRANSFER,
    }  # fmt: skip


def _private_defines(source: str, prefix: str) -> dict[str, int]:
    """A C file's own numeric #defines with ``prefix`` (header offsets it repeats)."""
    text = (CSRC / "net" / source).read_text()
    found = re.findall(rf"^#define ({prefix}\w+) (0x[0-9a-fA-F]+|\d+)\b", text, re.M)
    return {name: int(value, 0) for name, value in found}
