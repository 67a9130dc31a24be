"""The 64-byte UDP header and the control messages (spec 5.2, 5.3, 5.5; Appendix A).

Part of :mod:`rinions.net.codec` (import from there). No engine choice here: a header is a
handful of struct fields, the same work in C as in Python. Every number comes from
:mod:`rinions.formats`. The header is network order except the ALIVE rate request in
``tsz``, which the original writes in host (little-endian) order.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, replace
from typing import Union

from rinions.errors import ProtocolError
from rinions.formats import (
    ALIVE_TSZ_STRUCT,
    HDR_OFF_KEY,
    HDR_OFF_PORT,
    HDR_OFF_REPLY,
    HDR_OFF_TSZ,
    HDR_OFF_UUID,
    HEADER_HEAD_STRUCT,
    HEADER_NAMES_STRUCT,
    HEADER_SIZE,
    HEADER_TAIL_STRUCT,
    KEY_LENGTH,
    UUID_LENGTH,
    Command,
)

BytesLike = Union[bytes, bytearray, memoryview]

#: Every ``ProtocolError.reason`` the codec raises.
REASONS: tuple[str, ...] = (
    "runt",  # shorter than the 64-byte header
    "num_too_large",  # num records cannot fit in the bytes present
    "record_past_end",  # a record runs past the end of the datagram / joint part
    "bad_mode",  # a joint record whose mode word is not POSITION/ROTATION presence
    "bad_joint",  # joint number outside 0..33
    "non_finite",  # NaN or infinity in a position or rotation
    "bad_tsz",  # tsz outside 64..datagram length (TRANSFER_LOG / LOG)
    "bad_log_record",  # unknown log record type or wrong log record length
    "bad_field",  # encoding: a header field does not fit its slot
)

HEADER = struct.Struct(
    "!"
    + HEADER_HEAD_STRUCT.format.lstrip("!")
    + HEADER_NAMES_STRUCT.format
    + HEADER_TAIL_STRUCT.format.lstrip("!")
)
assert HEADER.size == HEADER_SIZE
U16_NET = struct.Struct("!H")
_ALIVE = int(Command.ALIVE)


@dataclass(frozen=True)
class Header:
    """The 64-byte UDP header, decoded."""

    command: int  #: com[0], a :class:`~rinions.formats.Command` value
    reply: int = 0  #: com[1], a :class:`~rinions.formats.Reply` value; 0 in requests
    msec: int = 0  #: sender's minute clock 0..59999 (TRANSFER/LOG*), else 0
    key: bytes = b""  #: group name (LOGIN request) or 16-char relay key; raw, up to NUL
    uuid: bytes = b""  #: 36-char animation UUID, raw, up to NUL
    port: int = 0  #: data port (LOGIN reply), NAT port (REGIST reply and later packets)
    num: int = 0  #: number of payload records
    tsz: int = 0  #: TRANSFER*: header + joint bytes; ALIVE: requested fps


def cstring(raw: bytes, limit: int) -> bytes:
    """``raw`` cut at ``limit`` and at its first NUL (a C string field)."""
    raw = raw[:limit]
    nul = raw.find(b"\0")
    return raw if nul < 0 else raw[:nul]


def as_field(value: str | bytes | bytearray, limit: int, what: str) -> bytes:
    """Bytes for a C string field of ``limit`` characters; ProtocolError("bad_field") else."""
    raw = value.encode("latin-1") if isinstance(value, str) else bytes(value)
    if len(raw) > limit or b"\0" in raw:
        raise ProtocolError("bad_field", f"{what} must be at most {limit} bytes without NUL")
    return raw


def raw_bytes(value: str | bytes) -> bytes:
    return value.encode("latin-1") if isinstance(value, str) else bytes(value)


def decode_header(data: BytesLike) -> Header:
    """Decode the first 64 bytes; raises ProtocolError("runt") when there are fewer."""
    if len(data) < HEADER_SIZE:
        raise ProtocolError("runt", f"{len(data)}-byte datagram is shorter than the header")
    com, rep, msec, key, uuid, port, num, tsz = HEADER.unpack_from(data)
    if com == _ALIVE:
        (tsz,) = ALIVE_TSZ_STRUCT.unpack_from(data, HDR_OFF_TSZ)
    return Header(
        com, rep, msec, cstring(key, KEY_LENGTH), cstring(uuid, UUID_LENGTH), port, num, tsz
    )


def encode_header(h: Header) -> bytes:
    """The 64 header bytes of ``h`` (ALIVE tsz little-endian, other u16 network order)."""
    buf = bytearray(HEADER_SIZE)
    pack_header(buf, h.command, h.reply, h.msec, h.key, h.uuid, h.port, h.num, h.tsz)
    return bytes(buf)


def pack_header(
    buf: bytearray | memoryview,
    command: int,
    reply_code: int,
    msec: int,
    key: str | bytes,
    uuid: str | bytes,
    port: int,
    num: int,
    tsz: int,
) -> None:
    """Write a header into ``buf[0:64]``; a field that does not fit raises "bad_field"."""
    key_b = as_field(key, KEY_LENGTH, "key")
    uuid_b = as_field(uuid, UUID_LENGTH, "uuid")
    try:
        HEADER.pack_into(buf, 0, command, reply_code, msec, key_b, uuid_b, port, num,
                         0 if command == _ALIVE else tsz)  # fmt: skip
        if command == _ALIVE:
            ALIVE_TSZ_STRUCT.pack_into(buf, HDR_OFF_TSZ, tsz)
    except struct.error as exc:
        raise ProtocolError("bad_field", f"header field out of range: {exc}") from exc


# --------------------------------------------------------------------------------------
# Control messages (spec 5.5)
# --------------------------------------------------------------------------------------


def login(group: str | bytes) -> bytes:
    """LOGIN request: the group name, cut to 16 characters as the original does."""
    return encode_header(Header(Command.LOGIN, key=raw_bytes(group)[:KEY_LENGTH]))


def regist(key: str | bytes, uuid: str | bytes) -> bytes:
    """REGIST request (port 0; the reply carries the NAT port)."""
    return encode_header(Header(Command.REGIST, key=raw_bytes(key), uuid=raw_bytes(uuid)))


def alive(key: str | bytes, uuid: str | bytes, nat_port: int, fps: int) -> bytes:
    """ALIVE keep-alive with the rate request ``fps`` (written little-endian)."""
    return encode_header(
        Header(Command.ALIVE, key=raw_bytes(key), uuid=raw_bytes(uuid), port=nat_port, tsz=fps)
    )


def delete(key: str | bytes, uuid: str | bytes, nat_port: int) -> bytes:
    """DELETE from a client: the relay forwards it to every registrant."""
    return encode_header(
        Header(Command.DELETE, key=raw_bytes(key), uuid=raw_bytes(uuid), port=nat_port)
    )


def logout(key: str | bytes, uuid: str | bytes, nat_port: int) -> bytes:
    """LOGOUT: the relay removes the registrant."""
    return encode_header(
        Header(Command.LOGOUT, key=raw_bytes(key), uuid=raw_bytes(uuid), port=nat_port)
    )


def server_delete(key: str | bytes, uuid: str | bytes) -> bytes:
    """The DELETE the relay announces when a registrant expires (port, num, tsz, msec 0)."""
    return encode_header(Header(Command.DELETE, key=raw_bytes(key), uuid=raw_bytes(uuid)))


def reply(header: Header, code: int, **changes: object) -> bytes:
    """The received header echoed with com[1] = ``code`` and any field ``changes``."""
    return encode_header(replace(header, reply=code, **changes))


def patch_reply(
    data: BytesLike, code: int, *, key: bytes | None = None, port: int | None = None
) -> bytes:
    """Echo the raw first 64 bytes of ``data`` with com[1] = ``code``, as the original does.

    ``key`` (16 bytes, NUL-terminated in its 17-byte slot) and ``port`` replace those
    fields when given; every other byte is returned exactly as received.
    """
    if len(data) < HEADER_SIZE:
        raise ProtocolError("runt")
    buf = bytearray(data[:HEADER_SIZE])
    buf[HDR_OFF_REPLY] = code
    if key is not None:
        slot = HDR_OFF_UUID - HDR_OFF_KEY
        buf[HDR_OFF_KEY:HDR_OFF_UUID] = as_field(key, KEY_LENGTH, "key").ljust(slot, b"\0")
    if port is not None:
        U16_NET.pack_into(buf, HDR_OFF_PORT, port)
    return bytes(buf)
