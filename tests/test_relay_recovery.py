"""Finding 5 of issue 13 with real processes: ``kill -9`` of ``rinions relay`` and a restart on
the same port; both ``rinions run`` clients see each other move again within 10 s, untouched.

A client notices a dead relay by a REGIST probe that nobody answers (``receive.PROBE_AFTER`` s
of silence, then ``PROBE_TIMEOUT`` s without an answer) and joins again at once. "Sees the
other" is read as the viewer would: the other's channel in shared memory changes.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import ExitStack
from typing import Any

import pytest
from client_support import make_uuid
from conftest import unique_prefix

from rinions.monitor import Monitor

RECOVERY_LIMIT = 10.0
_BASE = 39000 + (os.getpid() % 100) * 10


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _relay(port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rinions", "relay", "--bind", "127.0.0.1", "--port", str(port),
         "--min-port", str(_BASE), "--max-port", str(_BASE + 9)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


def _client(port: int, prefix: str, uuid: str, env: dict, secret: str | None, log) -> Any:
    extra = [] if secret is None else ["--group-secret", secret]
    return subprocess.Popen(
        [sys.executable, "-m", "rinions", "run", "--driver", "synthetic", "--relay",
         f"127.0.0.1:{port}", "--group", "RECOVERY", "--uuid", uuid, "--client-port", "0",
         "--shm-prefix", prefix, "-q", *extra],
        stdout=subprocess.DEVNULL, stderr=log, env=env,
    )  # fmt: skip


def _moving(monitor: Monitor, uuid: str) -> bool:
    """The channel of ``uuid`` changed within the last 0.3 s."""
    return any(v.uuid == uuid and v.age_s is not None and v.age_s < 0.3 for v in monitor.sample())


def _until_both_see(monitors, uuids, deadline: float) -> float | None:
    a, b = monitors
    while time.monotonic() < deadline:
        if _moving(a, uuids[1]) and _moving(b, uuids[0]):
            return time.monotonic()
        time.sleep(0.05)
    return None


@pytest.mark.parametrize("secret", [None, "recovery test secret"], ids=["plain", "secret"])
def test_clients_see_each_other_again_within_10_s_after_kill_9_of_the_relay(tmp_path, secret):
    port = _free_udp_port()
    env = {**os.environ, "RINIONS_STATUS_DIR": str(tmp_path)}
    prefixes = [unique_prefix("ra"), unique_prefix("rb")]
    uuids = [make_uuid(), make_uuid()]
    relay = _relay(port)
    clients = []
    monitors = [Monitor(p) for p in prefixes]
    stack = ExitStack()
    try:
        time.sleep(1.0)  # the relay binds its port
        log = stack.enter_context(open(tmp_path / "clients.log", "w"))  # noqa: SIM115
        clients = [_client(port, p, u, env, secret, log) for p, u in zip(prefixes, uuids)]
        assert _until_both_see(monitors, uuids, time.monotonic() + 20), "never joined"
        relay.send_signal(signal.SIGKILL)
        relay.wait()
        killed = time.monotonic()
        relay = _relay(port)
        while _moving(monitors[0], uuids[1]) or _moving(monitors[1], uuids[0]):
            time.sleep(0.02)  # the last frames before the kill age out: frozen avatars
        seen = _until_both_see(monitors, uuids, killed + 30)
        assert seen is not None, (tmp_path / "clients.log").read_text()
        recovery = seen - killed
        print(f"recovery after kill -9 ({'secret' if secret else 'plain'}): {recovery:.2f} s")
        assert recovery < RECOVERY_LIMIT
        assert all(c.poll() is None for c in clients)
    finally:
        for proc in [*clients, relay]:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in [*clients, relay]:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for m in monitors:
            m.close()
        stack.close()
