"""The relay's C TRANSFER fast path (csrc/relay_path.c) against the Python relay logic.

One receive batch is put straight into a data port's buffers, so the test decides what
arrives together: TRANSFERs (good and bad), REGISTs, ALIVEs and LOGOUTs mixed. The same
batch goes through a twin group whose transport only records; every member socket must
receive exactly what the twin says it was sent, in the same order, and both groups must
end with the same counters and tables.
"""

from __future__ import annotations

import socket
import struct
import time
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rinions import _native
from rinions.formats import HDR_OFF_PORT, Command
from rinions.frame import PoseFrame
from rinions.net import codec as p
from rinions.net.relay.config import RelayConfig
from rinions.net.relay.state import Group, Stats

pytestmark = pytest.mark.skipif(_native.lib is None, reason="C core not built")

HOST = "127.0.0.1"
IP = struct.unpack("!I", socket.inet_aton(HOST))[0]
KEY = b"FastPathKey12345"
MEMBERS = 4  #: sockets; member k registers with UUID uuid(k)


def uuid(k: int) -> str:
    return f"{k:08x}-fa57-4000-8000-{k:012x}"


class Recorder:
    """A transport that records what the Python logic sends, by destination."""

    def __init__(self) -> None:
        self.sent: dict[tuple[str, int], list[bytes]] = {}

    def fanout(self, data, dests, idx) -> int:
        picks = range(dests.count) if idx is None else idx
        for i in picks:
            self.sent.setdefault(dests.addresses[i], []).append(bytes(data))
        return len(picks)

    def sendto(self, data: bytes, ip: int, port: int) -> None:
        self.sent.setdefault((socket.inet_ntoa(struct.pack("!I", ip)), port), []).append(data)


@pytest.fixture(params=[0, 2], ids=["direct", "split"])
def rig(request):
    """A data port that sends each datagram at once (split_min 0) or collects every batch
    and splits its sends with the helper thread (split_min 2), and member sockets."""
    from rinions.relay import NativeDataPort

    members = []
    for _ in range(MEMBERS):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.settimeout(0.2)
        members.append(s)
    data_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    data_sock.bind((HOST, 0))
    server = SimpleNamespace(spin_us=0, split_min=request.param)
    port = NativeDataPort(server, data_sock, data_sock.getsockname()[1])
    yield port, members
    port._stop_helper()
    data_sock.close()
    for s in members:
        s.close()


def _groups(port):
    config = RelayConfig()
    native = Group(b"G", KEY, port.port, port, config, 0.0)
    twin = Group(b"G", KEY, port.port, Recorder(), config, 0.0)
    return native, twin


def _fill(port, batch) -> int:
    """Put (data, source port) datagrams into the port's receive buffers."""
    ip_be = struct.unpack("=I", socket.inet_aton(HOST))[0]
    for i, (data, sport) in enumerate(batch):
        at = i * port._slot
        port._view[at : at + len(data)] = data
        port._lens[i] = len(data)
        port._ips[i] = ip_be
        port._ports[i] = socket.htons(sport)
    return len(batch)


def _transfer(k: int, seq: int, members, *, upper=False, key=KEY, header_port=None) -> bytes:
    frame = PoseFrame()
    frame.flags[[0, 4]] = 0x0003
    frame.positions[0] = (seq, k, 0.5)
    text = uuid(k).upper() if upper else uuid(k)
    port = members[k].getsockname()[1] if header_port is None else header_port
    return p.encode_transfer(key, text, port, seq % 60000, frame)


