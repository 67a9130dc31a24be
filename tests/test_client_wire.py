"""The client against a scriptable fake relay: what it sends, what it accepts, what it refuses.

The fake relay (tests/client_support.py) answers LOGIN and REGIST from one socket, so every
datagram it injects comes from the relay's address, exactly like relayed traffic.
"""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest
from client_support import (
    KEY,
    FakeRelay,
    make_uuid,
    new_client,
    pose,
    quick_config,
    running_client,
    transfer,
    wait_for,
)

from rinions.errors import RelayRefused, RelayUnreachable
from rinions.formats import HDR_OFF_NUM, HEADER_SIZE, Command, Flag, Reply
from rinions.net import codec as protocol
from rinions.net.minute_clock import minute_clock, minute_delta
from rinions.shm.segments import SegmentSet

#: every test here runs with the C receive path and with the Python reference
pytestmark = pytest.mark.usefixtures("client_engine")


@pytest.fixture
def relay():
    fake = FakeRelay()
    try:
        yield fake
    finally:
        fake.close()


def _start_expecting(relay, shm_prefix, error, **changes):
    shm = SegmentSet(shm_prefix)
    client = new_client(quick_config(relay.port, **changes), shm)
    try:
        with pytest.raises(error) as info:
            client.start()
    finally:
        client.stop()
        shm.close()
    return info.value


@pytest.mark.parametrize(
    "login, regist, words",
    [
        (Reply.FORBIDDEN, Reply.OK, "FORBIDDEN"),
        (Reply.NG, Reply.OK, "no free data port"),
        (Reply.ERROR, Reply.OK, "login port"),
        (Reply.OK, Reply.REGIST_DUPLI, "is taken"),
    ],
)
def test_every_refusal_becomes_a_clear_error(relay, shm_prefix, login, regist, words):
    relay.login_reply, relay.regist_reply = login, regist
    error = _start_expecting(relay, shm_prefix, RelayRefused)
    assert words in str(error)
    assert error.reply == (login if login != Reply.OK else regist)


@pytest.mark.parametrize("silent", ["login", "regist"])
def test_no_answer_is_reported_as_unreachable(relay, shm_prefix, silent):
    if silent == "login":
        relay.login_reply = None
    else:
        relay.regist_reply = None
    error = _start_expecting(relay, shm_prefix, RelayUnreachable, reply_timeout=0.3)
    assert ("LOGIN" if silent == "login" else "REGIST") in str(error)
    # requests are retransmitted within the timeout
    command = Command.LOGIN if silent == "login" else Command.REGIST
    assert len(relay.of(command)) >= 2


def test_join_sequence_alive_and_keepalive_interval_on_the_wire(relay, shm_prefix):
    config = quick_config(relay.port, keepalive=0.3, silence_timeout=30.0, group="NSL_WIRE")
    with running_client(config, shm_prefix) as (client, _):
        assert wait_for(lambda: len(relay.of(Command.ALIVE)) >= 4, timeout=10)
        login = relay.of(Command.LOGIN)[0][1]
        regist = relay.of(Command.REGIST)[0][1]
        assert login.key == b"NSL_WIRE" and login.uuid == b"" and login.port == 0
        assert regist.key == KEY and regist.uuid == config.uuid.encode() and regist.port == 0
        alives = relay.of(Command.ALIVE)
        nat_port = client.session.nat_port
        assert all(h.port == nat_port and h.key == KEY and h.num == 0 for _, h, _ in alives)
        assert alives[0][1].tsz == 100  # 300 kbit/s / default 3 kbit per frame
        assert struct.unpack_from("<H", alives[0][2], 62)[0] == 100  # host byte order
        times = [t for t, _, _ in alives]
        mean_gap = (times[-1] - times[0]) / (len(times) - 1)
        assert mean_gap >= 0.25  # not faster than the keep-alive period (0.3 s)
    # everything came from the one client-port socket (the NAT mapping data return to)
    assert relay.client_addr[1] == nat_port


