"""Sans-I/O VMC receiver: OSC datagrams in, the latest humanoid pose and frame marks out.

A performer sends each frame as one or more OSC bundles (or single messages): the root
transform, one ``/VMC/Ext/Bone/Pos`` per bone, ``/VMC/Ext/OK`` (model state) and
``/VMC/Ext/T`` (its clock). A full bone set may span several datagrams, so the state here
keeps the latest value of every bone, and a frame is complete at each ``/VMC/Ext/T``
(sent after the bones by the performers we know); for senders that never send it the
driver takes the latest pose at its own rate (:meth:`VmcState.time_marked`).

Bundles are walked here (their element sizes checked); messages are python-osc's, except
Bone/Pos and Root/Pos in their one canonical layout, which nearly every datagram is made
of and which one ``struct`` call reads about forty times faster (``fast=False`` sends
every message through python-osc; tests check both agree). Nothing a datagram holds may
raise out of :meth:`VmcState.feed`: a datagram whose bundle structure is broken is dropped
whole and counted, a message that does not parse or has the wrong arguments is skipped and
counted, other addresses and unknown bones are ignored (also counted).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np
from pythonosc.osc_message import OscMessage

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
_BUNDLE = b"#bundle\0"
_BUNDLE_HEAD = 16  #: "#bundle\0" and the 8-byte time tag
_SIZE = struct.Struct(">i")
_IDENTITY = (0.0, 0.0, 0.0, 1.0)
_POSE_FLOATS = struct.Struct(">7f")
_BONE_HEAD = b"/VMC/Ext/Bone/Pos\0\0\0,sfffffff\0\0\0"  #: address and type tags, padded
_ROOT_HEAD = b"/VMC/Ext/Root/Pos\0\0\0,sfffffff\0\0\0"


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


def message_spans(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of every message of a datagram, in order, nested bundles flattened.

    Raises ValueError when an element size does not fit its bundle. The sizes are checked
    here because python-osc (1.10) trusts them: a negative one makes its bundle parser
    loop forever.
    """
    if data.startswith(_BUNDLE):
        spans: list[tuple[int, int]] = []
        _walk(data, 0, len(data), 0, spans)
        return spans
    if data[:1] == b"/":
        return [(0, len(data))]
    raise ValueError("neither an OSC message nor a bundle")


def _walk(data: bytes, start: int, end: int, depth: int, spans: list) -> None:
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
        if data.startswith(_BUNDLE, at):
            _walk(data, at, at + size, depth + 1, spans)
        else:
            spans.append((at, at + size))
        at += size


def _fast_pose_message(data: bytes, start: int, end: int) -> tuple[str, list] | None:
    """Bone/Pos or 7-float Root/Pos in their one canonical layout, read with one struct
    call; None for anything else (python-osc then parses it)."""
    if data.startswith(_BONE_HEAD, start):
        address = ADDR_BONE
    elif data.startswith(_ROOT_HEAD, start):
        address = ADDR_ROOT
    else:
        return None
    at = start + len(_BONE_HEAD)
    nul = data.find(b"\0", at, end)
    if nul < 0 or end - ((nul + 4) & ~3) != _POSE_FLOATS.size:
        return None
    try:
        name = data[at:nul].decode("ascii")
    except UnicodeDecodeError:
        return None
    return address, [name, *_POSE_FLOATS.unpack_from(data, end - _POSE_FLOATS.size)]


def _unit(xyzw: list) -> tuple | None:
    """The quaternion normalised, or None when it has no direction."""
    x, y, z, w = xyzw
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not norm > 1e-6 or not math.isfinite(norm):
        return None
    return (x / norm, y / norm, z / norm, w / norm)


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

    def __init__(self, *, fast: bool = True) -> None:
        self.fast = bool(fast)  #: False: every message through python-osc (the reference)
        self.counts = Counts()
        # plain lists while datagrams come in (cheaper per message than numpy rows)
        self._local: list = [_IDENTITY] * BONE_COUNT  #: Unity local rotations
        self._hips_position: tuple = (0.0, 0.0, 0.0)  #: Unity metres, relative to the root
        self._root_position: tuple = (0.0, 0.0, 0.0)
        self._root_rotation: tuple = _IDENTITY
        self.fresh = False  #: bone data arrived since the last take()
        self.loaded: int | None = None  #: /VMC/Ext/OK first value (None: never sent)
        self.tracking_status: int | None = None  #: /VMC/Ext/OK fourth value (V2.7)
        self.sender_time: float | None = None
        self.last_time_mark: float | None = None  #: receive time of the last /VMC/Ext/T
        self.state_note: str | None = None  #: a new unknown model state, to be reported
        self._last_note: str | None = None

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
        data = bytes(data)
        try:
            spans = message_spans(data)
        except Exception:  # the datagram's structure is broken: nothing of it is used
            counts.malformed += 1
            return 0
        marks = 0
        fast = self.fast
        for start, end in spans:
            counts.messages += 1
            try:
                parsed = _fast_pose_message(data, start, end) if fast else None
                if parsed is None:
                    message = OscMessage(data[start:end])  # python-osc: anything it raises
                    parsed = message.address, message.params  # on hostile input counts
                marks += self._apply(parsed[0], parsed[1], now)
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
            rotation = None if numbers is None else _unit(numbers[3:])
            if rotation is None:
                counts.malformed += 1
                return 0
            self._local[index] = rotation
            if index == HIPS:
                self._hips_position = tuple(numbers[:3])
            self.fresh = True
        elif address == ADDR_ROOT:
            numbers = _numbers(values, 1, 7)
            named = bool(values) and type(values[0]) is str and len(values) in (8, 14)
            rotation = None if not named or numbers is None else _unit(numbers[3:])
            if rotation is None:
                counts.malformed += 1
                return 0
            self._root_rotation = rotation
            self._root_position = tuple(numbers[:3])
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
            note = f"/VMC/Ext/OK {' '.join(map(str, values))}"
            if note != self._last_note:  # one report per new value, not one per frame
                self.state_note = self._last_note = note
        self.loaded = values[0]
        self.tracking_status = values[3] if len(values) == 4 else None

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A snapshot of the pose: (local rotations, root rotation, root position, hips
        position), all copies; clears :attr:`fresh`."""
        self.fresh = False
        return (np.array(self._local), np.array(self._root_rotation),
                np.array(self._root_position), np.array(self._hips_position))  # fmt: skip
