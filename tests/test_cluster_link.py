"""What carries datagrams between relay nodes: the NATS C client (``csrc/net/nats_link.c``) and
nats-py (the reference), each with the C relay engine, against a real nats-server.

Both links must deliver the same: every datagram a member at node a sends reaches the members
at node b byte for byte and in order; rate limits and members not yet proven are decided by
the relay logic (the C link hands it those batches); a hostile publisher on a group's subject
gets nothing to the members and is counted alike; batching over a window still sends the
last datagram when traffic stops; a group that closes while batches arrive leaves the node
running. Without the C client, ``--cluster-engine c`` is one line naming what to install.
"""

from __future__ import annotations

import asyncio
import os
import random
import socket
import subprocess
import sys
import threading
import time

import pytest
from client_support import make_uuid, transfer, wait_for
from cluster_support import Member, RelayNode, require_nats_c
from conftest import require_c

from rinions.formats import HDR_OFF_KEY, HEADER_SIZE, KEY_LENGTH, Command, Reply
from rinions.net import codec as protocol
from rinions.net.relay import cluster_rules as rules
from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread

pytest.importorskip("nats", reason="nats-py: pip install 'rinions[cluster]'")

_BASE = 36000 + (os.getpid() % 100) * 40  # data ports of this test process


def start_nodes(url: str, data: str, batch_us: int = 0, offset: int = 0) -> list[RelayThread]:
    """Two C-engine relay nodes whose datagrams between them go by ``data``."""
    require_c("relay")
    if data == "c":
        require_nats_c()
    made = []
    for i in range(2):
        low = _BASE + offset + 10 * i
        config = RelayConfig(min_data_port=low, max_data_port=low + 9)
        node = RelayThread(config=config, engine="c", cluster=url, node_name=f"n{i}",
                           cluster_engine=data, cluster_batch_us=batch_us)  # fmt: skip
        made.append(node.start())
    return made


def subject_of(node: RelayThread) -> str:
    assert node.server is not None
    (group,) = node.server.core.groups.values()
    return rules.group_subject(group.ident)


def cluster(node: RelayThread) -> dict:
    return node.stats()["cluster"]


def random_transfers(sender: Member, count: int, rng: random.Random) -> list[bytes]:
    """TRANSFERs the relay forwards unchanged, of random lengths: a valid header from the
    sender, then 0..1400 random payload bytes (the relay does not read the payload)."""
    base = transfer(sender.uuid, 0, 0.5, key=sender.key, port=sender.port)[:HEADER_SIZE]
    out = []
    for seq in range(count):
        header = bytearray(base)
        header[2:4] = (seq & 0xFFFF).to_bytes(2, "big")  # the msec field: a sequence number
        out.append(bytes(header) + rng.randbytes(rng.randrange(0, 1400)))
    return out


def received(member: Member, count: int, timeout: float = 5.0) -> list[bytes]:
    """Up to ``count`` TRANSFERs in arrival order (other commands skipped)."""
    got: list[bytes] = []
    deadline = time.monotonic() + timeout
    while len(got) < count and (left := deadline - time.monotonic()) > 0:
        member.sock.settimeout(left)
        try:
            data = member.sock.recv(4096)
        except (TimeoutError, socket.timeout):
            break
        if data[0] == Command.TRANSFER:
            got.append(data)
    return got


def stream(sender: Member, datagrams: list[bytes], per_burst: int = 16) -> None:
    """Send in bursts (several per receive batch at node a, several batches per message)."""
    for i in range(0, len(datagrams), per_burst):
        for data in datagrams[i : i + per_burst]:
            sender.send(data)
        time.sleep(0.001)


def roomy(member: Member) -> Member:
    """A member whose socket holds a whole test's datagrams (read after they all came)."""
    member.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    return member


def run_delivery(url: str, data: str, datagrams_seed: int) -> tuple[list[bytes], list[bytes], dict]:
    """Member s at node a sends; members r1, r2 at node b receive. (sent, r1's, r2's counts)"""
    a, b = start_nodes(url, data)
    try:
        sender, r1, r2 = Member(a, "LINK"), roomy(Member(b, "LINK")), roomy(Member(b, "LINK"))
        assert sender.regist(make_uuid()) == Reply.OK
        assert r1.regist(make_uuid()) == Reply.OK
        assert r2.regist(make_uuid()) == Reply.OK
        time.sleep(0.5)  # node b's subscription
        sent = random_transfers(sender, 400, random.Random(datagrams_seed))
        stream(sender, sent)
        got1, got2 = received(r1, len(sent)), received(r2, len(sent))
        assert wait_for(lambda: cluster(b)["datagrams_in"] >= len(sent), timeout=3)
        counts = {"a": cluster(a), "b": cluster(b)}
        assert got1 == got2
        return sent, got1, counts
    finally:
        for node in (a, b):
            node.stop()