def test_rate_request_uses_the_measured_packet_size(relay, shm_prefix):
    config = quick_config(relay.port, keepalive=0.4, silence_timeout=30.0, max_kbps=300)
    sender = make_uuid()
    with running_client(config, shm_prefix) as (client, _):
        wait_for(lambda: relay.client_addr is not None)
        datagram = transfer(sender, 0, 0.1) + bytes(504 - len(transfer(sender, 0, 0.1)))
        assert len(datagram) == 504  # 4.032 kbit -> kbpf 4 -> 75 fps
        for i in range(60):
            relay.inject(datagram[:2] + struct.pack("!H", (i * 25) % 60000) + datagram[4:])
            time.sleep(0.025)
        assert wait_for(lambda: relay.of(Command.ALIVE)[-1][1].tsz == 75, timeout=5)
        assert client.stats().rate_request == 75


def test_set_max_kbps_sends_a_new_rate_request_at_once(relay, shm_prefix):
    config = quick_config(relay.port, keepalive=60.0, silence_timeout=60.0)
    with running_client(config, shm_prefix) as (client, _):
        assert wait_for(lambda: len(relay.of(Command.ALIVE)) == 1)
        client.set_max_kbps(600)
        assert wait_for(lambda: len(relay.of(Command.ALIVE)) == 2)
        assert relay.of(Command.ALIVE)[-1][1].tsz == 200


def test_frames_on_the_wire_root_position_only_and_fps_cap(relay, shm_prefix):
    config = quick_config(relay.port, fps=10.0, silence_timeout=30.0)
    with running_client(config, shm_prefix) as (client, _):
        frame = pose(0.3)
        frame.flags[4] |= Flag.POSITION  # would be sent only with send_positions="all"
        sent = sum(client.send_frame(frame) for _ in range(50))  # a burst: one slot
        assert sent <= 2
        assert client.stats().drops["fps_cap"] >= 48
        assert wait_for(lambda: len(relay.of(Command.TRANSFER)) == sent)
        _, header, data = relay.of(Command.TRANSFER)[0]
        assert header.port == client.session.nat_port and header.key == KEY
        assert header.tsz == len(data)
        assert abs(minute_delta(minute_clock(), header.msec)) < 5000
        joints = protocol.decode_joints(data, header.num)
        assert set(joints.numbers[(joints.modes & Flag.POSITION) != 0]) == {0}
        assert set(joints.numbers) == {0, 1, 2, 4, 11, 16}


def test_send_positions_all_sends_every_valid_position(relay, shm_prefix):
    config = quick_config(relay.port, send_positions="all", silence_timeout=30.0)
    with running_client(config, shm_prefix) as (client, _):
        frame = pose(0.3)
        frame.flags[4] |= Flag.POSITION
        assert client.send_frame(frame)
        assert wait_for(lambda: relay.of(Command.TRANSFER))
        _, header, data = relay.of(Command.TRANSFER)[0]
        joints = protocol.decode_joints(data, header.num)
        assert set(joints.numbers[(joints.modes & Flag.POSITION) != 0]) == {0, 4}


def test_reordered_duplicated_and_malformed_datagrams(relay, shm_prefix):
    config = quick_config(relay.port, silence_timeout=30.0)
    sender = make_uuid()
    seen: list[int] = []

    def observe(uuid, channel, msec, frame):
        seen.append(msec)

    with running_client(config, shm_prefix, on_frame=observe) as (client, shm):
        wait_for(lambda: relay.client_addr is not None)
        for msec, seed in [(59900, 0.1), (100, 0.3), (59950, 0.2), (100, 0.9), (59900, 0.8)]:
            relay.inject(transfer(sender, msec, seed))
        assert wait_for(lambda: client.stats().drops.get("stale", 0) == 3)
        assert seen == [59900, 100]
        channel = shm.find_channel(sender)
        before = shm.read_channel(channel)
        assert before.positions[0, 0] == pytest.approx(0.3)

        good = transfer(sender, 200, 0.5)
        bad_joint = bytearray(good)
        struct.pack_into("<H", bad_joint, HEADER_SIZE + 2, 40)
        nan = bytearray(good)
        struct.pack_into("<f", nan, HEADER_SIZE + 4, float("nan"))
        too_many = bytearray(good)
        struct.pack_into("!H", too_many, HDR_OFF_NUM, 300)
        for datagram in (good[:40], good[:-3], bytes(bad_joint), bytes(nan), bytes(too_many)):
            relay.inject(datagram)
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.sendto(good, relay.client_addr)  # right key, wrong address
        stranger.close()
        relay.inject(transfer(sender, 300, 0.6, key=b"NotTheKeyAtAll!!"))
        assert wait_for(lambda: client.stats().malformed == 5)
        stats = client.stats()
        assert stats.drops["malformed:runt"] == 1
        assert stats.drops["malformed:bad_joint"] == 1
        assert stats.drops["malformed:non_finite"] == 1
        assert wait_for(lambda: client.stats().drops.get("foreign_address") == 1)
        assert wait_for(lambda: client.stats().drops.get("wrong_key") == 1)
        after = shm.read_channel(channel)
        assert np.array_equal(after.positions, before.positions)
        assert np.array_equal(after.rotations, before.rotations)
        assert seen == [59900, 100]
        relay.inject(good)  # the stream goes on
        assert wait_for(lambda: seen == [59900, 100, 200])


