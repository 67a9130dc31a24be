"""Issue 13, finding 1: a spoofed LOGOUT plus a squatter must not lock a client out unseen."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator

import pytest

from rinions.errors import RelayRefused
from rinions.formats import Reply
from rinions.net import codec as protocol
from rinions.net.client.session import Session, join
from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread

_BASE = 42000 + (os.getpid() % 200) * 20
UUID = "a" * 36
GROUP = "NSL_LOCKOUT"


@pytest.fixture
def relay() -> Iterator[RelayThread]:
    config = RelayConfig(min_data_port=_BASE, max_data_port=_BASE + 19)
    server = RelayThread("127.0.0.1", 0, config=config).start()
    try:
        yield server
    finally:
        server.stop()


def _sock() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _join(sock: socket.socket, relay: RelayThread, previous: Session | None = None) -> Session:
    return join(
        sock, "127.0.0.1", relay.login_port, GROUP, UUID,
        reply_timeout=0.6, regist_wait=0.0, previous=previous,
    )  # fmt: skip


def _members(relay: RelayThread) -> list[tuple[bytes, int]]:
    def read() -> list[tuple[bytes, int]]:
        group = relay.server.core.groups[GROUP.encode()]
        return [(m.uuid, m.nat_port) for m in group.members]

    return relay.call(read)


def test_rejoin_after_spoofed_logout_and_squatter_is_an_error_not_joined(relay):
    with _sock() as ours, _sock() as spoofer, _sock() as squatter:
        session = _join(ours, relay)
        # a LOGOUT carrying our identity from another port of the same host evicts us
        spoofer.sendto(protocol.logout(session.key, UUID, session.nat_port), session.data_addr)
        squatter.sendto(protocol.regist(session.key, UUID), session.data_addr)
        squatter.settimeout(2)
        reply = protocol.decode_header(squatter.recv(2048))
        assert reply.reply == Reply.OK
        # it proves it receives (a squatter that does not is replaced by the next REGIST)
        squatter.sendto(protocol.alive(session.key, UUID, reply.port, 0), session.data_addr)
        with pytest.raises(RelayRefused) as info:
            _join(ours, relay, previous=session)
        assert info.value.reply == Reply.REGIST_DUPLI
        assert "taken" in str(info.value)


def test_rejoin_from_a_new_socket_replaces_our_stale_registration(relay):
    with _sock() as old, _sock() as new:
        first = _join(old, relay)
        second = _join(new, relay, previous=first)  # our NAT port changed, the relay kept us
        assert second.nat_port == new.getsockname()[1]
        assert _members(relay) == [(UUID.encode(), second.nat_port)]