@pytest.mark.parametrize("seed", [1, 2])
def test_both_links_deliver_every_datagram_byte_for_byte_and_in_order(nats_server, seed):
    results = {data: run_delivery(nats_server.url, data, seed) for data in ("c", "python")}
    for data, (sent, got, counts) in results.items():
        assert got == sent, f"{data}: {len(got)} of {len(sent)} arrived, or out of order"
        assert counts["a"]["data"] == data and counts["b"]["data"] == data
        assert counts["a"]["data_connected"] is (True if data == "c" else None)
        assert counts["a"]["datagrams_out"] == len(sent) == counts["b"]["datagrams_in"]
        assert counts["b"]["bad_batches"] == 0 and counts["a"]["dropped_offline"] == 0
        # several datagrams share a NATS message
        assert counts["a"]["messages_out"] < len(sent)
    # value by value (the relay key and the UUIDs differ between the two runs)
    c_got, py_got = ([(d[2:4], d[HEADER_SIZE:]) for d in results[e][1]] for e in ("c", "python"))
    assert c_got == py_got
    assert results["c"][2]["b"]["handed_over"] == 0  # no rate limits: all of it in C


def flood(sender: Member, count: int, size: int = 500) -> None:
    """``count`` TRANSFERs as fast as one Python thread sends them, in bursts of 64."""
    base = transfer(sender.uuid, 0, 0.5, key=sender.key, port=sender.port)[:HEADER_SIZE]
    datagram = base + bytes(size)
    for i in range(count):
        sender.send(datagram)
        if i % 64 == 63:
            time.sleep(0.0002)


def test_groups_publishing_at_once_never_cost_the_c_link_its_connection(nats_server):
    """Three groups' data-port threads at node a publish at once, each writing its own
    message to the one NATS connection, while the link's loop writes what a full socket
    left: no writer may find the buffer empty (the client takes a write of 0 bytes for a
    closed connection, reconnects and loses the copies meanwhile)."""
    a, b = start_nodes(nats_server.url, "c")
    try:
        pairs = []
        for g in range(3):
            sender, receiver = Member(a, f"BUSY{g}"), Member(b, f"BUSY{g}")
            assert sender.regist(make_uuid()) == Reply.OK
            assert receiver.regist(make_uuid()) == Reply.OK
            pairs.append((sender, receiver))
        time.sleep(0.5)  # node b's subscriptions
        for _ in range(3):
            threads = [threading.Thread(target=flood, args=(s, 4000)) for s, _ in pairs]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        assert wait_for(lambda: cluster(b)["datagrams_in"] >= cluster(a)["datagrams_out"] > 0,
                        timeout=5)  # fmt: skip
        counts_a, counts_b = cluster(a), cluster(b)
        assert counts_a["data_reconnects"] == 0 and counts_b["data_reconnects"] == 0
        assert counts_a["dropped_offline"] == 0
        assert counts_b["datagrams_in"] == counts_a["datagrams_out"]
        assert counts_a["datagrams_out"] > 3 * 3 * 4000 // 2  # most of the flood crossed
    finally:
        for node in (a, b):
            node.stop()


