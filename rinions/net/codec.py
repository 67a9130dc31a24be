"""The one UDP codec of the animation relay protocol, shared by the relay and the client.

Facts: ``RINIONS_SPEC.md`` section 5 and Appendix A; every number comes from
``rinions.formats``. The 64-byte header is network order except the ALIVE rate request in
``tsz``, which the original writes in host (little-endian) order. Payload records are
little-endian and are never touched by the relay.

Joint records go through the small C codec ``csrc/wire_codec.c`` when the extension is
built (:func:`engine`, :func:`set_engine`), else through the vectorised numpy code here;
both accept and reject exactly the same datagrams, with the same reasons.

Decoding is strict: every way a datagram can be wrong raises
:class:`~rinions.errors.ProtocolError` with a short, countable ``reason`` (see
:data:`REASONS`), never another exception and never an out-of-range write.
"""

from __future__ import annotations

import struct
import threading
from dataclasses import dataclass, field, replace
from typing import Union

import numpy as np

from rinions._native import ffi as _ffi
from rinions._native import lib as _wire_lib
from rinions.errors import ProtocolError
from rinions.formats import (
    ALIVE_TSZ_STRUCT,
    ANGLE_RECORD_SIZE,
    ANGLE_RECORD_STRUCT,
    HDR_OFF_KEY,
    HDR_OFF_NUM,
    HDR_OFF_PORT,
    HDR_OFF_REPLY,
    HDR_OFF_TSZ,
    HDR_OFF_UUID,
    HEADER_HEAD_STRUCT,
    HEADER_NAMES_STRUCT,
    HEADER_SIZE,
    HEADER_TAIL_STRUCT,
    JOINT_COUNT,
    JOINT_HEAD_STRUCT,
    JOINT_POSITION_STRUCT,
    JOINT_ROTATION_STRUCT,
    KEY_LENGTH,
    LAPTIME_RECORD_SIZE,
    LAPTIME_RECORD_STRUCT,
    MAX_USER_NAME,
    NAME_RECORD_SIZE,
    NAME_RECORD_STRUCT,
    PRESENCE_MASK,
    RESERVED_RECORD_SIZE,
    STATE_MASK,
    UUID_LENGTH,
    Command,
    Flag,
)
from rinions.frame import PoseFrame

BytesLike = Union[bytes, bytearray, memoryview]

__all__ = [
    "REASONS",
    "RESERVED_JOINTS",
    "DecodedJoints",
    "ENGINES",
    "Header",
    "LogRecords",
    "TransferEncoder",
    "alive",
    "append_ipaddr",
    "decode_header",
    "decode_joints",
    "decode_log_records",
    "decode_packet",
    "delete",
    "encode_header",
    "encode_log_records",
    "encode_transfer",
    "engine",
    "login",
    "logout",
    "patch_reply",
    "regist",
    "reply",
    "server_delete",
    "set_engine",
]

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

#: SHM joints of the 4 reserved 32-byte records: fingers L/R, expression, other (spec 5.4).
RESERVED_JOINTS: tuple[int, ...] = tuple(range(JOINT_COUNT - 4, JOINT_COUNT))

_HEADER = struct.Struct(
    "!"
    + HEADER_HEAD_STRUCT.format.lstrip("!")
    + HEADER_NAMES_STRUCT.format
    + HEADER_TAIL_STRUCT.format.lstrip("!")
)
assert _HEADER.size == HEADER_SIZE
_U16_NET = struct.Struct("!H")
_SLOT = JOINT_HEAD_STRUCT.size  #: every joint record size is a multiple of this (4)
_POS_BYTES = JOINT_POSITION_STRUCT.size
_MIN_JOINT_RECORD = _SLOT + _POS_BYTES  #: smallest record with data (position only)
_ROT_BYTES = JOINT_ROTATION_STRUCT.size
_FULL_RECORD = np.dtype(
    [("mode", "<u2"), ("number", "<u2"), ("position", "<f4", 3), ("rotation", "<f4", 4)]
)
assert _FULL_RECORD.itemsize == RESERVED_RECORD_SIZE
_NON_JOINT_BITS = 0xFF & ~PRESENCE_MASK  #: low-byte bits no joint record may carry
_ANGLE_DTYPE = np.dtype([("mode", "<u2"), ("number", "<u2"), ("angle", "<f4")])
assert _ANGLE_DTYPE.itemsize == ANGLE_RECORD_SIZE
_IPADDR_HEAD = JOINT_HEAD_STRUCT  # <HH: mode, length

