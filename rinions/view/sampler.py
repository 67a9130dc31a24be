"""What the browser view draws: shared memory read as the viewer reads it, as JSON messages.

The reading is the viewer's, with ``rinions monitor``'s rules and the same reader
(:class:`rinions.shm.SegmentSet`): index slots scanned as the viewer scans them
(:func:`rinions.monitor.viewer_channels`: slots 0..20, first match wins), the 19 viewer joints,
identity rotation and zero position for a missing segment. It reads into the set's own buffers
(no per-channel objects), so 22 channels at 60 Hz stay cheap. On top it adds the age and update
rate and the client's status figures. The skeleton (names, parents, rest offsets) goes to the
page once, from :data:`SL_SKELETON`, so the page's forward kinematics and Python's share a table.
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rinions import __version__
from rinions.errors import ShmBusy, ShmError
from rinions.formats import (
    CHANNEL_COUNT,
    LAST_NETWORK_CHANNEL,
    VIEWER_JOINT_NUMBERS,
    VIEWER_JOINTS,
    Flag,
)
from rinions.monitor import viewer_channels
from rinions.motion.skeleton import SL_SKELETON
from rinions.view.status import StatusReader, status_path

RATE_WINDOW_S = 2.0  #: the update rate is the changes seen over this window
STATUS_POLL_S = 0.25  #: how often the status file is looked at
_VIEWER = np.array(VIEWER_JOINT_NUMBERS)
_VIEWER_BITS = _VIEWER.astype(np.uint64)
_IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def hello_message(prefix: str) -> dict[str, Any]:
    """The first message to a page: the skeleton and which joints carry data."""
    return {
        "type": "hello",
        "version": __version__,
        "prefix": prefix,
        "skeleton": {
            "names": list(SL_SKELETON.names),
            "parents": [int(p) for p in SL_SKELETON.parents],
            "offsets": [[float(v) for v in o] for o in SL_SKELETON.offsets],
            "order": [int(j) for j in SL_SKELETON.order],
            "root": int(SL_SKELETON.root),
        },
        "viewer_joints": list(VIEWER_JOINT_NUMBERS),
        "viewer_joint_names": list(VIEWER_JOINTS),
    }


def viewer_pose(segments: Any, channel: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """(rotations (19, 4), root position (3,), tracking) of a channel as the viewer applies it:
    identity rotation and zero position where a segment is missing (spec 1.7)."""
    missing = segments.read_into_buffers(channel)
    flags, positions, rotations = segments.read_buffers
    rot = rotations[_VIEWER]  # a copy
    absent = ((missing >> _VIEWER_BITS) & 1).astype(bool) if missing else None
    if absent is not None and absent.any():
        rot[absent] = _IDENTITY
    root = np.zeros(3) if absent is not None and absent[0] else positions[_VIEWER[0]].copy()
    return rot, root, bool(np.any(flags & Flag.TRACKING))


#: Binary pose message: float32 little-endian, [count, then per channel: channel number,
#: root position x y z, the 19 viewer joints' quaternions x y z w] (80 floats per channel).
POSE_FLOATS = 1 + 3 + 4 * len(VIEWER_JOINT_NUMBERS)


@dataclass
class _Track:
    """Per-channel state: the last pose read, when it changed, the changes in the rate window."""

    uuid: str
    visible: bool = True
    tracking: bool = False
    rot: np.ndarray | None = None
    root: np.ndarray | None = None
    key: bytes = b""
    changed_at: float | None = None
    changes: deque = field(default_factory=deque)


@dataclass
class Sampler:
    """Samples one prefix. :meth:`sample` reads; :meth:`poses` is the binary pose message
    (every frame), :meth:`meta` the JSON one (UUIDs, age, rate, status: a few times a second)."""

    prefix: str
    status_file: Any = None  #: Path of the status channel; default :func:`status_path`
    _segments: Any = None
    _tracks: dict[int, _Track] = field(default_factory=dict)
    _status: StatusReader | None = None
    _status_at: float = -1.0
    _now: float = 0.0
    error: str | None = None

    def __post_init__(self) -> None:
        path = status_path(self.prefix) if self.status_file is None else self.status_file
        self._status = StatusReader(path)

    def close(self) -> None:
        if self._segments is not None:
            self._segments.close()
            self._segments = None

    def sample(self, now: float | None = None) -> tuple[int, ...]:
        """Read every channel in use; returns their numbers (a change means meta changed)."""
        now = time.monotonic() if now is None else now
        self._now = now
        if now - self._status_at >= STATUS_POLL_S:
            self._status.poll()
            self._status_at = now
        try:
            if self._segments is None:
                from rinions.shm.segments import SegmentSet

                self._segments = SegmentSet(self.prefix, writable=False, clear=False)
            segments = self._segments
            segments.refresh()
            uuids = segments.index_uuids()
        except ShmError as exc:  # cannot open or read: say so, try again next time
            self.close()
            self.error = str(exc)
            self._tracks.clear()
            return ()
        self.error = None
        visible = viewer_channels(uuids)
        for channel in range(CHANNEL_COUNT):
            uuid = uuids[channel] if channel < len(uuids) else None
            if not uuid:
                self._tracks.pop(channel, None)
                continue
            track = self._tracks.get(channel)
            if track is None or track.uuid != uuid:
                track = self._tracks[channel] = _Track(uuid)
            track.visible = visible.get(uuid.lower()) == channel
            try:
                track.rot, track.root, track.tracking = viewer_pose(segments, channel)
            except ShmBusy:  # a writer was mid-frame on every retry: keep the last good read
                if track.rot is None:
                    del self._tracks[channel]
                continue
            except ShmError:  # e.g. a segment too small for this channel: the viewer sees none
                del self._tracks[channel]
                continue
            key = track.rot.tobytes() + track.root.tobytes()
            if track.key and key != track.key:
                track.changed_at = now
                track.changes.append(now)
            track.key = key
            while track.changes and now - track.changes[0] > RATE_WINDOW_S:
                track.changes.popleft()
        return tuple(self._tracks)

    def poses(self) -> bytes:
        """The binary pose message of the last sample (see :data:`POSE_FLOATS`)."""
        out = np.empty(1 + POSE_FLOATS * len(self._tracks), dtype="<f4")
        out[0] = len(self._tracks)
        for k, (channel, track) in enumerate(self._tracks.items()):
            row = out[1 + k * POSE_FLOATS: 1 + (k + 1) * POSE_FLOATS]
            row[0] = channel
            row[1:4] = track.root
            row[4:] = track.rot.reshape(-1)
        return out.tobytes()

    def meta(self, with_poses: bool = False) -> dict[str, Any]:
        """The JSON message of the last sample; ``with_poses`` adds ``root`` and ``rot``."""
        visible_at = {t.uuid.lower(): ch for ch, t in self._tracks.items() if t.visible}
        now = self._now
        channels = []
        for channel, track in self._tracks.items():
            entry = {
                "channel": channel,
                "uuid": track.uuid,
                "visible": track.visible,
                "hidden": _hidden_reason(channel, track, visible_at),
                "tracking": track.tracking,
                "age_s": None if track.changed_at is None else round(now - track.changed_at, 3),
                "rate_hz": round(len(track.changes) / RATE_WINDOW_S, 1),
                "status": self._status.figures(channel, track.uuid),
            }
            if with_poses:
                entry["root"] = track.root.tolist()
                entry["rot"] = track.rot.reshape(-1).tolist()
            channels.append(entry)
        return {
            "type": "meta",
            "time": time.time(),
            "prefix": self.prefix,
            "running": bool(channels),
            "error": self.error,
            "status_source": {"path": str(self._status.path), "state": self._status.state},
            "channels": channels,
        }

    def frame(self, now: float | None = None) -> dict[str, Any]:
        """:meth:`sample`, then :meth:`meta` with the poses: the whole state as JSON."""
        self.sample(now)
        return self.meta(with_poses=True)


def _hidden_reason(channel: int, track: _Track, visible_at: dict[str, int]) -> str | None:
    """Why the viewer does not show this channel, or None when it does."""
    if track.visible:
        return None
    if channel == LAST_NETWORK_CHANNEL:
        return "not visible to viewers (channel 21: viewers map channels 0-20)"
    first = visible_at.get(track.uuid.lower())
    if first is not None:
        return f"not visible to viewers (the same UUID is in channel {first}, which wins)"
    return "not visible to viewers"


def encode(message: dict[str, Any]) -> str:
    """Compact JSON for the WebSocket (JSON has no NaN: a non-finite value becomes null)."""
    try:
        return json.dumps(message, separators=(",", ":"), allow_nan=False)
    except ValueError:
        return json.dumps(_finite(message), separators=(",", ":"), allow_nan=False)


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value
