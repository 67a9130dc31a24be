"""Authenticated groups end to end: two ``--group-secret`` clients through our relay keep
seeing each other while forgers on another port and another address (127.0.0.2) send every
kind of datagram; the client's own receive path (both engines) takes only proven frames."""

from __future__ import annotations

import os
import socket
import threading
import time
from collections import Counter
from contextlib import ExitStack

import pytest
from client_support import FakeRelay, pose, quick_config, running_client, wait_for
from conftest import unique_prefix

from rinions.errors import ConfigError, RelayRefused
from rinions.formats import AUTH_FRAME_TRAILER, Command, Reply
from rinions.net import codec as protocol
from rinions.net.client import receive
from rinions.net.client.group_auth import ClientAuth
from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread

SECRET = "a long shared phrase for the test group"
_BASE = 36000 + (os.getpid() % 100) * 40

pytestmark = pytest.mark.usefixtures("client_engine")


@pytest.fixture
def relay():
    server = RelayThread(config=RelayConfig(min_data_port=_BASE, max_data_port=_BASE + 39)).start()
    try:
        yield server
    finally:
        server.stop()


class Seen:
    """Frames each client's receive path published, per sender UUID (the observer)."""

    def __init__(self) -> None:
        self.frames: Counter = Counter()

    def __call__(self, uuid: str, channel: int, msec: int, frame) -> None:
        self.frames[uuid] += 1


def _forge(session, uuid: str, nat_port: int) -> list[bytes]:
    k = session.key
    return [protocol.encode_transfer(k, uuid, nat_port, 5, pose(0.9)),
            protocol.alive(k, uuid, nat_port, 1), protocol.delete(k, uuid, nat_port),
            protocol.logout(k, uuid, nat_port), protocol.regist(k, uuid)]  # fmt: skip


def test_members_with_the_secret_see_each_other_and_forgers_never_get_through(relay):
    port = relay.login_port
    a_cfg = quick_config(port, group="SECURE", silence_timeout=30.0, group_secret=SECRET)
    b_cfg = quick_config(port, group="SECURE", silence_timeout=30.0, group_secret=SECRET)
    seen_a, seen_b = Seen(), Seen()
    with ExitStack() as stack:
        a, a_shm = stack.enter_context(running_client(a_cfg, unique_prefix("ga"), on_frame=seen_a))
        b, b_shm = stack.enter_context(running_client(b_cfg, unique_prefix("gb"), on_frame=seen_b))
        forgers = []
        for host in ("127.0.0.1", "127.0.0.2"):
            sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
            sock.bind((host, 0))
            forgers.append(sock)
        stop = threading.Event()
        gaps: list[float] = []

        def stream() -> None:
            last_a = last_b = time.monotonic()
            while not stop.wait(1 / 30):
                a.send_frame(pose(0.1))
                b.send_frame(pose(0.2))
                now = time.monotonic()
                if seen_b.frames[a_cfg.uuid]:
                    gaps.append(now - last_a)
                    last_a = now
                    seen_b.frames[a_cfg.uuid] = 0
                if seen_a.frames[b_cfg.uuid]:
                    gaps.append(now - last_b)
                    last_b = now
                    seen_a.frames[b_cfg.uuid] = 0

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        try:
            assert wait_for(lambda: b_shm.find_channel(a_cfg.uuid) is not None)
            assert wait_for(lambda: a_shm.find_channel(b_cfg.uuid) is not None)
            before = relay.stats()
            gaps.clear()
            sent = 0
            for _ in range(20):
                for victim, cfg in ((a, a_cfg), (b, b_cfg)):
                    session = victim.session
                    for datagram in _forge(session, cfg.uuid, session.nat_port):
                        for sock in forgers:
                            sock.sendto(datagram, session.data_addr)
                            sent += 1
                time.sleep(0.02)
            assert wait_for(
                lambda: relay.stats()["datagrams_in"] - before["datagrams_in"] >= sent, timeout=5
            )
            time.sleep(0.3)
        finally:
            stop.set()
            streamer.join()
        after = relay.stats()
        forged_drops = sum(after["drops"].get(r, 0) - before["drops"].get(r, 0)
                           for r in ("not_registered", "bad_proof", "replayed"))  # fmt: skip
        assert forged_drops == sent  # 100 % rejected
        assert after["registrants"] == 2
        assert a.stats().state == b.stats().state == "joined"
        assert b_shm.find_channel(a_cfg.uuid) is not None
        assert a_shm.find_channel(b_cfg.uuid) is not None
        assert gaps and max(gaps) < 0.5  # they never stopped seeing each other
        assert a.stats().joins == b.stats().joins == 1


