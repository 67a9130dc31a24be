"""Issue 13, finding 8: a TRANSFER over 2048 bytes goes on cut to 2048, as the original."""

from __future__ import annotations

import pytest
from test_relay import ENGINES, Client, make_config, need_engine
from test_relay_state import joined, transfer

from rinions import formats
from rinions._native import available, lib
from rinions.formats import Reply
from rinions.relay import RelayThread


def test_the_cut_is_the_c_receive_slot():
    if not available("relay"):
        pytest.skip("C core not built")
    assert lib.RN_FANOUT_SLOT == formats.RELAY_DATAGRAM_MAX


def test_logic_forwards_an_oversize_transfer_cut_to_2048_bytes():
    w, g = joined()
    g.handle(transfer(g, size=3000), g.members[0].ip, 5001, w.now)
    sent = g.transport.take()
    assert [len(d) for d, _ in sent] == [2048, 2048]
    assert sent[0][0] == transfer(g, size=3000)[:2048]
    assert g.stats.truncated == 1


@pytest.mark.parametrize("engine", ENGINES)
def test_3000_byte_transfer_reaches_members_cut_to_2048(engine):
    need_engine(engine)
    relay = RelayThread(config=make_config(), engine=engine).start()
    try:
        a, b = Client(relay, b"a" * 36), Client(relay, b"b" * 36)
        for c in (a, b):
            assert c.login().reply == Reply.OK and c.regist().reply == Reply.OK
        big = a.transfer(5) + bytes(range(256)) * 10
        assert len(big) > 2048
        a.send(big[:3000])
        assert b.sock.recv(4096) == big[:2048]
        assert relay.stats()["truncated"] == 1
        a.close()
        b.close()
    finally:
        relay.stop()
