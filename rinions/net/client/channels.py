"""Remote animations into their shared-memory channels: allocation, ordering, clearing.

Sans-I/O: the receive loop hands over decoded datagrams and a ``now``; this module decides
what reaches shared memory (spec 1.6 "Network channels", 5.8):

* a UUID gets a network channel on first sight (``SegmentSet.allocate_channel``: 1..20
  first, 21 last); a full table is counted as ``channels_full`` and retried at most once
  per ``retry_full_after`` seconds, never raised;
* only the records present in the datagram are written (the original's "slots not present
  keep their previous values"), through one reusable scratch frame (flags 0 elsewhere);
* a datagram whose minute clock is not newer than the last one written for its UUID
  (duplicate or reordered) is dropped as ``stale``, so a channel never moves backwards.
  Two exceptions keep a sender from being frozen out: a backward jump larger than
  ``resync_ms`` (its clock was reset), or a pause of more than ``resync_after`` seconds
  since its last accepted frame (the 60 s minute clock then says nothing about order).
* a record whose rotation is not near unit length (``ROTATION_LENGTH``) or whose position
  lies beyond ``POSITION_LIMIT`` metres is dropped and counted (``absurd_rotation``,
  ``absurd_position``); the other rotations are normalised, so nothing non-unit reaches the
  viewer (the codec already refuses non-finite values);
* each channel has a playout buffer (:mod:`rinions.net.client.playout`): a frame is
  published on arrival while the buffer says "straight through", else :meth:`tick` publishes
  what the buffer shows, on the playout clock;
* a channel whose sender is silent for ``release_after`` seconds is freed by
  :meth:`expire`, so senders that went away (or junk UUIDs) do not hold the 21 channels.
"""

from __future__ import annotations

import threading
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from rinions.errors import ShmArgumentError, ShmChannelsFull
from rinions.formats import UUID_LENGTH, Flag
from rinions.frame import PoseFrame
from rinions.net.client.playout import ChannelFigures, ChannelPlayout
from rinions.net.codec import DecodedJoints
from rinions.net.minute_clock import minute_delta, minute_elapsed

#: Called after a remote frame was published: (uuid, channel, msec, frame). ``frame`` is a
#: scratch buffer holding only this datagram's joints (flags 0 elsewhere); copy to keep.
FrameObserver = Callable[[str, int, int, PoseFrame], None]

DEFAULT_RESYNC_MS = 5000
DEFAULT_RESYNC_AFTER = 1.0
DEFAULT_RETRY_FULL_AFTER = 1.0
DEFAULT_RELEASE_AFTER = 10.0  #: s of silence after which a remote's channel is freed
ROTATION_LENGTH = (0.5, 2.0)  #: a rotation record's quaternion length must lie within
POSITION_LIMIT = 1000.0  #: m; a position coordinate beyond it drops the record
_ROTATION = int(Flag.ROTATION)
_POSITION = int(Flag.POSITION)


class ChannelStore(Protocol):
    """The part of :class:`rinions.shm.segments.SegmentSet` the client uses."""

    def publish(self, channel: int, frame: PoseFrame) -> int: ...
    def allocate_channel(self, uuid: str, first_frame: PoseFrame | None = None) -> int: ...
    def release_uuid(self, uuid: str) -> int | None: ...
    def clear_network(self) -> None: ...
    def set_local_uuid(self, uuid: str | None) -> None: ...


@dataclass
class _Remote:
    uuid: str
    channel: int
    last_msec: int
    last_accepted: float
    playout: ChannelPlayout


