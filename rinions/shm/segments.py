"""Python API over the C shared-memory core: the segments the patched viewer reads.

``SegmentSet`` opens the whole set (34 joint segments + ``AnimationIndex``) as the writer
or as a reader; ``ViewerReader`` reads it exactly as the patched viewer does. Frames go in
and out as ``PoseFrame`` numpy arrays; each call crosses into C once (no per-joint Python
loops). The layout and the seqlock extension are described in ``rinions/formats.py``.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from rinions import _native
from rinions.errors import (
    ShmArgumentError,
    ShmBusy,
    ShmChannelsFull,
    ShmError,
)
from rinions.formats import (
    CHANNEL_COUNT,
    FIRST_NETWORK_CHANNEL,
    JOINT_COUNT,
    LAST_NETWORK_CHANNEL,
    UUID_LENGTH,
    VIEWER_CHANNEL_COUNT,
    VIEWER_JOINT_NUMBERS,
)
from rinions.frame import PoseFrame

PREFIX_ENV = "RINIONS_SHM_PREFIX"
_JOINT_BITS = np.arange(JOINT_COUNT, dtype=np.uint64)


def default_prefix() -> str:
    """The segment-name prefix from ``$RINIONS_SHM_PREFIX``; empty is what the viewer opens."""
    return os.environ.get(PREFIX_ENV, "")


def _raise_for(code: int, what: str, os_error: int = 0) -> None:
    """Turn an RJ_* code into the matching exception."""
    _, lib = _native.require("shm")
    text = _native.ffi.string(lib.rj_strerror(code)).decode()
    message = f"{what}: {text}"
    if code == lib.RJ_ESYS and os_error:
        message += f" ({os.strerror(os_error) if os.name != 'nt' else os_error})"
    if code == lib.RJ_EBUSY:
        raise ShmBusy(message, code)
    if code == lib.RJ_EFULL:
        raise ShmChannelsFull(message, code)
    if code in (lib.RJ_EINVAL, lib.RJ_EJOINT, lib.RJ_ECHANNEL, lib.RJ_EUUID):
        raise ShmArgumentError(message, code)
    raise ShmError(message, code)


def _uuid_bytes(uuid: str) -> bytes:
    """Check and encode a 36-character animation UUID."""
    if not isinstance(uuid, str) or len(uuid) != UUID_LENGTH or not uuid.isascii():
        raise ShmArgumentError(f"animation UUID must be {UUID_LENGTH} ASCII characters: {uuid!r}")
    return uuid.encode("ascii")


def _check_channel(channel: int) -> None:
    if not 0 <= channel < CHANNEL_COUNT:
        raise ShmArgumentError(f"channel {channel} outside 0..{CHANNEL_COUNT - 1}")


@dataclass
class ChannelSnapshot:
    """One consistent read of a channel, with the record fields the viewer ignores."""

    frame: PoseFrame
    numbers: np.ndarray  #: (34,) uint16, the second u16 of each record
    missing: np.ndarray  #: (34,) bool, segment absent or too small for this channel


class SegmentSet:
    """All 35 segments of one name prefix, opened for writing (one writer) or reading."""

    def __init__(
        self,
        prefix: str | None = None,
        *,
        writable: bool = True,
        keep: bool = False,
        clear: bool = True,
    ) -> None:
        ffi, lib = _native.require("shm")
        self._ffi, self._lib = ffi, lib
        self.prefix = default_prefix() if prefix is None else prefix
        self.writable = writable
        flags = lib.RJ_OPEN_WRITE if writable else lib.RJ_OPEN_READ
        if keep:
            flags |= lib.RJ_OPEN_KEEP
        if not clear:
            flags |= lib.RJ_OPEN_NOCLEAR
        out = ffi.new("rj_set **")
        rc = lib.rj_open(out, self.prefix.encode("ascii"), flags)
        if rc != 0:
            _raise_for(rc, f"cannot open shared memory (prefix {self.prefix!r})", ffi.errno)
        self._set: Any = out[0]
        # reusable read buffers: reads allocate nothing per call
        self._r_flags = np.zeros(JOINT_COUNT, np.uint16)
        self._r_numbers = np.zeros(JOINT_COUNT, np.uint16)
        self._r_pos = np.zeros((JOINT_COUNT, 3))
        self._r_rot = np.zeros((JOINT_COUNT, 4))
        self._r_missing = ffi.new("uint64_t *")
        self._r_ptrs = (
            ffi.from_buffer("uint16_t[]", self._r_flags),
            ffi.from_buffer("uint16_t[]", self._r_numbers),
            ffi.from_buffer("double[]", self._r_pos),
            ffi.from_buffer("double[]", self._r_rot),
        )
        self._uuid_buf = ffi.new("char[]", UUID_LENGTH + 1)
        self._publish_cache: tuple[Any, ...] | None = None

    # -- lifecycle -------------------------------------------------------------------
    def close(self) -> None:
        """Zero-fill (writer), unmap and unlink what this set created, unless kept."""
        if self._set is not None:
            self._lib.rj_close(self._set)
            self._set = None

    def __enter__(self) -> SegmentSet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # last resort; close() is the normal path
        with contextlib.suppress(Exception):
            self.close()

    @property
    def _handle(self) -> Any:
        if self._set is None:
            raise ShmError("shared-memory set is closed")
        return self._set

    def _check(self, rc: int, what: str) -> int:
        if rc < 0:
            _raise_for(rc, what, self._lib.rj_os_error(self._set))
        return rc

    def refresh(self) -> int:
        """Reader: map segments that appeared and remap ones whose writer went away."""
        return self._lib.rj_refresh(self._handle)

    @property
    def channel_count(self) -> int:
        """Channels usable in every segment (22, or 21 when a viewer created them)."""
        return self._lib.rj_channel_count(self._handle)

    def segment_size(self, segment: int) -> int:
        """Mapped bytes of joint segment 0..33 or of the index (34); 0 when absent."""
        return int(self._lib.rj_segment_size(self._handle, segment))

    # -- records ---------------------------------------------------------------------
    def publish(self, channel: int, frame: PoseFrame) -> int:
        """Write a whole frame into ``channel`` in one seqlocked call.

        Joints whose flags carry POSITION/ROTATION are written (flags, joint number and the
        present slots); other records keep their values. Returns records written.
        """
        rc = self._lib.rj_publish(self._handle, channel, *self._frame_pointers(frame))
        return self._check(rc, f"publish to channel {channel}")

    def _frame_pointers(self, frame: PoseFrame) -> tuple[Any, Any, Any]:
        """C pointers to the frame's arrays, cached while the caller reuses its buffers."""
        cache = self._publish_cache
        flags, positions, rotations = frame.flags, frame.positions, frame.rotations
        hit = cache is not None and cache[0] is flags and cache[1] is positions
        if hit and cache[2] is rotations:
            return cache[3]
        ffi = self._ffi
        flags = _checked_array(flags, np.uint16, (JOINT_COUNT,), "flags")
        positions = _checked_array(positions, np.float64, (JOINT_COUNT, 3), "positions")
        rotations = _checked_array(rotations, np.float64, (JOINT_COUNT, 4), "rotations")
        pointers = (
            ffi.from_buffer("uint16_t[]", flags),
            ffi.from_buffer("double[]", positions),
            ffi.from_buffer("double[]", rotations),
        )
        if flags is frame.flags and positions is frame.positions and rotations is frame.rotations:
            # the caller reuses its PoseFrame buffers (the pipeline does): keep the pointers
            self._publish_cache = (flags, positions, rotations, pointers)
        return pointers

    def write_record(
        self,
        channel: int,
        joint: int,
        flags: int,
        position: np.ndarray | None = None,
        rotation: np.ndarray | None = None,
        number: int | None = None,
    ) -> None:
        """Write one whole record (zeros where a slot is not given)."""
        rec = self._ffi.new("rj_record *")
        rec.flags = flags
        rec.number = joint if number is None else number
        if position is not None:
            rec.position = [float(v) for v in np.asarray(position, float).reshape(3)]
        if rotation is not None:
            rec.rotation = [float(v) for v in np.asarray(rotation, float).reshape(4)]
        self._check(
            self._lib.rj_write_record(self._handle, channel, joint, rec),
            f"write joint {joint} of channel {channel}",
        )

    def clear_channel(self, channel: int) -> None:
        self._check(self._lib.rj_clear_channel(self._handle, channel), f"clear channel {channel}")

    def read_record(self, channel: int, joint: int) -> tuple[int, int, np.ndarray, np.ndarray]:
        """(flags, number, position (3,), rotation (4,)) of one record, read consistently."""
        rec = self._ffi.new("rj_record *")
        self._check(
            self._lib.rj_read_record(self._handle, channel, joint, rec),
            f"read joint {joint} of channel {channel}",
        )
        return rec.flags, rec.number, np.array(list(rec.position)), np.array(list(rec.rotation))

    def read_channel(self, channel: int, out: PoseFrame | None = None) -> PoseFrame:
        """A consistent copy of the whole channel; raises ShmBusy after bounded retries."""
        self.read_into_buffers(channel)
        if out is None:
            return PoseFrame(self._r_rot.copy(), self._r_pos.copy(), self._r_flags.copy())
        out.rotations[...] = self._r_rot
        out.positions[...] = self._r_pos
        out.flags[...] = self._r_flags
        return out

    def snapshot(self, channel: int) -> ChannelSnapshot:
        """read_channel plus the joint-number words and which segments are missing."""
        missing = self.read_into_buffers(channel)
        frame = PoseFrame(self._r_rot.copy(), self._r_pos.copy(), self._r_flags.copy())
        bits = ((missing >> _JOINT_BITS) & 1).astype(bool)
        return ChannelSnapshot(frame, self._r_numbers.copy(), bits)

    @property
    def read_buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The (flags, positions, rotations) arrays :meth:`read_into_buffers` fills (read-only
        views, overwritten by the next read): a reader at frame rate allocates nothing."""
        views = (self._r_flags.view(), self._r_pos.view(), self._r_rot.view())
        for view in views:
            view.flags.writeable = False
        return views

    def read_into_buffers(self, channel: int) -> int:
        """Read into the set's own buffers (no allocation; see :attr:`read_buffers`); returns the
        missing-segment bits."""
        rc = self._lib.rj_read_channel_arrays(self._handle, channel, *self._r_ptrs, self._r_missing)
        self._check(rc, f"read channel {channel}")
        return int(self._r_missing[0])

    # -- index -----------------------------------------------------------------------
    def set_local_uuid(self, uuid: str | None) -> None:
        """Index slot 0: the local animation UUID (None clears it)."""
        self.set_uuid(0, uuid)

    def set_uuid(self, channel: int, uuid: str | None) -> None:
        arg = self._ffi.NULL if uuid is None else _uuid_bytes(uuid)
        self._check(self._lib.rj_set_uuid(self._handle, channel, arg), f"set index slot {channel}")

    def uuid_at(self, channel: int) -> str | None:
        """The UUID in index slot ``channel``, or None when the slot is empty."""
        _check_channel(channel)
        rc = self._lib.rj_get_uuid(self._handle, channel, self._uuid_buf)
        if rc < 0:
            if rc in (self._lib.RJ_ENOSPACE, self._lib.RJ_ENOSEGMENT):
                return None
            self._check(rc, f"read index slot {channel}")
        return self._ffi.string(self._uuid_buf).decode("ascii", "replace") if rc == 1 else None

    def index_uuids(self) -> list[str | None]:
        """One entry per channel: its UUID or None."""
        return [self.uuid_at(ch) for ch in range(CHANNEL_COUNT)]

    def find_channel(
        self, uuid: str, first: int = FIRST_NETWORK_CHANNEL, last: int = LAST_NETWORK_CHANNEL
    ) -> int | None:
        """The channel whose slot holds ``uuid`` (case-insensitive), searching first..last."""
        rc = self._lib.rj_find_channel(self._handle, _uuid_bytes(uuid), first, last)
        if rc == self._lib.RJ_ENOTFOUND:
            return None
        return self._check(rc, "find channel")

    def allocate_channel(self, uuid: str, first_frame: PoseFrame | None = None) -> int:
        """The UUID's network channel: existing, else the first free of 1..20, else 21.

        With ``first_frame`` a new channel holds that frame before its index slot names
        the UUID, so the viewer never finds the UUID with an empty (all-zero) channel.
        """
        if first_frame is None:
            rc = self._lib.rj_allocate_channel(self._handle, _uuid_bytes(uuid))
        else:
            rc = self._lib.rj_allocate_channel_with(
                self._handle, _uuid_bytes(uuid), *self._frame_pointers(first_frame)
            )
        return self._check(rc, f"allocate a channel for {uuid}")

    def release_uuid(self, uuid: str) -> int | None:
        """Clear the UUID's network slot and that channel's records; the channel or None."""
        rc = self._lib.rj_release_uuid(self._handle, _uuid_bytes(uuid))
        if rc == self._lib.RJ_ENOTFOUND:
            return None
        return self._check(rc, f"release {uuid}")

    def clear_network(self) -> None:
        """Clear index slots 1..21 and channels 1..21 (leaving the network)."""
        self._check(self._lib.rj_clear_network(self._handle), "clear network channels")

    def clear_all(self) -> None:
        self._check(self._lib.rj_clear_all(self._handle), "clear all segments")


def _checked_array(a: Any, dtype: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """C-contiguous array of the right dtype and shape (converted only when needed)."""
    arr = np.ascontiguousarray(a, dtype=dtype)
    if arr.shape != shape:
        raise ShmArgumentError(f"{name} must have shape {shape}, not {arr.shape}")
    return arr


@dataclass
class ViewerPose:
    """What the patched viewer applies for one animation UUID (spec 1.7)."""

    channel: int
    joints: tuple[int, ...]  #: SHM joint numbers, the 19 the viewer knows
    rotations: np.ndarray  #: (19, 4) x y z w; identity where the segment is missing
    positions: np.ndarray  #: (19, 3); zero where the segment is missing
    flags: np.ndarray  #: (19,) uint16 (the viewer ignores them; shown for monitoring)


class ViewerReader:
    """Reads shared memory the way the patched viewer does.

    Each read looks the UUID up in index slots 0..20 (first match wins, so local data beat
    a network echo), then takes the 19 viewer joints of that channel; a missing segment
    gives identity rotation and zero position. Missing segments are retried on each read.
    """

    def __init__(self, prefix: str | None = None) -> None:
        self._set = SegmentSet(prefix, writable=False)

    def close(self) -> None:
        self._set.close()

    def __enter__(self) -> ViewerReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def segments(self) -> SegmentSet:
        return self._set

    def read(self, uuid: str) -> ViewerPose | None:
        """The pose the viewer would apply for ``uuid``, or None (external mode off)."""
        self._set.refresh()
        channel = self._set.find_channel(uuid, 0, VIEWER_CHANNEL_COUNT - 1)
        if channel is None:
            return None
        snap = self._set.snapshot(channel)
        joints = np.array(VIEWER_JOINT_NUMBERS)
        rotations = snap.frame.rotations[joints]
        positions = snap.frame.positions[joints]
        missing = snap.missing[joints]
        rotations[missing] = (0.0, 0.0, 0.0, 1.0)
        positions[missing] = 0.0
        return ViewerPose(
            channel, VIEWER_JOINT_NUMBERS, rotations, positions, snap.frame.flags[joints]
        )
