"""Authenticated groups at the relay, and what forged REGISTs can point at a victim (issue 13,
findings 2 and 4): the rules without sockets, then both engines on loopback with forgers on
another port of the same host and on another source address (127.0.0.2)."""

from __future__ import annotations

import socket

import pytest
from test_relay import HOST, Client, need_engine, start, wait_until
from test_relay_state import World

from rinions.formats import AUTH_CONTROL_TRAILER, Command, Reply
from rinions.net import codec as p
from rinions.net.group_auth import GroupKeys
from rinions.net.relay.auth_group import AuthGroup
from rinions.net.relay.config import ip_to_int

SECRET = "correct horse battery staple"
A, B, M = ip_to_int("10.0.0.1"), ip_to_int("10.0.0.2"), ip_to_int("10.0.0.66")
UA, UB = b"a" * 36, b"b" * 36


@pytest.fixture(scope="module")
def keys() -> GroupKeys:
    return GroupKeys(SECRET, "NSL_TEST")


def _auth_world(keys: GroupKeys):
    w = World()
    out = w.core.login(p.login(b"NSL_TEST") + keys.login_trailer(), A, w.now)
    h = p.decode_header(out)
    g = next(g for g in w.core.groups.values() if isinstance(g, AuthGroup))
    for uuid, ip, port in ((UA, A, 5001), (UB, B, 5002)):
        g.handle(keys.sign(p.regist(h.key, uuid)), ip, port, w.now)
        g.handle(keys.sign(p.alive(h.key, uuid, port, 0)), ip, port, w.now)
    assert [p.decode_header(d).reply for d, _ in g.transport.take()] == [Reply.OK, Reply.OK]
    return w, g


def test_the_verify_key_is_part_of_the_groups_identity(keys):
    w = World()
    plain = p.decode_header(w.core.login(p.login(b"NSL_TEST"), A, w.now))
    mine = p.decode_header(w.core.login(p.login(b"NSL_TEST") + keys.login_trailer(), A, w.now))
    other = GroupKeys("another secret entirely", "NSL_TEST")
    theirs = p.decode_header(w.core.login(p.login(b"NSL_TEST") + other.login_trailer(), M, w.now))
    again = p.decode_header(w.core.login(p.login(b"NSL_TEST") + keys.login_trailer(), B, w.now))
    assert len({plain.port, mine.port, theirs.port}) == 3  # no first-come race for the name
    assert (again.port, again.key) == (mine.port, mine.key)
    assert len(w.core.groups) == 3


def _flipped(data: bytes) -> bytes:
    """``data`` with the lowest bit of its last byte changed (setting the byte to 0 left a
    signature whose last byte was 0 valid: one run in 256 failed)."""
    return data[:-1] + bytes([data[-1] ^ 1])


def test_control_messages_without_a_fresh_signature_are_dropped(keys):
    w, g = _auth_world(keys)
    k = g.key
    stranger = GroupKeys("not the group's secret", "NSL_TEST")
    captured = keys.sign(p.logout(k, UA, 5001))
    forged = [
        (p.regist(k, UA), M, 6000),  # unsigned REGIST of A's UUID
        (stranger.sign(p.regist(k, UA)), M, 6000),  # signed with another key
        (p.logout(k, UA, 5001), A, 5001),  # unsigned, even from A's own socket
        (p.delete(k, UA, 5001), A, 5001),
        (p.alive(k, UA, 5001, 1), A, 5001),  # would throttle A to 1 fps
        (captured, A, 6001),  # A's real LOGOUT from another port of A's host
        (captured, M, 5001),  # ... and from another address
        (_flipped(keys.sign(p.regist(k, UB))), M, 6000),  # a bit of the signature changed
    ]
    for data, ip, port in forged:
        g.handle(data, ip, port, w.now + 1)
    assert g.transport.take() == []  # no reply, no fan-out
    assert [m.uuid_field for m in g.members] == [UA, UB]
    assert g.period.tolist() == [0.0, 0.0]
    assert sum(g.stats.drops[r] for r in ("bad_proof", "not_registered")) == len(forged)
    g.handle(captured, A, 5001, w.now + 2)  # the real one, from A's socket: it counts
    assert [m.uuid_field for m in g.members] == [UB]
    g.handle(captured, A, 5001, w.now + 2)  # replayed: the counter is not fresh
    assert g.stats.drops["not_registered"] >= 1


def test_a_replayed_regist_does_not_move_a_member_but_a_fresh_one_does(keys):
    w, g = _auth_world(keys)
    first = keys.sign(p.regist(g.key, UA))
    g.handle(first, A, 5001, w.now)  # same socket: ALRDY
    assert p.decode_header(g.transport.take()[0][0]).reply == Reply.REGIST_ALRDY
    g.handle(first, M, 7000, w.now)  # replayed from elsewhere
    assert g.stats.drops["replayed"] == 1 and g.transport.take() == []
    assert (g.by_uuid[b"a" * 36].ip, g.by_uuid[b"a" * 36].nat_port) == (A, 5001)
    g.handle(keys.sign(p.regist(g.key, UA)), A, 5999, w.now)  # NAT rebinding: a new port
    assert p.decode_header(g.transport.take()[0][0]).reply == Reply.OK
    assert g.by_uuid[b"a" * 36].nat_port == 5999 and len(g.members) == 2


