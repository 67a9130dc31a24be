"""Issue 13, finding 3: one host (or forged sources) must not exhaust the relay's groups."""

from __future__ import annotations

import socket

import pytest
from test_relay import ENGINES, HOST, Client, make_config, need_engine
from test_relay_state import UA, UB, World, transfer

from rinions.formats import Reply
from rinions.net import codec as p
from rinions.net.relay.config import ip_to_int
from rinions.relay import RelayThread

FLOOD = 98
PORTS = {"min_data_port": 9001, "max_data_port": 9000 + FLOOD}  # the flood could take them all
ATTACKER = ip_to_int("10.0.0.9")
LEGIT = ip_to_int("192.168.5.7")


def _flood(w: World, sources: list[int]) -> None:
    for i, ip in enumerate(sources):
        w.login(b"NSL_F%03d" % i, ip)


def _legit_group_works(w: World, name: bytes = b"NSL_LEGIT") -> None:
    h = w.login(name, LEGIT)
    assert h is not None and h.reply == Reply.OK and h.port
    g = w.group(name)
    g.handle(p.regist(h.key, UA), LEGIT, 5001, w.now + 0.5)
    g.handle(p.regist(h.key, UB), LEGIT + 1, 5002, w.now + 0.5)
    assert [p.decode_header(d).reply for d, _ in g.transport.take()] == [Reply.OK, Reply.OK]
    for uuid, ip, port in ((UA, LEGIT, 5001), (UB, LEGIT + 1, 5002)):
        g.handle(p.alive(h.key, uuid, port, 0), ip, port, w.now + 0.5)  # proves it receives
    g.handle(transfer(g), LEGIT, 5001, w.now + 0.6)
    assert [to for _, to in g.transport.take()] == [("192.168.5.7", 5001), ("192.168.5.8", 5002)]


def test_98_logins_from_one_host_leave_a_port_for_a_new_group():
    w = World(**PORTS)
    _flood(w, [ATTACKER] * FLOOD)
    assert len(w.core.groups) == w.config.max_groups_per_source
    assert w.core.snapshot()["drops"]["source_budget"] == FLOOD - w.config.max_groups_per_source
    _legit_group_works(w)


def test_forged_sources_across_an_address_range_cannot_starve_a_new_group():
    w = World(**PORTS)
    _flood(w, [ip_to_int(f"10.{i // 250}.{i % 250}.1") for i in range(3 * FLOOD)])
    assert len(w.core.groups) == FLOOD  # every port is taken by a pending group
    _legit_group_works(w)  # the oldest pending flood group made room
    # the registered group is never evicted by more flooding
    w.now += 1
    _flood(w, [ip_to_int(f"11.{i // 250}.{i % 250}.1") for i in range(3 * FLOOD)])
    assert b"NSL_LEGIT" in w.core.groups


def test_unregistered_groups_are_reclaimed_within_5_s_registered_ones_stay():
    w = World(**PORTS)
    _flood(w, [ATTACKER] * 3)
    _legit_group_works(w)
    w.core.housekeeping(w.now + 5.0)
    assert list(w.core.groups) == [b"NSL_LEGIT"]
    assert w.core.snapshot()["pending_reclaimed"] == 3


@pytest.mark.parametrize("engine", ENGINES)
def test_login_flood_from_one_host_then_a_new_group_works_over_udp(engine):
    need_engine(engine)
    relay = RelayThread(config=make_config(FLOOD, reply_rate=1e6), engine=engine).start()
    try:
        flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        flood.bind((HOST, 0))
        flood.settimeout(2.0)
        for i in range(FLOOD):
            flood.sendto(p.login(b"NSL_F%03d" % i), (HOST, relay.login_port))
            flood.recv(2048)
        a, b = Client(relay, b"a" * 36), Client(relay, b"b" * 36)
        for c in (a, b):  # another host: 127.0.0.2
            c.sock.close()
            c.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            c.sock.bind(("127.0.0.2", 0))
            c.port = c.sock.getsockname()[1]
            assert c.login(b"NSL_LEGIT").reply == Reply.OK
            assert c.regist().reply == Reply.OK
        a.send(a.transfer(7))
        assert len(b.recv()) == 504
        flood.close()
        a.close()
        b.close()
    finally:
        relay.stop()
