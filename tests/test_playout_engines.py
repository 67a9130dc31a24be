"""The playout buffer over both receive engines: same rule, same shared memory.

Each engine keeps one playout buffer per remote channel (Python: ChannelPlayout; C: net_rx.c
with playout.c) and publishes on arrival or on the playout clock (``tick``). Driven here with
explicit times, the two must leave the same values in shared memory at every tick, and
``off`` must be today's write-on-arrival.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from client_support import make_uuid, transfer
from conftest import require_c

from rinions.formats import JOINT_COUNT
from rinions.frame import PoseFrame
from rinions.net import codec as protocol
from rinions.net.client.channels import RemoteChannels
from rinions.shm.segments import SegmentSet

FPS = 30.0


def _engine(name: str, shm: SegmentSet, mode):
    if name == "python":
        return RemoteChannels(shm, Counter(), playout=mode)
    require_c("client")
    from rinions.net.client.channels_native import NativeRemoteChannels

    return NativeRemoteChannels(shm, Counter(), playout=mode)


def _run(name: str, prefix: str, mode, arrivals: np.ndarray) -> list[np.ndarray]:
    """Frames n through engine ``name`` at arrivals[n]; shm read of channel at each tick."""
    shm = SegmentSet(prefix)
    try:
        engine = _engine(name, shm, mode)
        uuid = make_uuid(7).encode()
        order = list(np.argsort(arrivals, kind="stable"))
        reads = []
        out = PoseFrame()
        t, end = 0.0, float(arrivals.max()) + 0.5
        while t < end:
            while order and arrivals[order[0]] <= t:
                n = int(order.pop(0))
                datagram = transfer(uuid.decode(), int(n * 33), n * 0.01)
                _, joints, _ = protocol.decode_packet(datagram)
                engine.write(uuid, int(n * 33), joints, float(arrivals[n]), minute_now=0)
            engine.tick(t)
            channel = engine.channel_of(uuid)
            if channel is not None:
                shm.read_channel(channel, out)
                reads.append(np.concatenate([out.rotations.ravel(), out.positions.ravel()]))
            t += 0.008
        return reads
    finally:
        shm.close()


@pytest.mark.parametrize("mode", ["off", "auto", 80.0])
def test_engines_leave_the_same_shared_memory(mode, shm_prefix) -> None:
    rng = np.random.default_rng(3)
    arrivals = np.arange(150) / FPS + np.abs(rng.normal(0, 0.04, 150))
    python = _run("python", shm_prefix + "p", mode, arrivals)
    c = _run("c", shm_prefix + "c", mode, arrivals)
    assert len(python) == len(c) > 100
    np.testing.assert_allclose(np.array(python), np.array(c), atol=1e-9)


def test_auto_on_a_lan_is_write_on_arrival(shm_prefix) -> None:
    arrivals = np.arange(90) / FPS + 0.0005
    off = _run("python", shm_prefix + "o", "off", arrivals)
    auto = _run("python", shm_prefix + "a", "auto", arrivals)
    np.testing.assert_array_equal(np.array(off), np.array(auto))


def test_a_buffered_channel_changes_smoothly(shm_prefix) -> None:
    rng = np.random.default_rng(4)
    arrivals = np.arange(300) / FPS + np.abs(rng.normal(0, 0.05, 300))
    reads = np.array(_run("python", shm_prefix + "s", "auto", arrivals))
    seed = reads[:, 4 * JOINT_COUNT]  # root position x: the frame's seed, 0.01 per frame
    steps = np.diff(seed[len(seed) // 2 :])
    assert steps.min() >= -1e-12  # never backwards
    assert steps.max() <= 0.01 + 1e-6  # never more than the sender's own step
    moving = steps[steps > 0]
    assert np.median(moving) <= 0.01 * 0.008 / 0.033 * 1.15  # its speed, 10 % time stretch


def test_what_the_engines_show_is_what_the_model_says(shm_prefix) -> None:
    """The shared memory of a buffered channel against ChannelPlayout fed by hand."""
    from rinions.net.client.playout import ChannelPlayout

    rng = np.random.default_rng(5)
    arrivals = np.arange(120) / FPS + np.abs(rng.normal(0, 0.05, 120))
    model = ChannelPlayout(60.0)
    out = PoseFrame()
    expected = []
    order = list(np.argsort(arrivals, kind="stable"))
    last = -1
    t, end = 0.0, float(arrivals.max()) + 0.5
    while t < end:
        while order and arrivals[order[0]] <= t:
            n = int(order.pop(0))
            if n > last:  # the engines' ordering rule
                _, joints, _ = protocol.decode_packet(transfer("x" * 36, n * 33, n * 0.01))
                frame = PoseFrame()
                frame.flags[joints.numbers] = joints.modes
                frame.positions[joints.numbers] = joints.positions
                frame.rotations[joints.numbers] = joints.rotations
                model.push(float(arrivals[n]), n * 33, frame)
                model.update(float(arrivals[n]))
                last = n
        if model.update(t) and model.frame_at(t, out):
            expected.append(np.concatenate([out.rotations.ravel(), out.positions.ravel()]))
        t += 0.008
    for engine in ("python", "c"):
        reads = np.array(_run(engine, shm_prefix + engine[0], 60.0, arrivals))
        joints = np.array([0, 1, 2, 4, 11, 16])  # the ones the frames carry
        cols = np.concatenate(
            [
                (4 * joints[:, None] + np.arange(4)).ravel(),
                (4 * JOINT_COUNT + 3 * joints[:, None] + np.arange(3)).ravel(),
            ]
        )
        np.testing.assert_allclose(reads[-50:, cols], np.array(expected)[-50:, cols], atol=1e-6)