# Plain ints for the hot paths: an enum attribute lookup costs more than the work it guards.
_POSITION = int(Flag.POSITION)
_ROTATION = int(Flag.ROTATION)
_NAME = int(Flag.NAME)
_LAPTIME = int(Flag.LAPTIME)
_ANGLE = int(Flag.ANGLE)
_IPADDR = int(Flag.IPADDR)
_ALIVE = int(Command.ALIVE)
_TRANSFER = int(Command.TRANSFER)
_JOINT_PART_COMMANDS = (int(Command.TRANSFER_LOG), int(Command.LOG))
_LOG_ONLY_COMMANDS = (int(Command.LOG_START), int(Command.LOG_STOP))
_MODE_KEEP = STATE_MASK | PRESENCE_MASK  #: mode bits of a frame's flags that go on the wire
_RESERVED_FIRST = RESERVED_JOINTS[0]
_U16 = np.dtype(np.uint16)
_F64 = np.dtype(np.float64)
_BYTES_C = "unsigned char[]"
_IMMUTABLE = (bytes, str)


# --------------------------------------------------------------------------------------
# Engines: the C codec (csrc/wire_codec.c) when the extension has it, else numpy/struct
# --------------------------------------------------------------------------------------

ENGINES: tuple[str, ...] = ("c", "python")

_wire = _wire_lib if hasattr(_wire_lib, "rn_wire_decode_joints") else None  # None: not built
#: The codec in use; :func:`set_engine` switches it (tests, benchmarks).
_c_lib = _wire
#: C error codes (wire_codec.h) -> ProtocolError reasons; the others are caller faults.
_C_REASONS: dict[int, tuple[str, str]] = {}
if _wire is not None:
    _C_REASONS = {
        _wire.RN_WIRE_E_NUM_TOO_LARGE: ("num_too_large", "the records cannot fit in the datagram"),
        _wire.RN_WIRE_E_RECORD_PAST_END: ("record_past_end", "a joint record runs past the end"),
        _wire.RN_WIRE_E_BAD_MODE: ("bad_mode", "a joint record's mode word is not a joint mode"),
        _wire.RN_WIRE_E_BAD_JOINT: ("bad_joint", "a joint number is outside 0..33"),
        _wire.RN_WIRE_E_NON_FINITE: ("non_finite", "a position or rotation is NaN or infinite"),
        _wire.RN_WIRE_E_RUNT: ("runt", "datagram shorter than the header"),
    }


def engine() -> str:
    """The joint-record codec in use: ``"c"`` or ``"python"``."""
    return "python" if _c_lib is None else "c"


def set_engine(name: str) -> str:
    """Use the C codec (``"c"``, needs the built extension) or the numpy/struct fallback
    (``"python"``) from now on, in every thread; returns the previous engine's name."""
    global _c_lib
    previous = engine()
    if name == "c":
        if _wire is None:
            raise RuntimeError("the C codec is not built (python csrc/build_ffi.py)")
        _c_lib = _wire
    elif name == "python":
        _c_lib = None
    else:
        raise ValueError(f"engine must be one of {ENGINES}, not {name!r}")
    return previous


def _c_array(arr: object, dtype: np.dtype, shape: tuple[int, ...], ctype: str) -> object:
    """cffi pointer to ``arr`` when it is a C-contiguous ndarray of exactly dtype/shape,
    else None (the caller then takes the numpy path, which broadcasts/casts as before)."""
    if (
        type(arr) is not np.ndarray
        or arr.dtype != dtype
        or arr.shape != shape
        or not arr.flags.c_contiguous
    ):
        return None
    return _ffi.from_buffer(ctype, arr)


# --------------------------------------------------------------------------------------
# Header (spec 5.2)
# --------------------------------------------------------------------------------------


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