def test_another_secret_or_none_is_another_group(relay):
    port = relay.login_port
    cfgs = [quick_config(port, group="SECURE", silence_timeout=30.0, group_secret=secret)
            for secret in (SECRET, SECRET, "some other secret", None)]  # fmt: skip
    with ExitStack() as stack:
        clients = [stack.enter_context(running_client(c, unique_prefix("gs")))[0] for c in cfgs]
        ports = [c.session.data_addr for c in clients]
        assert ports[0] == ports[1] and len(set(ports[1:])) == 3


def test_the_receive_path_takes_only_proven_new_frames(shm_prefix):
    """From the relay's own address (what a forged source, or anm_server forwarding anyone's
    datagram, looks like): unsealed, tampered and replayed frames are counted and dropped,
    a proven one is published once."""
    fake = FakeRelay()
    config = quick_config(fake.port, silence_timeout=30.0, group_secret=SECRET)
    member = ClientAuth(SECRET, config.group)
    other = "feedc0de-0000-4000-8000-00000000beef"
    try:
        with running_client(config, shm_prefix) as (client, shm):
            assert wait_for(lambda: fake.client_addr is not None)
            key = client.session.key
            plain = protocol.encode_transfer(key, other, 5555, 100, pose(0.3))
            sealed = member.seal(plain)
            tampered = bytearray(sealed)
            tampered[100] ^= 1
            fake.inject(plain)
            fake.inject(bytes(tampered))
            fake.inject(member.seal(plain)[:-1])  # cut short
            fake.inject(ClientAuth("not the group's secret", config.group).seal(plain))
            assert wait_for(lambda: sum(v for k, v in client.stats().drops.items()
                                        if k.startswith("auth_")) >= 4)  # fmt: skip
            assert shm.find_channel(other) is None
            fake.inject(sealed)
            assert wait_for(lambda: shm.find_channel(other) is not None)
            fake.inject(sealed)  # replayed
            assert wait_for(lambda: client.stats().drops.get("auth_replay", 0) == 1)
            drops = client.stats().drops
            assert drops["auth_missing"] >= 1 and drops["auth_bad_mac"] >= 2
            assert len(sealed) == len(plain) + AUTH_FRAME_TRAILER
    finally:
        fake.close()


def test_sealed_frames_and_signed_control_leave_from_the_registered_socket(shm_prefix):
    fake = FakeRelay()
    config = quick_config(fake.port, silence_timeout=30.0, group_secret=SECRET)
    try:
        with running_client(config, shm_prefix) as (client, _):
            assert wait_for(lambda: fake.of(Command.ALIVE))
            assert client.send_frame(pose(0.5))
            assert wait_for(lambda: fake.of(Command.TRANSFER))
        login = fake.of(Command.LOGIN)[0][2]
        member = ClientAuth(SECRET, config.group)
        assert login == member.login(protocol.login(config.group))  # the verify key, no secret
        assert SECRET.encode() not in b"".join(r[2] for r in fake.received)
        for command in (Command.REGIST, Command.ALIVE, Command.DELETE, Command.LOGOUT):
            assert all(member.proves(r[2]) for r in fake.of(command)), command
        frame = fake.of(Command.TRANSFER)[0][2]
        header = protocol.decode_header(frame)
        assert len(frame) == header.tsz + AUTH_FRAME_TRAILER  # the trailer after the records
        assert member.admit(frame, Counter())
    finally:
        fake.close()


