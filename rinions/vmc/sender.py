"""``--vmc-out``: our frames to VMC receivers (VSeeFace, VirtualMotionCapture, Warudo,
Unity EVMC4U), sent as a performer sends them.

Each frame is a few OSC bundles, each under :data:`MAX_DATAGRAM` bytes so no datagram is
fragmented: the first starts with ``/VMC/Ext/Root/Pos`` (the root at the origin,
unrotated), then one ``/VMC/Ext/Bone/Pos`` per mapped bone (local position from the SL
skeleton, local rotation in Unity's frame), and the last bundle carries ``/VMC/Ext/OK``
(loaded, calibrated, normal mode, tracking) and ``/VMC/Ext/T`` (our clock), so a receiver
that closes frames on ``/VMC/Ext/T`` has every bone by then.

The bundles are built once with python-osc; a frame then only writes its floats into
them (one numpy assignment per bundle) and sends them on a non-blocking socket: the
capture loop never waits here, and a full send buffer drops the frame (counted).
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Callable

import numpy as np
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder

from rinions.errors import ConfigError
from rinions.formats import JOINT, Flag
from rinions.frame import PoseFrame
from rinions.motion.skeleton import SL_SKELETON
from rinions.vmc.bones import (
    BONE_COUNT,
    BONE_NAMES,
    HIPS,
    rest_offsets_unity,
    sl_to_humanoid,
    sl_to_unity_vector,
)
from rinions.vmc.receiver import ADDR_BONE, ADDR_OK, ADDR_ROOT, ADDR_TIME

MAX_DATAGRAM = 1200  #: bytes; below common path MTUs with room for IP/UDP headers
_PELVIS = JOINT["mPelvis"]
_PELVIS_REST = SL_SKELETON.offsets[_PELVIS]  #: the pelvis above the feet at rest (SL m)
_TRACKING = int(Flag.TRACKING)
_BUNDLE_HEAD = 16  #: "#bundle\0" + time tag
_FLOATS = 28  #: 7 float32 at the end of a Root/Bone message


def _message(address: str, *args: object) -> bytes:
    builder = OscMessageBuilder(address)
    for arg in args:
        kind = {str: "s", int: "i", float: "f"}[type(arg)]
        builder.add_arg(arg, kind)
    return builder.build().dgram


def _bundle(messages: list[bytes]) -> bytes:
    builder = OscBundleBuilder(IMMEDIATELY)
    for m in messages:
        builder.add_content(OscMessage(m))
    return builder.build().dgram


@dataclass
class SenderCounts:
    frames: int = 0
    datagrams: int = 0
    dropped: int = 0  #: send buffer full or no route


class VmcSender:
    """One performer sending to every ``targets`` (host, port); call :meth:`send` per frame."""

    def __init__(
        self,
        targets: Sequence[tuple[str, int]],
        *,
        max_datagram: int = MAX_DATAGRAM,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        try:
            self.targets = [(socket.gethostbyname(host), int(port)) for host, port in targets]
        except OSError as exc:
            raise ConfigError(f"vmc_out: cannot resolve {targets}: {exc}") from None
        self.counts = SenderCounts()
        self._clock = clock
        self._start = clock()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._values = np.zeros((BONE_COUNT, 7), dtype=">f4")
        self._values[:, :3] = rest_offsets_unity()
        self._build(max_datagram)

    def _build(self, limit: int) -> None:
        zero = (0.0,) * 6 + (1.0,)
        messages = [(_message(ADDR_ROOT, "root", *zero), None)]
        messages += [(_message(ADDR_BONE, name, *zero), i) for i, name in enumerate(BONE_NAMES)]
        tail = [_message(ADDR_OK, 1, 3, 0, 1), _message(ADDR_TIME, 0.0)]
        groups: list[list[tuple[bytes, int | None]]] = [[]]
        size = _BUNDLE_HEAD
        for item in messages:
            if groups[-1] and size + 4 + len(item[0]) > limit:
                groups.append([])
                size = _BUNDLE_HEAD
            groups[-1].append(item)
            size += 4 + len(item[0])
        if size + sum(4 + len(m) for m in tail) > limit:
            groups.append([])
        groups[-1] += [(m, None) for m in tail]
        self._buffers: list[bytearray] = []
        self._slots: list[tuple[np.ndarray, np.ndarray]] = []  # (byte indexes, bone rows)
        for group in groups:
            buf = bytearray(_bundle([m for m, _ in group]))
            at, rows, index = _BUNDLE_HEAD, [], []
            for dgram, bone in group:
                end = at + 4 + len(dgram)
                if bone is not None:
                    rows.append(bone)
                    index.append(np.arange(end - _FLOATS, end))
                at = end
            self._buffers.append(buf)
            flat = np.concatenate(index) if index else np.zeros(0, np.intp)
            self._slots.append((flat, np.array(rows, dtype=np.intp)))
        self._lost = bytearray(_bundle([_message(ADDR_OK, 1, 3, 0, 0), tail[1]]))
        last = self._buffers[-1]
        self._time_at = len(last) - 4
        self._tracking_at = len(last) - len(tail[1]) - 8  # OK's last int, before T's size

    def send(self, pose: PoseFrame) -> int:
        """Encode and send one frame to every target; returns the datagrams that went out."""
        values = self._values
        values[:, 3:] = sl_to_humanoid(pose.rotations)
        values[HIPS, :3] = sl_to_unity_vector(pose.positions[_PELVIS] + _PELVIS_REST)
        raw = values.view(np.uint8).reshape(BONE_COUNT, _FLOATS)
        for buf, (index, rows) in zip(self._buffers, self._slots):
            if len(rows):
                np.frombuffer(buf, dtype=np.uint8)[index] = raw[rows].ravel()
        last = self._buffers[-1]
        tracking = 1 if np.any(pose.flags & _TRACKING) else 0
        struct.pack_into(">i", last, self._tracking_at, tracking)
        struct.pack_into(">f", last, self._time_at, self._clock() - self._start)
        sent = 0
        for target in self.targets:
            for buf in self._buffers:
                try:
                    self._sock.sendto(buf, target)
                    sent += 1
                except OSError:  # BlockingIOError (buffer full), no route, port closed
                    self.counts.dropped += 1
        self.counts.frames += 1
        self.counts.datagrams += sent
        return sent

    def lost(self) -> None:
        """No tracked user: tell every target (``/VMC/Ext/OK`` tracking 0, and the time)."""
        struct.pack_into(">f", self._lost, len(self._lost) - 4, self._clock() - self._start)
        for target in self.targets:
            try:
                self._sock.sendto(self._lost, target)
                self.counts.datagrams += 1
            except OSError:
                self.counts.dropped += 1

    def close(self) -> None:
        self._sock.close()
