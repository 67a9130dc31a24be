"""Flood: 100,000 random datagrams at the login and data ports while a group relays.

The relay must keep forwarding the legitimate group throughout, and its drop counters
must account for every garbage datagram, by reason.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from test_relay import ENGINES, HOST, Client, make_config, need_engine

from rinions.formats import Command, Reply
from rinions.relay import RelayThread

FLOOD = 100_000
CHUNK = 250


def garbage(rng: np.random.Generator, key: bytes, n: int) -> list[bytes]:
    """Random datagrams: pure noise, runts, and well-formed headers with our key from
    senders that are not registrants."""
    out = []
    sizes = rng.integers(0, 600, n)
    blob = rng.integers(0, 256, int(sizes.sum()) + 64 * n, dtype=np.uint8).tobytes()
    at = 0
    for i, size in enumerate(sizes.tolist()):
        data = bytearray(blob[at : at + size])
        at += size
        if i % 5 == 0 and size >= 64:  # right key, unknown registrant
            data[0] = Command.TRANSFER
            data[4:20] = key
            data[58:60] = b"\x00\x01"  # header port 1: nobody registered there
        out.append(bytes(data))
    return out


def wait_for(relay: RelayThread, count: int, timeout: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        stats = relay.stats()
        if stats["datagrams_in"] >= count or time.monotonic() > deadline:
            return stats
        time.sleep(0.005)


@pytest.mark.parametrize("engine", ENGINES)
def test_flood_keeps_group_relaying_and_counts_garbage(engine):
    need_engine(engine)
    relay = RelayThread(config=make_config(group_key_prefix=b"NSL_"), engine=engine).start()
    try:
        a, b = Client(relay, b"a" * 36), Client(relay, b"b" * 36)
        for c in (a, b):
            assert c.login().reply == Reply.OK and c.regist().reply == Reply.OK
        base = wait_for(relay, 6)["datagrams_in"]  # 2 LOGINs, 2 REGISTs, 2 ALIVEs
        rng = np.random.default_rng(7)
        junk = garbage(rng, a.key, FLOOD)
        flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        flood.bind((HOST, 0))
        login_addr, data_addr = (HOST, relay.login_port), (HOST, a.data_port)
        legit_sent, received = 0, {a: 0, b: 0}
        sent = 0
        for start in range(0, FLOOD, CHUNK):
            for i, data in enumerate(junk[start : start + CHUNK]):
                flood.sendto(data, login_addr if (start + i) % 2 else data_addr)
            sent += CHUNK
            a.send(a.transfer(legit_sent))
            legit_sent += 1
            wait_for(relay, base + sent + legit_sent)
            for c in (a, b):
                received[c] += len(c.recv_all(0.0005)) if legit_sent % 10 == 0 else 0
        for c in (a, b):
            received[c] += len(c.recv_all(0.3))
        stats = wait_for(relay, base + FLOOD + legit_sent)
        assert received == {a: legit_sent, b: legit_sent}
        assert stats["datagrams_in"] == base + FLOOD + legit_sent
        drops = stats["drops"]
        assert stats["dropped"] == FLOOD
        login_junk = junk[1::2]
        data_junk = junk[0::2]
        runts_login = sum(len(d) < 64 for d in login_junk)
        assert drops.get("runt", 0) == runts_login + sum(len(d) < 64 for d in data_junk)
        assert drops["bad_prefix"] == len(login_junk) - runts_login
        assigned = sum(len(d) >= 64 and d[4:20] == a.key for d in data_junk)
        assert drops["not_registered"] == assigned
        assert drops["bad_key"] == sum(len(d) >= 64 and d[4:20] != a.key for d in data_junk)
        flood.close()
    finally:
        relay.stop()