def test_delete_clears_a_channel_and_stop_says_goodbye(relay, shm_prefix):
    config = quick_config(relay.port, silence_timeout=30.0, output="net")
    other = make_uuid()
    with running_client(config, shm_prefix) as (client, shm):
        shm.set_local_uuid(config.uuid)
        wait_for(lambda: relay.client_addr is not None)
        relay.inject(transfer(other, 10, 0.4))
        assert wait_for(lambda: shm.find_channel(other) == 1)
        relay.inject(protocol.server_delete(KEY, other))
        assert wait_for(lambda: shm.find_channel(other) is None)
        assert not shm.read_channel(1).flags.any()
        relay.inject(transfer(other, 20, 0.4))
        assert wait_for(lambda: shm.find_channel(other) == 1)
        nat_port = client.session.nat_port
        client.stop()
        assert shm.index_uuids()[1:] == [None] * 21
        assert not shm.read_channel(1).flags.any()
    assert wait_for(lambda: relay.received[-1][1].command == Command.LOGOUT)
    tail = [h for _, h, _ in relay.received][-2:]
    assert [h.command for h in tail] == [Command.DELETE, Command.LOGOUT]
    assert all(h.port == nat_port and h.uuid == config.uuid.encode() for h in tail)


def test_net_mode_clears_local_slot_while_joined(relay, shm_prefix):
    uuid = make_uuid()
    with SegmentSet(shm_prefix) as shm:
        shm.set_local_uuid(uuid)
        client = new_client(quick_config(relay.port, uuid=uuid, silence_timeout=30.0), shm)
        client.start()
        try:
            assert shm.index_uuids()[0] is None
        finally:
            client.stop()
        assert shm.index_uuids()[0] == uuid  # restored after leaving, as the original


def test_silent_relay_and_own_delete_lead_to_a_new_login(relay, shm_prefix):
    config = quick_config(relay.port, silence_timeout=0.5, keepalive=0.2)
    with running_client(config, shm_prefix) as (client, _):
        relay.regist_reply = None  # silent: not even the client's REGIST probe is answered
        assert wait_for(lambda: len(relay.of(Command.LOGIN)) >= 2, timeout=10)
        relay.regist_reply = Reply.OK
        assert wait_for(lambda: client.stats().joins >= 2 and client.joined)
        regists, alives = len(relay.of(Command.REGIST)), len(relay.of(Command.ALIVE))
        relay.inject(protocol.server_delete(KEY, config.uuid))  # the relay forgot us
        assert wait_for(lambda: len(relay.of(Command.REGIST)) > regists, timeout=10)
        assert wait_for(lambda: len(relay.of(Command.ALIVE)) > alives)  # after the OK
        assert client.joined


def test_an_unproven_own_delete_means_join_again_even_when_asked_to_leave(relay, shm_prefix):
    """The relay's expiry DELETE carries no proof, and neither does a forged one: with
    rejoin_on_delete=False the client still REGISTers again instead of leaving (issue 13).
    Only a DELETE signed by our authenticated group makes it leave (test_group_auth_client)."""
    config = quick_config(relay.port, silence_timeout=30.0, rejoin_on_delete=False)
    with running_client(config, shm_prefix) as (client, _):
        wait_for(lambda: relay.client_addr is not None)
        regists = len(relay.of(Command.REGIST))
        relay.inject(protocol.server_delete(KEY, config.uuid))
        assert wait_for(lambda: len(relay.of(Command.REGIST)) > regists)
        time.sleep(0.2)
        assert client.stats().state == "joined" and client.send_frame(pose(0.1))


