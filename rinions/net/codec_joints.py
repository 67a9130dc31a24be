"""Joint records (spec 5.4) in pure Python: the reference engine of :mod:`rinions.net.codec`.

A joint record is ``<HH>`` mode, SHM joint number, then ``<3f>`` position if mode & 0x01 and
``<4f>`` rotation if mode & 0x02, little-endian. :mod:`rinions.net.codec_native` offers the
same three names (:func:`decode_joints`, :func:`decode_joint_part`, :class:`JointEncoder`)
through ``csrc/net/wire_codec.c``; both accept and reject exactly the same datagrams with the
same reasons, and the tests compare them datagram by datagram.

Decoding is vectorised numpy: record sizes depend on each record's mode word, so record
starts form a linked list that pointer doubling walks in O(log n) numpy operations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rinions.errors import ProtocolError
from rinions.formats import (
    HEADER_SIZE,
    JOINT_COUNT,
    JOINT_HEAD_STRUCT,
    JOINT_POSITION_STRUCT,
    JOINT_ROTATION_STRUCT,
    PRESENCE_MASK,
    RESERVED_RECORD_SIZE,
    STATE_MASK,
    Flag,
)
from rinions.frame import PoseFrame
from rinions.net.codec_header import BytesLike

#: SHM joints of the 4 reserved 32-byte records: fingers L/R, expression, other (spec 5.4).
RESERVED_JOINTS: tuple[int, ...] = tuple(range(JOINT_COUNT - 4, JOINT_COUNT))

SLOT = JOINT_HEAD_STRUCT.size  #: every joint record size is a multiple of this (4)
POS_BYTES = JOINT_POSITION_STRUCT.size
ROT_BYTES = JOINT_ROTATION_STRUCT.size
MIN_JOINT_RECORD = SLOT + POS_BYTES  #: smallest record with data (position only)
MODE_KEEP = STATE_MASK | PRESENCE_MASK  #: mode bits of a frame's flags that go on the wire
RESERVED_FIRST = RESERVED_JOINTS[0]
_FULL_RECORD = np.dtype(
    [("mode", "<u2"), ("number", "<u2"), ("position", "<f4", 3), ("rotation", "<f4", 4)]
)
assert _FULL_RECORD.itemsize == RESERVED_RECORD_SIZE
_NON_JOINT_BITS = 0xFF & ~PRESENCE_MASK  #: low-byte bits no joint record may carry
_POSITION = int(Flag.POSITION)
_ROTATION = int(Flag.ROTATION)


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
        size = len(self.modes) * SLOT + has_pos.sum() * POS_BYTES + has_rot.sum() * ROT_BYTES
        return int(size)

    def apply_to(self, frame: PoseFrame) -> PoseFrame:
        """Write these records into ``frame`` rows (flags = mode words), vectorised."""
        frame.flags[self.numbers] = self.modes
        has_pos = (self.modes & _POSITION) != 0
        has_rot = (self.modes & _ROTATION) != 0
        frame.positions[self.numbers[has_pos]] = self.positions[has_pos]
        frame.rotations[self.numbers[has_rot]] = self.rotations[has_rot]
        return frame


# -- the rules both engines apply before looking at a record ------------------------------


def joints_length(data: BytesLike, num: int) -> int:
    """Bytes after the header, once ``num`` records can fit in them (TRANSFER)."""
    length = len(data) - HEADER_SIZE
    if length < 0:
        raise ProtocolError("runt")
    if num < 0:
        raise ValueError(f"num must not be negative, not {num}")
    if num * MIN_JOINT_RECORD > length:
        raise ProtocolError("num_too_large", f"{num} records cannot fit in {length} bytes")
    return length


def joint_part_length(end: int) -> int:
    """Bytes of the joint part ``data[64:end]`` once it is whole 4-byte slots."""
    length = end - HEADER_SIZE
    if length % SLOT:
        raise ProtocolError("record_past_end", "joint part is not a whole number of records")
    return length


# -- decoding -------------------------------------------------------------------------------


def decode_joints(data: BytesLike, num: int) -> DecodedJoints:
    """Decode ``num`` joint records following the 64-byte header of datagram ``data``.

    Trailing bytes after the records are allowed (extensions old peers ignore).
    """
    length = joints_length(data, num)
    nxt, m = _slot_links(data, HEADER_SIZE, length)
    nodes = _chain(nxt, num)
    if nodes[-1] > m:
        raise ProtocolError("record_past_end", "a joint record runs past the end")
    return _gather(data, HEADER_SIZE + SLOT * nodes[:-1])


def decode_joint_part(data: BytesLike, end: int) -> DecodedJoints:
    """Joint records filling ``data[64:end]`` exactly (TRANSFER_LOG / LOG joint part)."""
    length = joint_part_length(end)
    nxt, m = _slot_links(data, HEADER_SIZE, length)
    nodes = _chain(nxt, m)
    hit = np.flatnonzero(nodes == m)
    if len(hit) == 0:
        raise ProtocolError("record_past_end", "a joint record runs past tsz")
    return _gather(data, HEADER_SIZE + SLOT * nodes[: hit[0]])


def _chain(nxt: np.ndarray, steps: int) -> np.ndarray:
    """Nodes 0, nxt[0], nxt[nxt[0]], ... (steps + 1 of them), by pointer doubling."""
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
    m = length // SLOT
    modes = np.frombuffer(data, "<u2", count=2 * m, offset=start)[::2]
    size = 1 + 3 * (modes & _POSITION) + 4 * ((modes >> 1) & 1)
    nxt = np.empty(m + 2, np.intp)
    nxt[:m] = np.arange(m) + size
    nxt[:m][nxt[:m] > m] = m + 1
    nxt[m:] = m + 1
    return nxt, m


def _gather(data: BytesLike, offsets: np.ndarray) -> DecodedJoints:
    buf = np.frombuffer(data, np.uint8)
    heads = buf[offsets[:, None] + np.arange(SLOT)].view("<u2")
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
    pos_off = offsets[has_pos] + SLOT
    positions[has_pos] = buf[pos_off[:, None] + np.arange(POS_BYTES)].view("<f4")
    rot_off = offsets[has_rot] + SLOT + POS_BYTES * has_pos[has_rot]
    rotations[has_rot] = buf[rot_off[:, None] + np.arange(ROT_BYTES)].view("<f4")
    if not (np.isfinite(positions).all() and np.isfinite(rotations).all()):
        raise ProtocolError("non_finite", "a position or rotation is NaN or infinite")
    return DecodedJoints(numbers, modes.astype(np.uint16), positions, rotations)


# -- encoding -------------------------------------------------------------------------------


class JointEncoder:
    """Writes one frame's joint records into ``buffer[64:]`` (the caller owns the buffer).

    Every joint is laid out as a full 32-byte record in a preallocated structured array,
    and a byte mask keeps the head, position and rotation bytes that the mode calls for
    (``np.compress`` packs them into the output buffer).
    """

    def __init__(self, buffer: bytearray) -> None:
        self._records = np.zeros(JOINT_COUNT, _FULL_RECORD)
        self._records["number"] = np.arange(JOINT_COUNT)
        self._record_bytes = self._records.view(np.uint8).reshape(-1)
        self._keep = np.zeros((JOINT_COUNT, RESERVED_RECORD_SIZE), bool)
        self._modes = np.zeros(JOINT_COUNT, np.uint16)
        self._out = np.frombuffer(buffer, np.uint8)

    def encode(self, frame: PoseFrame, reserved: bool) -> tuple[int, int]:
        """(joint bytes, record count) of ``frame``; ``reserved`` forces joints 30..33."""
        modes = self._modes
        np.bitwise_and(frame.flags, MODE_KEEP, out=modes, casting="unsafe")
        if reserved:
            modes[RESERVED_FIRST:] |= PRESENCE_MASK
        has_pos = (modes & _POSITION) != 0
        has_rot = (modes & _ROTATION) != 0
        rec = self._records
        rec["mode"] = modes
        rec["position"] = frame.positions
        rec["rotation"] = frame.rotations
        keep = self._keep
        keep[:, :SLOT] = (has_pos | has_rot)[:, None]
        keep[:, SLOT : SLOT + POS_BYTES] = has_pos[:, None]
        keep[:, SLOT + POS_BYTES :] = has_rot[:, None]
        joint_bytes = int(np.count_nonzero(keep))
        end = HEADER_SIZE + joint_bytes
        np.compress(keep.reshape(-1), self._record_bytes, out=self._out[HEADER_SIZE:end])
        return joint_bytes, int(np.count_nonzero(has_pos | has_rot))