@pytest.mark.parametrize("data", ["c", "python"])
def test_rate_limits_and_unproven_members_are_decided_by_the_relay_logic(nats_server, data):
    """A member asking for 5 datagrams/s gets about that many; one that never sent an ALIVE
    gets none (a relay sends nothing before one); the C link hands those batches over."""
    a, b = start_nodes(nats_server.url, data)
    try:
        sender, limited, plain = Member(a, "RATE"), Member(b, "RATE"), roomy(Member(b, "RATE"))
        silent = Member(b, "RATE")
        for m in (sender, limited, plain):
            assert m.regist(make_uuid()) == Reply.OK
        silent.uuid = make_uuid()  # REGIST without the ALIVE that proves it receives
        silent.sock.sendto(protocol.regist(silent.key, silent.uuid), silent.data)
        assert silent.receive(Command.REGIST).reply == Reply.OK
        limited.send(protocol.alive(limited.key, limited.uuid, limited.port, 5))
        time.sleep(0.5)
        sent = random_transfers(sender, 200, random.Random(3))
        started = time.monotonic()
        for i in range(0, len(sent), 10):  # 2 s at 100/s, in bursts: batches of many kB
            for data_ in sent[i : i + 10]:
                sender.send(data_)
            time.sleep(0.1)
        elapsed = time.monotonic() - started
        got_plain = received(plain, len(sent))
        got_limited = received(limited, len(sent), timeout=1.0)
        got_silent = received(silent, 1, timeout=0.5)
        assert got_plain == sent
        assert 3 <= len(got_limited) <= 5 * (elapsed + rules_burst()) + 2, len(got_limited)
        assert got_silent == []
        if data == "c":
            assert cluster(b)["handed_over"] > 0
    finally:
        for node in (a, b):
            node.stop()


def rules_burst() -> float:
    from rinions.net.relay.cluster_peers import DELIVERY_BURST, MAX_BATCH_SPAN

    return DELIVERY_BURST + MAX_BATCH_SPAN


