"""End-to-end relay tests on loopback with real sockets, C fan-out and pure Python."""

from __future__ import annotations

import random
import socket
import time

import pytest

from rinions import _native
from rinions.formats import Command, Reply
from rinions.net import codec as p
from rinions.net.relay.config import AllowList, RelayConfig
from rinions.relay import RelayThread

HOST = "127.0.0.1"
MODES = [False] + ([True] if _native.lib is not None else [])


def port_range(size: int) -> tuple[int, int]:
    base = random.Random().randrange(20000, 60000 - size)
    return base, base + size - 1


def make_config(size: int = 5, **kw) -> RelayConfig:
    low, high = port_range(size)
    return RelayConfig(min_data_port=low, max_data_port=high, housekeeping_interval=0.05, **kw)


class Client:
    def __init__(self, relay: RelayThread, uuid: bytes) -> None:
        self.relay = relay
        self.uuid = uuid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, 0))
        self.sock.settimeout(2.0)
        self.port = self.sock.getsockname()[1]
        self.key = b""
        self.data_port = 0

    def login(self, group: bytes = b"NSL_TEST") -> p.Header:
        self.sock.sendto(p.login(group), (HOST, self.relay.login_port))
        h = p.decode_header(self.sock.recv(2048))
        self.key, self.data_port = h.key, h.port
        return h

    def regist(self) -> p.Header:
        self.sock.sendto(p.regist(self.key, self.uuid), (HOST, self.data_port))
        return p.decode_header(self.sock.recv(2048))

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, (HOST, self.data_port))

    def recv(self, timeout: float = 2.0) -> bytes:
        self.sock.settimeout(timeout)
        return self.sock.recv(2048)

    def recv_all(self, quiet: float = 0.3) -> list[bytes]:
        out = []
        try:
            while True:
                out.append(self.recv(quiet))
        except socket.timeout:
            return out

    def transfer(self, msec: int = 0) -> bytes:
        head = p.Header(Command.TRANSFER, msec=msec, key=self.key, uuid=self.uuid,
                        port=self.port, num=0, tsz=504)  # fmt: skip
        return p.encode_header(head) + bytes(range(256)) + bytes(184)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(params=MODES, ids=lambda native: "native" if native else "python")
def native(request):
    return request.param


def start(native: bool, **kw) -> RelayThread:
    return RelayThread(config=make_config(**kw), native=native).start()


def group_of(native, n, **kw):
    relay = start(native, **kw)
    clients = [Client(relay, bytes([ord("a") + i]) * 36) for i in range(n)]
    for c in clients:
        assert c.login().reply == Reply.OK
        assert c.regist().reply == Reply.OK
    return relay, clients


def test_login_same_group_and_refusals(native):
    relay = start(native, size=1, group_key_prefix=b"NSL_")
    try:
        a, b = Client(relay, b"a" * 36), Client(relay, b"b" * 36)
        first = a.login()
        assert first.reply == Reply.OK and first.port == relay.config.min_data_port
        second = b.login()
        assert (second.key, second.port) == (first.key, first.port)
        assert b.login(b"NOPREFIX").reply == Reply.FORBIDDEN
        assert b.login(b"NSL_OTHER").reply == Reply.NG  # the range has one port
        b.sock.sendto(p.regist(b"NSL_KEY", b.uuid), (HOST, relay.login_port))
        assert p.decode_header(b.recv()).reply == Reply.ERROR
        drops = relay.stats()["drops"]
        assert drops == {"bad_prefix": 1, "no_free_port": 1, "not_login": 1}
    finally:
        relay.stop()


def test_allow_list_forbidden(native):
    relay = start(native, allow=AllowList.parse("10.0.0.0/8"))
    try:
        assert Client(relay, b"a" * 36).login().reply == Reply.FORBIDDEN
    finally:
        relay.stop()


def test_regist_ok_dupli_and_forwarding_unchanged_to_all(native):
    relay, (a, b, c) = group_of(native, 3)
    try:
        dup = Client(relay, b.uuid)
        dup.login()
        assert dup.regist().reply == Reply.REGIST_DUPLI
        data = a.transfer(msec=1234)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:  # the client's send socket
            tx.sendto(data, (HOST, a.data_port))
        assert a.recv() == data and b.recv() == data and c.recv() == data
        assert dup.recv_all(0.2) == []
    finally:
        relay.stop()