class RemoteChannels:
    """Writes each remote UUID's frames into its own network channel."""

    def __init__(
        self,
        store: ChannelStore,
        drops: Counter,
        *,
        on_frame: FrameObserver | None = None,
        resync_ms: int = DEFAULT_RESYNC_MS,
        resync_after: float = DEFAULT_RESYNC_AFTER,
        retry_full_after: float = DEFAULT_RETRY_FULL_AFTER,
        playout: str | float = "off",
        release_after: float = DEFAULT_RELEASE_AFTER,
    ) -> None:
        self._store = store
        self._drops = drops
        self._on_frame = on_frame
        self._resync_ms = resync_ms
        self._resync_after = resync_after
        self._retry_full_after = retry_full_after
        self._remotes: dict[bytes, _Remote] = {}
        self._refused: dict[bytes, float] = {}  # uuid -> when the full table refused it
        self._scratch = PoseFrame()
        self._shown = PoseFrame()
        self.playout_mode = playout
        self._release_after = release_after
        self._lock = threading.Lock()  # the receive thread, the playout clock, the status

    @property
    def channels_in_use(self) -> int:
        return len(self._remotes)

    def channel_of(self, uuid: bytes | str) -> int | None:
        """The channel of a UUID (any case), or None."""
        remote = self._remotes.get(_key(uuid))
        return None if remote is None else remote.channel

    def write(
        self,
        uuid: bytes,
        msec: int,
        joints: DecodedJoints,
        now: float,
        minute_now: int | None = None,
    ) -> int | None:
        """Take one decoded datagram; returns its channel, or None when it was dropped.

        The scratch frame gets the sane records' mode words on their joints (0 elsewhere)
        and their positions and unit rotations; ``publish`` writes only the slots the final
        mode word of each joint calls for, so a repeated joint ends up as its last record
        says. ``minute_now`` is the minute clock for the delay figure (None: read it).
        """
        with self._lock:
            channel = self._write(uuid, msec, joints, now, minute_now)
        if channel is not None and self._on_frame is not None:
            self._on_frame(self._remotes[_key(uuid)].uuid, channel, msec, self._scratch)
        return channel

    def _write(
        self, uuid: bytes, msec: int, joints: DecodedJoints, now: float, minute_now: int | None
    ) -> int | None:
        key = _key(uuid)
        remote = self._remotes.get(key)
        if remote is not None and not self._is_newer(remote, msec, now):
            self._drops["stale"] += 1
            return None
        keep, rotations = self._sane(joints)
        if not keep.any():
            self._drops["empty"] += 1
            return None
        scratch = self._scratch
        numbers = joints.numbers[keep].astype(np.intp)  # once, not per fancy assignment
        scratch.flags.fill(0)
        scratch.flags[numbers] = joints.modes[keep]
        scratch.positions[numbers] = joints.positions[keep]
        scratch.rotations[numbers] = rotations[keep]
        if remote is None:
            # a new channel gets this frame before its index slot names the UUID
            remote = self._allocate(key, uuid, msec, now, scratch)
            if remote is None:
                return None
        remote.last_msec = msec
        remote.last_accepted = now
        remote.playout.push(now, msec, scratch, float(minute_elapsed(msec, minute_now)))
        if not remote.playout.update(now):
            self._store.publish(remote.channel, scratch)
        return remote.channel

    def _sane(self, joints: DecodedJoints) -> tuple[np.ndarray, np.ndarray]:
        """Which records may reach shared memory (drops counted), and unit rotations."""
        modes = joints.modes.astype(np.int64)
        rotations = np.asarray(joints.rotations, np.float64)
        length = np.sqrt(np.sum(rotations * rotations, axis=1))
        low, high = ROTATION_LENGTH
        writes_rotation = (modes & _ROTATION) != 0
        bad_rotation = writes_rotation & ~((length >= low) & (length <= high))
        far = ~np.all(np.abs(np.asarray(joints.positions)) <= POSITION_LIMIT, axis=1)
        bad_position = ((modes & _POSITION) != 0) & far & ~bad_rotation
        if bad_rotation.any():
            self._drops["absurd_rotation"] += int(bad_rotation.sum())
        if bad_position.any():
            self._drops["absurd_position"] += int(bad_position.sum())
        scale = np.where(writes_rotation & ~bad_rotation, length, 1.0)
        return ~(bad_rotation | bad_position), rotations / scale[:, None]

    def tick(self, now: float) -> int:
        """The playout clock: publish every buffered channel as shown at ``now``; how many."""
        written = 0
        with self._lock:
            for remote in self._remotes.values():
                if remote.playout.update(now) and remote.playout.frame_at(now, self._shown):
                    self._store.publish(remote.channel, self._shown)
                    written += 1
        return written

    def expire(self, now: float) -> int:
        """Free the channels whose sender was silent over ``release_after`` s; how many."""
        if self._release_after <= 0:
            return 0
        with self._lock:
            silent = [
                key
                for key, remote in self._remotes.items()
                if now - remote.last_accepted > self._release_after
            ]
            for key in silent:
                self._release(key)
        if silent:
            self._drops["idle_released"] += len(silent)
        return len(silent)

    def figures(self) -> dict[int, tuple[str, ChannelFigures, bool]]:
        """Per channel: (uuid, playout figures, buffering), a snapshot."""
        with self._lock:
            return {
                r.channel: (r.uuid, r.playout.figures(), r.playout.buffering)
                for r in self._remotes.values()
            }

    def delete(self, uuid: bytes) -> int | None:
        """A DELETE for ``uuid``: clear its slot and channel; returns the channel cleared."""
        with self._lock:
            key = _key(uuid)
            self._refused.pop(key, None)
            if key in self._remotes:
                return self._release(key)
            text = _text(uuid)
            return None if text is None else self._release_text(text)

    def _release(self, key: bytes) -> int | None:
        return self._release_text(self._remotes.pop(key).uuid)

    def _release_text(self, text: str) -> int | None:
        try:
            return self._store.release_uuid(text)
        except ShmArgumentError:
            return None

    def clear(self) -> None:
        """Forget every remote and clear network slots and channels 1..21."""
        with self._lock:
            self._remotes.clear()
            self._refused.clear()
            self._store.clear_network()

    def _is_newer(self, remote: _Remote, msec: int, now: float) -> bool:
        step = minute_delta(msec, remote.last_msec)
        if step > 0:
            return True
        return step < -self._resync_ms or now - remote.last_accepted > self._resync_after

    def _allocate(
        self, key: bytes, uuid: bytes, msec: int, now: float, first_frame: PoseFrame
    ) -> _Remote | None:
        refused_at = self._refused.get(key)
        if refused_at is not None and now - refused_at < self._retry_full_after:
            self._drops["channels_full"] += 1
            return None
        text = _text(uuid)
        if text is None:
            self._drops["bad_uuid"] += 1
            return None
        try:
            channel = self._store.allocate_channel(text, first_frame)
        except ShmChannelsFull:
            self._refused[key] = now
            self._drops["channels_full"] += 1
            return None
        except ShmArgumentError:
            self._drops["bad_uuid"] += 1
            return None
        self._refused.pop(key, None)
        remote = _Remote(text, channel, msec, now, ChannelPlayout(self.playout_mode))
        self._remotes[key] = remote
        return remote


def _key(uuid: bytes | str) -> bytes:
    raw = uuid.encode("latin-1") if isinstance(uuid, str) else uuid
    return raw.lower()


def _text(uuid: bytes) -> str | None:
    """The UUID as text when it is printable ASCII of the UUID length, else None."""
    try:
        text = uuid.decode("ascii")
    except UnicodeDecodeError:
        return None
    return text if len(text) == UUID_LENGTH and text.isprintable() else None


__all__ = ["ChannelStore", "FrameObserver", "RemoteChannels"]
