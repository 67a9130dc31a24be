"""A big group's fan-out split by receiver between the group thread and a helper sender (C
engine), and the same streams through the Python engine: every receiver gets every datagram,
in order, across rate limits and membership changes."""

from __future__ import annotations

import threading

import pytest
from test_relay import ENGINES, Client, group_of, need_engine, wait_until

from rinions.net import codec as p

RECEIVERS = 24
BURST = 16  #: datagrams sent back to back: receive batches of several datagrams
SPLIT_ALWAYS = 2  #: split every receive batch with at least 2 sends (the path under test)


@pytest.fixture(params=ENGINES)
def engine(request) -> str:
    need_engine(request.param)
    return request.param


def big_group(engine: str, extra: int = 0):
    return group_of(engine, RECEIVERS, size=2, max_registrants=RECEIVERS + extra,
                    max_members_per_source=RECEIVERS + extra,
                    split_min=SPLIT_ALWAYS)  # fmt: skip


def helpers() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.endswith("-send")]


def stream(sender: Client, clients: list[Client], bursts: int, start: int = 0,
           partial: frozenset[int] = frozenset()) -> tuple[list[bytes], dict]:  # fmt: skip
    """Send ``bursts`` bursts of TRANSFERs (numbered from ``start``, each with distinct
    payload bytes); after each burst every client reads what arrived (all of the burst,
    or whatever comes for the ``partial`` ones). Returns the datagrams sent and what each
    client received, in arrival order."""
    sent: list[bytes] = []
    got: dict[int, list[bytes]] = {i: [] for i in range(len(clients))}
    for b in range(bursts):
        burst = []
        for i in range(BURST):
            seq = start + b * BURST + i
            data = bytearray(sender.transfer(msec=seq))
            data[64:66] = seq.to_bytes(2, "big")  # payload differs per datagram too
            burst.append(bytes(data))
        for data in burst:
            sender.send(data)
        sent += burst
        for i, c in enumerate(clients):
            if i in partial:
                got[i] += c.recv_all(0.02)
                continue
            for _ in range(BURST):
                try:
                    got[i].append(c.recv(2.0))
                except TimeoutError:
                    break
    return sent, got


def test_split_forwards_every_datagram_to_every_receiver_in_order(engine):
    group, clients = big_group(engine)
    try:
        a = clients[0]
        sent, got = stream(a, clients, bursts=25)
        assert bool(helpers()) == (engine == "c"), "the split path was not taken"
        for i in range(RECEIVERS):
            assert got[i] == sent, f"receiver {i}: {len(got[i])}/{len(sent)} or out of order"
        stats = group.stats()
        assert stats["datagrams_out"] >= RECEIVERS * len(sent)
        assert stats["drops"].get("send_failed", 0) == 0
    finally:
        group.stop()
    wait_until(lambda: not helpers(), 2.0)  # the helper sender thread ends with the relay


def test_split_keeps_rate_limit_order_and_membership_changes(engine):
    group, clients = big_group(engine, extra=1)
    try:
        a, slow, last = clients[0], clients[5], clients[-1]
        handled = group.stats()["datagrams_in"] + 1
        slow.send(p.alive(slow.key, slow.uuid, slow.port, 10))  # 10 fps for this one only
        wait_until(lambda: group.stats()["datagrams_in"] >= handled)
        sent, got = stream(a, clients, bursts=4, partial=frozenset({5}))
        late = Client(group, b"z" * 36)  # joins, then one receiver leaves, mid-stream
        late.login()
        assert late.regist().reply == 1
        last.send(p.logout(last.key, last.uuid, last.port))
        wait_until(lambda: group.stats()["registrants"] == RECEIVERS)
        more, got2 = stream(a, [*clients[:-1], late], bursts=4, start=1000, partial=frozenset({5}))
        for i in range(RECEIVERS - 1):
            if i != 5:
                assert got[i] + got2[i] == sent + more, f"receiver {i}"
        assert got[RECEIVERS - 1] == sent  # left before the second part
        assert got2[RECEIVERS - 1] == more  # the late one: everything after joining
        slow_got = got[5] + got2[5]
        assert 1 <= len(slow_got) < len(sent + more) // 2  # throttled
        order = [(sent + more).index(d) for d in slow_got]  # a subsequence, in order
        assert order == sorted(order)
    finally:
        group.stop()


def test_split_membership_change_inside_one_batch(engine):
    group, clients = big_group(engine, extra=1)
    try:
        a, leaving = clients[0], clients[-1]
        late = Client(group, b"z" * 36)
        late.login()
        first = [a.transfer(msec=i) for i in range(BURST)]
        second = [a.transfer(msec=100 + i) for i in range(BURST)]
        third = [a.transfer(msec=200 + i) for i in range(BURST)]
        for data in first:  # back to back: one or two receive batches
            a.send(data)
        late.send(p.regist(late.key, late.uuid))
        late.send(p.alive(late.key, late.uuid, late.port, 0))  # data reach it from here on
        for data in second:
            a.send(data)
        leaving.send(p.logout(leaving.key, leaving.uuid, leaving.port))
        for data in third:
            a.send(data)
        for i, c in enumerate(clients[:-1]):
            assert c.recv_all(0.2) == first + second + third, f"receiver {i}"
        assert leaving.recv_all(0.1) == first + second
        got = late.recv_all(0.1)
        assert p.decode_header(got[0]).reply == 1
        assert got[1:] == second + third
    finally:
        group.stop()
