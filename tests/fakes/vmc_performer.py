"""A VMC performer as the real ones send (VirtualMotionCapture, XR Animator, VSeeFace).

OSC is encoded here by hand with ``struct`` (not python-osc, which the code under test
uses), so the tests check our parsing against an independent encoder. Per frame, in
order: ``/VMC/Ext/Root/Pos`` (v2.1: with MR scale and offset), every humanoid bone as
``/VMC/Ext/Bone/Pos`` including finger bones we do not map, blend shapes
(``/VMC/Ext/Blend/Val`` ... ``/VMC/Ext/Blend/Apply``), then ``/VMC/Ext/OK`` (V2.7: four
ints) and ``/VMC/Ext/T``; spread over several bundles of ``bones_per_bundle`` messages,
as performers split frames that do not fit one datagram. ``bundled=False`` sends every
message as its own datagram; ``time_marks=False`` leaves out ``/VMC/Ext/T`` (senders
that do not send it). Rates: 60 frames per second by default, as the performers do.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterable, Mapping, Sequence

#: HumanBodyBones a VRM avatar has, fingers included (a performer sends them all).
HUMANOID_BONES = (
    "Hips", "Spine", "Chest", "UpperChest", "Neck", "Head", "LeftEye", "RightEye", "Jaw",
    "LeftShoulder", "LeftUpperArm", "LeftLowerArm", "LeftHand",
    "RightShoulder", "RightUpperArm", "RightLowerArm", "RightHand",
    "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "LeftToes",
    "RightUpperLeg", "RightLowerLeg", "RightFoot", "RightToes",
    "LeftThumbProximal", "LeftThumbIntermediate", "LeftThumbDistal",
    "LeftIndexProximal", "LeftIndexIntermediate", "LeftIndexDistal",
    "RightThumbProximal", "RightThumbIntermediate", "RightThumbDistal",
    "RightIndexProximal", "RightIndexIntermediate", "RightIndexDistal",
)  # fmt: skip
BLEND_SHAPES = ("Joy", "Angry", "Blink", "A")
IDENTITY = (0.0, 0.0, 0.0, 1.0)


def osc_string(text: str) -> bytes:
    raw = text.encode() + b"\0"
    return raw + b"\0" * (-len(raw) % 4)


def osc_message(address: str, *args: object) -> bytes:
    """One OSC message: s (str), i (int), f (float), each argument typed by its Python type."""
    tags, payload = ",", b""
    for arg in args:
        if isinstance(arg, str):
            tags, payload = tags + "s", payload + osc_string(arg)
        elif isinstance(arg, int):
            tags, payload = tags + "i", payload + struct.pack(">i", arg)
        else:
            tags, payload = tags + "f", payload + struct.pack(">f", float(arg))
    return osc_string(address) + osc_string(tags) + payload


def osc_bundle(messages: Iterable[bytes], timetag: int = 1) -> bytes:
    out = b"#bundle\0" + struct.pack(">Q", timetag)
    for m in messages:
        out += struct.pack(">i", len(m)) + m
    return out


def bone_message(name: str, rotation: Sequence[float], position=(0.0, 0.0, 0.0)) -> bytes:
    return osc_message("/VMC/Ext/Bone/Pos", name, *position, *rotation)


def frame_messages(
    bones: Mapping[str, Sequence[float]],
    t: float,
    *,
    root_rotation: Sequence[float] = IDENTITY,
    root_position: Sequence[float] = (0.0, 0.0, 0.0),
    hips_position: Sequence[float] = (0.0, 0.95, 0.0),
    ok: Sequence[int] = (1, 3, 0, 1),
    time_marks: bool = True,
) -> list[bytes]:
    """The messages of one frame; bones missing from ``bones`` are sent as identity."""
    out = [osc_message("/VMC/Ext/Root/Pos", "root", *root_position, *root_rotation,
                       1.0, 1.0, 1.0, 0.0, 0.0, 0.0)]  # fmt: skip
    for name in HUMANOID_BONES:
        position = hips_position if name == "Hips" else (0.0, 0.1, 0.0)
        out.append(bone_message(name, bones.get(name, IDENTITY), position))
    out += [osc_message("/VMC/Ext/Blend/Val", name, 0.0) for name in BLEND_SHAPES]
    out.append(osc_message("/VMC/Ext/Blend/Apply"))
    out.append(osc_message("/VMC/Ext/OK", *ok))
    if time_marks:
        out.append(osc_message("/VMC/Ext/T", float(t)))
    return out


def frame_datagrams(
    bones: Mapping[str, Sequence[float]],
    t: float,
    *,
    bundled: bool = True,
    bones_per_bundle: int = 12,
    **options,
) -> list[bytes]:
    """One frame as the datagrams a performer sends (several bundles, or bare messages)."""
    messages = frame_messages(bones, t, **options)
    if not bundled:
        return messages
    n = bones_per_bundle
    return [osc_bundle(messages[i : i + n]) for i in range(0, len(messages), n)]


class Performer:
    """Sends frames from ``pose_at(t) -> {bone: xyzw}`` to ``address`` at ``rate`` fps."""

    def __init__(self, address: tuple[str, int], pose_at, *, rate: float = 60.0, **frame_options):
        self.address = address
        self.pose_at = pose_at
        self.rate = rate
        self.frame_options = frame_options
        self.sent: list[tuple[float, float]] = []  #: (sender time, monotonic at send)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def send_frame(self, t: float) -> None:
        for datagram in frame_datagrams(self.pose_at(t), t, **self.frame_options):
            self.sock.sendto(datagram, self.address)
        self.sent.append((t, time.monotonic()))

    def _run(self) -> None:
        start = time.monotonic()
        k = 0
        while not self._stop.is_set():
            self.send_frame(k / self.rate)
            k += 1
            delay = start + k / self.rate - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def __enter__(self) -> Performer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()
