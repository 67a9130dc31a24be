"""Sans-I/O VMC receiver: OSC datagrams in, the latest humanoid pose and frame marks out.

A performer sends each frame as one or more OSC bundles (or single messages): the root
transform, one ``/VMC/Ext/Bone/Pos`` per bone, ``/VMC/Ext/OK`` (model state) and
``/VMC/Ext/T`` (its clock). A full bone set may span several datagrams, so the state here
keeps the latest value of every bone, and a frame is complete at each ``/VMC/Ext/T``
(sent after the bones by the performers we know); for senders that never send it the
driver takes the latest pose at its own rate (:meth:`VmcState.time_marked`).

Parsing is python-osc's. Nothing a datagram holds may raise out of :meth:`VmcState.feed`:
a datagram that does not parse is dropped whole and counted, a known message with the
wrong arguments is skipped and counted, other addresses and unknown bones are ignored
(also counted).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage

from rinions.motion import quat
from rinions.vmc.bones import BONE_COUNT, BONE_INDEX, HIPS

ADDR_ROOT = "/VMC/Ext/Root/Pos"
ADDR_BONE = "/VMC/Ext/Bone/Pos"
ADDR_OK = "/VMC/Ext/OK"
ADDR_TIME = "/VMC/Ext/T"
#: Seconds without a /VMC/Ext/T after which the sender counts as one that does not send it.
TIME_MARK_TIMEOUT = 1.0
#: Known values of /VMC/Ext/OK: loaded, calibration state, calibration mode, tracking.
OK_RANGES = ((0, 1), (0, 3), (0, 2), (0, 1))
MAX_NESTING = 8  #: bundles inside bundles; performers nest none or one
_BUNDLE_HEAD = 16  #: "#bundle\0" and the 8-byte time tag
_SIZE = struct.Struct(">i")


@dataclass
class Counts:
    """What the receiver saw; malformed and unknown_state are the ones to report."""

    datagrams: int = 0
    messages: int = 0
    frames: int = 0  #: /VMC/Ext/T marks
    malformed: int = 0  #: datagrams that did not parse + known messages with bad arguments
    ignored: int = 0  #: other addresses (blend shapes, devices, ...)
    unknown_bones: int = 0  #: Bone/Pos for bones we do not map (fingers, Jaw, ...)
    unknown_state: int = 0  #: /VMC/Ext/OK with values the protocol does not define


def check_bundle(data: bytes) -> None:
    """Raise ValueError unless every bundle element size fits its bundle.

    python-osc (1.10) trusts these sizes: a negative one makes its parser loop forever, so
    they are checked here, without recursion, before it sees the datagram.
    """
    spans = [(0, len(data), 0)]
    while spans:
        start, end, depth = spans.pop()
        if depth > MAX_NESTING:
            raise ValueError("bundles nested too deep")
        at = start + _BUNDLE_HEAD
        if at > end:
            raise ValueError("bundle without a time tag")
        while at < end:
            if at + 4 > end:
                raise ValueError("bundle element size cut off")
            (size,) = _SIZE.unpack_from(data, at)
            at += 4
            if size <= 0 or size % 4 or at + size > end:
                raise ValueError(f"bundle element size {size} does not fit")
            if data[at : at + 8] == b"#bundle\0":
                spans.append((at, at + size, depth + 1))
            at += size


def _messages(data: bytes) -> Iterator[OscMessage]:
    """Every message of a datagram in order, nested bundles flattened (python-osc parses)."""
    if OscBundle.dgram_is_bundle(data):
        check_bundle(data)
        stack = [iter(OscBundle(data))]
        while stack:
            item = next(stack[-1], None)
            if item is None:
                stack.pop()
            elif isinstance(item, OscBundle):
                stack.append(iter(item))
            else:
                yield item
    elif OscMessage.dgram_is_message(data):
        yield OscMessage(data)
    else:
        raise ValueError("neither an OSC message nor a bundle")


def _numbers(values: list, start: int, count: int) -> list[float] | None:
    """``count`` finite numbers from ``values[start:]`` (ints or floats, not booleans)."""
    out = values[start : start + count]
    if len(out) != count:
        return None
    for v in out:
        if type(v) not in (float, int) or not math.isfinite(v):
            return None
    return out


class VmcState:
    """The latest pose a performer sent, and what it says about itself."""

    def __init__(self) -> None:
        self.counts = Counts()
        self.local = np.tile(quat.identity(1), (BONE_COUNT, 1))  #: Unity local rotations
        self.hips_position = np.zeros(3)  #: Unity metres, relative to the root
        self.root_position = np.zeros(3)
        self.root_rotation = quat.identity()
        self.fresh = False  #: bone data arrived since the last take()
        self.loaded: int | None = None  #: /VMC/Ext/OK first value (None: never sent)
        self.tracking_status: int | None = None  #: /VMC/Ext/OK fourth value (V2.7)
        self.sender_time: float | None = None
        self.last_time_mark: float | None = None  #: receive time of the last /VMC/Ext/T
        self.state_note: str | None = None  #: the latest unknown model state, for a report

    @property
    def lost(self) -> bool:
        """The sender says it has no avatar loaded or has lost tracking."""
        return self.loaded == 0 or self.tracking_status == 0

    def time_marked(self, now: float) -> bool:
        """Does this sender mark frames with /VMC/Ext/T (seen within the last second)?"""
        last = self.last_time_mark
        return last is not None and now - last <= TIME_MARK_TIMEOUT

    def feed(self, data: bytes | memoryview, now: float) -> int:
        """One datagram; returns how many frames it completed (its /VMC/Ext/T marks)."""
        counts = self.counts
        counts.datagrams += 1
        try:
            messages = list(_messages(bytes(data)))
        except Exception:  # python-osc raises several kinds on hostile input: all count
            counts.malformed += 1
            return 0
        marks = 0
        for message in messages:
            counts.messages += 1
            try:
                marks += self._apply(message.address, message.params, now)
            except Exception:
                counts.malformed += 1
        return marks

    def _apply(self, address: str, values: list, now: float) -> int:
        counts = self.counts
        if address == ADDR_BONE:
            if not values or type(values[0]) is not str:
                counts.malformed += 1
                return 0
            index = BONE_INDEX.get(values[0])
            if index is None:
                counts.unknown_bones += 1
                return 0
            numbers = _numbers(values, 1, 7)
            if numbers is None or not self._set_rotation(self.local[index], numbers[3:]):
                counts.malformed += 1
                return 0
            if index == HIPS:
                self.hips_position[:] = numbers[:3]
            self.fresh = True
        elif address == ADDR_ROOT:
            numbers = _numbers(values, 1, 7)
            named = bool(values) and type(values[0]) is str and len(values) in (8, 14)
            if not named or numbers is None or not self._set_rotation(
                self.root_rotation, numbers[3:]
            ):
                counts.malformed += 1
                return 0
            self.root_position[:] = numbers[:3]
            self.fresh = True
        elif address == ADDR_TIME:
            numbers = _numbers(values, 0, 1)
            if numbers is None or len(values) != 1:
                counts.malformed += 1
                return 0
            self.sender_time = float(numbers[0])
            self.last_time_mark = now
            counts.frames += 1
            return 1
        elif address == ADDR_OK:
            self._model_state(values)
        else:
            counts.ignored += 1
        return 0

    def _model_state(self, values: list) -> None:
        if len(values) not in (1, 3, 4) or any(type(v) is not int for v in values):
            self.counts.malformed += 1
            return
        unknown = [v for v, (lo, hi) in zip(values, OK_RANGES) if not lo <= v <= hi]
        if unknown:
            self.counts.unknown_state += 1
            self.state_note = f"/VMC/Ext/OK {' '.join(map(str, values))}"
        self.loaded = values[0]
        self.tracking_status = values[3] if len(values) == 4 else None

    @staticmethod
    def _set_rotation(target: np.ndarray, xyzw: list[float]) -> bool:
        norm = math.sqrt(sum(v * v for v in xyzw))
        if not norm > 1e-6:
            return False
        target[:] = [v / norm for v in xyzw]
        return True

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A snapshot of the pose: (local rotations, root rotation, root position, hips
        position), all copies; clears :attr:`fresh`."""
        self.fresh = False
        return (self.local.copy(), self.root_rotation.copy(), self.root_position.copy(),
                self.hips_position.copy())  # fmt: skip
