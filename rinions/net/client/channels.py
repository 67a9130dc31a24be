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
* a *deferred* channel (:meth:`RemoteChannels.set_deferred`) is ordered and observed the
  same way, but the playout buffer publishes it, on its own clock.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from rinions.errors import ShmArgumentError, ShmChannelsFull
from rinions.formats import UUID_LENGTH
from rinions.frame import PoseFrame
from rinions.net.codec import DecodedJoints
from rinions.net.minute_clock import minute_delta

#: Called after a remote frame was published: (uuid, channel, msec, frame). ``frame`` is a
#: scratch buffer holding only this datagram's joints (flags 0 elsewhere); copy to keep.
FrameObserver = Callable[[str, int, int, PoseFrame], None]

DEFAULT_RESYNC_MS = 5000
DEFAULT_RESYNC_AFTER = 1.0
DEFAULT_RETRY_FULL_AFTER = 1.0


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
        self._deferred: set[int] = set()

    @property
    def channels_in_use(self) -> int:
        return len(self._remotes)

    def channel_of(self, uuid: bytes | str) -> int | None:
        """The channel of a UUID (any case), or None."""
        remote = self._remotes.get(_key(uuid))
        return None if remote is None else remote.channel

    def write(self, uuid: bytes, msec: int, joints: DecodedJoints, now: float) -> int | None:
        """Publish one decoded datagram; returns its channel, or None when it was dropped.

        The scratch frame gets the records' mode words on their joints (0 elsewhere) and
        their positions and rotations; ``publish`` writes only the slots the final mode word
        of each joint calls for, so a repeated joint ends up as its last record says.
        """
        key = _key(uuid)
        remote = self._remotes.get(key)
        if remote is not None and not self._is_newer(remote, msec, now):
            self._drops["stale"] += 1
            return None
        scratch = self._scratch
        numbers = joints.numbers.astype(np.intp)  # once, not per fancy assignment
        scratch.flags.fill(0)
        scratch.flags[numbers] = joints.modes
        scratch.positions[numbers] = joints.positions
        scratch.rotations[numbers] = joints.rotations
        if remote is None:
            # a new channel gets this frame before its index slot names the UUID
            remote = self._allocate(key, uuid, msec, now, scratch)
            if remote is None:
                return None
        remote.last_msec = msec
        remote.last_accepted = now
        if remote.channel not in self._deferred:
            self._store.publish(remote.channel, scratch)
        if self._on_frame is not None:
            self._on_frame(remote.uuid, remote.channel, msec, scratch)
        return remote.channel

    def set_deferred(self, channel: int, on: bool) -> None:
        """A deferred channel's frames are ordered and observed but not published: the
        playout buffer (:mod:`rinions.net.client.playout_publisher`) publishes them."""
        if on:
            self._deferred.add(int(channel))
        else:
            self._deferred.discard(int(channel))

    def delete(self, uuid: bytes) -> int | None:
        """A DELETE for ``uuid``: clear its slot and channel; returns the channel cleared."""
        key = _key(uuid)
        self._refused.pop(key, None)
        remote = self._remotes.pop(key, None)
        text = remote.uuid if remote is not None else _text(uuid)
        if text is None:
            return None
        try:
            return self._store.release_uuid(text)
        except ShmArgumentError:
            return None

    def clear(self) -> None:
        """Forget every remote and clear network slots and channels 1..21."""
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
        remote = _Remote(text, channel, msec, now)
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