def test_data_count_only_from_the_exact_registered_socket(keys):
    w, g = _auth_world(keys)
    frame = keys.seal(p.encode_header(p.Header(Command.TRANSFER, key=g.key, uuid=UA, port=5001)))
    g.handle(frame, A, 6001, w.now)  # same IP and header port, other source port
    g.handle(frame, M, 5001, w.now)
    assert g.transport.take() == [] and g.stats.drops["not_registered"] == 2
    g.handle(frame, A, 5001, w.now)
    assert sorted(to for _, to in g.transport.take()) == [("10.0.0.1", 5001), ("10.0.0.2", 5002)]


def test_plain_groups_keep_the_original_rule():
    """Source IP and header port, as the original: an original client sends TRANSFER,
    DELETE and LOGOUT from sockets other than the one it registered from."""
    w = World()
    h = p.decode_header(w.core.login(p.login(b"NSL_TEST"), A, w.now))
    g = w.group()
    g.handle(p.regist(h.key, UA), A, 8100, w.now)
    g.handle(p.alive(h.key, UA, 8100, 0), A, 8100, w.now)
    g.transport.take()
    frame = p.encode_header(p.Header(Command.TRANSFER, key=g.key, uuid=UA, port=8100))
    g.handle(frame, A, 40000, w.now)  # the send socket
    assert [to for _, to in g.transport.take()] == [("10.0.0.1", 8100)]
    g.handle(p.logout(h.key, UA, 8100), A, 40001, w.now)
    assert not g.members


def test_forged_regists_alone_send_a_victim_nothing():
    """Finding 4: REGISTs that seem to come from a victim (forged source) make it a member,
    but a member receives only after an ALIVE from exactly there, which the victim never
    sends; an original client sends one from its receive socket at once."""
    w = World()
    h = p.decode_header(w.core.login(p.login(b"NSL_TEST"), A, w.now))
    g = w.group()
    g.handle(p.regist(h.key, UA), A, 8100, w.now)
    g.handle(p.alive(h.key, UA, 8100, 0), A, 8100, w.now)
    victim = ip_to_int("192.0.2.9")
    for i in range(20):
        g.handle(p.regist(h.key, b"%036d" % i), victim, 9000 + i, w.now)
    g.transport.take()
    frame = p.encode_header(p.Header(Command.TRANSFER, key=g.key, uuid=UA, port=8100))
    frame += bytes(2048 - len(frame))
    for _ in range(10):
        g.handle(frame, A, 40000, w.now)
    g.handle(p.delete(h.key, UA, 8100), A, 40000, w.now)
    sent = g.transport.take()
    assert sum(len(d) for d, (ip, _) in sent if ip == "192.0.2.9") == 0
    assert len(sent) == 11  # to A only


def test_members_behind_one_address_are_capped_but_leave_room_for_a_nat():
    w = World()
    h = p.decode_header(w.core.login(p.login(b"NSL_TEST"), A, w.now))
    g = w.group()
    replies = []
    for i in range(30):
        g.handle(p.regist(h.key, b"%036d" % i), M, 9000 + i, w.now)
        replies.append(p.decode_header(g.transport.take()[0][0]).reply)
    limit = w.config.max_members_per_source
    assert limit >= 21  # carrier-grade NAT: 21 and more members behind one address
    assert replies == [Reply.OK] * limit + [Reply.NG] * (30 - limit)
    g.handle(p.regist(h.key, UB), B, 5002, w.now)  # another address still gets in
    assert p.decode_header(g.transport.take()[0][0]).reply == Reply.OK


# -- both engines on loopback ----------------------------------------------------------------


class Member(Client):
    """A member of the authenticated group: everything from its one socket, with proofs."""

    def __init__(self, relay, uuid: bytes, keys: GroupKeys, host: str = HOST) -> None:
        super().__init__(relay, uuid)
        self.keys = keys
        if host != HOST:
            self.sock.close()
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((host, 0))
            self.port = self.sock.getsockname()[1]

    def join(self) -> None:
        self.sock.sendto(p.login(b"NSL_TEST") + self.keys.login_trailer(),
                         (HOST, self.relay.login_port))  # fmt: skip
        h = p.decode_header(self.sock.recv(2048))
        self.key, self.data_port = h.key, h.port
        self.sent = [self.keys.sign(p.regist(self.key, self.uuid))]
        self.send(self.sent[0])
        assert p.decode_header(self.recv()).reply == Reply.OK
        self.sent.append(self.keys.sign(p.alive(self.key, self.uuid, self.port, 0)))
        self.send(self.sent[1])

    def frame(self, msec: int) -> bytes:
        return self.keys.seal(self.transfer(msec))


