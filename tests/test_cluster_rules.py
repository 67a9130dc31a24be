"""The cluster's rules without NATS: batches, keys, claims, liveness, and the group hooks
(the pinned tap member, deferred REGIST, delivery of other nodes' datagrams)."""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest
from client_support import transfer
from hypothesis import given
from hypothesis import strategies as st

from rinions.formats import HDR_OFF_KEY, HEADER_SIZE, KEY_LENGTH, RELAY_DATAGRAM_MAX, Command, Reply
from rinions.net import codec as protocol
from rinions.net.relay import cluster_rules as rules
from rinions.net.relay.cluster_rules import Claim, Decision
from rinions.net.relay.config import RelayConfig
from rinions.net.relay.state import Group, RelayCore

_ALPHABET = set(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789xX")


# -- batches ---------------------------------------------------------------------------


#: what a relay forwards, so what a batch may hold: a header at least, at most the
#: original's 2048-byte buffer
FORWARDED = st.binary(min_size=HEADER_SIZE, max_size=RELAY_DATAGRAM_MAX)


@given(st.lists(FORWARDED, max_size=40), st.integers(64, 9000))
def test_batches_carry_every_datagram_in_order_within_the_limit(datagrams, limit):
    payloads = list(rules.pack(datagrams, limit))
    back = [bytes(d) for p in payloads for d in rules.unpack(p)]
    assert back == datagrams
    for payload in payloads:
        inside = rules.unpack(payload)
        assert len(payload) <= limit or len(inside) == 1  # only a lone big one goes over
    assert (not payloads) == (not datagrams)


def test_one_message_carries_many_small_datagrams():
    datagrams = [bytes([i]) * 200 for i in range(100)]
    payloads = list(rules.pack(datagrams))
    assert len(payloads) == 1
    assert len(payloads[0]) == len(rules.BATCH_MAGIC) + 100 * (2 + 200)


@given(st.lists(st.binary(min_size=HEADER_SIZE, max_size=300), min_size=1, max_size=5),
       st.data())
def test_a_cut_batch_is_refused_never_misread(datagrams, data):
    payload = next(rules.pack(datagrams))
    cut = data.draw(st.integers(len(rules.BATCH_MAGIC), len(payload) - 1))
    boundaries = {len(rules.BATCH_MAGIC)}
    at = len(rules.BATCH_MAGIC)
    for d in datagrams:
        at += 2 + len(d)
        boundaries.add(at)
    if cut in boundaries:  # a whole prefix of the datagrams: still a valid batch
        assert len(rules.unpack(payload[:cut])) < len(datagrams)
    else:
        with pytest.raises(ValueError):
            rules.unpack(payload[:cut])


def test_foreign_payloads_are_refused():
    with pytest.raises(ValueError, match="not a rinions batch"):
        rules.unpack(b"hello")


def test_no_batch_is_longer_than_a_node_packs():
    entry = (1000).to_bytes(2, "big") + bytes(1000)
    most = rules.BATCH_MAGIC + entry * ((rules.MAX_BATCH_BYTES - 3) // len(entry))
    assert len(rules.unpack(most)) == len(most) // len(entry)
    with pytest.raises(ValueError, match="more than a node packs"):
        rules.unpack(most + entry)  # whole, one entry too many
    biggest = bytes(rules.MAX_BATCH_BYTES - len(rules.BATCH_MAGIC) - 2)
    assert len(next(rules.pack([biggest]))) == rules.MAX_BATCH_BYTES
    with pytest.raises(ValueError, match="does not fit a batch"):
        list(rules.pack([biggest + b"!"]))


KEY = b"K" * KEY_LENGTH


def keyed(n: int, key: bytes = KEY) -> bytes:
    """n bytes with ``key`` in the header's key field (as much of it as fits)."""
    return (bytes(HDR_OFF_KEY) + key + bytes(max(0, n)))[:n]


@given(st.lists(st.tuples(st.integers(0, RELAY_DATAGRAM_MAX + 60), st.booleans()), min_size=1,
                max_size=6), st.booleans())  # fmt: skip
def test_a_batch_holds_only_what_a_relay_forwards_or_none_of_it_is_read(entries, with_key):
    """Each entry a relay would forward (a header at least, the original's 2048 bytes at most,
    with the group's key when the key is asked for), or the batch is refused whole: no node
    packs anything else, so it comes from a stranger."""
    datagrams = [keyed(n, KEY if ours else b"L" * KEY_LENGTH) for n, ours in entries]
    payload = rules.BATCH_MAGIC + b"".join(len(d).to_bytes(2, "big") + d for d in datagrams)
    key = KEY if with_key else None
    forwarded = all(HEADER_SIZE <= n <= RELAY_DATAGRAM_MAX and (ours or not with_key)
                    for n, ours in entries)  # fmt: skip
    if forwarded:
        assert [bytes(d) for d in rules.unpack(payload, key)] == datagrams
    else:
        with pytest.raises(ValueError, match="no relay forwards one|another group's key"):
            rules.unpack(payload, key)


# -- names and keys ----------------------------------------------------------------------


@given(st.binary(min_size=16, max_size=32), st.binary(min_size=1, max_size=16))
def test_relay_key_is_one_per_salt_and_group_in_the_original_alphabet(salt, name):
    key = rules.relay_key(salt, name)
    assert key == rules.relay_key(salt, name)
    assert len(key) == KEY_LENGTH and set(key) <= _ALPHABET
    assert key != rules.relay_key(salt, name + b"x")
    assert key != rules.relay_key(salt + b"x", name)


@given(st.binary(min_size=0, max_size=16), st.text("abcdefABCDEF0123456789-", max_size=36))
def test_claim_keys_are_valid_and_fold_case_as_the_relay(name, uuid):
    upper = rules.claim_key(name, uuid.upper().encode().ljust(36, b"\0"))
    lower = rules.claim_key(name, uuid.lower().encode())
    assert upper == lower
    assert all(c.isalnum() or c in "._-" for c in upper)
    assert rules.group_subject(name).startswith(rules.SUBJECT_PREFIX)
    assert " " not in rules.group_subject(name) and "*" not in rules.group_subject(name)


# -- claims ------------------------------------------------------------------------------

_claims = st.builds(Claim, st.text(max_size=12), st.text("0123456789abcdef", min_size=1,
                    max_size=16), st.integers(0, 2**32 - 1), st.integers(0, 65535))  # fmt: skip


@given(_claims)
def test_claims_round_trip(claim):
    assert Claim.decode(claim.encode()) == claim


@pytest.mark.parametrize("raw", [b"", b"{}", b"[1]", b"not json", b'{"node": 1}'])
def test_a_value_that_is_not_a_claim_decodes_to_none(raw):
    assert Claim.decode(raw) is None


@given(st.one_of(st.none(), _claims), _claims, st.booleans())
def test_decide(existing, mine, alive):
    decision = rules.decide(existing, mine, alive)
    if existing is None:
        assert decision is Decision.TAKE
    elif existing.instance == mine.instance:
        assert decision is Decision.OURS  # our own entry, whatever the liveness says
    else:
        assert decision is (Decision.TAKEN if alive else Decision.TAKE)


@given(st.lists(st.tuples(st.sampled_from("abc"), st.floats(0, 100)), max_size=20),
       st.floats(0, 120))  # fmt: skip
def test_liveness(beats, now):
    live = rules.Liveness("me", 0.0, dead_after=2.0)
    beats = sorted(beats, key=lambda b: b[1])
    last: dict[str, float] = {}
    for instance, t in beats:
        live.heard(instance, t)
        last[instance] = t
    now = max([now] + [t for _, t in beats])
    assert live.alive("me", now)
    for instance in "abc":
        since = last.get(instance, 0.0)  # never heard: alive only while we could not know
        assert live.alive(instance, now) == (now - since <= 2.0)
    live.restart(now)
    assert all(live.alive(i, now + 1.9) for i in "abcz")  # nothing known yet: no takeover
    assert not live.alive("z", now + 2.1)


# -- the group hooks ---------------------------------------------------------------------


class Wire:
    """A transport that records what went where."""

    def __init__(self) -> None:
        self.sent: list[tuple[bytes, tuple[str, int]]] = []

    def fanout(self, data, dests, idx):
        targets = dests.addresses if idx is None else [dests.addresses[i] for i in idx.tolist()]
        self.sent += [(bytes(data), t) for t in targets]
        return len(targets)

    def fanout_many(self, datagrams, dests, idx):
        return sum(self.fanout(d, dests, idx) for d in datagrams)

    def sendto(self, data, ip, port):
        self.sent.append((bytes(data), ("127.0.0.1", port)))

    def hold(self):
        return contextlib.nullcontext()

    def close(self):
        pass


class FakePeers:
    def __init__(self) -> None:
        self.claims: list[tuple[Group, bytes, int, int]] = []

    def relay_key(self, name: bytes) -> bytes:
        return rules.relay_key(b"salt", name)

    def opened(self, group):
        group.pin(0x7F000001, 9999, b"tap")

    def closed(self, group):
        pass

    def claim(self, group, data, ip, sport):
        self.claims.append((group, data, ip, sport))

    def released(self, group, member):
        pass


LOOP = 0x7F000001
TAP = ("127.0.0.1", 9999)


def _core(**config) -> tuple[RelayCore, Wire, FakePeers]:
    wire, peers = Wire(), FakePeers()
    core = RelayCore(RelayConfig(**config), lambda port: wire, peers=peers)
    return core, wire, peers


def _open(core: RelayCore) -> Group:
    reply = core.login(protocol.login("G"), LOOP, 0.0)
    assert reply is not None and protocol.decode_header(reply).reply == Reply.OK
    group = core.groups[b"G"]
    assert group.key == rules.relay_key(b"salt", b"G")  # the cluster's key, not a random one
    return group


def _regist(group: Group, peers: FakePeers, uuid: str, port: int, now: float = 0.0) -> int:
    group.handle(protocol.regist(group.key, uuid.encode()), LOOP, port, now)
    assert peers.claims, "a REGIST waits for the cluster's claim"
    _, data, ip, sport = peers.claims.pop()
    code = group.admit(data, ip, sport, now)
    # as an original client: an ALIVE from the registered socket proves it receives
    group.handle(protocol.alive(group.key, uuid.encode(), port, 0), LOOP, port, now)
    return code


def test_regist_waits_for_the_claim_and_the_tap_counts_for_no_rule():
    core, wire, peers = _core(max_registrants=2, registrant_timeout=5.0, max_idle_time=10.0)
    group = _open(core)
    assert group.pinned == 1 and core.snapshot()["registrants"] == 0
    wire.sent.clear()
    group.handle(protocol.regist(group.key, b"u" * 36), LOOP, 4001, 0.0)
    assert wire.sent == [] and len(peers.claims) == 1  # no answer before the claim
    _, data, ip, sport = peers.claims.pop()
    assert group.admit(data, ip, sport, 0.0) == Reply.OK
    assert protocol.decode_header(wire.sent[-1][0]).reply == Reply.OK
    assert _regist(group, peers, "v" * 36, 4002) == Reply.OK
    group.handle(protocol.regist(group.key, b"w" * 36), LOOP, 4003, 0.0)
    assert not peers.claims  # full (2 clients; the tap not counted): refused at once
    assert protocol.decode_header(wire.sent[-1][0]).reply == Reply.NG
    assert core.snapshot()["registrants"] == 2
    # the tap never expires; the clients do; then the group idles out despite the tap
    assert group.expire(100.0) == 2 and group.members[0].pinned
    assert group.idle(100.0)


def test_a_repeated_regist_from_the_same_socket_needs_no_claim():
    core, wire, peers = _core()
    group = _open(core)
    assert _regist(group, peers, "u" * 36, 4001) == Reply.OK
    group.handle(protocol.regist(group.key, b"u" * 36), LOOP, 4001, 1.0)
    assert not peers.claims
    assert protocol.decode_header(wire.sent[-1][0]).reply == Reply.REGIST_ALRDY


def test_forwards_reach_the_tap_and_deliveries_reach_only_local_clients():
    core, wire, peers = _core()
    group = _open(core)
    _regist(group, peers, "u" * 36, 4001)
    _regist(group, peers, "v" * 36, 4002)
    wire.sent.clear()
    group.handle(transfer("u" * 36, 1, 0.5, key=group.key, port=4001), LOOP, 5000, 1.0)
    assert sorted(t for _, t in wire.sent) == [("127.0.0.1", 4001), ("127.0.0.1", 4002), TAP]
    wire.sent.clear()
    remote = transfer("r" * 36, 1, 0.5, key=group.key, port=7000)
    group.deliver([remote, remote], 1.0)
    assert sorted(t for _, t in wire.sent) == [("127.0.0.1", 4001)] * 2 + [("127.0.0.1", 4002)] * 2
    # a client's rate request applies to other nodes' datagrams as to local ones
    alive = protocol.alive(group.key, b"v" * 36, 4002, 1)  # 1 fps
    group.handle(alive, LOOP, 4002, 1.0)
    wire.sent.clear()
    for i in range(10):
        group.deliver([remote], 1.0 + i * 0.01)
    to_v = [t for _, t in wire.sent if t == ("127.0.0.1", 4002)]
    to_u = [t for _, t in wire.sent if t == ("127.0.0.1", 4001)]
    assert len(to_u) == 10 and 1 <= len(to_v) <= 2  # 1 fps over 0.1 s (due may lag a period)
    assert not any(t == TAP for _, t in wire.sent)


def test_a_rate_limited_receiver_gets_a_batch_spread_over_its_time():
    """Batches from another node hold what its members sent since the last one: a receiver
    asking for 100 fps gets what fits 100 fps of that time, not one datagram per batch."""
    core, wire, peers = _core()
    group = _open(core)
    _regist(group, peers, "u" * 36, 4001)
    _regist(group, peers, "v" * 36, 4002)
    group.handle(protocol.alive(group.key, b"v" * 36, 4002, 100), LOOP, 4002, 1.0)  # 100 fps
    remote = [transfer("r" * 36, k, 0.5, key=group.key, port=7000) for k in range(10)]
    wire.sent.clear()
    for b in range(20):  # ten datagrams every 0.1 s: 100 per second, what v asked for
        group.deliver(remote, 2.0 + 0.1 * b)
    to_v = sum(1 for _, t in wire.sent if t == ("127.0.0.1", 4002))
    to_u = sum(1 for _, t in wire.sent if t == ("127.0.0.1", 4001))
    assert to_u == 200
    assert 180 <= to_v <= 200


def test_other_nodes_get_their_share_of_a_receiver_busy_with_local_senders():
    """Local senders alone fill v's 60 fps; batches from another node still get a fair part
    of it, and v never gets more than its rate (plus the delivery burst) in all."""
    from rinions.net.relay.cluster_peers import DELIVERY_BURST

    core, wire, peers = _core()
    group = _open(core)
    for uuid, port in (("u" * 36, 4001), ("w" * 36, 4003), ("v" * 36, 4002)):
        _regist(group, peers, uuid, port)
    group.handle(protocol.alive(group.key, b"v" * 36, 4002, 60), LOOP, 4002, 1.0)
    remote = [transfer("r" * 36, k, 0.5, key=group.key, port=7000) for k in range(4)]
    wire.sent.clear()
    t = 2.0
    for step in range(240):  # 4 s: u and w each at 30 fps, a batch of 4 every 0.133 s
        t = 2.0 + step / 60
        sender, port = (("u" * 36, 4001), ("w" * 36, 4003))[step % 2]
        group.handle(transfer(sender, step, 0.1, key=group.key, port=port), LOOP, port, t)
        if step % 8 == 7:
            group.deliver(remote, t + 0.001)
    to_v = [d for d, a in wire.sent if a == ("127.0.0.1", 4002)]
    from_remote = sum(1 for d in to_v if d[21:22] == b"r")
    period = (1000 // 60) / 1000
    assert len(to_v) <= (t - 2.0 + DELIVERY_BURST) / period + 2
    assert from_remote >= 0.25 * len(remote) * 30  # a fair part of the 120 it was sent


def test_delete_and_expiry_announcements_go_to_the_tap():
    core, wire, peers = _core(registrant_timeout=5.0)
    group = _open(core)
    _regist(group, peers, "u" * 36, 4001)
    wire.sent.clear()
    group.expire(10.0)
    deletes = [(d, t) for d, t in wire.sent if d[0] == Command.DELETE]
    assert TAP in [t for _, t in deletes]


def test_the_tap_is_fed_by_the_throttled_path_too():
    core, wire, peers = _core()
    group = _open(core)
    _regist(group, peers, "u" * 36, 4001)
    group.handle(protocol.alive(group.key, b"u" * 36, 4001, 10), LOOP, 4001, 0.0)
    assert group.throttled
    wire.sent.clear()
    for i in range(5):
        group.handle(transfer("u" * 36, 1, 0.5, key=group.key, port=4001), LOOP, 5000, 1 + i / 1e3)
    assert [t for _, t in wire.sent].count(TAP) == 5
    assert np.isinf(group.last_seen[0])


# -- the tap reader ---------------------------------------------------------------------


def test_the_tap_reader_returns_every_datagram_in_order_with_its_source_port():
    import socket

    from rinions.net.relay.cluster import python_drain

    taps = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(1)]
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    try:
        for tap in taps:
            tap.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            tap.bind(("127.0.0.1", 0))
            tap.setblocking(False)
        for s in senders:
            s.bind(("127.0.0.1", 0))
        sent = []
        for i in range(100):  # more than one recvmmsg batch
            data = bytes([i % 251]) * (1 + (i * 37) % 1400)
            sender = senders[i % 3]
            for tap in taps:
                sender.sendto(data, tap.getsockname())
            sent.append((sender.getsockname()[1], data))
        time.sleep(0.05)
        assert python_drain(taps[0], 4096) == sent
        assert python_drain(taps[0], 10) == []
    finally:
        for sock in taps + senders:
            sock.close()


def test_fanout_many_sends_the_same_in_both_engines():
    import socket

    from rinions import _native
    from rinions.net.relay.ports import PythonDataPort
    from rinions.net.relay.state import Destinations, Registrant

    if not _native.available("relay"):
        pytest.skip("platform: the C relay engine is not built here")
    from rinions.net.relay.relay_native import NativeDataPort

    receivers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    for r in receivers:
        r.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        r.bind(("127.0.0.1", 0))
        r.settimeout(1.0)
    dests = Destinations()
    dests.rebuild([Registrant(LOOP, r.getsockname()[1], b"u" * 36, "127.0.0.1", i)
                   for i, r in enumerate(receivers)])  # fmt: skip
    datagrams = [bytes([i]) * (64 + i * 7) for i in range(100)]  # more than one batch
    got = {}
    for name, make in (("c", NativeDataPort), ("python", PythonDataPort)):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        port = make(sock, sock.getsockname()[1])
        try:
            sent = port.fanout_many(datagrams, dests, np.array([0, 2]))
        finally:
            port.close()
        assert sent == 2 * len(datagrams)
        got[name] = [[receivers[k].recv(2048) for _ in datagrams] for k in (0, 2)]
    assert got["c"] == got["python"] == [datagrams, datagrams]
    receivers[1].setblocking(False)
    with pytest.raises(BlockingIOError):
        receivers[1].recv(2048)  # not picked
    for r in receivers:
        r.close()