def _datagram(op, members, seq):
    kind, k, arg = op
    sport = members[k].getsockname()[1]
    if kind == "transfer":
        return _transfer(k, seq, members), sport
    if kind == "transfer_upper":
        return _transfer(k, seq, members, upper=True), sport
    if kind == "bad_key":
        return _transfer(k, seq, members, key=b"WrongKeyWrongKey"), sport
    if kind == "unknown_port":
        return _transfer(k, seq, members, header_port=9), sport
    if kind == "runt":
        return _transfer(k, seq, members)[:40], sport
    if kind == "regist":
        return p.regist(KEY, uuid(k)), sport
    if kind == "alive":
        return p.alive(KEY, uuid(k), sport, arg), sport
    if kind == "logout":
        return p.logout(KEY, uuid(k), sport), sport
    if kind == "delete":
        return p.delete(KEY, uuid(k), sport), sport
    raise AssertionError(kind)


def _received(members) -> dict[tuple[str, int], list[bytes]]:
    """Everything that reaches each member socket (loopback delivers within microseconds,
    later only when the kernel defers it to ksoftirqd: 5 ms of quiet ends the wait)."""
    got = {}
    for s in members:
        out = []
        s.settimeout(0.005)
        while True:
            try:
                out.append(s.recv(4096))
            except (TimeoutError, socket.timeout):
                break
        got[s.getsockname()] = out
    return got


def _same_state(native: Group, twin: Group) -> None:
    a, b = native.stats, twin.stats
    for name in ("datagrams_in", "bytes_in", "datagrams_out", "bytes_out"):
        assert getattr(a, name) == getattr(b, name), name
    assert a.drops == b.drops
    assert [m.uuid for m in native.members] == [m.uuid for m in twin.members]
    for name in ("last_seen", "period", "due"):
        assert np.array_equal(getattr(native, name), getattr(twin, name)), name
    assert native.last_activity == twin.last_activity


OPS = st.lists(
    st.tuples(
        st.sampled_from(["transfer"] * 6 + ["transfer_upper", "bad_key", "unknown_port",
                                            "runt", "regist", "alive", "logout", "delete"]),
        st.integers(0, MEMBERS - 1),
        st.sampled_from([10, 30, 1000]),  # ALIVE rate requests: throttle some receivers
    ),  # fmt: skip
    min_size=1,
    max_size=40,
)


# the rig's sockets are reused on purpose: each example drains them first
@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(ops=OPS, steps=st.lists(st.sampled_from([0.0, 0.02, 0.05, 0.2]), min_size=1, max_size=3))
def test_a_mixed_batch_is_relayed_exactly_as_the_python_logic_relays_it(rig, ops, steps):
    port, members = rig
    _received(members)  # nothing left from an earlier example
    port._g = port._g_arrays = None  # a fresh C view for the fresh groups
    native, twin = _groups(port)
    first = [(p.regist(KEY, uuid(k)), members[k].getsockname()[1]) for k in range(MEMBERS - 1)]
    n = _fill(port, first)
    port._handle_batch(native, n, 0.0)
    for data, sport in first:
        twin.handle(data, IP, sport, 0.0)
    now, seq = 0.0, 0
    chunks = np.array_split(np.arange(len(ops)), len(steps))
    for step, chunk in zip(steps, chunks):
        now += step
        batch = []
        for i in chunk:
            seq += 1
            batch.append(_datagram(ops[i], members, seq))
        if not batch:
            continue
        port._handle_batch(native, _fill(port, batch), now)
        for data, sport in batch:
            twin.handle(data, IP, sport, now)
    got = _received(members)
    for s in members:
        assert got[s.getsockname()] == twin.transport.sent.get(s.getsockname(), [])
    _same_state(native, twin)


def test_transfers_after_a_regist_in_the_same_batch_reach_the_new_member(rig):
    port, members = rig
    native, _ = _groups(port)
    batch = [(p.regist(KEY, uuid(0)), members[0].getsockname()[1]),
             (_transfer(0, 1, members), members[0].getsockname()[1]),
             (p.regist(KEY, uuid(1)), members[1].getsockname()[1]),
             (_transfer(0, 2, members), members[0].getsockname()[1])]  # fmt: skip
    port._handle_batch(native, _fill(port, batch), 0.0)
    got = _received(members)
    seqs = {addr: [p.decode_header(d).msec for d in data if d[0] == Command.TRANSFER]
            for addr, data in got.items()}  # fmt: skip
    assert seqs[members[0].getsockname()] == [1, 2]
    assert seqs[members[1].getsockname()] == [2]
    assert native.stats.datagrams_in == 4 and native.stats.datagrams_out == 2 + 3
    assert native.last_seen[0] == 0.0


