"""The relay's C engine (csrc/net/relay_path.c through relay_native) against the Python relay
logic, datagram by datagram.

One receive batch goes into a data port through its public test seam (``feed``), so the test
decides what arrives together: TRANSFERs (good and bad, including a member's address carrying
another member's UUID), REGISTs, ALIVEs and LOGOUTs mixed. The same batch goes through a twin
group whose transport only records; every member socket must receive exactly what the twin
says it was sent, in the same order, and both groups must end with the same counters and
tables. The Python engine's data port runs the same tests (its sockets against the same twin).
"""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rinions import _native
from rinions.formats import HDR_OFF_PORT, Command
from rinions.frame import PoseFrame
from rinions.net import codec as p
from rinions.net.relay.config import RelayConfig
from rinions.net.relay.ports import PythonDataPort, data_socket
from rinions.net.relay.relay_native import NativeDataPort
from rinions.net.relay.state import Group, Stats

HOST = "127.0.0.1"
IP = struct.unpack("!I", socket.inet_aton(HOST))[0]
KEY = b"FastPathKey12345"
MEMBERS = 4  #: sockets; member k registers with UUID uuid(k)
#: (engine, split_min): C sending each datagram at once, C collecting every batch and
#: splitting its sends with the helper thread, and the Python engine
PORTS = [("c", 0), ("c", 2), ("python", 0)]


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

    def hold(self):
        raise AssertionError("the twin is never touched from outside")


def new_port(engine: str, split_min: int):
    if engine == "c" and not _native.available("relay"):  # in CI the conftest fails this skip
        pytest.skip("C core not built (python csrc/build_ffi.py)")
    sock = data_socket(HOST, 0)
    assert sock is not None
    port = sock.getsockname()[1]
    if engine == "c":
        return NativeDataPort(sock, port, split_min=split_min)
    return PythonDataPort(sock, port)


@pytest.fixture(params=PORTS, ids=["c-direct", "c-split", "python"])
def kind(request):
    return request.param


@pytest.fixture
def members():
    socks = []
    for _ in range(MEMBERS):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.settimeout(0.2)
        socks.append(s)
    yield socks
    for s in socks:
        s.close()


class Rig:
    """A data port of one engine fed by the test (no serving thread), its group, and the
    twin group of the Python logic with a recording transport."""

    def __init__(self, kind) -> None:
        self.port = new_port(*kind)
        config = RelayConfig()
        self.group = Group(b"G", KEY, self.port.port, self.port, config, 0.0)
        self.twin = Group(b"G", KEY, self.port.port, Recorder(), config, 0.0)
        self.port.attach(self.group, serve=False)

    def feed(self, batch, now: float, twin: bool = True) -> None:
        """(data, source port) datagrams from HOST as one receive batch, to both groups."""
        self.port.feed([(data, (HOST, sport)) for data, sport in batch], now)
        if twin:
            for data, sport in batch:
                self.twin.handle(data, IP, sport, now)

    def close(self) -> None:
        self.port.close()
        self.port.join()


@pytest.fixture
def rig(kind):
    r = Rig(kind)
    yield r
    r.close()


def _enrol(k: int, members) -> list:
    """Member k's REGIST and the ALIVE from the same socket that lets data reach it."""
    sport = members[k].getsockname()[1]
    return [(p.regist(KEY, uuid(k)), sport), (p.alive(KEY, uuid(k), sport, 0), sport)]


def _transfer(k: int, seq: int, members, *, upper=False, key=KEY, header_port=None,
              text=None) -> bytes:  # fmt: skip
    frame = PoseFrame()
    frame.flags[[0, 4]] = 0x0003
    frame.positions[0] = (seq, k, 0.5)
    text = text or uuid(k)
    text = text.upper() if upper else text
    port = members[k].getsockname()[1] if header_port is None else header_port
    return p.encode_transfer(key, text, port, seq % 60000, frame)


def _datagram(op, members, seq):
    kind, k, arg, shift = op
    sport = members[k].getsockname()[1]
    if kind == "transfer":
        return _transfer(k, seq, members), sport
    if kind == "transfer_upper":
        return _transfer(k, seq, members, upper=True), sport
    if kind == "bad_key":
        return _transfer(k, seq, members, key=b"WrongKeyWrongKey"), sport
    if kind == "unknown_port":
        return _transfer(k, seq, members, header_port=9), sport
    if kind == "other_uuid":  # member k's address and header port, another member's UUID
        return _transfer(k, seq, members, text=uuid((k + 1 + shift) % MEMBERS)), sport
    if kind == "unknown_uuid":
        return _transfer(k, seq, members, text=uuid(0x77)), sport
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


def _sent(rig) -> dict[tuple[str, int], int]:
    """How many datagrams the twin has sent to each address so far."""
    return {addr: len(data) for addr, data in rig.twin.transport.sent.items()}


