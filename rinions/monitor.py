"""``rinions monitor``: what the patched viewer would read from shared memory, live.

For every index slot in use it shows the UUID, the channel the viewer resolves for it
(slots 0..20 scanned in order, first match wins; channel 21 and shadowed duplicates are
invisible to it), which of the 19 viewer joints carry data, the root position, head and
arm angles, and how long ago the channel last changed. Shared memory holds no time stamp,
so the age is what the monitor itself observed: ``--once`` watches for a short window and
reports ``null`` when nothing changed within it.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rinions.errors import ShmBusy, ShmError
from rinions.formats import (
    CHANNEL_COUNT,
    JOINT,
    PRESENCE_MASK,
    SEGMENT_NAMES,
    VIEWER_CHANNEL_COUNT,
    VIEWER_JOINT_NUMBERS,
    Flag,
)

VIEWER_JOINT_INDEX = np.array(VIEWER_JOINT_NUMBERS)
#: Joints whose rotation angle the monitor reports (head and arms).
ANGLE_JOINTS = ("mNeck", "mHead", "mShoulderLeft", "mElbowLeft", "mShoulderRight", "mElbowRight")
_ANGLE_INDEX = np.array([JOINT[n] for n in ANGLE_JOINTS])


def rotation_angles_deg(quats: np.ndarray) -> np.ndarray:
    """Rotation angle of each (x, y, z, w) quaternion in degrees; 0 for the zero quaternion."""
    vec = np.linalg.norm(quats[..., :3], axis=-1)
    return np.degrees(2.0 * np.arctan2(vec, np.abs(quats[..., 3])))


def roll_pitch_yaw_deg(q: np.ndarray) -> tuple[float, float, float]:
    """Roll (about +x forward), pitch (+y left), yaw (+z up) of one quaternion, degrees."""
    norm = float(np.linalg.norm(q))
    if norm == 0.0:
        return 0.0, 0.0, 0.0
    x, y, z, w = q / norm
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return tuple(round(float(np.degrees(a)), 2) for a in (roll, pitch, yaw))


@dataclass
class ChannelView:
    """One channel in use, as the viewer would see it."""

    channel: int
    uuid: str
    viewer_visible: bool
    live_joints: list[str]
    tracking: bool
    root_position: list[float]
    head_roll_pitch_yaw: tuple[float, float, float]
    angles_deg: dict[str, float]
    rotations: dict[str, list[float]]
    age_s: float | None = None

    def as_dict(self) -> dict:
        return {
            "channel": self.channel,
            "uuid": self.uuid,
            "viewer_visible": self.viewer_visible,
            "live_joints": self.live_joints,
            "tracking": self.tracking,
            "root_position": self.root_position,
            "head_roll_pitch_yaw": list(self.head_roll_pitch_yaw),
            "angles_deg": self.angles_deg,
            "rotations": self.rotations,
            "age_s": self.age_s,
        }


def viewer_channels(uuids: list[str | None]) -> dict[str, int]:
    """UUID (lower case) -> the channel the viewer resolves: first of slots 0..20."""
    chosen: dict[str, int] = {}
    for channel, uuid in enumerate(uuids[:VIEWER_CHANNEL_COUNT]):
        if uuid:
            chosen.setdefault(uuid.lower(), channel)
    return chosen


@dataclass
class Monitor:
    """Samples a prefix's segments; remembers when each channel last changed."""

    prefix: str | None = None
    #: the reader (a read-only SegmentSet of ``prefix``, opened on first use when None)
    segments: Any = None
    _last: dict[int, bytes] = field(default_factory=dict)
    _changed_at: dict[int, float] = field(default_factory=dict)
    _views: dict[int, ChannelView] = field(default_factory=dict)

    def _open(self) -> Any:
        if self.segments is None:
            from rinions.shm.segments import SegmentSet

            self.segments = SegmentSet(self.prefix, writable=False, clear=False)
        return self.segments

    def close(self) -> None:
        if self.segments is not None:
            self.segments.close()
            self.segments = None

    def sample(self, now: float | None = None) -> list[ChannelView]:
        """Read every channel in use once, as the viewer would."""
        now = time.monotonic() if now is None else now
        segments = self._open()
        segments.refresh()
        uuids = segments.index_uuids()
        visible = viewer_channels(uuids)
        views = []
        for channel in range(min(CHANNEL_COUNT, len(uuids))):
            uuid = uuids[channel]
            if not uuid:
                self._last.pop(channel, None)
                self._changed_at.pop(channel, None)
                self._views.pop(channel, None)
                continue
            try:
                snap = segments.snapshot(channel)
            except ShmBusy:  # a writer was mid-frame on every retry: show the last good read
                if channel in self._views:
                    views.append(self._views[channel])
                continue
            frame = snap.frame
            fingerprint = b"".join(
                a.tobytes() for a in (frame.rotations, frame.positions, frame.flags)
            )
            if channel in self._last and self._last[channel] != fingerprint:
                self._changed_at[channel] = now
            self._last[channel] = fingerprint
            changed = self._changed_at.get(channel)
            view = _view(
                channel,
                uuid,
                visible.get(uuid.lower()) == channel,
                snap,
                None if changed is None else round(now - changed, 3),
            )
            self._views[channel] = view
            views.append(view)
        return views

    def watch(self, window: float, step: float = 0.01) -> list[ChannelView]:
        """Sample for ``window`` seconds and return the last sample (ages filled in)."""
        deadline = time.monotonic() + window
        views = self.sample()
        while time.monotonic() < deadline:
            time.sleep(step)
            views = self.sample()
        return views


