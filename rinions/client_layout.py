"""Per-sender memo of the joint-record layout, so repeated layouts decode in a few calls.

A sender's TRANSFERs nearly always carry the same joints with the same mode words, frame
after frame; only the floats change. The first datagram of a layout (and any datagram
that differs) goes through the one codec, :func:`rinions.protocol.decode_joints`, with all
its checks. The layout it found (record offsets, mode words, joint numbers) is kept per
sender. A later datagram of the same length and ``num`` whose record heads are identical
at the same offsets has, by induction over the records, exactly the same structure, so
only its floats need reading and the non-finite check. Nothing here knows the wire
format beyond the record sizes in :mod:`rinions.formats`.

The result is shaped for writing shared memory with as few calls as possible (this runs
for every received datagram, usually with cold caches, where each numpy call costs ~10
µs): the flags word of all 34 joints, and the floats with their indices into one flat
buffer holding a frame's positions then rotations (:data:`ROTATION_BASE`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from math import isfinite

import numpy as np

from rinions import protocol
from rinions.errors import ProtocolError
from rinions.formats import (
    HEADER_SIZE,
    JOINT_COUNT,
    JOINT_HEAD_STRUCT,
    JOINT_POSITION_STRUCT,
    JOINT_ROTATION_STRUCT,
    Flag,
)

_HEAD = JOINT_HEAD_STRUCT.size
_POS = JOINT_POSITION_STRUCT.size
_ROT = JOINT_ROTATION_STRUCT.size
_POSITION = int(Flag.POSITION)
_ROTATION = int(Flag.ROTATION)

#: In the flat frame buffer: positions (34 x 3) first, rotations (34 x 4) from here.
ROTATION_BASE = JOINT_COUNT * 3
FLAT_SIZE = JOINT_COUNT * 7


@dataclass
class JointUpdate:
    """The records of one datagram, ready to scatter into a flat frame buffer."""

    numbers: np.ndarray  #: (n,) SHM joint numbers of the records, in wire order
    flags: np.ndarray  #: (34,) uint16: each record's mode word on its joint, 0 elsewhere
    flag_bytes: bytes  #: the same in native byte order, for a memcpy into a frame
    targets: np.ndarray  #: flat-buffer indices of the floats present, in wire order
    values: np.ndarray | tuple[float, ...]  #: the floats for ``targets``


def _wire_order(has_pos: np.ndarray, has_rot: np.ndarray) -> np.ndarray:
    """(n, 7) mask of the floats present per record: position x y z, rotation x y z w."""
    return np.concatenate((np.repeat(has_pos[:, None], 3, 1), np.repeat(has_rot[:, None], 4, 1)), 1)


def _targets(numbers: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Flat-buffer index of every float present, in wire order (record by record)."""
    position = (3 * numbers)[:, None] + np.arange(3)
    rotation = (ROTATION_BASE + 4 * numbers)[:, None] + np.arange(4)
    full = np.concatenate((position, rotation), axis=1)
    return full[present].astype(np.intp)


def _flags(numbers: np.ndarray, modes: np.ndarray) -> np.ndarray:
    flags = np.zeros(JOINT_COUNT, np.uint16)
    flags[numbers] = modes  # a repeated joint keeps its last record's mode, as written
    return flags


@dataclass
class _Layout:
    length: int
    num: int
    heads: struct.Struct  #: unpacks the (mode, number) words, skipping the floats
    expected: tuple[int, ...]
    floats: struct.Struct  #: unpacks the floats, skipping the heads (wire order)
    update: JointUpdate

    @classmethod
    def of(cls, decoded: protocol.DecodedJoints, length: int, num: int) -> _Layout:
        modes = decoded.modes.astype(np.intp)
        numbers = decoded.numbers.astype(np.intp)
        has_pos = ((modes & _POSITION) != 0).tolist()
        has_rot = ((modes & _ROTATION) != 0).tolist()
        # per record: head, [3 floats], [4 floats]; built once per layout, not per frame
        head_parts, float_parts = ["<"], ["<"]
        for pos, rot in zip(has_pos, has_rot):
            skip = _POS * pos + _ROT * rot
            head_parts.append(f"HH{skip}x")
            float_parts.append(f"{_HEAD}x" + "3f" * pos + "4f" * rot)
        present = _wire_order(np.array(has_pos, bool), np.array(has_rot, bool))
        flags = _flags(numbers, decoded.modes)
        update = JointUpdate(
            numbers=numbers,
            flags=flags,
            flag_bytes=flags.tobytes(),
            targets=_targets(numbers, present),
            values=np.zeros(int(present.sum()), np.float32),
        )
        expected = tuple(np.stack((modes, numbers), axis=1).ravel().tolist())
        return cls(
            length, num, struct.Struct("".join(head_parts)), expected,
            struct.Struct("".join(float_parts)), update,
        )  # fmt: skip


class LayoutMemo:
    """Decodes TRANSFER joint records, remembering each sender's last layout."""

    def __init__(self) -> None:
        self._layouts: dict[bytes, _Layout] = {}
        self.hits = 0
        self.misses = 0

    def decode(self, sender: bytes, data: memoryview, num: int) -> JointUpdate:
        """The records of ``data`` (a whole datagram); raises ProtocolError like the codec.

        The returned update's arrays are reused for the sender's next datagram.
        """
        length = len(data)
        layout = self._layouts.get(sender)
        if (
            layout is not None
            and layout.length == length
            and layout.num == num
            and layout.heads.unpack_from(data, HEADER_SIZE) == layout.expected
        ):
            self.hits += 1
            return self._read_floats(layout, data)
        decoded = protocol.decode_joints(data, num)
        self.misses += 1
        layout = _Layout.of(decoded, length, num)
        self._layouts[sender] = layout
        return self._read_floats(layout, data)

    def forget(self, sender: bytes) -> None:
        self._layouts.pop(sender, None)

    @staticmethod
    def _read_floats(layout: _Layout, data: memoryview) -> JointUpdate:
        """One struct call, no numpy: this runs per datagram, usually with cold caches."""
        values = layout.floats.unpack_from(data, HEADER_SIZE)
        if not isfinite(sum(values)):  # NaN/inf anywhere makes the sum NaN or inf
            raise ProtocolError("non_finite", "a position or rotation is NaN or infinite")
        update = layout.update
        update.values = values
        return update


def update_from_decoded(decoded: protocol.DecodedJoints) -> JointUpdate:
    """A JointUpdate for records the codec decoded some other way (TRANSFER_LOG, LOG)."""
    numbers = decoded.numbers.astype(np.intp)
    has_pos = (decoded.modes & _POSITION) != 0
    has_rot = (decoded.modes & _ROTATION) != 0
    present = _wire_order(has_pos, has_rot)
    values = np.concatenate((decoded.positions, decoded.rotations), axis=1)[present]
    flags = _flags(numbers, decoded.modes)
    return JointUpdate(
        numbers, flags, flags.tobytes(), _targets(numbers, present), values.astype(np.float32)
    )
