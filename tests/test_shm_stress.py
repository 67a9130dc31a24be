"""Torn-read protection: a writer publishing flat out, readers never see half a frame."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from rinions.errors import ShmBusy
from rinions.shm.segments import SegmentSet

READS = 200_000

WRITER = """
import sys, time
import numpy as np
from rinions.frame import PoseFrame
from rinions.shm.segments import SegmentSet
shm = SegmentSet(sys.argv[1])
frame = PoseFrame()
frame.flags[:] = 3
print("ready", flush=True)
n = 0
deadline = time.monotonic() + float(sys.argv[2])
while time.monotonic() < deadline:
    n += 1
    frame.positions.fill(n)     # every value of frame n carries n
    frame.rotations.fill(n)
    shm.publish(1, frame)
shm.close()
print(n, flush=True)
"""


def test_no_torn_frames_under_a_flat_out_writer(shm_prefix: str) -> None:
    writer = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(WRITER), shm_prefix, "120"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert writer.stdout.readline().strip() == "ready"
        reader = SegmentSet(shm_prefix, writable=False)
        torn = busy = whole = 0
        seen = set()
        try:
            while whole < READS:
                try:
                    reader.read_into_buffers(1)
                except ShmBusy:
                    busy += 1
                    continue
                _, positions, rotations = reader.read_buffers  # no copy per read
                n = positions[0, 0]
                if not ((positions == n).all() and (rotations == n).all()):
                    torn += 1
                whole += 1
                if whole % 1000 == 0:
                    seen.add(n)
        finally:
            reader.close()
        assert torn == 0
        assert len(seen) > 50, "the writer must really be moving while we read"
        assert busy < READS  # bounded retries report busy, they never spin forever
    finally:
        writer.terminate()
        writer.wait(timeout=30)


@pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="platform: reads /dev/shm directly"
)
def test_unprotected_reads_do_tear(shm_prefix: str) -> None:
    """Control experiment: without the seqlock the same race is visible (the test can fail)."""
    writer = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(WRITER), shm_prefix, "60"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert writer.stdout.readline().strip() == "ready"
        import mmap
        from pathlib import Path

        views = []
        for name in ("mPelvis", "Avatar"):
            with open(Path("/dev/shm") / (shm_prefix + name), "rb") as fh:
                views.append(mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ))
        torn = 0
        deadline = time.monotonic() + 20
        while torn == 0 and time.monotonic() < deadline:
            first = np.frombuffer(views[0], np.float64, 1, 64 + 8)[0]
            last = np.frombuffer(views[1], np.float64, 1, 64 + 8)[0]
            torn += first != last
        for v in views:
            v.close()
        assert torn > 0
    finally:
        writer.terminate()
        writer.wait(timeout=30)
