"""Watch-only members (``--driver none``): quiet but joined, and back after a relay restart.

A watcher sends no motion, so no echo of its own tells it the relay is alive; the client
asks (REGIST again, answered REGIST_ALRDY) when it has heard nothing for a third of its
silence timeout. Then a lone watcher stays joined, and a dead relay still shows as silence.
The second half starts real processes: two watchers and two senders through ``rinions
relay``.
"""

from __future__ import annotations

import os
import re
import time

import pytest
from client_support import quick_config, running_client, wait_for
from test_e2e import channel_of, free_udp_ports, monitor, spawn, stop
from test_e2e import wait_for as wait_for_process

from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread

_BASE = 33000 + (os.getpid() % 200) * 20


def _relay(login_port: int = 0) -> RelayThread:
    config = RelayConfig(min_data_port=_BASE, max_data_port=_BASE + 19)
    return RelayThread("127.0.0.1", login_port, config=config).start()


@pytest.mark.usefixtures("client_engine")
def test_a_lone_watcher_stays_joined_and_notices_a_dead_relay(shm_prefix):
    server = _relay()
    port = server.login_port
    config = quick_config(port, group="WATCH", keepalive=0.3, silence_timeout=0.9,
                          reply_timeout=0.5)  # fmt: skip
    try:
        with running_client(config, shm_prefix) as (client, _):
            time.sleep(3.0)  # more than three silence timeouts without a datagram of ours
            assert client.stats().joins == 1 and client.stats().state == "joined"
            server.stop()
            assert wait_for(lambda: client.stats().state != "joined", timeout=5)
            server = _relay(port)
            assert wait_for(lambda: client.stats().joins >= 2 and client.joined, timeout=10)
    finally:
        server.stop()


@pytest.mark.slow
def test_two_watchers_and_two_senders_in_one_group(tmp_path, shm_prefix):
    login, *data = free_udp_ports(4)
    names = ("relay", "a", "b", "w1", "w2")
    logs = {n: tmp_path / f"{n}.log" for n in names}
    relay = spawn("relay", "--bind", "127.0.0.1", "--port", str(login), "--min-port",
                  str(data[0]), "--max-port", str(data[-1]), log=logs["relay"])  # fmt: skip
    procs = [relay]
    uuids = {"a": "aaaaaaaa-0000-4000-8000-00000000000a",
             "b": "bbbbbbbb-0000-4000-8000-00000000000b"}  # fmt: skip
    prefixes = {n: f"{shm_prefix}{n}" for n in names[1:]}
    try:
        time.sleep(0.5)
        common = ["run", "--relay", f"127.0.0.1:{login}", "--group", "WATCHERS",
                  "--client-port", "0", "--quiet", "--seconds", "90"]  # fmt: skip
        for n in ("a", "b"):
            procs.append(spawn(*common, "--driver", "synthetic", "--uuid", uuids[n],
                               prefix=prefixes[n], log=logs[n]))  # fmt: skip
        watch = [a for a in common if a != "--quiet"]  # (its UUID is a notice: not with -q)
        for n in ("w1", "w2"):  # no --uuid: each registers a random one
            procs.append(spawn(*watch, "--driver", "none", prefix=prefixes[n], log=logs[n]))
        every = list(logs.values())
        for viewer, senders in (("w1", "ab"), ("w2", "ab"), ("a", "b"), ("b", "a")):
            for s in senders:
                wait_for_process(lambda v=viewer, s=s: channel_of(monitor(prefixes[v]), uuids[s]),
                                 40, f"{s} in {viewer}", every)  # fmt: skip
        for w in ("w1", "w2"):
            shown = monitor(prefixes[w])["channels"]
            assert {c["uuid"].lower() for c in shown} == set(uuids.values())  # no own channel
            assert all(c["channel"] >= 1 for c in shown)
        for n in ("a", "b"):  # the watchers send nothing, so nobody shows them
            assert len(monitor(prefixes[n])["channels"]) == 2  # its own echo and the other
        found = [re.search(r"as ([0-9a-f-]{36})", logs[w].read_text()) for w in ("w1", "w2")]
        assert all(found) and found[0].group(1) != found[1].group(1)
        assert "REGIST_DUPLI" not in logs["w2"].read_text()
    finally:
        for proc in reversed(procs):
            stop(proc)
    for proc in procs[1:]:
        assert proc.returncode == 0
