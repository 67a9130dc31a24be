"""The cluster's two C paths against the Python relay, datagram by datagram.

* **Out**: with the C engine a group's fast path puts the copies for the cluster's pinned
  member (the tap) into an outbox in memory, packed as a cluster batch, and rings the tap with
  one 1-byte datagram when the outbox was empty; the Python engine sends every copy to the
  tap. Whatever the batch, the tap must get the same datagrams in either engine, and the same
  the Python logic (a twin group) decides to send it.
* **In**: ``fanout_packed`` parses another node's batch and sends its datagrams; the C parser
  must accept exactly what :func:`~rinions.net.relay.cluster_rules.unpack_body` accepts, and
  send the same datagrams in the same order, or nothing.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time

import numpy as np
import pytest
import test_relay_fast as fast
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_relay_fast import (
    HOST,
    KEY,
    OPS,
    Recorder,
    _datagram,
    _enrol,
    _received,
    _transfer,
    new_port,
)

from rinions.formats import Command
from rinions.net.relay import cluster_rules as rules
from rinions.net.relay.config import RelayConfig
from rinions.net.relay.state import Group

LOOPBACK = struct.unpack("!I", socket.inet_aton(HOST))[0]
LABEL = b"rinions-cluster"
kind = fast.kind  # the fixtures: each engine's data port, the member sockets
members = fast.members


class TapRig:
    """A data port of one engine with the cluster's tap pinned in its group (outbox on where
    the engine has one), and the twin group of the Python logic with the same tap."""

    def __init__(self, kind, capacity: int = 4 << 20) -> None:
        self.tap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tap.bind((HOST, 0))
        self.tap.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.tap_address = self.tap.getsockname()
        self.port = new_port(*kind)
        config = RelayConfig()
        self.group = Group(b"G", KEY, self.port.port, self.port, config, 0.0)
        self.twin = Group(b"G", KEY, self.port.port, Recorder(), config, 0.0)
        for group in (self.group, self.twin):
            group.pin(LOOPBACK, self.tap_address[1], LABEL)
        self.outbox = self.port.tap_outbox(capacity)
        self.port.attach(self.group, serve=False)

    def feed(self, batch, now: float) -> None:
        self.port.feed([(data, (HOST, sport)) for data, sport in batch], now)
        for data, sport in batch:
            self.twin.handle(data, LOOPBACK, sport, now)

    def tapped(self) -> tuple[int, list[bytes], list[bytes]]:
        """(bells, datagrams, the twin's) the tap got since the last call: what reached its
        socket and, after a bell, what the outbox held; and what the twin sent it."""
        want = self.twin.transport.sent.pop(self.tap_address, [])
        expect = len(want)
        got = _received([self.tap])[self.tap_address]
        bells = sum(1 for d in got if len(d) == 1)
        out = [d for d in got if len(d) > 1]
        for payload, count in self.port.take_tapped(rules.MAX_BATCH_BYTES, rules.BATCH_MAGIC):
            datagrams = rules.unpack(payload)
            assert len(datagrams) == count and len(payload) <= rules.MAX_BATCH_BYTES
            out += [bytes(d) for d in datagrams]
        while not self.outbox and len(out) < expect:  # the rest of what came by UDP
            more = _received([self.tap], {self.tap_address: expect - len(out)})
            if not more[self.tap_address]:
                break
            out += [d for d in more[self.tap_address] if len(d) > 1]
        return bells, out, want

    def close(self) -> None:
        self.port.close()
        self.port.join()
        self.tap.close()


@pytest.fixture
def tap_rig(kind):
    r = TapRig(kind)
    yield r
    r.close()


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(ops=OPS)
def test_the_tap_gets_what_the_python_logic_sends_it_in_either_engine(tap_rig, members, ops):
    rig = tap_rig
    rig.tapped()
    setup = [d for k in range(3) for d in _enrol(k, members)]
    batch = setup + [_datagram(op, members, seq) for seq, op in enumerate(ops)]
    rig.feed(batch, 1.0)
    bells, got, want = rig.tapped()
    transfers = [d for d in want if d[0] == 3]  # TRANSFERs keep their order in the outbox
    assert [d for d in got if d[0] == 3] == transfers
    assert sorted(got) == sorted(want)
    assert bells <= (1 if rig.outbox else 0)
    _received(members)  # drain for the next example


def test_the_bell_rings_once_per_emptied_outbox(kind, members):
    rig = TapRig(kind)
    try:
        if not rig.outbox:
            pytest.skip("platform: the Python engine has no outbox (its tap gets every copy)")
    finally:
        if not rig.outbox:
            rig.close()
    try:
        setup = [d for k in range(2) for d in _enrol(k, members)]
        rig.feed(setup, 0.0)
        rig.tapped()
        sport = members[0].getsockname()[1]
        for round_ in range(3):
            for i in range(5):  # five receive batches, one bell
                rig.feed([(_transfer(0, round_ * 10 + i, members), sport)], 1.0 + i * 0.01)
            bells, got, want = rig.tapped()
            assert bells == 1 and got == want and len(got) == 5
        assert rig.group.stats.drops.get("cluster_outbox_full", 0) == 0
    finally:
        rig.close()


def test_a_full_outbox_drops_and_counts_and_writes_nothing_outside(kind, members):
    if kind[0] != "c":
        pytest.skip("platform: the Python engine has no outbox")
    sent = [_transfer(0, i, members) for i in range(5)]
    rig = TapRig(kind, capacity=2 * (2 + len(sent[0])) + 10)  # room for two entries
    try:
        rig.feed([d for k in range(2) for d in _enrol(k, members)], 0.0)
        sport = members[0].getsockname()[1]
        rig.feed([(d, sport) for d in sent], 1.0)
        _, got, want = rig.tapped()
        assert got == sent[:2] and want == sent
        with rig.port.hold():
            pass
        assert rig.group.stats.drops["cluster_outbox_full"] == 3
        # after the take there is room again, and the members got all five regardless
        rig.feed([(sent[0], sport)], 2.0)
        assert rig.tapped()[1] == [sent[0]]
    finally:
        rig.close()


@pytest.mark.parametrize("split_min", [0, 2], ids=["c-direct", "c-split"])
def test_a_nodes_own_members_get_a_receive_batch_after_it_is_published(members, split_min):
    """With a NATS route the serving thread publishes each receive batch before this node's
    own members get their copies, the sender's echo included: the other nodes' path is the
    longer one. So in C (``rn_relay_serve``) and where a big batch's sends are collected and
    split between two threads (``split_min``). At each publish the members hold no copy of
    that batch yet; afterwards every member has every TRANSFER once, in order."""
    from rinions._native import ffi

    port = new_port("c", split_min)
    group = Group(b"G", KEY, port.port, port, RelayConfig(), 0.0)
    tap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tap.bind((HOST, 0))
    group.pin(LOOPBACK, tap.getsockname()[1], LABEL)
    port.tap_direct(rules.BATCH_MAGIC, 1 << 16)
    published: list[tuple[list[bytes], list[int]]] = []  # (batch, copies members held then)
    got: list[list[bytes]] = [[] for _ in members]

    def drain() -> list[int]:
        held = []
        for k, m in enumerate(members):
            m.setblocking(False)
            before = len(got[k])
            with contextlib.suppress(BlockingIOError):
                while True:
                    got[k].append(m.recv(4096))
            held.append(len(got[k]) - before)
        return held

    @ffi.callback("void(void *, const unsigned char *, size_t, int32_t)")
    def publish(ctx, batch, size, count):  # the data-port thread, holding the group's lock
        body = ffi.buffer(batch, size)[len(rules.BATCH_MAGIC) :]
        published.append(([bytes(d) for d in rules.unpack_body(body)], drain()))

    try:
        port.attach(group)
        for k in range(3):
            for data, _ in _enrol(k, members):
                members[k].sendto(data, (HOST, port.port))
        deadline = time.monotonic() + 2
        while len(group.members) - group.pinned < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        drain()  # the replies and DELETE announcements
        g = port.cluster_handles()[0]
        with port.hold():
            g.publish, g.publish_ctx = publish, ffi.NULL
        sent = [_transfer(0, i, members) for i in range(60)]
        for burst in range(0, len(sent), 20):  # bursts: receive batches of several
            for data in sent[burst : burst + 20]:
                members[0].sendto(data, (HOST, port.port))
            time.sleep(0.05)
        deadline = time.monotonic() + 2
        while sum(len(b) for b, _ in published) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.01)
        with port.hold():
            g.publish = ffi.NULL
        time.sleep(0.05)
        drain()
        assert [d for batch, _ in published for d in batch] == sent
        before, seen = 0, np.zeros(len(members), int)  # published before; members got
        for batch, held in published:
            seen += held
            assert (seen[:3] <= before).all()  # nothing of this batch yet, nor of later ones
            before += len(batch)
        assert len(published) < len(sent)  # several datagrams per receive batch
        for k in range(3):
            assert [d for d in got[k] if d[0] == Command.TRANSFER] == sent
    finally:
        port.close()
        port.join()
        tap.close()


# -- other nodes' batches -----------------------------------------------------------------

#: entries of every length around what a relay forwards (64-2048 bytes), with the group's key
#: or another one in the key field
ENTRIES = st.lists(st.tuples(st.one_of(st.integers(0, 700), st.integers(2000, 2100)),
                             st.booleans(), st.binary(min_size=0, max_size=40)),
                   max_size=12)  # fmt: skip


def keyed_entry(n: int, ours: bool, noise: bytes) -> bytes:
    key = KEY if ours else b"L" * len(KEY)
    return (b"\x01\x00\x00\x00" + key + noise + bytes(n))[:n]


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(entries=ENTRIES, cut=st.one_of(st.none(), st.integers(0, 9000)), with_key=st.booleans())
def test_a_packed_batch_is_parsed_and_sent_alike_or_refused_alike(kind, members, entries, cut,
                                                                  with_key):  # fmt: skip
    datagrams = [keyed_entry(*e) for e in entries]
    key = KEY if with_key else None
    payload = b"".join(rules.pack(datagrams)) if datagrams else rules.BATCH_MAGIC
    body = rules.body_of(payload)
    if cut is not None:
        body = body[: min(cut, len(body))]
    port = new_port(*kind)
    group = Group(b"G", KEY, port.port, port, RelayConfig(), 0.0)
    port.attach(group, serve=False)
    try:
        port.feed([(d, (HOST, sport)) for k in range(2) for d, sport in _enrol(k, members)], 0.0)
        _received(members)
        try:
            want = [bytes(d) for d in rules.unpack_body(body, key)]
        except ValueError:
            want = None
        with port.hold():
            if want is None:
                with pytest.raises(ValueError):
                    port.fanout_packed(body, group.dests, None, key)
                sent = 0
            else:
                sent, count = port.fanout_packed(body, group.dests, np.array([1]), key)
                assert count == len(want) and sent == len(want)
        got = _received(members, {members[1].getsockname(): sent})
        assert got[members[0].getsockname()] == []  # not picked
        assert got[members[1].getsockname()] == (want or [])
    finally:
        port.close()
        port.join()


def test_takes_racing_a_feeding_thread_lose_nothing_uncounted_and_keep_the_order(kind, members):
    """A small outbox, filled by one thread while another takes small batches: every copy
    arrives in order, or is counted as dropped for want of room."""
    if kind[0] != "c":
        pytest.skip("platform: the Python engine has no outbox")
    sent = [_transfer(0, i, members) for i in range(3000)]
    entry = 2 + len(sent[0])
    rig = TapRig(kind, capacity=40 * entry)
    try:
        rig.feed([d for k in range(2) for d in _enrol(k, members)], 0.0)
        rig.tapped()
        sport = members[0].getsockname()[1]
        limit = len(rules.BATCH_MAGIC) + 2 * entry  # two entries a batch at most

        def feeder() -> None:
            for i in range(0, len(sent), 3):
                rig.port.feed([(d, (HOST, sport)) for d in sent[i : i + 3]], 1.0 + i * 1e-4)

        thread = threading.Thread(target=feeder)
        thread.start()
        got: list[bytes] = []
        while thread.is_alive():
            for payload, count in rig.port.take_tapped(limit, rules.BATCH_MAGIC):
                assert len(payload) <= limit and count <= 2
                got += [bytes(d) for d in rules.unpack(payload)]
        thread.join()
        for payload, _ in rig.port.take_tapped(limit, rules.BATCH_MAGIC):
            got += [bytes(d) for d in rules.unpack(payload)]
        with rig.port.hold():
            pass
        dropped = rig.group.stats.drops.get("cluster_outbox_full", 0)
        # how much the taker gets depends on the scheduler; at least two batches of it
        assert len(got) + dropped == len(sent) and len(got) > 2
        index = {d: i for i, d in enumerate(sent)}
        order = [index[d] for d in got]
        assert order == sorted(order)  # a subsequence of what was sent, in order
        _received(members)
    finally:
        rig.close()
