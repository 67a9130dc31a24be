"""Log records after the joint records: NAME, LAPTIME, ANGLE, IPADDR (spec 5.4, 5.9).

Part of :mod:`rinions.net.codec` (import from there). Rare datagrams (a logging sender, the
relay's data log), so one reference in Python and no engine choice.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from rinions.errors import ProtocolError
from rinions.formats import (
    ANGLE_RECORD_SIZE,
    ANGLE_RECORD_STRUCT,
    HDR_OFF_NUM,
    HEADER_SIZE,
    JOINT_COUNT,
    JOINT_HEAD_STRUCT,
    LAPTIME_RECORD_SIZE,
    LAPTIME_RECORD_STRUCT,
    MAX_USER_NAME,
    NAME_RECORD_SIZE,
    NAME_RECORD_STRUCT,
    Flag,
)
from rinions.net.codec_header import U16_NET, BytesLike, as_field, cstring, raw_bytes

_SLOT = JOINT_HEAD_STRUCT.size
_ANGLE_DTYPE = np.dtype([("mode", "<u2"), ("number", "<u2"), ("angle", "<f4")])
assert _ANGLE_DTYPE.itemsize == ANGLE_RECORD_SIZE
_IPADDR_HEAD = JOINT_HEAD_STRUCT  # <HH: mode, length
_NAME = int(Flag.NAME)
_LAPTIME = int(Flag.LAPTIME)
_ANGLE = int(Flag.ANGLE)
_IPADDR = int(Flag.IPADDR)


@dataclass
class LogRecords:
    """The log records after the joint records of TRANSFER_LOG / LOG / LOG_START / LOG_STOP."""

    name: bytes | None = None  #: user name, 15 bytes max
    laptime: int | None = None  #: u32 milliseconds since logging started
    angle_joints: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint16))
    angles: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: radians
    ipaddr: bytes | None = None  #: dotted quad, added by the relay

    @property
    def count(self) -> int:
        return (
            (self.name is not None)
            + (self.laptime is not None)
            + len(self.angle_joints)
            + (self.ipaddr is not None)
        )


def encode_log_records(log: LogRecords) -> bytes:
    """Bytes of ``log`` in the original order: NAME, LAPTIME, ANGLE..., IPADDR."""
    parts: list[bytes] = []
    if log.name is not None:
        name = as_field(log.name, MAX_USER_NAME, "user name")
        parts.append(NAME_RECORD_STRUCT.pack(_NAME, NAME_RECORD_SIZE, name))
    if log.laptime is not None:
        try:
            parts.append(LAPTIME_RECORD_STRUCT.pack(_LAPTIME, LAPTIME_RECORD_SIZE, log.laptime))
        except struct.error as exc:
            raise ProtocolError("bad_field", f"laptime out of range: {exc}") from exc
    if len(log.angle_joints):
        rec = np.empty(len(log.angle_joints), _ANGLE_DTYPE)
        rec["mode"] = _ANGLE
        rec["number"] = log.angle_joints
        rec["angle"] = log.angles
        parts.append(rec.tobytes())
    if log.ipaddr is not None:
        parts.append(_ipaddr_record(log.ipaddr))
    return b"".join(parts)


def _ipaddr_record(ip: bytes | str) -> bytes:
    raw = raw_bytes(ip) + b"\0"
    return _IPADDR_HEAD.pack(_IPADDR, _IPADDR_HEAD.size + len(raw)) + raw


def decode_log_records(data: BytesLike, offset: int, count: int) -> LogRecords:
    """Decode ``count`` log records starting at ``offset``; a length-0 record is an error.

    A short bounded loop (at most ``count`` records, each at least 4 bytes): unlike the
    original it always advances and rejects unknown types (spec 9.3.11).
    """
    view = memoryview(data)
    end = len(view)
    if count * _SLOT > end - offset:
        raise ProtocolError("num_too_large", f"{count} log records cannot fit")
    log = LogRecords()
    joints: list[int] = []
    angles: list[float] = []
    for _ in range(count):
        if offset + _SLOT > end:
            raise ProtocolError("record_past_end", "a log record runs past the end")
        mode, second = JOINT_HEAD_STRUCT.unpack_from(view, offset)
        kind = mode & 0xFF
        if kind == _NAME and second == NAME_RECORD_SIZE:
            if offset + NAME_RECORD_SIZE > end:
                raise ProtocolError("record_past_end", "NAME record runs past the end")
            log.name = cstring(NAME_RECORD_STRUCT.unpack_from(view, offset)[2], MAX_USER_NAME)
            offset += NAME_RECORD_SIZE
        elif kind == _LAPTIME and second == LAPTIME_RECORD_SIZE:
            if offset + LAPTIME_RECORD_SIZE > end:
                raise ProtocolError("record_past_end", "LAPTIME record runs past the end")
            log.laptime = LAPTIME_RECORD_STRUCT.unpack_from(view, offset)[2]
            offset += LAPTIME_RECORD_SIZE
        elif kind == _ANGLE:
            if offset + ANGLE_RECORD_SIZE > end:
                raise ProtocolError("record_past_end", "ANGLE record runs past the end")
            if second >= JOINT_COUNT:
                raise ProtocolError("bad_joint", f"ANGLE joint {second} outside 0..33")
            angle = ANGLE_RECORD_STRUCT.unpack_from(view, offset)[2]
            if not np.isfinite(angle):
                raise ProtocolError("non_finite", "ANGLE is NaN or infinite")
            joints.append(second)
            angles.append(angle)
            offset += ANGLE_RECORD_SIZE
        elif kind == _IPADDR and second > _SLOT:
            if offset + second > end:
                raise ProtocolError("record_past_end", "IPADDR record runs past the end")
            log.ipaddr = cstring(bytes(view[offset + _SLOT : offset + second]), second)
            offset += second
        else:
            raise ProtocolError("bad_log_record", f"log record type {kind:#x} length {second}")
    log.angle_joints = np.asarray(joints, np.uint16)
    log.angles = np.asarray(angles, np.float64)
    return log


def append_ipaddr(data: BytesLike, ip: str | bytes) -> bytes:
    """The datagram with an IPADDR record appended and ``num`` incremented (what the
    relay sends to its data log); ``num`` saturates at 65535."""
    if len(data) < HEADER_SIZE:
        raise ProtocolError("runt")
    buf = bytearray(data)
    (num,) = U16_NET.unpack_from(buf, HDR_OFF_NUM)
    U16_NET.pack_into(buf, HDR_OFF_NUM, min(num + 1, 0xFFFF))
    buf += _ipaddr_record(ip)
    return bytes(buf)
