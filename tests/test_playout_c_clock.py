"""The C engine runs the playout buffer and its clock without Python (the e2e guard).

Why: when every remote frame came back to Python for the playout figures, 20 clients on two
cores lost 70-80 % of their frames and the end-to-end p99 went from about 1 ms to seconds.
These tests pin the structure that keeps it cheap, without timing anything: one
``rn_rx_poll`` call publishes a whole burst of LAN frames (no return to Python per frame),
and a buffered channel is written on the playout clock inside one call as well.
"""

from __future__ import annotations

import socket
from collections import Counter

import pytest
from client_support import KEY, make_uuid, transfer
from conftest import require_c

from rinions.shm.segments import SegmentSet


@pytest.fixture
def rig(shm_prefix):
    require_c("client")
    from rinions.net.client.channels_native import NativeRemoteChannels

    def make(playout):
        rx = NativeRemoteChannels(shm, Counter(), playout=playout)  # no observer: no Python
        rx.set_session(relay.getsockname(), KEY, make_uuid(1).encode())
        return rx

    shm = SegmentSet(shm_prefix)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    client.bind(("127.0.0.1", 0))
    client.setblocking(False)
    relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    relay.bind(("127.0.0.1", 0))
    yield make, client, (lambda d: relay.sendto(d, client.getsockname()))
    client.close()
    relay.close()
    shm.close()


def test_a_burst_of_lan_frames_is_published_in_one_call(rig) -> None:
    make, client, send = rig
    rx = make("off")  # a burst has the jitter "auto" buffers for: measured, not buffered
    senders = [make_uuid(10 + n) for n in range(5)]
    for k in range(40):
        for s in senders:
            send(transfer(s, 100 + 33 * k, k * 0.01))
    assert rx.poll(client.fileno(), 200) is None  # returns only when the time is up
    counters = rx.counters()
    assert counters.published == 200
    assert counters.played == 0  # nothing buffered: written on arrival
    figures = rx.figures()
    assert sorted(figures) == [1, 2, 3, 4, 5]
    assert all(f.frames == 40 for _, f, _ in figures.values())


def test_a_buffered_channel_is_written_on_the_c_clock(rig) -> None:
    make, client, send = rig
    rx = make(80.0)  # a fixed delay: always buffered
    sender = make_uuid(20)
    for k in range(3):
        send(transfer(sender, 100 + 33 * k, k * 0.01))
    assert rx.poll(client.fileno(), 300) is None
    counters = rx.counters()
    assert counters.published == 3  # taken in (the first also allocated the channel) ...
    assert counters.played >= 20  # ... and written about every 8 ms for 0.3 s, in C
    (_, figures, buffering), = rx.figures().values()
    assert buffering and figures.frames == 3
