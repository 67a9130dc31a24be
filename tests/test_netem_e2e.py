"""End to end through ``rinions netem``: a real relay, two ``rinions run``, one behind the proxy.

The client behind the proxy is unchanged (it is only given the proxy's address as its
relay); each one's ``rinions monitor --once --json`` must show the other moving, and the
proxy's counters must show that the data traffic, not only LOGIN, went through it.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time

import pytest
from test_e2e import (
    ROOT,
    UUID_A,
    UUID_B,
    channel_of,
    env_for,
    free_udp_ports,
    monitor,
    spawn,
    stop,
    wait_for,
)

GROUP = "NETEM_E2E"


@pytest.mark.slow
def test_a_client_behind_the_proxy_and_a_direct_one_see_each_other(tmp_path, shm_prefix):
    login, proxy_port, *data = free_udp_ports(5)
    logs = [tmp_path / n for n in ("relay.log", "netem.log", "a.log", "b.log")]
    relay = spawn("relay", "--bind", "127.0.0.1", "--port", str(login),
                  "--min-port", str(data[0]), "--max-port", str(data[-1]), log=logs[0])
    netem = subprocess.Popen(
        [sys.executable, "-m", "rinions", "netem", "--listen", f"127.0.0.1:{proxy_port}",
         "--to", f"127.0.0.1:{login}", "--delay-ms", "40", "--jitter-ms", "5",
         "--loss", "0.02", "--down-delay-ms", "60", "--seed", "17"],
        cwd=ROOT, env=env_for(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    procs = [relay]
    try:
        prefix_a, prefix_b = shm_prefix + "a", shm_prefix + "b"
        common = ["run", "--driver", "synthetic", "--group", GROUP, "--client-port", "0",
                  "--quiet", "--seconds", "60"]  # fmt: skip
        run_a = spawn(*common, "--relay", f"127.0.0.1:{proxy_port}", "--uuid", UUID_A,
                      prefix=prefix_a, log=logs[2])  # fmt: skip
        run_b = spawn(*common, "--relay", f"127.0.0.1:{login}", "--uuid", UUID_B,
                      prefix=prefix_b, log=logs[3])  # fmt: skip
        procs += [run_a, run_b]
        for prefix, other in ((prefix_a, UUID_B), (prefix_b, UUID_A)):
            first = wait_for(lambda p=prefix, o=other: channel_of(monitor(p), o), 40,
                             f"{other} in {prefix}", logs)  # fmt: skip
            assert len(first["live_joints"]) >= 10

            def moved(p=prefix, o=other, before=first["rotations"]):
                now = channel_of(monitor(p), o)
                return now is not None and now["rotations"] != before

            wait_for(moved, 10, f"{other} moving in {prefix}", logs)
        # let the two stream through the proxy for a while: >100 datagrams each way at 30 fps
        streamed_until = time.monotonic() + 5.0
        while time.monotonic() < streamed_until:
            assert run_a.poll() is None and run_b.poll() is None, "a client stopped"
            time.sleep(0.2)
    finally:
        for proc in reversed(procs):
            stop(proc)
        netem.send_signal(signal.SIGTERM)
        _, err = netem.communicate(timeout=15)
        logs[1].write_text(err)
    assert netem.returncode == 0, err
    stats = json.loads(re.search(r"stopped; (\{.*\})", err).group(1))
    assert stats["rewritten_logins"] >= 1  # A was sent to the proxy's data port
    # A's frames went up through the proxy, and B's frames (and A's echo) came down it
    assert stats["up"]["received"] > 100 and stats["down"]["received"] > 100
    assert 0 < stats["up"]["lost"] < stats["up"]["received"] * 0.1
    assert "Traceback" not in err
    assert monitor(prefix_a)["channels"] == []  # A left cleanly through the proxy