def _view(channel: int, uuid: str, visible: bool, snap: Any, age: float | None) -> ChannelView:
    frame = snap.frame
    rotations = frame.rotations[VIEWER_JOINT_INDEX].copy()
    positions = frame.positions[VIEWER_JOINT_INDEX].copy()
    missing = snap.missing[VIEWER_JOINT_INDEX]
    rotations[missing] = (0.0, 0.0, 0.0, 1.0)  # the viewer's fallback for missing segments
    positions[missing] = 0.0
    flags = frame.flags[VIEWER_JOINT_INDEX]
    live = ((flags & PRESENCE_MASK) != 0) & (np.linalg.norm(rotations, axis=1) > 0) & ~missing
    angles = rotation_angles_deg(frame.rotations[_ANGLE_INDEX])
    return ChannelView(
        channel=channel,
        uuid=uuid,
        viewer_visible=visible,
        live_joints=[SEGMENT_NAMES[j] for j, ok in zip(VIEWER_JOINT_NUMBERS, live) if ok],
        tracking=bool(np.any(frame.flags & Flag.TRACKING)),
        root_position=[round(float(v), 4) for v in positions[0]],
        head_roll_pitch_yaw=roll_pitch_yaw_deg(frame.rotations[JOINT["mHead"]]),
        angles_deg={n: round(float(a), 2) for n, a in zip(ANGLE_JOINTS, angles)},
        rotations={
            SEGMENT_NAMES[j]: [round(float(v), 6) for v in q]
            for j, q in zip(VIEWER_JOINT_NUMBERS, rotations)
        },
        age_s=age,
    )


def network_figures(prefix: str | None) -> dict | None:
    """What the network client writing this shared memory measured (its status file:
    delay, jitter, loss, playout delay, latency histogram per remote channel), or None."""
    from rinions.net.client.status_file import read_status
    from rinions.shm.segments import default_prefix

    return read_status(default_prefix() if prefix is None else prefix)


def _net_of(network: dict | None, view: ChannelView) -> dict | None:
    for record in (network or {}).get("channels", ()):
        if record.get("channel") == view.channel and record.get("uuid") == view.uuid:
            return record
    return None


