"""What the browser view draws: shared memory read as the viewer reads it, as JSON messages.

The reading is :class:`rinions.monitor.Monitor`'s (the same reader as ``rinions monitor``): the
index scanned as the viewer scans it, the 19 viewer joints, identity rotation and zero position for
a missing segment. On top it adds the update rate and the client's status figures. The skeleton
(names, parents, rest offsets) goes to the page once, from :data:`SL_SKELETON`, so the page's
forward kinematics and Python's use the same table.
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from rinions import __version__
from rinions.errors import ShmError
from rinions.formats import LAST_NETWORK_CHANNEL, VIEWER_JOINT_NUMBERS, VIEWER_JOINTS
from rinions.monitor import Monitor
from rinions.motion.skeleton import SL_SKELETON
from rinions.view.status import StatusReader, status_path

RATE_WINDOW_S = 2.0  #: the update rate is the changes seen over this window
STATUS_POLL_S = 0.25  #: how often the status file is looked at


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


@dataclass
class _Track:
    """Per-channel change history: the update rate."""

    last: tuple | None = None
    changes: deque = field(default_factory=deque)


@dataclass
class Sampler:
    """Samples one prefix; each :meth:`frame` is one message for every page."""

    prefix: str
    status_file: Any = None  #: Path of the status channel; default :func:`status_path`
    _monitor: Monitor | None = None
    _tracks: dict[int, _Track] = field(default_factory=dict)
    _status: StatusReader | None = None
    _status_at: float = -1.0
    error: str | None = None

    def __post_init__(self) -> None:
        path = status_path(self.prefix) if self.status_file is None else self.status_file
        self._status = StatusReader(path)

    def close(self) -> None:
        if self._monitor is not None:
            self._monitor.close()
            self._monitor = None

    def frame(self, now: float | None = None) -> dict[str, Any]:
        """One read of every channel in use, as a ``frame`` message."""
        now = time.monotonic() if now is None else now
        views = self._sample(now)
        if now - self._status_at >= STATUS_POLL_S:
            self._status.poll()
            self._status_at = now
        visible_at = {v.uuid.lower(): v.channel for v in views if v.viewer_visible}
        channels = []
        for view in views:
            rot = [v for name in VIEWER_JOINTS for v in view.rotations[name]]
            track = self._tracks.setdefault(view.channel, _Track())
            key = (tuple(view.root_position), tuple(rot))
            if track.last is not None and key != track.last:
                track.changes.append(now)
            track.last = key
            while track.changes and now - track.changes[0] > RATE_WINDOW_S:
                track.changes.popleft()
            channels.append({
                "channel": view.channel,
                "uuid": view.uuid,
                "visible": view.viewer_visible,
                "hidden": _hidden_reason(view, visible_at),
                "tracking": view.tracking,
                "live_joints": len(view.live_joints),
                "age_s": view.age_s,
                "rate_hz": round(len(track.changes) / RATE_WINDOW_S, 1),
                "root": view.root_position,
                "rot": rot,
                "status": self._status.figures(view.channel, view.uuid),
            })
        in_use = {c["channel"] for c in channels}
        for gone in set(self._tracks) - in_use:
            del self._tracks[gone]
        return {
            "type": "frame",
            "time": time.time(),
            "prefix": self.prefix,
            "running": bool(channels),
            "error": self.error,
            "status_source": {"path": str(self._status.path), "state": self._status.state},
            "channels": channels,
        }

    def _sample(self, now: float) -> list:
        try:
            if self._monitor is None:
                self._monitor = Monitor(self.prefix)
            views = self._monitor.sample(now)
        except ShmError as exc:  # cannot open or read: say so, try again next time
            self.close()
            self.error = str(exc)
            return []
        self.error = None
        return views


def _hidden_reason(view: Any, visible_at: dict[str, int]) -> str | None:
    """Why the viewer does not show this channel, or None when it does."""
    if view.viewer_visible:
        return None
    if view.channel == LAST_NETWORK_CHANNEL:
        return "not visible to viewers (channel 21: viewers map channels 0-20)"
    first = visible_at.get(view.uuid.lower())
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
