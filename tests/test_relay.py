"""End-to-end relay tests on loopback with real sockets, for both engines (C and pure Python)."""

from __future__ import annotations

import argparse
import random
import socket
import time
from collections.abc import Callable
from types import SimpleNamespace

import pytest

from rinions import _native
from rinions.errors import ConfigError
from rinions.formats import Command, Reply
from rinions.net import codec as p
from rinions.net.relay.config import AllowList, RelayConfig
from rinions.relay import (
    NativeDataPort,
    PythonDataPort,
    RelayThread,
    add_arguments,
    engine_from_args,
)

HOST = "127.0.0.1"
ENGINES = ["c", "python"]


def need_engine(engine: str) -> None:
    """Skip the C engine where the C core is not built (in CI the conftest fails that skip)."""
    if engine == "c" and not _native.available("relay"):
        pytest.skip("C core not built (python csrc/build_ffi.py)")


def port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((HOST, port))
        except OSError:
            return False
    return True


def wait_until(predicate: Callable[[], object], timeout: float = 5.0) -> None:
    """Poll ``predicate`` until it holds; fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {predicate.__doc__ or predicate}")
        time.sleep(0.005)


def port_range(size: int) -> tuple[int, int]:
    base = random.Random().randrange(20000, 60000 - size)
    return base, base + size - 1


def make_config(size: int = 5, **kw) -> RelayConfig:
    low, high = port_range(size)
    return RelayConfig(min_data_port=low, max_data_port=high, housekeeping_interval=0.05, **kw)


class Client:
    """A member's socket; ``relay`` is anything with the relay's ``login_port``."""

    def __init__(self, relay: RelayThread | SimpleNamespace, uuid: bytes) -> None:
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

    def regist(self, *, alive: bool = True) -> p.Header:
        """REGIST, then (on OK) an ALIVE from this socket, as an original client's receive
        thread sends at once: the relay forwards to a member only after that."""
        self.sock.sendto(p.regist(self.key, self.uuid), (HOST, self.data_port))
        h = p.decode_header(self.sock.recv(2048))
        if alive and h.reply == Reply.OK:
            self.sock.sendto(p.alive(self.key, self.uuid, h.port, 0), (HOST, self.data_port))
        return h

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


@pytest.fixture(params=ENGINES)
def engine(request) -> str:
    need_engine(request.param)
    return request.param


def start(engine: str, split_min: int | None = None, **kw) -> RelayThread:
    return RelayThread(config=make_config(**kw), engine=engine, split_min=split_min).start()


def group_of(engine: str, n: int, **kw):
    relay = start(engine, **kw)
    clients = [Client(relay, bytes([ord("a") + i]) * 36) for i in range(n)]
    for c in clients:
        assert c.login().reply == Reply.OK
        assert c.regist().reply == Reply.OK
    return relay, clients


def test_login_same_group_and_refusals(engine):
    relay = start(engine, size=1, group_key_prefix=b"NSL_")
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


def test_allow_list_forbidden(engine):
    relay = start(engine, allow=AllowList.parse("10.0.0.0/8"))
    try:
        assert Client(relay, b"a" * 36).login().reply == Reply.FORBIDDEN
    finally:
        relay.stop()


def test_regist_ok_dupli_and_forwarding_unchanged_to_all(engine):
    relay, (a, b, c) = group_of(engine, 3)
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


def test_rate_limit_per_receiver(engine):
    relay, (a, b) = group_of(engine, 2)
    try:
        handled = relay.stats()["datagrams_in"] + 1
        b.send(p.alive(b.key, b.uuid, b.port, 10))
        wait_until(lambda: relay.stats()["datagrams_in"] >= handled)
        t0 = time.monotonic()
        for i in range(60):  # 2 s of a 30 fps stream
            a.send(a.transfer(i))
            time.sleep(max(0.0, t0 + (i + 1) / 30 - time.monotonic()))
        got_a, got_b = len(a.recv_all()), len(b.recv_all())
        assert got_a == 60
        assert 15 <= got_b <= 25  # about a third
    finally:
        relay.stop()


def test_delete_fan_out_and_logout(engine):
    relay, (a, b) = group_of(engine, 2)
    try:
        delete = p.delete(a.key, a.uuid, a.port)
        a.send(delete)
        assert a.recv() == delete and b.recv() == delete
        a.send(p.logout(a.key, a.uuid, a.port))
        wait_until(lambda: relay.stats()["registrants"] == 1)
        b.send(b.transfer())
        assert b.recv() == b.transfer()
        assert a.recv_all(0.2) == []
    finally:
        relay.stop()


def test_expiry_by_time_announced_with_delete(engine):
    relay, (a, b) = group_of(engine, 2, registrant_timeout=0.6)
    try:
        deadline = time.monotonic() + 5.0
        while relay.stats()["expired"] < 1:  # a keeps alive, b stays silent
            assert time.monotonic() < deadline, "b did not expire"
            a.send(p.alive(a.key, a.uuid, a.port, 0))
            time.sleep(0.05)
        announce = p.server_delete(a.key, b.uuid)
        assert announce in a.recv_all(0.2)
        assert announce in b.recv_all(0.2)
        stats = relay.stats()
        assert stats["registrants"] == 1 and stats["expired"] == 1
    finally:
        relay.stop()


def test_idle_group_closed_and_port_reused(engine):
    relay = start(engine, size=1, max_idle_time=0.3)
    try:
        c = Client(relay, b"a" * 36)
        first = c.login()
        wait_until(lambda: relay.stats()["groups"] == 0)
        wait_until(lambda: port_is_free(first.port))  # the C engine's thread lets go of it
        second = c.login(b"NSL_OTHER")
        assert second.reply == Reply.OK and second.port == first.port
        assert c.regist().reply == Reply.OK  # the port really is open again
    finally:
        relay.stop()


def test_restart_on_same_login_port(engine):
    config = make_config()
    relay = RelayThread(config=config, engine=engine).start()
    port = relay.login_port
    relay.stop()
    relay = RelayThread(login_port=port, config=config, engine=engine).start()
    try:
        assert relay.login_port == port
        assert Client(relay, b"a" * 36).login().reply == Reply.OK
    finally:
        relay.stop()


def test_the_engine_is_chosen_once_and_native_is_its_deprecated_spelling(engine):
    with RelayThread(config=make_config(), engine=engine) as relay:
        assert relay.server.engine == engine
        Client(relay, b"a" * 36).login()
        (group,) = relay.server.core.groups.values()
        kind = NativeDataPort if engine == "c" else PythonDataPort
        assert type(group.transport) is kind  # every data port of the engine chosen
    with pytest.warns(DeprecationWarning, match="engine="):
        old = RelayThread(config=make_config(), native=engine == "c")
    with old:
        assert old.server.engine == engine
    with pytest.raises(ConfigError, match="engine must be one of"):
        RelayThread(config=make_config(), engine="numpy").start()


def test_engine_options_and_the_deprecated_no_native():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert engine_from_args(parser.parse_args([])) == "auto"
    assert engine_from_args(parser.parse_args(["--engine", "c"])) == "c"
    assert engine_from_args(parser.parse_args(["--no-native"])) == "python"
    with pytest.raises(ConfigError, match="--no-native"):
        engine_from_args(parser.parse_args(["--no-native", "--engine", "c"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--engine", "numpy"])
    assert "--no-native" not in parser.format_help()


def test_command_line_relay_stats_signal_and_clean_stop(tmp_path, engine):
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
         "--bind", HOST, "--pid-file", str(pid_file), "--engine", engine],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        c = Client(SimpleNamespace(login_port=login_port), b"a" * 36)
        c.sock.settimeout(0.5)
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


def test_engine_c_without_the_c_core_is_one_line_naming_the_build():
    import subprocess
    import sys

    hide_the_core = (
        "import sys\n"
        "class Hide:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'rinions._shm':\n"
        "            raise ImportError('hidden by the test')\n"
        "sys.meta_path.insert(0, Hide())\n"
        "from rinions.relay import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", hide_the_core, "--engine", "c", "-p", "0", "--bind", HOST],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 1  # the machine lacks something: a runtime error
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert lines[0].startswith("rinions relay: ") and "pip install" in lines[0]
