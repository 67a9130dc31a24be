"""The client's C receive path (csrc/net_rx.c) on its own: what it handles, hands back, counts."""

from __future__ import annotations

import socket
import time
from collections import Counter

import numpy as np
import pytest
from client_support import KEY, make_uuid, pose, transfer
from conftest import require_c
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rinions.errors import ProtocolError
from rinions.formats import Command, Flag
from rinions.net import codec as protocol
from rinions.net.client.channels import POSITION_LIMIT, ROTATION_LENGTH
from rinions.net.minute_clock import minute_clock
from rinions.shm.segments import SegmentSet


@pytest.fixture(autouse=True, scope="module")
def _c_client_built() -> None:
    require_c("client")


@pytest.fixture
def rig(shm_prefix):
    """A receive path on a socket, a 'relay' socket that may talk to it, and a stranger."""
    from rinions.net.client.channels_native import NativeRemoteChannels

    shm = SegmentSet(shm_prefix)
    seen: list[tuple[str, int, int, float]] = []
    rx = NativeRemoteChannels(
        shm, Counter(), on_frame=lambda u, ch, ms, f: seen.append((u, ch, ms, f.positions[0, 0]))
    )
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.setblocking(False)
    relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    relay.bind(("127.0.0.1", 0))
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    own = make_uuid()
    rx.set_session(relay.getsockname(), KEY, own.encode())
    to = client.getsockname()

    def poll_all(timeout_ms: int = 10) -> list[bytes]:
        """Poll until a quiet timeout; the datagrams handed back."""
        handed = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            before = rx.counters().datagrams + _drops(rx)
            data = rx.poll(client.fileno(), timeout_ms)
            if data is not None:
                handed.append(data)
            elif rx.counters().datagrams + _drops(rx) == before:
                break
        return handed

    yield rx, shm, seen, (lambda d: relay.sendto(d, to)), (lambda d: stranger.sendto(d, to)), \
        poll_all, own  # fmt: skip
    for s in (client, relay, stranger):
        s.close()
    shm.close()


def _drops(rx) -> int:
    return sum(rx.drop_counts().values())


def test_transfers_are_published_in_c_and_other_commands_handed_back(rig):
    rx, shm, seen, send, _, poll_all, _ = rig
    sender = make_uuid()
    send(transfer(sender, 100, 0.25))
    send(protocol.server_delete(KEY, sender))
    send(transfer(sender, 200, 0.5))
    handed = poll_all()
    assert [protocol.decode_header(d).command for d in handed] == [Command.DELETE]
    assert [(u, ch, ms) for u, ch, ms, _ in seen] == [(sender, 1, 100), (sender, 1, 200)]
    got, want = shm.read_channel(1), pose(0.5)
    assert np.array_equal(got.flags, want.flags)
    np.testing.assert_allclose(got.positions[0], want.positions[0], atol=1e-7)  # root only
    np.testing.assert_allclose(got.rotations[want.valid], want.rotations[want.valid], atol=1e-7)
    counters = rx.counters()
    assert (counters.datagrams, counters.published) == (3, 2)
    assert counters.bytes == sum(len(d) for d in (transfer(sender, 1, 0.1),) * 2) + len(handed[0])
    assert counters.last_rx_ns > 0


def test_every_bad_datagram_is_counted_by_reason_and_touches_nothing(rig):
    rx, shm, seen, send, stranger, poll_all, _ = rig
    sender = make_uuid()
    good = transfer(sender, 100, 0.25)
    send(good)
    poll_all()
    before = shm.read_channel(1)
    stranger(transfer(sender, 200, 0.9))  # right key, wrong address
    send(transfer(sender, 200, 0.9, key=b"NotTheKeyAtAll!!"))
    send(good[:40])  # runt
    send(good + b"\0" * 3000)  # larger than any slot
    bad_joint = bytearray(good)
    bad_joint[66] = 40
    send(bytes(bad_joint))
    send(good[:-3])  # record past the end
    nan = bytearray(good)
    nan[68:72] = np.float32("nan").tobytes()
    send(bytes(nan))
    send(good)  # a duplicate: stale
    empty = bytearray(good[:64])
    empty[60:62] = b"\0\0"
    send(bytes(empty))
    assert poll_all() == []
    assert rx.drop_counts() == Counter({
        "foreign_address": 1, "wrong_key": 1, "malformed:runt": 1, "malformed:too_long": 1,
        "malformed:bad_joint": 1, "malformed:record_past_end": 1,
        "malformed:non_finite": 1, "stale": 1, "empty": 1,
    })  # fmt: skip
    after = shm.read_channel(1)
    assert np.array_equal(after.positions, before.positions)
    assert np.array_equal(after.rotations, before.rotations)
    assert len(seen) == 1


def test_own_echo_gives_the_round_trip_and_the_key_ignores_case(rig):
    rx, shm, _, send, _, poll_all, own = rig
    assert rx.counters().rtt_ms == -1
    send(transfer(own.upper(), (minute_clock() - 25) % 60000, 0.1, key=KEY.swapcase()))
    poll_all()
    assert 20 <= rx.counters().rtt_ms < 1000
    assert rx.channel_of(own) == 1 and shm.find_channel(own) == 1


