"""Relay nodes in this process (both engines) joined through a real nats-server: one relay
key, REGIST_DUPLI, LOGOUT and expiry across nodes, a dead node's claim taken over, and the
``--cluster`` errors."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from client_support import make_uuid, transfer, wait_for
from cluster_support import Member, NatsServer, require_nats_c

from rinions.errors import ConfigError, RelayError
from rinions.formats import Command, Reply
from rinions.net import codec as protocol
from rinions.net.relay import cluster_rules as rules
from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread

nats = pytest.importorskip("nats", reason="nats-py: pip install 'rinions[cluster]'")

_BASE = 37000 + (os.getpid() % 100) * 20


@pytest.fixture(scope="module")
def nats_server(tmp_path_factory):
    server = NatsServer(tmp_path_factory.mktemp("nats")).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(params=[("python", "python"), ("c", "python"), ("c", "c")],
                ids=["python", "c-nats-py", "c-nats-c"])  # fmt: skip
def nodes(request, nats_server):
    """Two relay nodes (a, b) with short expiry, on the test's engines: the relay's, and
    what carries the datagrams between nodes (nats-py, or the NATS C client)."""
    engine, data = request.param
    if engine == "c":
        from rinions import _native

        if not _native.available("relay"):
            pytest.skip("platform: the C relay engine is not built here")
    if data == "c":
        require_nats_c()
    made = []
    for i in range(2):
        low = _BASE + 10 * i
        config = RelayConfig(min_data_port=low, max_data_port=low + 9, registrant_timeout=1.5,
                             housekeeping_interval=0.2)  # fmt: skip
        made.append(RelayThread(config=config, engine=engine, cluster=nats_server.url,
                                node_name=f"n{i}", cluster_engine=data).start())  # fmt: skip
    try:
        yield made
    finally:
        for node in made:
            node.stop()


def test_one_key_dupli_across_nodes_and_release_on_logout(nodes):
    a, b = nodes
    at_a, at_b = Member(a), Member(b)
    assert at_a.key == at_b.key and at_a.data != at_b.data
    uuid = make_uuid()
    assert at_a.regist(uuid) == Reply.OK
    assert at_b.regist(uuid.upper()) == Reply.REGIST_DUPLI  # compared as one relay does
    at_a.send(protocol.logout(at_a.key, uuid, at_a.port))

    def free() -> bool:
        return at_b.regist(uuid) == Reply.OK

    assert wait_for(free, timeout=3, interval=0.1)
    other = make_uuid()
    assert at_a.regist(other) == Reply.OK
    at_b.send(transfer(uuid, 7, 0.5, key=at_b.key, port=at_b.port))
    got = at_a.receive(Command.TRANSFER)  # b's member reaches a's through NATS
    assert got.uuid.decode() == uuid and got.key[:16] == at_a.key
    assert b.stats()["cluster"]["claims"] >= 1
    at_a.close()
    at_b.close()


def test_expiry_at_one_node_is_announced_at_the_other_and_frees_the_uuid(nodes):
    a, b = nodes
    quiet, watcher = Member(a, "EXPIRY"), Member(b, "EXPIRY")
    silent_uuid = make_uuid()
    assert quiet.regist(silent_uuid) == Reply.OK
    assert watcher.regist(make_uuid()) == Reply.OK
    deadline = time.monotonic() + 6
    announced = None
    while time.monotonic() < deadline and announced is None:
        watcher.send(protocol.alive(watcher.key, watcher.uuid, watcher.port, 0))  # stay fresh
        try:
            header = watcher.receive(Command.DELETE, timeout=0.3)
        except TimeoutError:
            continue
        if header.uuid.decode() == silent_uuid:
            announced = header
    assert announced is not None, "the server DELETE of the expired member reached node b"
    assert announced.key[:16] == watcher.key
    fresh = Member(b, "EXPIRY")  # the expired UUID's claim went with it
    assert wait_for(lambda: fresh.regist(silent_uuid) == Reply.OK, timeout=3, interval=0.2)
    for member in (quiet, watcher, fresh):
        member.close()


def test_a_node_that_stops_cleanly_releases_its_members_at_once(nodes):
    a, b = nodes
    leaving, staying = Member(a, "CLEAN"), Member(b, "CLEAN")
    uuid = make_uuid()
    assert leaving.regist(uuid) == Reply.OK
    assert staying.regist(uuid) == Reply.REGIST_DUPLI
    started = time.monotonic()
    a.stop()
    assert time.monotonic() - started < 3.0, "the node let go of NATS promptly"
    fresh = Member(b, "CLEAN")
    # released by the stop itself, well before a take-over (DEAD_AFTER) could free it
    assert wait_for(lambda: fresh.regist(uuid) == Reply.OK, timeout=1.0, interval=0.1)
    for member in (leaving, staying, fresh):
        member.close()


async def _write_claim(url: str, key: str, claim: rules.Claim) -> None:
    nc = await nats.connect(url)
    try:
        kv = await nc.jetstream().key_value(rules.BUCKET)
        await kv.put(key, claim.encode())
    finally:
        await nc.close()


def test_a_dead_nodes_claim_is_taken_over_after_its_heartbeats_stop(nodes, nats_server):
    a, _ = nodes
    member = Member(a, "DEAD")
    uuid = make_uuid()
    ghost = rules.Claim("gone", "0123456789abcdef", 0x7F000001, 1234)  # never sends heartbeats
    asyncio.run(_write_claim(nats_server.url, rules.claim_key(b"DEAD", uuid.encode()), ghost))
    started = time.monotonic()
    answers = []
    while time.monotonic() - started < 6:
        answers.append(member.regist(uuid))
        if answers[-1] == Reply.OK:
            break
        time.sleep(0.2)
    assert answers[-1] == Reply.OK
    assert a.stats()["cluster"]["taken_over"] >= 1
    member.close()


async def _claim_exists(url: str, key: str) -> bool:
    nc = await nats.connect(url)
    try:
        kv = await nc.jetstream().key_value(rules.BUCKET)
        await kv.get(key)
        return True
    except nats.js.errors.KeyNotFoundError:
        return False
    finally:
        await nc.close()


def test_claims_of_a_dead_node_nobody_takes_over_are_swept(nodes, nats_server):
    key = rules.claim_key(b"SWEPT", make_uuid().encode())
    ghost = rules.Claim("gone", "fedcba9876543210", 0x7F000001, 1234)
    asyncio.run(_write_claim(nats_server.url, key, ghost))
    assert wait_for(lambda: not asyncio.run(_claim_exists(nats_server.url, key)), timeout=12,
                    interval=0.5)  # fmt: skip
    assert sum(node.stats()["cluster"]["swept"] for node in nodes) >= 1


def test_cluster_errors_are_one_line(nats_server):
    from rinions.net.relay.cluster import check_url

    with pytest.raises(ConfigError, match="nats://HOST:4222"):
        check_url("localhost:4222")
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))
    port = closed.getsockname()[1]
    closed.close()
    with pytest.raises(RelayError, match="cannot reach NATS"):
        RelayThread(cluster=f"nats://127.0.0.1:{port}").start(timeout=20)
    run = subprocess.run([sys.executable, "-m", "rinions.relay", "--cluster", "nowhere"],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and "--cluster" in run.stderr


def test_a_nats_server_with_a_password_admits_only_nodes_that_give_it(tmp_path):
    server = NatsServer(tmp_path, credentials=("relay", "s3cret-pw")).start()
    try:
        host = f"127.0.0.1:{server.port}"
        for url in (f"nats://{host}", f"nats://relay:wrong@{host}"):
            started = time.monotonic()
            with pytest.raises(RelayError, match="NATS refused this node") as refused:
                RelayThread(cluster=url).start(timeout=20)
            assert time.monotonic() - started < 10  # at once, not retried for ever
            assert "\n" not in str(refused.value) and "wrong" not in str(refused.value)
        run = subprocess.run([sys.executable, "-m", "rinions.relay", "-p", "0", "--cluster",
                              f"nats://relay:wrong@{host}"],
                             capture_output=True, text=True, timeout=60)  # fmt: skip
        assert run.returncode == 1, run.stderr
        assert run.stderr.strip().count("\n") == 0 and "NATS refused this node" in run.stderr
        assert "wrong" not in run.stderr and "Traceback" not in run.stderr
        node = RelayThread(cluster=f"nats://relay:s3cret-pw@{host}").start(timeout=20)
        try:
            assert node.stats()["cluster"]["connected"]
        finally:
            node.stop()
    finally:
        server.stop()


def test_the_nats_url_and_its_password_can_come_from_a_file(tmp_path):
    """--cluster-file: the password is not on the command line (the process list); a file
    other users may read is warned about; a missing file and both options are one line."""
    server = NatsServer(tmp_path, credentials=("relay", "s3cret-pw")).start()
    relay = [sys.executable, "-m", "rinions.relay", "-p", "0", "--stats", "0.3"]
    try:
        good = tmp_path / "cluster.url"
        good.write_text(f"nats://relay:s3cret-pw@127.0.0.1:{server.port}\n")
        good.chmod(0o600)
        proc = subprocess.Popen([*relay, "--cluster-file", str(good)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)  # fmt: skip
        try:
            assert proc.stdout is not None
            counters = json.loads(proc.stdout.readline())
            assert counters["cluster"]["connected"]
            assert "s3cret-pw" not in " ".join(Path(f"/proc/{proc.pid}/cmdline").read_text()
                                               .split("\0"))  # fmt: skip
        finally:
            proc.terminate()
            _, err = proc.communicate(timeout=20)
        assert "chmod 600" not in err and "s3cret-pw" not in err
        wrong = tmp_path / "readable.url"
        wrong.write_text(f"nats://relay:wrong@127.0.0.1:{server.port}\n")
        wrong.chmod(0o644)
        run = subprocess.run([*relay, "--cluster-file", str(wrong)], capture_output=True,
                             text=True, timeout=60)  # fmt: skip
        lines = run.stderr.strip().splitlines()
        assert run.returncode == 1 and len(lines) == 2, run.stderr
        assert "other users may read it: chmod 600" in lines[0]
        assert "NATS refused this node" in lines[1] and "wrong" not in run.stderr
    finally:
        server.stop()
    for args in (["--cluster-file", str(tmp_path / "missing")],
                 ["--cluster", "nats://127.0.0.1:4222", "--cluster-file", str(good)]):
        run = subprocess.run([*relay, *args], capture_output=True, text=True, timeout=60)
        assert run.returncode == 2 and run.stderr.strip().count("\n") == 0, run.stderr
        assert "--cluster-file" in run.stderr and "Traceback" not in run.stderr


def test_without_nats_py_the_error_names_the_extra(monkeypatch):
    from rinions.net.relay.cluster import check_url

    monkeypatch.setitem(sys.modules, "nats", None)  # import nats -> ImportError
    with pytest.raises(ConfigError, match=r"pip install 'rinions\[cluster\]'"):
        check_url("nats://127.0.0.1:4222")