def test_stop_does_not_wait_out_a_rejoin_in_progress(relay, shm_prefix):
    config = quick_config(relay.port, silence_timeout=0.3, keepalive=0.1, reply_timeout=5.0)
    with running_client(config, shm_prefix) as (client, _):
        relay.login_reply = relay.regist_reply = None  # it stops answering: the client keeps
        # trying (a REGIST answer would tell it the relay is still there)
        assert wait_for(lambda: client.stats().state == "rejoining")
        assert wait_for(lambda: len(relay.of(Command.LOGIN)) >= 2)
        started = time.monotonic()
        client.stop()
        assert time.monotonic() - started < 3.0  # not the 5 s reply timeout
        assert client.stats().state == "stopped"


def test_forwarded_transfer_log_is_written_like_transfer(relay, shm_prefix):
    config = quick_config(relay.port, silence_timeout=30.0)
    sender = make_uuid()
    with running_client(config, shm_prefix) as (client, shm):
        wait_for(lambda: relay.client_addr is not None)
        frame = pose(0.6)
        log_records = protocol.LogRecords(name=b"user", laptime=1234)
        full = protocol.encode_transfer(KEY, sender, 9, 50, frame, command=Command.TRANSFER_LOG,
                                        log=log_records)  # fmt: skip
        tsz = protocol.decode_header(full).tsz
        relay.inject(full[:tsz])  # what the relay forwards: cut to tsz, num unchanged
        assert wait_for(lambda: shm.find_channel(sender) is not None)
        got = shm.read_channel(shm.find_channel(sender))
        np.testing.assert_allclose(got.positions[0], frame.positions[0], atol=1e-7)
        assert client.stats().malformed == 0


def test_both_receive_paths_share_one_channel_table_and_the_stats(relay, shm_prefix, client_engine):
    """TRANSFER (C fast path) and TRANSFER_LOG (handed back) order against each other."""
    config = quick_config(relay.port, silence_timeout=30.0)
    sender = make_uuid()
    with running_client(config, shm_prefix) as (client, shm):
        assert client.engine == client_engine
        wait_for(lambda: relay.client_addr is not None)
        relay.inject(transfer(sender, 500, 0.3))
        assert wait_for(lambda: shm.find_channel(sender) == 1)
        older = protocol.encode_transfer(KEY, sender, 9, 400, pose(0.9),
                                         command=Command.TRANSFER_LOG)  # fmt: skip
        relay.inject(older[: protocol.decode_header(older).tsz])
        assert wait_for(lambda: client.stats().drops.get("stale") == 1)
        assert shm.read_channel(1).positions[0, 0] == pytest.approx(0.3)
        newer = protocol.encode_transfer(KEY, sender, 9, 600, pose(0.7),
                                         command=Command.TRANSFER_LOG)  # fmt: skip
        relay.inject(newer[: protocol.decode_header(newer).tsz])
        assert wait_for(lambda: shm.read_channel(1).positions[0, 0] == pytest.approx(0.7))
        relay.inject(transfer(sender, 550, 0.1))  # older than the TRANSFER_LOG
        assert wait_for(lambda: client.stats().drops.get("stale") == 2)
        relay.inject(transfer(config.uuid, minute_clock(), 0.2))  # our own echo
        # the echo's round trip is known on arrival; its channel may be published a tick later
        assert wait_for(lambda: client.stats().rtt_ms is not None)
        assert wait_for(lambda: client.stats().channels_in_use == 2)
        stats = client.stats()
        assert stats.rtt_ms < 1000 and stats.channels_in_use == 2
        assert stats.own_channel == shm.find_channel(config.uuid)
        assert stats.datagrams_received >= 5 and stats.frames_in_per_s > 0
        assert stats.malformed == 0 and stats.kbps_in > 0