def test_rate_limit_per_receiver(native):
    relay, (a, b) = group_of(native, 2)
    try:
        b.send(p.alive(b.key, b.uuid, b.port, 10))
        time.sleep(0.1)
        t0 = time.monotonic()
        for i in range(60):  # 2 s of a 30 fps stream
            a.send(a.transfer(i))
            time.sleep(max(0.0, t0 + (i + 1) / 30 - time.monotonic()))
        got_a, got_b = len(a.recv_all()), len(b.recv_all())
        assert got_a == 60
        assert 15 <= got_b <= 25  # about a third
    finally:
        relay.stop()


def test_delete_fan_out_and_logout(native):
    relay, (a, b) = group_of(native, 2)
    try:
        delete = p.delete(a.key, a.uuid, a.port)
        a.send(delete)
        assert a.recv() == delete and b.recv() == delete
        a.send(p.logout(a.key, a.uuid, a.port))
        time.sleep(0.1)
        assert relay.stats()["registrants"] == 1
        b.send(b.transfer())
        assert b.recv() == b.transfer()
        assert a.recv_all(0.2) == []
    finally:
        relay.stop()


def test_expiry_by_time_announced_with_delete(native):
    relay, (a, b) = group_of(native, 2, registrant_timeout=0.6)
    try:
        deadline = time.monotonic() + 1.2
        while time.monotonic() < deadline:  # a keeps alive, b stays silent
            a.send(p.alive(a.key, a.uuid, a.port, 0))
            time.sleep(0.1)
        announce = p.server_delete(a.key, b.uuid)
        assert announce in a.recv_all(0.2)
        assert announce in b.recv_all(0.2)
        stats = relay.stats()
        assert stats["registrants"] == 1 and stats["expired"] == 1
    finally:
        relay.stop()


def test_idle_group_closed_and_port_reused(native):
    relay = start(native, size=1, max_idle_time=0.3)
    try:
        c = Client(relay, b"a" * 36)
        first = c.login()
        time.sleep(0.7)
        assert relay.stats()["groups"] == 0
        second = c.login(b"NSL_OTHER")
        assert second.reply == Reply.OK and second.port == first.port
        assert c.regist().reply == Reply.OK  # the port really is open again
    finally:
        relay.stop()


def test_restart_on_same_login_port(native):
    config = make_config()
    relay = RelayThread(config=config, native=native).start()
    port = relay.login_port
    relay.stop()
    relay = RelayThread(login_port=port, config=config, native=native).start()
    try:
        assert relay.login_port == port
        assert Client(relay, b"a" * 36).login().reply == Reply.OK
    finally:
        relay.stop()


def test_command_line_relay_stats_signal_and_clean_stop(tmp_path):
    import json
    import signal
    import subprocess
    import sys

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        login_port = s.getsockname()[1]
    low, high = port_range(3)
    conf = tmp_path / "anm.conf"
    conf.write_text(f"MinUdpDataPort {low}\nMaxUdpDataPort {high}\nGroupKeyPrefix NSL_")
    pid_file = tmp_path / "relay.pid"
    proc = subprocess.Popen(
        [sys.executable, "-m", "rinions.relay", "-f", str(conf), "-p", str(login_port),
         "--bind", HOST, "--pid-file", str(pid_file)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        c = Client.__new__(Client)
        c.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        c.sock.settimeout(0.5)
        c.relay = type("R", (), {"login_port": login_port})()
        for _ in range(20):  # wait for the relay to come up
            try:
                h = c.login()
                break
            except socket.timeout:
                continue
        assert h.reply == Reply.OK and low <= h.port <= high
        assert c.login(b"BAD").reply == Reply.FORBIDDEN
        assert int(pid_file.read_text()) == proc.pid
        proc.send_signal(signal.SIGUSR1)
        stats = json.loads(proc.stdout.readline())
        assert stats["logins"] == 1 and stats["groups"] == 1 and stats["drops"] == {"bad_prefix": 1}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert not pid_file.exists()
        err = proc.stderr.read()
        assert "login group=NSL_TEST" in err and "relay stopped" in err
    finally:
        if proc.poll() is None:
            proc.kill()
        c.sock.close()