def test_the_fast_path_follows_membership_changes(rig):
    """A LOGOUT replaces the group's arrays: the C view must not keep the old ones."""
    port, members = rig
    native, _ = _groups(port)
    setup = [(p.regist(KEY, uuid(k)), members[k].getsockname()[1]) for k in range(3)]
    port._handle_batch(native, _fill(port, setup), 0.0)
    _received(members)
    sport = members[2].getsockname()[1]
    batch = [(_transfer(0, 1, members), members[0].getsockname()[1]),
             (p.logout(KEY, uuid(2), sport), sport),
             (_transfer(0, 2, members), members[0].getsockname()[1]),
             (_transfer(2, 3, members), sport)]  # fmt: skip
    port._handle_batch(native, _fill(port, batch), 1.0)
    got = _received(members)
    assert [p.decode_header(d).msec for d in got[members[2].getsockname()]] == [1]
    assert [p.decode_header(d).msec for d in got[members[1].getsockname()]] == [1, 2]
    assert native.stats.drops["not_registered"] == 1  # the logged-out sender
    header_port = struct.unpack_from("!H", _transfer(0, 1, members), HDR_OFF_PORT)[0]
    assert header_port == members[0].getsockname()[1]


def test_fast_path_counters_fold_into_the_group_stats(rig):
    port, members = rig
    native, _ = _groups(port)
    setup = [(p.regist(KEY, uuid(k)), members[k].getsockname()[1]) for k in range(2)]
    port._handle_batch(native, _fill(port, setup), 0.0)
    before = Stats()
    before.add(native.stats)
    datagram = _transfer(1, 5, members)
    batch = [(datagram, members[1].getsockname()[1])] * 10
    port._handle_batch(native, _fill(port, batch), 2.0)
    assert native.stats.datagrams_in - before.datagrams_in == 10
    assert native.stats.bytes_in - before.bytes_in == 10 * len(datagram)
    assert native.stats.datagrams_out - before.datagrams_out == 20
    assert native.stats.bytes_out - before.bytes_out == 20 * len(datagram)
    assert native.last_activity == 2.0 and native.last_seen[1] == 2.0


def test_the_serving_loop_keeps_expiry_stats_and_membership_right():
    """The real data-port thread (rn_relay_serve) with housekeeping on the other thread:
    TRANSFERs forwarded in C keep their sender alive, a silent member expires and gets no
    more datagrams, and the counters are current at every snapshot."""
    from test_relay import group_of

    relay, (a, b) = group_of(True, 2, registrant_timeout=0.5)  # housekeeping every 50 ms
    try:
        sent, echoes = 0, []
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:  # only a talks, and only TRANSFERs
            a.send(a.transfer(sent))
            sent += 1
            time.sleep(0.005)
            echoes += a.recv_all(0.0005)  # keep a's socket buffer from overflowing
        stats = relay.stats()
        assert stats["datagrams_in"] >= 2 + sent  # 2 REGISTs, every TRANSFER counted
        assert stats["registrants"] == 1 and stats["expired"] == 1  # b, not a
        got_b = b.recv_all(0.2)
        announce = p.server_delete(a.key, b.uuid)
        assert announce in got_b
        after = got_b[got_b.index(announce) + 1 :]
        assert after == []  # nothing for b once it expired
        echoes += a.recv_all(0.2)
        assert len([d for d in echoes if d[0] == Command.TRANSFER]) == sent
        assert stats["datagrams_out"] >= sent + len(got_b)
    finally:
        relay.stop()