def snapshot_dict(prefix: str | None, views: list[ChannelView]) -> dict:
    from rinions.shm.segments import default_prefix

    network = network_figures(prefix)
    channels = []
    for v in views:
        record = v.as_dict()
        record["net"] = _net_of(network, v)  # with the latency histogram; None: not remote
        channels.append(record)
    return {
        "prefix": default_prefix() if prefix is None else prefix,
        "time": time.time(),
        "channels": channels,
        "network": None if network is None else {
            k: network.get(k)
            for k in ("uuid", "group", "state", "error", "playout", "rtt_ms", "note")
        },
    }  # fmt: skip


#: Shown under the table when an age is "-": what it means and what it does not.
AGE_NOTE = (
    "age -: no change seen since the monitor started watching. Shared memory carries "
    "no time stamp, so a writer that repeats the same pose (a still pose at 30 fps) "
    "looks the same as one that stopped."
)


def format_text(views: list[ChannelView], network: dict | None = None) -> str:
    """Plain-text table of the channels in use (``network``: the client's status file)."""
    lines = []
    state = (network or {}).get("state")
    if state not in (None, "joined"):  # e.g. "taken": someone else holds our UUID
        error = (network or {}).get("error")
        lines.append(f"network: {state}" + (f" ({error})" if error else ""))
    if not views:
        return "\n".join([*lines, "no channel in use (nothing is writing to this shared memory)"])
    unchanged = False
    for v in views:
        unchanged = unchanged or v.age_s is None
        age = "-" if v.age_s is None else f"{v.age_s:.2f}s"
        seen = "" if v.viewer_visible else " (not visible to the viewer)"
        roll, pitch, yaw = v.head_roll_pitch_yaw
        a = v.angles_deg
        lines.append(
            f"ch {v.channel:2d} {v.uuid}{seen} age {age} joints {len(v.live_joints)}/19 "
            f"{'tracking' if v.tracking else 'not tracking'}\n"
            f"      root {v.root_position}  head r/p/y {roll:.0f}/{pitch:.0f}/{yaw:.0f}  "
            f"arms L {a['mShoulderLeft']:.0f}/{a['mElbowLeft']:.0f} "
            f"R {a['mShoulderRight']:.0f}/{a['mElbowRight']:.0f} deg"
        )
        net = _net_of(network, v)
        if net is not None:
            delay = "-" if net.get("delay_ms") is None else f"{net['delay_ms']:.0f} ms"
            lines.append(
                f"      net delay {delay} (minute clock) jitter {net['jitter_ms']:.1f} ms "
                f"loss {100 * net['loss']:.1f}% playout {net['playout_ms']:.0f} ms"
            )
    if unchanged:
        lines.append(AGE_NOTE)
    return "\n".join(lines)


def run(
    *,
    prefix: str | None = None,
    once: bool = False,
    as_json: bool = False,
    interval: float = 0.5,
    window: float = 0.3,
) -> int:
    """The ``rinions monitor`` command."""
    monitor = Monitor(prefix)
    try:
        if once:
            try:
                views = monitor.watch(window)
            except ShmError as exc:
                print(f"rinions: error: {exc}", file=sys.stderr)
                return 1
            out = snapshot_dict(prefix, views)
            print(json.dumps(out) if as_json else format_text(views, network_figures(prefix)))
            return 0
        return _live(monitor, prefix, as_json, interval)
    finally:
        monitor.close()


def _live(monitor: Monitor, prefix: str | None, as_json: bool, interval: float) -> int:
    use_rich = not as_json and sys.stdout.isatty()
    try:
        if use_rich:
            from rich.live import Live
            from rich.text import Text

            with Live("", auto_refresh=False) as live:
                while True:
                    text = format_text(monitor.sample(), network_figures(prefix))
                    live.update(Text(text), refresh=True)
                    time.sleep(interval)
        while True:
            views = monitor.sample()
            if as_json:
                text = json.dumps(snapshot_dict(prefix, views))
            else:
                text = format_text(views, network_figures(prefix))
            print(text, flush=True)
            time.sleep(interval)
    except KeyboardInterrupt:
        return 0