def _cstring(raw: bytes, limit: int) -> bytes:
    raw = raw[:limit]
    nul = raw.find(b"\0")
    return raw if nul < 0 else raw[:nul]


def _as_bytes(value: str | bytes | bytearray, limit: int, what: str) -> bytes:
    raw = value.encode("latin-1") if isinstance(value, str) else bytes(value)
    if len(raw) > limit or b"\0" in raw:
        raise ProtocolError("bad_field", f"{what} must be at most {limit} bytes without NUL")
    return raw


def decode_header(data: BytesLike) -> Header:
    """Decode the first 64 bytes; raises ProtocolError("runt") when there are fewer."""
    if len(data) < HEADER_SIZE:
        raise ProtocolError("runt", f"{len(data)}-byte datagram is shorter than the header")
    com, rep, msec, key, uuid, port, num, tsz = _HEADER.unpack_from(data)
    if com == _ALIVE:
        (tsz,) = ALIVE_TSZ_STRUCT.unpack_from(data, HDR_OFF_TSZ)
    return Header(
        com, rep, msec, _cstring(key, KEY_LENGTH), _cstring(uuid, UUID_LENGTH), port, num, tsz
    )


def encode_header(h: Header) -> bytes:
    """The 64 header bytes of ``h`` (ALIVE tsz little-endian, other u16 network order)."""
    buf = bytearray(HEADER_SIZE)
    _pack_header(buf, h.command, h.reply, h.msec, h.key, h.uuid, h.port, h.num, h.tsz)
    return bytes(buf)


