"""The client with our relay on loopback: groups, channels, DELETE, a relay restart."""

from __future__ import annotations

import os
import socket
import time
from contextlib import ExitStack

import numpy as np
import pytest
from client_support import Streamer, make_uuid, pose, quick_config, running_client, wait_for
from conftest import unique_prefix

from rinions.formats import Reply
from rinions.net import codec as protocol
from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread

_BASE = 30000 + (os.getpid() % 200) * 50  # data ports of this test process


def _relay(login_port: int = 0) -> RelayThread:
    config = RelayConfig(min_data_port=_BASE, max_data_port=_BASE + 49)
    return RelayThread("127.0.0.1", login_port, config=config).start()


#: every test here runs with the C receive path and with the Python reference
pytestmark = pytest.mark.usefixtures("client_engine")


@pytest.fixture
def relay():
    server = _relay()
    try:
        yield server
    finally:
        server.stop()


def _is_pose(got, want) -> bool:
    try:
        _same_pose(got, want)
    except AssertionError:
        return False
    return True


def _same_pose(got, want) -> None:
    """``got`` (read from SHM) carries ``want``'s rotations, root position and flags."""
    sent = want.valid
    assert np.array_equal(got.flags[sent], want.flags[sent])
    np.testing.assert_allclose(got.rotations[sent], want.rotations[sent], atol=1e-7)
    np.testing.assert_allclose(got.positions[0], want.positions[0], atol=1e-7)  # f32 on wire
    assert not got.flags[~sent].any()


def test_two_clients_see_each_other_and_another_group_sees_nothing(relay):
    port = relay.login_port
    a_cfg = quick_config(port, group="GROUP_ONE", silence_timeout=30.0)
    b_cfg = quick_config(port, group="GROUP_ONE", silence_timeout=30.0)
    c_cfg = quick_config(port, group="GROUP_TWO", silence_timeout=30.0)
    with ExitStack() as stack:
        a, a_shm = stack.enter_context(running_client(a_cfg, unique_prefix("ca")))
        b, b_shm = stack.enter_context(running_client(b_cfg, unique_prefix("cb")))
        c, c_shm = stack.enter_context(running_client(c_cfg, unique_prefix("cc")))
        frame = pose(0.123456789)
        assert b.session.data_addr == a.session.data_addr != c.session.data_addr
        with Streamer([a], [frame]):
            assert wait_for(lambda: b_shm.find_channel(a_cfg.uuid) is not None)
            assert wait_for(lambda: a_shm.find_channel(a_cfg.uuid) is not None)  # echo
            for shm in (a_shm, b_shm):  # the newest frame written, not only the channel taken
                assert wait_for(
                    lambda shm=shm: _is_pose(shm.read_channel(shm.find_channel(a_cfg.uuid)), frame)
                )
            assert wait_for(lambda: a.stats().rtt_ms is not None)
            assert wait_for(lambda: a.stats().own_channel is not None)
            assert wait_for(lambda: b.stats().frames_in_per_s > 0 and a.stats().frames_sent > 0)
        _same_pose(b_shm.read_channel(b_shm.find_channel(a_cfg.uuid)), frame)
        _same_pose(a_shm.read_channel(a_shm.find_channel(a_cfg.uuid)), frame)
        assert a_shm.index_uuids()[0] is None  # "net" mode: seen only through the echo
        assert c_shm.index_uuids()[1:] == [None] * 21
        assert c.stats().datagrams_received == 0

        a_channel = b_shm.find_channel(a_cfg.uuid)
        a.stop()  # DELETE then LOGOUT
        assert wait_for(lambda: b_shm.find_channel(a_cfg.uuid) is None)
        assert not b_shm.read_channel(a_channel).flags.any()
        assert a_shm.index_uuids()[1:] == [None] * 21


def _fake_member(session, uuid: str) -> tuple[socket.socket, int]:
    """A bare socket registered in the client's group; returns it and its NAT port."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(2.0)
    sock.sendto(protocol.regist(session.key, uuid), session.data_addr)
    reply = protocol.decode_header(sock.recv(2048))
    assert reply.reply == Reply.OK
    return sock, reply.port


def test_21_remote_uuids_fill_channels_in_order_and_the_22nd_is_refused(relay, shm_prefix):
    # a high bandwidth limit asks the relay to forward everything (no per-receiver throttle)
    config = quick_config(relay.login_port, group="CROWD", silence_timeout=30.0, max_kbps=65535)
    uuids = [make_uuid() for _ in range(22)]
    with running_client(config, shm_prefix) as (client, shm), ExitStack() as stack:
        members = [_fake_member(client.session, u) for u in uuids]
        for sock, _ in members:
            stack.callback(sock.close)
        for i, (uuid, (sock, nat)) in enumerate(zip(uuids, members)):
            datagram = protocol.encode_transfer(client.session.key, uuid, nat, 100, pose(i / 50))

            def arrived(uuid=uuid, sock=sock, datagram=datagram) -> bool:
                if shm.find_channel(uuid) is not None:
                    return True
                sock.sendto(datagram, client.session.data_addr)  # again, if UDP lost it
                return False

            if i < 21:
                assert wait_for(arrived, interval=0.05)
            else:
                sock.sendto(datagram, client.session.data_addr)
        assert wait_for(lambda: client.stats().drops.get("channels_full", 0) >= 1)
        assert shm.index_uuids()[1:] == uuids[:21]
        assert shm.find_channel(uuids[21]) is None
        assert client.stats().channels_in_use == 21
        np.testing.assert_allclose(shm.read_channel(21).positions[0, 0], 20 / 50, atol=1e-7)


def test_relay_restart_on_the_same_port_resumes_both_clients(shm_prefix):
    server = _relay()
    port = server.login_port
    knobs = dict(group="RESTART", keepalive=0.3, silence_timeout=1.0, reply_timeout=0.5)
    a_cfg, b_cfg = quick_config(port, **knobs), quick_config(port, **knobs)
    seen = {"a": 0, "b": 0}

    def counter(name):
        def observe(uuid, channel, msec, frame):
            if uuid != (a_cfg.uuid if name == "a" else b_cfg.uuid):  # the other one's frames
                seen[name] += 1

        return observe

    clients = []
    try:
        with ExitStack() as stack:
            for name, cfg in (("a", a_cfg), ("b", b_cfg)):
                client, _ = stack.enter_context(
                    running_client(cfg, shm_prefix + name, on_frame=counter(name))
                )
                clients.append(client)
            a, b = clients
            stack.enter_context(Streamer([a, b], [pose(0.1), pose(0.2)]))
            assert wait_for(lambda: seen["a"] > 5 and seen["b"] > 5)
            server.stop()
            last: list[dict[str, int]] = []

            def settled() -> bool:  # no frame in the last 0.1 s: the relay is gone
                last.append(dict(seen))
                return len(last) > 1 and last[-1] == last[-2]

            assert wait_for(settled, interval=0.1)
            before = dict(seen)
            server = _relay(port)
            restarted = time.monotonic()
            assert wait_for(
                lambda: seen["a"] > before["a"] + 5 and seen["b"] > before["b"] + 5, timeout=10
            ), "both clients resume streaming within 10 s of the restart"
            assert time.monotonic() - restarted < 10
            assert a.stats().joins >= 2 and b.stats().joins >= 2
    finally:
        server.stop()