def test_a_full_table_is_counted_and_a_new_session_drops_the_old_relay(rig, shm_prefix):
    rx, shm, _, send, stranger, poll_all, _ = rig
    uuids = [make_uuid() for _ in range(22)]
    for i, uuid in enumerate(uuids):
        send(transfer(uuid, 10, i / 100))
    poll_all()
    assert shm.index_uuids()[1:] == uuids[:21]
    assert rx.channels_in_use == 21 and rx.drop_counts()["channels_full"] == 1
    rx.set_session(("127.0.0.1", 9), KEY, make_uuid().encode())  # the relay moved
    send(transfer(uuids[0], 20, 0.7))
    poll_all()
    assert rx.drop_counts()["foreign_address"] == 1
    rx.clear()
    assert rx.channels_in_use == 0 and shm.index_uuids()[1:] == [None] * 21


def test_poll_waits_its_timeout_and_reports_socket_errors(rig):
    rx, *_ = rig
    quiet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    quiet.bind(("127.0.0.1", 0))
    quiet.setblocking(False)
    started = time.monotonic()
    assert rx.poll(quiet.fileno(), 120) is None
    assert 0.1 <= time.monotonic() - started < 1.0
    fd = quiet.fileno()
    quiet.close()
    with pytest.raises(OSError):
        rx.poll(fd, 10)


def test_icmp_refusals_do_not_end_the_receive(rig):
    """An ALIVE to a closed port brings ECONNREFUSED on the next receive: not an error."""
    rx, *_ = rig
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    closed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    closed.bind(("127.0.0.1", 0))
    dead = closed.getsockname()
    closed.close()
    s.connect(dead)  # Linux reports ICMP errors on connected sockets
    s.send(b"x" * 64)
    time.sleep(0.05)
    s.setblocking(False)
    assert rx.poll(s.fileno(), 20) is None
    s.close()


def test_a_closed_segment_set_is_an_error_not_a_crash(shm_prefix):
    from rinions.errors import ShmError
    from rinions.net.client.channels_native import NativeRemoteChannels

    shm = SegmentSet(shm_prefix)
    rx = NativeRemoteChannels(shm, Counter())
    shm.close()
    data = transfer(make_uuid(), 10, 0.1)
    joints = protocol.decode_joints(data, protocol.decode_header(data).num)
    for call in (rx.clear, lambda: rx.delete(b"x" * 36), lambda: rx.poll(0, 1),
                 lambda: rx.write(b"x" * 36, 10, joints, 0.0)):  # fmt: skip
        with pytest.raises(ShmError):
            call()


RECORD_DROPS = ("absurd_rotation", "absurd_position")  #: counted per record, not datagram


def _record_drops(joints) -> Counter:
    """The records the channel rules drop (channels.ROTATION_LENGTH, POSITION_LIMIT)."""
    low, high = ROTATION_LENGTH
    drops: Counter = Counter()
    for mode, position, rotation in zip(joints.modes, joints.positions, joints.rotations):
        if mode & Flag.ROTATION and not low <= np.linalg.norm(rotation) <= high:
            drops["absurd_rotation"] += 1
        elif mode & Flag.POSITION and not np.all(np.abs(position) <= POSITION_LIMIT):
            drops["absurd_position"] += 1
    return drops


def _expected(datagram: bytes) -> tuple[str, Counter]:
    """What the Python reference path makes of one datagram from the relay's address, and
    which of its records it drops."""
    if len(datagram) < 64:
        return "malformed:runt", Counter()
    if datagram[4:20].lower() != KEY.lower():
        return "wrong_key", Counter()
    if datagram[0] != Command.TRANSFER:
        return "handed", Counter()
    reference = protocol.for_engine("python")
    try:
        joints = reference.decode_joints(datagram, int.from_bytes(datagram[60:62], "big"))
    except ProtocolError as exc:
        return f"malformed:{exc.reason}", Counter()
    records = _record_drops(joints)
    return ("empty" if len(joints) == sum(records.values()) else "written"), records


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast")  # the fallback, on NaN
@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(st.lists(st.tuples(st.integers(0, 600), st.integers(0, 255)), max_size=8),
       st.integers(1, 700))  # fmt: skip
def test_mutated_datagrams_get_the_python_verdict_and_are_counted_once(rig, mutations, cut):
    rx, _, _, send, _, poll_all, _ = rig
    datagram = bytearray(transfer(make_uuid(), 100, 0.4))  # a new sender each time
    for at, value in mutations:
        if at < len(datagram):
            datagram[at] = value
    datagram = bytes(datagram[:cut])
    before_drops, before_published = rx.drop_counts(), rx.counters().published
    send(datagram)
    handed = poll_all()
    drops = rx.drop_counts() - before_drops
    records = Counter({k: drops.pop(k) for k in RECORD_DROPS if k in drops})
    published = rx.counters().published - before_published
    assert len(handed) + sum(drops.values()) + published == 1
    want, want_records = _expected(datagram)
    assert records == want_records
    if want == "handed":
        assert handed == [datagram]
    elif want == "written":  # published, or refused by the channel rules
        assert published == 1 or set(drops) <= {"bad_uuid", "channels_full", "stale"}
    else:
        assert drops == Counter({want: 1})