def _forgeries(a: Member, keys: GroupKeys) -> list[bytes]:
    """Everything an attacker can make of A's identity without the secret, A's proofs it
    captured on the way (its REGIST, ALIVE and a frame) included."""
    k, u, port = a.key, a.uuid, a.port
    frame = a.frame(7)
    a.send(frame)
    assert a.recv() == frame
    captured = [*a.sent, frame]
    plain = [a.transfer(9), p.alive(k, u, port, 1), p.delete(k, u, port), p.logout(k, u, port),
             p.regist(k, u)]  # fmt: skip
    tampered = [d[:-AUTH_CONTROL_TRAILER] + bytes(AUTH_CONTROL_TRAILER) for d in a.sent]
    tampered += [_flipped(keys.sign(p.logout(k, u, port)))]
    return captured + plain + tampered


@pytest.mark.parametrize("engine", ["c", "python"])
def test_forged_datagrams_from_another_port_and_address_are_all_rejected(engine, keys):
    need_engine(engine)
    relay = start(engine)
    a, b = Member(relay, UA, keys), Member(relay, UB, keys)
    same_host = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    same_host.bind((HOST, 0))
    elsewhere = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    elsewhere.bind(("127.0.0.2", 0))
    try:
        a.join()
        b.join()
        wait_until(lambda: relay.stats()["registrants"] == 2)
        forged = _forgeries(a, keys)
        assert b.recv_all(0.3)  # A's frame
        before = relay.stats()
        for sock in (same_host, elsewhere):
            for data in forged:
                sock.sendto(data, (HOST, a.data_port))
        total = 2 * len(forged)
        wait_until(lambda: relay.stats()["datagrams_in"] - before["datagrams_in"] >= total)
        after = relay.stats()
        assert after["datagrams_out"] == before["datagrams_out"]  # no reply, no fan-out
        dropped = sum(after["drops"].values()) - sum(before["drops"].values())
        assert dropped == total  # 100 %
        assert after["registrants"] == 2
        genuine = a.frame(1)
        a.send(genuine)
        assert b.recv() == genuine and a.recv() == genuine  # not evicted, not throttled
        assert b.recv_all(0.3) == [] and a.recv_all(0.1) == []  # no forgery reached anyone
    finally:
        for s in (a, b, same_host, elsewhere):
            s.close()
        relay.stop()


@pytest.mark.parametrize("engine", ["c", "python"])
def test_a_fresh_signed_regist_moves_a_member_behind_a_new_nat_port(engine, keys):
    need_engine(engine)
    relay = start(engine)
    a, b = Member(relay, UA, keys), Member(relay, UB, keys)
    try:
        a.join()
        b.join()
        moved = Member(relay, UA, keys)  # A's new socket (its NAT mapping changed)
        moved.join()
        wait_until(lambda: relay.stats()["registrants"] == 2)
        frame = b.frame(3)
        b.send(frame)
        assert moved.recv() == frame and a.recv_all(0.3) == []
        moved.close()
    finally:
        a.close()
        b.close()
        relay.stop()


@pytest.mark.parametrize("engine", ["c", "python"])
def test_forged_regists_from_a_victim_get_it_no_fanout(engine):
    """Both engines: REGISTs from the victim's address (as a forged source would look) give
    it no copy of the group's traffic until it sends an ALIVE itself."""
    need_engine(engine)
    relay = start(engine)
    a = Client(relay, UA)
    victims = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(20)]
    try:
        a.login()
        a.regist()
        for i, victim in enumerate(victims):
            victim.bind(("127.0.0.2", 0))
            victim.sendto(p.regist(a.key, b"%036d" % i), (HOST, a.data_port))
        wait_until(lambda: relay.stats()["registrants"] == 21)
        for victim in victims:
            victim.settimeout(1.0)
            assert p.decode_header(victim.recv(2048)).reply == Reply.OK  # 64 bytes each
        big = a.transfer() + bytes(2048 - len(a.transfer()))
        for _ in range(10):
            a.send(big)
        assert len(a.recv_all(0.3)) == 10
        for victim in victims:
            victim.settimeout(0.05)
            with pytest.raises(socket.timeout):
                victim.recv(2048)
    finally:
        a.close()
        for victim in victims:
            victim.close()
        relay.stop()


def test_the_keys_and_trailers_are_pinned(keys):
    """Known answers: members of one group must derive the same keys on every version and
    platform (scrypt, BLAKE2b, Ed25519 are deterministic), and the trailer bytes are as
    docs/compatibility.md lists them."""
    assert keys.verify_key.hex() == (
        "ec15d7a5b9af6f78420a01f939758dce139d33f77e4490298b3e17e3824e3385"
    )
    assert keys.fingerprint.hex() == "16f3f80c7b3a9f76"
    frame = keys.seal(b"\x04" + bytes(63), counter=5)
    mac = "dd698808f47c3a6f650460f38853ec96"
    assert frame[64:].hex() == "526e413103" + "0000000000000005" + mac
    control = keys.sign(b"\x06" + bytes(63), counter=7)
    assert control[64:78].hex() == "526e413102" + "0000000000000007" + "69"
    assert len(control) == 64 + 77 and len(frame) == 64 + 29
    login = p.login(b"NSL_TEST") + keys.login_trailer()
    assert login[64:69] == b"RnA1\x01" and login[69:] == keys.verify_key