def test_a_signed_delete_of_our_uuid_makes_us_leave_an_unsigned_one_rejoin(shm_prefix):
    fake = FakeRelay()
    config = quick_config(fake.port, silence_timeout=30.0, group_secret=SECRET,
                          rejoin_on_delete=False)  # fmt: skip
    member = ClientAuth(SECRET, config.group)
    try:
        with running_client(config, shm_prefix) as (client, _):
            assert wait_for(lambda: fake.client_addr is not None)
            regists = len(fake.of(Command.REGIST))
            fake.inject(protocol.server_delete(client.session.key, config.uuid))  # the relay's
            assert wait_for(lambda: len(fake.of(Command.REGIST)) > regists)  # registers again
            assert client.joined and len(fake.of(Command.LOGIN)) == 1
            key = client.session.key
            fake.inject(member.control(protocol.delete(key, config.uuid, 5555)))
            assert wait_for(lambda: client.stats().state == "left")
    finally:
        fake.close()


def test_a_taken_uuid_shows_as_taken_and_ends_the_run(shm_prefix, monkeypatch):
    monkeypatch.setattr(receive, "TAKEN_FATAL_AFTER", 0.5)
    fake = FakeRelay()
    config = quick_config(fake.port, silence_timeout=30.0)
    try:
        with running_client(config, shm_prefix) as (client, _):
            assert wait_for(lambda: fake.client_addr is not None)
            fake.regist_reply = Reply.REGIST_DUPLI  # a squatter holds our UUID now
            fake.inject(protocol.server_delete(client.session.key, config.uuid))
            assert wait_for(lambda: client.stats().state == "taken")
            assert "taken" in (client.stats().last_error or "")
            assert client.status_record()["state"] == "taken"
            assert wait_for(lambda: isinstance(client.failure, RelayRefused))
            assert client.failure.reply == Reply.REGIST_DUPLI
    finally:
        fake.close()


def test_a_short_secret_is_a_one_line_error():
    with pytest.raises(ConfigError, match="group_secret must be at least 8"):
        quick_config(1, group_secret="short")


def test_a_uuid_taken_while_running_ends_rinions_run_with_exit_1(shm_prefix, monkeypatch, capsys):
    """The run itself: joined, then the UUID is taken (a squatter after the relay forgot us):
    the status says so, and once it persists ``rinions run`` exits 1 with the reason."""
    from rinions import cli

    monkeypatch.setattr(receive, "TAKEN_FATAL_AFTER", 0.5)
    monkeypatch.setenv("RINIONS_SHM_PREFIX", shm_prefix)
    fake = FakeRelay()

    def squat() -> None:
        if wait_for(lambda: fake.client_addr is not None and fake.of(Command.ALIVE)):
            fake.regist_reply = Reply.REGIST_DUPLI
            fake.inject(protocol.server_delete(fake.of(Command.ALIVE)[0][1].key,
                                               fake.of(Command.ALIVE)[0][1].uuid))  # fmt: skip

    squatter = threading.Thread(target=squat, daemon=True)
    squatter.start()
    try:
        code = cli.main(["run", "--driver", "synthetic", "--relay", f"127.0.0.1:{fake.port}",
                         "--client-port", "0", "--seconds", "20", "-q"])  # fmt: skip
    finally:
        squatter.join()
        fake.close()
    assert code == 1
    assert "is taken" in capsys.readouterr().err


def test_a_missing_pynacl_is_one_line_naming_what_to_install(monkeypatch, shm_prefix):
    import sys

    monkeypatch.setitem(sys.modules, "nacl.signing", None)  # as if PyNaCl were not installed
    config = quick_config(1, group_secret=SECRET)
    with pytest.raises(ConfigError, match=r"pip install 'pynacl>=1\.5'"):
        ClientAuth(config.group_secret, config.group)