def hostile_payloads(rng: random.Random, good: bytes) -> list[bytes]:
    """Batches that are not whole: wrong or missing magic, cut lengths, lengths past the
    end, random bytes, more than a node ever packs; and whole ones with a datagram no relay
    forwards (shorter than a header, longer than 2048 bytes, another group's key) after a
    good one; all must be dropped whole and counted."""
    magic = rules.BATCH_MAGIC
    entry = len(good).to_bytes(2, "big") + good

    def whole(*datagrams: bytes) -> bytes:
        return magic + b"".join(len(d).to_bytes(2, "big") + d for d in datagrams)

    stranger = good[:HDR_OFF_KEY] + b"Z" * KEY_LENGTH + good[HDR_OFF_KEY + KEY_LENGTH :]
    bad = [b"", b"R", magic[:2], b"XX1" + entry, b"RN2" + entry, magic + b"\x00",
           magic + entry[:-1], magic + entry + b"\x05", magic + b"\xff\xff" + good,
           magic + entry + entry[: len(entry) // 2],
           magic + entry * (rules.MAX_BATCH_BYTES // len(entry) + 1),  # whole, but too long
           whole(good, good[: HEADER_SIZE - 1]), whole(good, good.ljust(2049, b"\0")),
           whole(good, stranger)]  # fmt: skip
    for _ in range(40):
        body = rng.randbytes(rng.randrange(1, 600))
        if body[:3] != magic:
            bad.append(body)
        cut = magic + entry * rng.randrange(1, 4)
        bad.append(cut[: rng.randrange(len(magic) + 1, len(cut))])
    return bad


def test_the_c_link_and_the_rules_agree_on_the_longest_batch():
    """A batch over it is counted bad by both links (the compiled library's number)."""
    require_c("nats")
    from rinions import _native

    assert _native.lib.RN_NATS_MAX_BATCH == rules.MAX_BATCH_BYTES


def publish(url: str, subject: str, payloads: list[bytes]) -> None:
    import nats

    async def run() -> None:
        nc = await nats.connect(url)
        for payload in payloads:
            await nc.publish(subject, payload)
        await nc.flush()
        await nc.close()

    asyncio.run(run())


def run_hostile(url: str, data: str) -> tuple[list[bytes], int, int]:
    """A stranger publishes bad batches, then one good one, into node b's group subject:
    (what the member got, bad batches counted, bad batches sent)."""
    a, b = start_nodes(url, data)
    try:
        member, other = Member(b, "HOSTILE"), Member(b, "HOSTILE")
        assert member.regist(make_uuid()) == Reply.OK
        assert other.regist(make_uuid()) == Reply.OK
        time.sleep(0.5)
        good = transfer(other.uuid, 42, 0.25, key=other.key, port=other.port)
        bad = hostile_payloads(random.Random(7), good)
        whole = rules.BATCH_MAGIC + len(good).to_bytes(2, "big") + good
        publish(url, subject_of(b), [*bad, whole])
        got = received(member, 5, timeout=2.0)
        assert wait_for(lambda: cluster(b)["messages_in"] >= len(bad) + 1, timeout=3)
        return got, cluster(b)["bad_batches"], len(bad)
    finally:
        for node in (a, b):
            node.stop()


def test_a_hostile_publisher_gets_nothing_through_and_is_counted_alike(nats_server):
    results = {data: run_hostile(nats_server.url, data) for data in ("c", "python")}
    for data, (got, counted, sent) in results.items():
        assert len(got) == 1 and got[0][2:4] == (42).to_bytes(2, "big"), data
        assert counted == sent, f"{data}: {counted} of {sent} bad batches counted"
    assert results["c"][0][0][HEADER_SIZE:] == results["python"][0][0][HEADER_SIZE:]


def test_a_batch_window_sends_fewer_messages_and_still_sends_the_last_datagram(nats_server):
    """With 30 ms of batching, 20 datagrams sent within a few ms cross in at most 3 messages,
    and the ones after the first go out when the window ends, with no more traffic (not at
    the next heartbeat, a second later): three times over."""
    a, b = start_nodes(nats_server.url, "c", batch_us=30_000)
    try:
        sender, receiver = Member(a, "WINDOW"), roomy(Member(b, "WINDOW"))
        assert sender.regist(make_uuid()) == Reply.OK
        assert receiver.regist(make_uuid()) == Reply.OK
        time.sleep(0.5)
        for seed in range(3):
            before = cluster(a)["messages_out"]
            sent = random_transfers(sender, 20, random.Random(seed))
            started = time.monotonic()
            for data in sent:
                sender.send(data)
            got = received(receiver, len(sent), timeout=2.0)
            took = time.monotonic() - started
            assert got == sent
            assert took < 0.2, f"the window's last batch took {took:.3f} s"
            assert cluster(a)["messages_out"] - before <= 3
            time.sleep(0.1)
    finally:
        for node in (a, b):
            node.stop()


def test_a_group_closing_while_batches_arrive_leaves_the_node_serving(nats_server, tmp_path):
    """Members at node b (a real process) come and go, so its group opens and closes, while
    node a streams into the group: the node never stops, and serves the last member."""
    require_c("relay")
    require_nats_c()
    node_a = RelayThread(config=RelayConfig(min_data_port=_BASE + 20, max_data_port=_BASE + 29),
                         engine="c", cluster=nats_server.url, node_name="a",
                         cluster_engine="c").start()  # fmt: skip
    node_b = RelayNode(nats_server.url, "b", (_BASE + 30, _BASE + 39), tmp_path, engine="c",
                       cluster_engine="c").wait_ready()  # fmt: skip
    try:
        sender = Member(node_a, "CHURN")
        assert sender.regist(make_uuid()) == Reply.OK
        datagram = transfer(sender.uuid, 1, 0.5, key=sender.key, port=sender.port)
        stop = False

        def flood() -> None:
            while not stop:
                for _ in range(50):
                    sender.send(datagram)
                time.sleep(0.001)

        import threading

        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        try:
            for cycle in range(20):
                if cycle == 3:
                    settled = rss_kib(node_b.proc.pid)
                member = Member(node_b.address, "CHURN")
                uuid = make_uuid()
                assert member.regist(uuid) == Reply.OK
                assert received(member, 1, timeout=3.0)
                member.send(protocol.logout(member.key, uuid, member.port))
                member.close()
                time.sleep(0.05)
                assert node_b.proc.poll() is None, node_b.log_path.read_text()[-2000:]
            last = Member(node_b.address, "CHURN")
            assert last.regist(make_uuid()) == Reply.OK
            assert len(received(last, 20, timeout=3.0)) == 20
            grown = rss_kib(node_b.proc.pid) - settled  # thousands of NATS messages later
            assert grown < 2 * 1024, f"node b grew by {grown} KiB over 17 groups"
        finally:
            stop = True
            flooder.join(2)
        assert node_b.proc.poll() is None
    finally:
        node_a.stop()
        node_b.kill()


def rss_kib(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):  # noqa: SIM115
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_without_the_nats_c_client_the_error_names_what_to_install(nats_server, tmp_path):
    require_c("relay")
    env = dict(os.environ, RINIONS_NATS_LIBRARY=str(tmp_path / "libnats.so.missing"))
    base = [sys.executable, "-m", "rinions.relay", "--bind", "127.0.0.1", "-p", "0",
            "--cluster", nats_server.url, "--engine", "c"]  # fmt: skip
    done = subprocess.run([*base, "--cluster-engine", "c"], env=env, capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert done.returncode == 1, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "libnats" in lines[0] and "--cluster-engine" in lines[0], lines
    assert "Traceback" not in done.stderr
    wrong = subprocess.run([*base[:-2], "--engine", "python", "--cluster-engine", "c"], env=env,
                           capture_output=True, text=True, timeout=60)  # fmt: skip
    assert wrong.returncode == 2 and "--engine c" in wrong.stderr.strip().splitlines()[-1]


def test_auto_carries_data_by_nats_py_when_the_c_client_is_missing(nats_server, tmp_path):
    require_c("relay")
    env = dict(os.environ, RINIONS_NATS_LIBRARY=str(tmp_path / "libnats.so.missing"))
    command = [sys.executable, "-m", "rinions.relay", "--bind", "127.0.0.1", "-p", "0",
               "--min-port", str(_BASE + 30), "--max-port", str(_BASE + 39), "--cluster",
               nats_server.url, "--engine", "c", "-d"]  # fmt: skip
    proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)  # fmt: skip
    try:
        seen = []
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
            seen.append(line)
            if "relay listening" in line:
                break
        text = "".join(seen)
        assert "relay listening" in text and "nats-py" in text and "libnats" in text, text
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.parametrize("data", ["c", "python"])
def test_an_authenticated_groups_members_at_two_nodes_see_each_other(nats_server, data):
    """An authenticated group (--group-secret) runs the relay logic for every datagram (the C
    fast path is off): its copies still cross by the chosen link, both ways."""
    from contextlib import ExitStack

    from client_support import Streamer, pose, quick_config, running_client
    from conftest import unique_prefix

    a, b = start_nodes(nats_server.url, data, offset=0)
    try:
        uuids = [make_uuid(), make_uuid()]
        frames: list[dict[str, int]] = [{}, {}]

        def observer(i: int):
            def observe(uuid, channel, msec, frame) -> None:
                text = uuid.decode() if isinstance(uuid, bytes) else str(uuid)
                frames[i][text] = frames[i].get(text, 0) + 1

            return observe

        with ExitStack() as stack:
            clients = []
            for i, node in enumerate((a, b)):
                cfg = quick_config(node.login_port, group="SECRET_LINK", uuid=uuids[i],
                                   group_secret="a long enough shared group secret")  # fmt: skip
                client, _ = stack.enter_context(
                    running_client(cfg, unique_prefix(f"auth{i}"), on_frame=observer(i)))
                clients.append(client)
            stack.enter_context(Streamer(clients, [pose(0.25), pose(0.5)]))

            def both_see() -> bool:
                return frames[0].get(uuids[1], 0) >= 5 and frames[1].get(uuids[0], 0) >= 5

            assert wait_for(both_see, timeout=10), frames
        if data == "c":
            assert cluster(a)["data"] == "c" and cluster(a)["messages_out"] > 0
            assert cluster(b)["handed_over"] > 0  # the relay logic delivers them
    finally:
        for node in (a, b):
            node.stop()


@pytest.mark.parametrize("data", ["c", "python"])
def test_a_group_first_opened_while_nats_is_away_crosses_once_it_is_back(nats_server, data):
    """Members log in to a new group at two nodes during a NATS outage: each node serves its
    own members at once (the claims are decided locally), and once NATS is back the group's
    datagrams cross between the nodes."""
    a, b = start_nodes(nats_server.url, data)
    try:
        nats_server.stop()
        assert wait_for(lambda: not cluster(a)["connected"] and not cluster(b)["connected"],
                        timeout=10)  # fmt: skip
        sender, receiver = Member(a, "OUTAGE"), Member(b, "OUTAGE")
        assert sender.regist(make_uuid()) == Reply.OK
        assert receiver.regist(make_uuid()) == Reply.OK
        nats_server.start()
        datagram = transfer(sender.uuid, 7, 0.25, key=sender.key, port=sender.port)

        def crossed() -> bool:
            sender.send(datagram)
            return bool(received(receiver, 1, timeout=0.2))

        assert wait_for(crossed, timeout=15), (cluster(a), cluster(b))
    finally:
        for node in (a, b):
            node.stop()