def _pack_header(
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
    key_b = _as_bytes(key, KEY_LENGTH, "key")
    uuid_b = _as_bytes(uuid, UUID_LENGTH, "uuid")
    try:
        _HEADER.pack_into(buf, 0, command, reply_code, msec, key_b, uuid_b, port, num,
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
    raw = group.encode("latin-1") if isinstance(group, str) else bytes(group)
    return encode_header(Header(Command.LOGIN, key=raw[:KEY_LENGTH]))


def regist(key: str | bytes, uuid: str | bytes) -> bytes:
    """REGIST request (port 0; the reply carries the NAT port)."""
    return encode_header(Header(Command.REGIST, key=_b(key), uuid=_b(uuid)))


def alive(key: str | bytes, uuid: str | bytes, nat_port: int, fps: int) -> bytes:
    """ALIVE keep-alive with the rate request ``fps`` (written little-endian)."""
    return encode_header(Header(Command.ALIVE, key=_b(key), uuid=_b(uuid), port=nat_port, tsz=fps))


def delete(key: str | bytes, uuid: str | bytes, nat_port: int) -> bytes:
    """DELETE from a client: the relay forwards it to every registrant."""
    return encode_header(Header(Command.DELETE, key=_b(key), uuid=_b(uuid), port=nat_port))


def logout(key: str | bytes, uuid: str | bytes, nat_port: int) -> bytes:
    """LOGOUT: the relay removes the registrant."""
    return encode_header(Header(Command.LOGOUT, key=_b(key), uuid=_b(uuid), port=nat_port))


def server_delete(key: str | bytes, uuid: str | bytes) -> bytes:
    """The DELETE the relay announces when a registrant expires (port, num, tsz, msec 0)."""
    return encode_header(Header(Command.DELETE, key=_b(key), uuid=_b(uuid)))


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
        buf[HDR_OFF_KEY:HDR_OFF_UUID] = _as_bytes(key, KEY_LENGTH, "key").ljust(slot, b"\0")
    if port is not None:
        _U16_NET.pack_into(buf, HDR_OFF_PORT, port)
    return bytes(buf)


def _b(value: str | bytes) -> bytes:
    return value.encode("latin-1") if isinstance(value, str) else bytes(value)


# --------------------------------------------------------------------------------------
# Joint records (spec 5.4)
# --------------------------------------------------------------------------------------


@dataclass
class DecodedJoints:
    """Joint records of one datagram, in wire order.

    Absent positions/rotations (mode without POSITION/ROTATION) are 0.
    """

    numbers: np.ndarray  #: (n,) uint16 SHM joint numbers 0..33
    modes: np.ndarray  #: (n,) uint16 mode words as received
    positions: np.ndarray  #: (n, 3) float64 metres
    rotations: np.ndarray  #: (n, 4) float64 x y z w

    def __len__(self) -> int:
        return len(self.numbers)

    @property
    def byte_size(self) -> int:
        """Bytes these records occupy on the wire."""
        has_pos = (self.modes & _POSITION) != 0
        has_rot = (self.modes & _ROTATION) != 0
        size = len(self.modes) * _SLOT + has_pos.sum() * _POS_BYTES + has_rot.sum() * _ROT_BYTES
        return int(size)

    def apply_to(self, frame: PoseFrame) -> PoseFrame:
        """Write these records into ``frame`` rows (flags = mode words), vectorised."""
        frame.flags[self.numbers] = self.modes
        has_pos = (self.modes & _POSITION) != 0
        has_rot = (self.modes & _ROTATION) != 0
        frame.positions[self.numbers[has_pos]] = self.positions[has_pos]
        frame.rotations[self.numbers[has_rot]] = self.rotations[has_rot]
        return frame


def _chain(nxt: np.ndarray, steps: int) -> np.ndarray:
    """Nodes 0, nxt[0], nxt[nxt[0]], ... (steps + 1 of them), by pointer doubling.

    Record sizes depend on each record's mode word, so record starts form a linked list;
    doubling walks it in O(log n) numpy operations instead of a Python loop per joint.
    """
    nodes = np.zeros(1, np.intp)
    jump = nxt
    while len(nodes) < steps + 1:
        nodes = np.concatenate((nodes, jump[nodes]))
        jump = jump[jump]
    return nodes[: steps + 1]


def _slot_links(data: BytesLike, start: int, length: int) -> tuple[np.ndarray, int]:
    """Next-record slot for every 4-byte slot of ``data[start:start+length]``.

    Slot ``m`` (= length // 4) means "exactly at the end", ``m + 1`` "ran past the end".
    """
    m = length // _SLOT
    modes = np.frombuffer(data, "<u2", count=2 * m, offset=start)[::2]
    size = 1 + 3 * (modes & _POSITION) + 4 * ((modes >> 1) & 1)
    nxt = np.empty(m + 2, np.intp)
    nxt[:m] = np.arange(m) + size
    nxt[:m][nxt[:m] > m] = m + 1
    nxt[m:] = m + 1
    return nxt, m


def _gather(data: BytesLike, offsets: np.ndarray) -> DecodedJoints:
    buf = np.frombuffer(data, np.uint8)
    heads = buf[offsets[:, None] + np.arange(_SLOT)].view("<u2")
    modes = heads[:, 0]
    if np.any((modes & _NON_JOINT_BITS) != 0) or np.any((modes & PRESENCE_MASK) == 0):
        raise ProtocolError("bad_mode", "a joint record's mode word is not a joint mode")
    numbers = heads[:, 1].copy()
    if np.any(numbers >= JOINT_COUNT):
        raise ProtocolError("bad_joint", f"joint number {int(numbers.max())} outside 0..33")
    n = len(offsets)
    has_pos = (modes & _POSITION) != 0
    has_rot = (modes & _ROTATION) != 0
    positions = np.zeros((n, 3))
    rotations = np.zeros((n, 4))
    pos_off = offsets[has_pos] + _SLOT
    positions[has_pos] = buf[pos_off[:, None] + np.arange(_POS_BYTES)].view("<f4")
    rot_off = offsets[has_rot] + _SLOT + _POS_BYTES * has_pos[has_rot]
    rotations[has_rot] = buf[rot_off[:, None] + np.arange(_ROT_BYTES)].view("<f4")
    if not (np.isfinite(positions).all() and np.isfinite(rotations).all()):
        raise ProtocolError("non_finite", "a position or rotation is NaN or infinite")
    return DecodedJoints(numbers, modes.astype(np.uint16), positions, rotations)


def _decode_c(lib: object, data: BytesLike, num: int, cap: int) -> DecodedJoints:
    """The C decoder (``num`` < 0: records fill ``data[64:]`` exactly, at most ``cap``)."""
    ints = np.empty(2 * cap, _U16)
    floats = np.empty(7 * cap)
    pi = _ffi.from_buffer("uint16_t[]", ints)
    pf = _ffi.from_buffer("double[]", floats)
    n = lib.rn_wire_decode_joints(  # type: ignore[attr-defined]
        _ffi.from_buffer(_BYTES_C, data), len(data), num, cap, pi, pi + cap, pf, pf + 3 * cap
    )
    if n < 0:
        fault = _C_REASONS.get(n)
        if fault is None:
            raise RuntimeError(f"rn_wire_decode_joints failed with code {n}")
        raise ProtocolError(*fault)
    if n == cap:  # TRANSFER: always all of them
        return DecodedJoints(
            ints[:n], ints[n:], floats[: 3 * n].reshape(n, 3), floats[3 * n :].reshape(n, 4)
        )
    return DecodedJoints(
        ints[:n],
        ints[cap : cap + n],
        floats[: 3 * cap].reshape(cap, 3)[:n],
        floats[3 * cap :].reshape(cap, 4)[:n],
    )


def decode_joints(data: BytesLike, num: int) -> DecodedJoints:
    """Decode ``num`` joint records following the 64-byte header of datagram ``data``.

    Trailing bytes after the records are allowed (extensions old peers ignore).
    """
    length = len(data) - HEADER_SIZE
    if length < 0:
        raise ProtocolError("runt")
    if num < 0:
        raise ValueError(f"num must not be negative, not {num}")
    if num * _MIN_JOINT_RECORD > length:
        raise ProtocolError("num_too_large", f"{num} records cannot fit in {length} bytes")
    lib = _c_lib
    if lib is not None:
        return _decode_c(lib, data, num, num)
    nxt, m = _slot_links(data, HEADER_SIZE, length)
    nodes = _chain(nxt, num)
    if nodes[-1] > m:
        raise ProtocolError("record_past_end", "a joint record runs past the end")
    starts = nodes[:-1]
    return _gather(data, HEADER_SIZE + _SLOT * starts)


def _decode_joint_part(data: BytesLike, end: int) -> DecodedJoints:
    """Joint records filling ``data[64:end]`` exactly (TRANSFER_LOG / LOG joint part)."""
    length = end - HEADER_SIZE
    if length % _SLOT:
        raise ProtocolError("record_past_end", "joint part is not a whole number of records")
    lib = _c_lib
    if lib is not None:
        part = data if end == len(data) else memoryview(data)[:end]
        return _decode_c(lib, part, -1, length // _MIN_JOINT_RECORD)
    nxt, m = _slot_links(data, HEADER_SIZE, length)
    nodes = _chain(nxt, m)
    hit = np.flatnonzero(nodes == m)
    if len(hit) == 0:
        raise ProtocolError("record_past_end", "a joint record runs past tsz")
    starts = nodes[: hit[0]]
    return _gather(data, HEADER_SIZE + _SLOT * starts)


# --------------------------------------------------------------------------------------
# Log records (spec 5.4, 5.9)
# --------------------------------------------------------------------------------------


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
        name = _as_bytes(log.name, MAX_USER_NAME, "user name")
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
    raw = _b(ip) + b"\0"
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
            log.name = _cstring(NAME_RECORD_STRUCT.unpack_from(view, offset)[2], MAX_USER_NAME)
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
            log.ipaddr = _cstring(bytes(view[offset + _SLOT : offset + second]), second)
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
    (num,) = _U16_NET.unpack_from(buf, HDR_OFF_NUM)
    _U16_NET.pack_into(buf, HDR_OFF_NUM, min(num + 1, 0xFFFF))
    buf += _ipaddr_record(ip)
    return bytes(buf)


def decode_packet(data: BytesLike) -> tuple[Header, DecodedJoints | None, LogRecords | None]:
    """Header plus joint and log records, by command.

    TRANSFER: ``num`` joint records. TRANSFER_LOG / LOG: the joint records fill
    ``data[64:tsz]`` and the remaining ``num`` records after them are log records; a
    TRANSFER_LOG forwarded by the relay (cut to ``tsz``) decodes with no log records.
    LOG_START / LOG_STOP: ``num`` log records. Other commands: header only.
    """
    h = decode_header(data)
    if h.command == _TRANSFER:
        return h, decode_joints(data, h.num), None
    if h.command in _JOINT_PART_COMMANDS:
        if not HEADER_SIZE <= h.tsz <= len(data):
            raise ProtocolError("bad_tsz", f"tsz {h.tsz} outside 64..{len(data)}")
        joints = _decode_joint_part(data, h.tsz)
        rest = h.num - len(joints)
        if rest < 0:
            raise ProtocolError("num_too_large", "num is smaller than the joint records")
        if h.tsz == len(data):
            return h, joints, None
        return h, joints, decode_log_records(data, h.tsz, rest)
    if h.command in _LOG_ONLY_COMMANDS:
        return h, None, decode_log_records(data, HEADER_SIZE, h.num)
    return h, None, None


# --------------------------------------------------------------------------------------
# TRANSFER encoding (hot path of the client: 30 frames per second)
# --------------------------------------------------------------------------------------


class TransferEncoder:
    """Builds TRANSFER / TRANSFER_LOG / LOG datagrams into one reusable buffer.

    The C encoder (csrc/wire_codec.c) writes the records straight into the buffer; the
    numpy fallback lays every joint out as a full 32-byte record in a preallocated
    structured array, and a byte mask keeps the head, position and rotation bytes that
    the mode calls for (``np.compress`` packs them into the output buffer).
    """

    def __init__(self) -> None:
        self._records = np.zeros(JOINT_COUNT, _FULL_RECORD)
        self._records["number"] = np.arange(JOINT_COUNT)
        self._record_bytes = self._records.view(np.uint8).reshape(-1)
        self._keep = np.zeros((JOINT_COUNT, RESERVED_RECORD_SIZE), bool)
        self._modes = np.zeros(JOINT_COUNT, np.uint16)
        self._buffer = bytearray(HEADER_SIZE + JOINT_COUNT * RESERVED_RECORD_SIZE)
        self._out = np.frombuffer(self._buffer, np.uint8)
        self._joint_space = len(self._buffer) - HEADER_SIZE
        self._c_out = (
            None if _ffi is None else _ffi.from_buffer(_BYTES_C, self._buffer) + HEADER_SIZE
        )
        self._c_count = None if _ffi is None else _ffi.new("int *")
        self._names: tuple[object, object, bytes, bytes] | None = None
        self._arrays: list[object] = [None, None, None]  #: last frame arrays seen by C
        self._pointers: list[object] = [None, None, None]  #: and their cffi pointers

    def encode_into(
        self,
        key: str | bytes,
        uuid: str | bytes,
        nat_port: int,
        msec: int,
        frame: PoseFrame,
        *,
        reserved: bool = False,
        command: int = Command.TRANSFER,
        log: LogRecords | None = None,
    ) -> memoryview:
        """Encode into the internal buffer; the view is valid until the next call."""
        lib = _c_lib
        joints = None
        if lib is not None:
            joints = self._joints_c(lib, frame, reserved)
        if joints is None:
            joints = self._joints_numpy(frame, reserved)
        joint_bytes, num = joints
        end = HEADER_SIZE + joint_bytes
        if log is not None:
            num += log.count
        names = self._names
        if names is None or names[0] is not key or names[1] is not uuid:
            names = (
                key, uuid, _as_bytes(key, KEY_LENGTH, "key"), _as_bytes(uuid, UUID_LENGTH, "uuid")
            )  # fmt: skip
            if type(key) in _IMMUTABLE and type(uuid) in _IMMUTABLE:  # a bytearray may change
                self._names = names
        if command == _ALIVE:  # not a joint datagram, but encode it as before
            _pack_header(self._buffer, command, 0, msec, names[2], names[3], nat_port, num, end)
        else:
            try:
                _HEADER.pack_into(
                    self._buffer, 0, command, 0, msec, names[2], names[3], nat_port, num, end
                )
            except struct.error as exc:
                raise ProtocolError("bad_field", f"header field out of range: {exc}") from exc
        view = memoryview(self._buffer)[:end]
        if log is None:
            return view
        return memoryview(view.tobytes() + encode_log_records(log))

    def _joints_c(self, lib: object, frame: PoseFrame, reserved: bool) -> tuple[int, int] | None:
        """Joint records by the C encoder; None when the frame's arrays are not exactly
        (34,) uint16 / (34, 3) and (34, 4) float64, C-contiguous (numpy path then)."""
        arrays, pointers = self._arrays, self._pointers
        flags, positions, rotations = frame.flags, frame.positions, frame.rotations
        # The pointers of the arrays seen last are kept: callers reuse their frame buffers.
        # (A pointer keeps its array alive and unresizable, so it never dangles.)
        if flags is not arrays[0]:
            pointers[0] = _c_array(flags, _U16, (JOINT_COUNT,), "uint16_t[]")
            arrays[0] = flags
        if positions is not arrays[1]:
            pointers[1] = _c_array(positions, _F64, (JOINT_COUNT, 3), "double[]")
            arrays[1] = positions
        if rotations is not arrays[2]:
            pointers[2] = _c_array(rotations, _F64, (JOINT_COUNT, 4), "double[]")
            arrays[2] = rotations
        p_flags, p_positions, p_rotations = pointers
        if p_flags is None or p_positions is None or p_rotations is None:
            return None
        count = self._c_count
        size = lib.rn_wire_encode_joints(  # type: ignore[attr-defined]
            p_flags, p_positions, p_rotations, JOINT_COUNT, _MODE_KEEP,
            _RESERVED_FIRST if reserved else JOINT_COUNT, self._c_out, self._joint_space, count,
        )  # fmt: skip
        if size < 0:
            raise RuntimeError(f"rn_wire_encode_joints failed with code {size}")
        return size, count[0]

    def _joints_numpy(self, frame: PoseFrame, reserved: bool) -> tuple[int, int]:
        """Joint records by numpy: every joint as a full 32-byte record, then a byte mask."""
        modes = self._modes
        np.bitwise_and(frame.flags, _MODE_KEEP, out=modes, casting="unsafe")
        if reserved:
            modes[_RESERVED_FIRST:] |= PRESENCE_MASK
        has_pos = (modes & _POSITION) != 0
        has_rot = (modes & _ROTATION) != 0
        rec = self._records
        rec["mode"] = modes
        rec["position"] = frame.positions
        rec["rotation"] = frame.rotations
        keep = self._keep
        keep[:, :_SLOT] = (has_pos | has_rot)[:, None]
        keep[:, _SLOT : _SLOT + _POS_BYTES] = has_pos[:, None]
        keep[:, _SLOT + _POS_BYTES :] = has_rot[:, None]
        joint_bytes = int(np.count_nonzero(keep))
        end = HEADER_SIZE + joint_bytes
        np.compress(keep.reshape(-1), self._record_bytes, out=self._out[HEADER_SIZE:end])
        return joint_bytes, int(np.count_nonzero(has_pos | has_rot))

    def encode(self, *args: object, **kwargs: object) -> bytes:
        """Like :meth:`encode_into` but returns an independent ``bytes``."""
        return bytes(self.encode_into(*args, **kwargs))  # type: ignore[arg-type]


_local = threading.local()


def _thread_encoder() -> TransferEncoder:
    encoder = getattr(_local, "encoder", None)
    if encoder is None:
        encoder = _local.encoder = TransferEncoder()
    return encoder


def encode_transfer(
    key: str | bytes,
    uuid: str | bytes,
    nat_port: int,
    msec: int,
    frame: PoseFrame,
    *,
    reserved: bool = False,
    command: int = Command.TRANSFER,
    log: LogRecords | None = None,
) -> bytes:
    """A TRANSFER datagram: one record per joint whose flags carry POSITION/ROTATION.

    ``reserved`` adds the 4 reserved 32-byte records (joints 30..33, both position and
    rotation) as the original always sends. ``num`` counts all records, ``tsz`` is header
    plus joint bytes, ``msec`` goes out in network order. With ``log`` (TRANSFER_LOG /
    LOG) the log records follow the joint records.
    """
    return bytes(
        _thread_encoder().encode_into(
            key, uuid, nat_port, msec, frame, reserved=reserved, command=command, log=log
        )
    )
