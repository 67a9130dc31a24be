"""Round trip through two real processes: ``--vmc-out`` of one into ``--driver vmc`` of another.

The first plays the demo motion into its shared memory and sends it as VMC; the second
receives it (rotation smoothing off, no fps cap) into its own shared memory. Every frame
the second shows must be one the first showed, within 1e-4 for every joint the first
gives a rotation (OSC carries 32-bit floats). The demo plays at a quarter speed, so the
first one's channel 0, sampled every millisecond or so, is seen in each of its frames
even on a busy machine.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from test_e2e import free_udp_ports, monitor, spawn, stop
from test_e2e import wait_for as wait_for_process

from rinions.errors import ShmError
from rinions.formats import Flag
from rinions.shm.segments import SegmentSet

TOLERANCE = 1e-4


def _open(prefix: str) -> SegmentSet | None:
    try:
        return SegmentSet(prefix, writable=False, clear=False)
    except ShmError:
        return None


def _read(segments: SegmentSet):
    try:
        frame = segments.read_channel(0)
    except ShmError:  # busy: the writer was mid-frame every retry
        return None
    return frame if frame.flags.any() else None


def _live(prefix: str) -> bool:
    return any(c["channel"] == 0 for c in monitor(prefix)["channels"])


def _error(a: np.ndarray, b: np.ndarray) -> float:
    """Largest component difference, each joint's quaternion sign aligned."""
    sign = np.where(np.sum(a * b, axis=1) < 0, -1.0, 1.0)[:, None]
    return float(np.max(np.abs(a - sign * b)))


@pytest.mark.slow
def test_vmc_out_into_the_vmc_driver_reproduces_the_rotations(tmp_path, shm_prefix):
    (port,) = free_udp_ports(1)
    sender_log, receiver_log = tmp_path / "sender.log", tmp_path / "receiver.log"
    logs = [sender_log, receiver_log]
    a, b = shm_prefix + "out", shm_prefix + "in"
    receiver = spawn(
        "run", "--driver", "vmc", "--driver-option", f"port={port}", "--driver-option",
        "bind=127.0.0.1", "--rotation-smoothing", "none", "--fps", "0", "--quiet",
        "--seconds", "90", prefix=b, log=receiver_log,
    )  # fmt: skip
    sender = spawn(
        "run", "--driver", "demo", "--driver-option", "speed=0.25", "--vmc-out",
        f"127.0.0.1:{port}", "--quiet", "--seconds", "90", prefix=a, log=sender_log,
    )  # fmt: skip
    out_shm = in_shm = None
    try:
        # open the segments only once both write frames (not while they are being made)
        wait_for_process(lambda: _live(b), 40, "frames in the receiver", logs)
        out_shm, in_shm = _open(a), _open(b)
        history: list = []  # every distinct frame the sender showed
        received: list = []  # every distinct frame the receiver showed
        deadline = time.monotonic() + 8.0
        while time.monotonic() < deadline:  # only reads here: the loop must stay fast
            sent = _read(out_shm)
            if sent is not None and (
                not history or not np.array_equal(sent.rotations, history[-1].rotations)
            ):
                history.append(sent)
            got = _read(in_shm)
            if got is not None and len(history) >= 2 and (  # (older frames may predate it)
                not received or not np.array_equal(got.rotations, received[-1].rotations)
            ):
                received.append(got)
            time.sleep(0.0005)
    finally:
        for segments in (out_shm, in_shm):
            if segments is not None:
                segments.close()
        assert stop(sender) == 0, sender_log.read_text()
        assert stop(receiver) == 0, receiver_log.read_text()
    errors = []
    for got in received:
        rotated = [(s.flags & Flag.ROTATION) != 0 for s in history]
        assert all(np.all(got.flags[m] & Flag.ROTATION) for m in rotated)  # every joint came
        errors.append(min(_error(s.rotations[m], got.rotations[m])
                          for s, m in zip(history, rotated)))  # fmt: skip
    errors_array = np.array(errors)
    matched = errors_array <= TOLERANCE
    assert len(errors) >= 40, f"only {len(errors)} frames arrived in 8 s"
    # a sender frame replaced within one poll (the test process stalled by the machine's load)
    # cannot be known: such frames are forgiven up to 1 in 20; a rule error misses them all
    assert (~matched).sum() <= max(1, len(errors) // 20), f"unmatched {np.sort(errors_array)[-5:]}"
    assert errors_array[matched].max() <= TOLERANCE