def _since(rig, before: dict[tuple[str, int], int]) -> dict[tuple[str, int], int]:
    return {addr: n - before.get(addr, 0) for addr, n in _sent(rig).items()}


def _received(members, expect=None) -> dict[tuple[str, int], list[bytes]]:
    """Everything that reaches each member socket. With ``expect`` (address -> how many
    datagrams the twin sent there, see _sent) each socket is first read until that many
    arrived (2 s at most: the kernel may defer loopback delivery to ksoftirqd on a busy
    machine); then 5 ms of quiet ends the wait for anything more."""
    got = {}
    for s in members:
        out = []
        want = (expect or {}).get(s.getsockname(), 0)
        deadline = time.monotonic() + 2.0
        while len(out) < want and time.monotonic() < deadline:
            s.settimeout(max(0.001, deadline - time.monotonic()))
            try:
                out.append(s.recv(4096))
            except (TimeoutError, socket.timeout):
                break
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
                                            "other_uuid", "other_uuid", "unknown_uuid",
                                            "runt", "regist", "alive", "logout", "delete"]),
        st.integers(0, MEMBERS - 1),
        st.sampled_from([10, 30, 1000]),  # ALIVE rate requests: throttle some receivers
        st.integers(0, MEMBERS - 2),  # which other member's UUID an "other_uuid" carries
    ),  # fmt: skip
    min_size=1,
    max_size=40,
)


# the member sockets are reused on purpose: each example drains them first
@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(ops=OPS, steps=st.lists(st.sampled_from([0.0, 0.02, 0.05, 0.2]), min_size=1, max_size=3))
def test_a_mixed_batch_is_relayed_exactly_as_the_python_logic_relays_it(kind, members, ops,
                                                                        steps):  # fmt: skip
    _received(members)  # nothing left from an earlier example
    rig = Rig(kind)
    try:
        first = [d for k in range(MEMBERS - 1) for d in _enrol(k, members)]
        rig.feed(first, 0.0)
        now, seq = 0.0, 0
        chunks = np.array_split(np.arange(len(ops)), len(steps))
        for step, chunk in zip(steps, chunks):
            now += step
            batch = []
            for i in chunk:
                seq += 1
                batch.append(_datagram(ops[i], members, seq))
            if batch:
                rig.feed(batch, now)
        got = _received(members, _sent(rig))
        for s in members:
            assert got[s.getsockname()] == rig.twin.transport.sent.get(s.getsockname(), [])
        _same_state(rig.group, rig.twin)
    finally:
        rig.close()


def test_a_member_address_with_another_members_uuid_is_dropped(rig, members):
    """Source IP and header port of member 0 but the UUID of member 1 (any case), or of
    nobody: the sender is not member 0, so nothing is forwarded and nobody's time moves
    (mutation check: relay_path.c accepting on address and port alone fails this)."""
    setup = [d for k in range(3) for d in _enrol(k, members)]
    rig.feed(setup, 0.0)
    _received(members, _sent(rig))
    sport = members[0].getsockname()[1]
    batch = [(_transfer(0, 1, members, text=uuid(1)), sport),
             (_transfer(0, 2, members, text=uuid(1), upper=True), sport),
             (_transfer(0, 3, members, text=uuid(0x77)), sport),
             (_transfer(0, 4, members, text=uuid(2)), 40000)]  # fmt: skip
    before = Stats()
    before.add(rig.group.stats)
    rig.feed(batch, 5.0)
    assert all(got == [] for got in _received(members).values())
    assert rig.group.stats.drops["uuid_mismatch"] - before.drops["uuid_mismatch"] == 4
    assert rig.group.stats.datagrams_out == before.datagrams_out
    assert rig.group.last_seen.tolist() == [0.0, 0.0, 0.0] and rig.group.last_activity == 0.0
    _same_state(rig.group, rig.twin)
    before = _sent(rig)
    rig.feed([(_transfer(0, 5, members), sport)], 6.0)  # its own UUID still goes through
    got = _received(members, _since(rig, before))
    assert [len(got[m.getsockname()]) for m in members] == [1, 1, 1, 0]


def test_transfers_after_a_regist_in_the_same_batch_reach_the_new_member(rig, members):
    batch = [*_enrol(0, members),
             (_transfer(0, 1, members), members[0].getsockname()[1]),
             *_enrol(1, members),
             (_transfer(0, 2, members), members[0].getsockname()[1])]  # fmt: skip
    rig.feed(batch, 0.0)
    got = _received(members, _sent(rig))
    seqs = {addr: [p.decode_header(d).msec for d in data if d[0] == Command.TRANSFER]
            for addr, data in got.items()}  # fmt: skip
    assert seqs[members[0].getsockname()] == [1, 2]
    assert seqs[members[1].getsockname()] == [2]
    assert rig.group.stats.datagrams_in == 6 and rig.group.stats.datagrams_out == 2 + 3
    assert rig.group.last_seen[0] == 0.0
    _same_state(rig.group, rig.twin)


