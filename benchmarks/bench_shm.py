"""Shared-memory publish/read: the C core from Python vs a pure-Python mmap + struct version.

Both write the same bytes (flags, joint number, position, rotation of the 19 viewer joints,
and the seqlock bumps) into the same segments, side by side in one run, so the ratio is
meaningful on a noisy machine. Run: ``python benchmarks/bench_shm.py`` (Linux: /dev/shm).
"""

from __future__ import annotations

import argparse
import mmap
import os
import statistics
import struct
import time
from pathlib import Path

import numpy as np

from rinions.formats import (
    JOINT_COUNT,
    PRESENCE_MASK,
    RECORD_SIZE,
    SEGMENT_NAMES,
    VIEWER_JOINT_NUMBERS,
    Flag,
)
from rinions.frame import PoseFrame
from rinions.shm.segments import SegmentSet

HEAD = struct.Struct("<HH")
SEQ = struct.Struct("<I")
VEC3 = struct.Struct("<3d")
VEC4 = struct.Struct("<4d")
RECORD = struct.Struct("<HHHH7d")
POSITION, ROTATION = int(Flag.POSITION), int(Flag.ROTATION)


class PurePythonWriter:
    """The same publish written with mmap + struct, one joint at a time."""

    def __init__(self, prefix: str) -> None:
        self.maps = []
        for name in SEGMENT_NAMES:
            with open(Path("/dev/shm") / (prefix + name), "r+b") as fh:
                self.maps.append(mmap.mmap(fh.fileno(), 0))

    def publish(self, channel: int, frame: PoseFrame) -> None:
        base = channel * RECORD_SIZE
        pelvis = self.maps[0]
        seq = SEQ.unpack_from(pelvis, base + 4)[0]
        SEQ.pack_into(pelvis, base + 4, seq + 1)
        flags = frame.flags.tolist()
        positions, rotations = frame.positions.tolist(), frame.rotations.tolist()
        for j in range(JOINT_COUNT):
            f = flags[j]
            if not f & PRESENCE_MASK:
                continue
            seg = self.maps[j]
            HEAD.pack_into(seg, base, f, j)
            if f & POSITION:
                VEC3.pack_into(seg, base + 8, *positions[j])
            if f & ROTATION:
                VEC4.pack_into(seg, base + 32, *rotations[j])
        SEQ.pack_into(pelvis, base + 4, seq + 2)

    def read_channel(self, channel: int) -> list[tuple]:
        base = channel * RECORD_SIZE
        pelvis = self.maps[0]
        while True:
            s1 = SEQ.unpack_from(pelvis, base + 4)[0]
            if s1 & 1:
                continue
            records = [RECORD.unpack_from(seg, base) for seg in self.maps]
            if SEQ.unpack_from(pelvis, base + 4)[0] == s1:
                return records

    def close(self) -> None:
        for m in self.maps:
            m.close()


def per_call(fn, calls: int, repeats: int) -> tuple[float, float]:
    """(median, best) seconds per call over `repeats` batches of `calls` calls."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls)
    return statistics.median(samples), min(samples)


def viewer_frame() -> PoseFrame:
    frame = PoseFrame()
    joints = np.array(VIEWER_JOINT_NUMBERS)
    frame.flags[joints] = Flag.ROTATION | Flag.TRACKING
    frame.flags[0] |= Flag.POSITION
    rng = np.random.default_rng(1)
    frame.rotations[:] = rng.normal(size=(JOINT_COUNT, 4))
    frame.rotations /= np.linalg.norm(frame.rotations, axis=1, keepdims=True)
    frame.positions[0] = (0.1, 0.2, 1.0)
    return frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--calls", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    prefix = f"bench{os.getpid()}_"
    frame = viewer_frame()
    with SegmentSet(prefix) as shm:
        pure = PurePythonWriter(prefix)
        try:
            rows = [
                (
                    "publish 19-joint frame",
                    lambda: shm.publish(0, frame),
                    lambda: pure.publish(0, frame),
                ),
                (
                    "consistent channel read",
                    lambda: shm.read_into_buffers(0),
                    lambda: pure.read_channel(0),
                ),
                (
                    "channel read -> PoseFrame",
                    lambda: shm.read_channel(0, frame_out),
                    lambda: pure.read_channel(0),
                ),
            ]
            frame_out = PoseFrame()
            print(f"{'operation':28} {'C core median':>14} {'pure Python':>12} {'speed-up':>9}")
            for name, fast, slow in rows:
                fast_med, _ = per_call(fast, args.calls, args.repeats)
                slow_med, _ = per_call(slow, args.calls // 4, args.repeats)
                print(
                    f"{name:28} {fast_med * 1e6:11.2f} us {slow_med * 1e6:9.2f} us "
                    f"{slow_med / fast_med:8.1f}x"
                )
            assert shm.read_channel(0).flags[0] == frame.flags[0]
        finally:
            pure.close()
    print("target: publish < 3 us median and >= 5x the pure-Python writer")


if __name__ == "__main__":
    main()