def test_the_fast_path_follows_membership_changes(rig, members):
    """A LOGOUT replaces the group's tables: the C engine must not keep the old ones."""
    setup = [d for k in range(3) for d in _enrol(k, members)]
    rig.feed(setup, 0.0)
    _received(members, _sent(rig))
    sport = members[2].getsockname()[1]
    batch = [(_transfer(0, 1, members), members[0].getsockname()[1]),
             (p.logout(KEY, uuid(2), sport), sport),
             (_transfer(0, 2, members), members[0].getsockname()[1]),
             (_transfer(2, 3, members), sport)]  # fmt: skip
    before = _sent(rig)
    rig.feed(batch, 1.0)
    got = _received(members, _since(rig, before))
    assert [p.decode_header(d).msec for d in got[members[2].getsockname()]] == [1]
    assert [p.decode_header(d).msec for d in got[members[1].getsockname()]] == [1, 2]
    assert rig.group.stats.drops["not_registered"] == 1  # the logged-out sender
    header_port = struct.unpack_from("!H", _transfer(0, 1, members), HDR_OFF_PORT)[0]
    assert header_port == members[0].getsockname()[1]
    _same_state(rig.group, rig.twin)


def test_fast_path_counters_fold_into_the_group_stats(rig, members):
    setup = [d for k in range(2) for d in _enrol(k, members)]
    rig.feed(setup, 0.0)
    before = Stats()
    before.add(rig.group.stats)
    datagram = _transfer(1, 5, members)
    rig.feed([(datagram, members[1].getsockname()[1])] * 10, 2.0)
    stats = rig.group.stats
    assert stats.datagrams_in - before.datagrams_in == 10
    assert stats.bytes_in - before.bytes_in == 10 * len(datagram)
    assert stats.datagrams_out - before.datagrams_out == 20
    assert stats.bytes_out - before.bytes_out == 20 * len(datagram)
    assert rig.group.last_activity == 2.0 and rig.group.last_seen[1] == 2.0
    _same_state(rig.group, rig.twin)


def test_the_throttle_and_alive_times_cross_between_c_and_the_logic(rig, members):
    """An ALIVE (the logic) sets a rate, TRANSFERs (C) then follow it, an ALIVE after them
    sees the times C wrote: both groups agree after every batch."""
    setup = [d for k in range(3) for d in _enrol(k, members)]
    rig.feed(setup, 0.0)
    s0, s1 = members[0].getsockname()[1], members[1].getsockname()[1]
    rig.feed([(p.alive(KEY, uuid(1), s1, 10), s1)], 0.5)
    _same_state(rig.group, rig.twin)
    for i in range(12):
        rig.feed([(_transfer(0, i, members), s0)] * 2, 1.0 + i * 0.04)
        _same_state(rig.group, rig.twin)
    rig.feed([(p.alive(KEY, uuid(2), members[2].getsockname()[1], 0),
               members[2].getsockname()[1])], 2.0)  # fmt: skip
    _same_state(rig.group, rig.twin)
    got = _received(members, _sent(rig))
    for s in members:
        assert got[s.getsockname()] == rig.twin.transport.sent.get(s.getsockname(), [])


@pytest.mark.parametrize("engine", ["c", "python"])
def test_the_serving_loop_keeps_expiry_stats_and_membership_right(engine):
    """The real data port (C: its thread in rn_relay_serve) with housekeeping on the loop's
    thread: forwarded TRANSFERs keep their sender alive, a silent member expires and gets no
    more datagrams, and the counters are current at every snapshot."""
    from test_relay import group_of, need_engine

    need_engine(engine)
    relay, (a, b) = group_of(engine, 2, registrant_timeout=0.5)  # housekeeping every 50 ms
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


def test_an_idle_ports_thread_sleeps_long_and_still_stops_at_once():
    """An idle group's serving thread waits in C for WAIT_MS (a second: 150 idle groups
    woken every 50 ms took 11 % of a core), and close() still stops it at once: an empty
    datagram to its own port wakes it. Closing frees the port for the next group."""
    from rinions.net.relay.relay_native import WAIT_MS

    assert WAIT_MS >= 500
    for _ in range(5):
        port = new_port("c", 0)
        group = Group(b"IDLE", KEY, port.port, port, RelayConfig(), 0.0)
        port.attach(group)
        time.sleep(0.05)  # the thread is waiting in rn_relay_serve
        started = time.monotonic()
        port.close()
        port.join(WAIT_MS / 1000 + 1)
        assert port.finished
        assert time.monotonic() - started < 0.25 * WAIT_MS / 1000
        assert not group.stats.drops  # the wake-up is no datagram of the group's
        again = data_socket(HOST, port.port)  # the port is free again
        assert again is not None
        again.close()
