"""End to end with real processes: a relay and two ``rinions run`` in one group.

Each run has its own shared-memory prefix and animation UUID; each one's
``rinions monitor --once --json`` must show the other's animation moving in a network
channel, and stopping one must clear its channel in the other within a second.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rinions.monitor import Monitor

ROOT = Path(__file__).resolve().parents[1]
UUID_A = "aaaaaaaa-0000-4000-8000-00000000000a"
UUID_B = "bbbbbbbb-0000-4000-8000-00000000000b"
GROUP = "E2E_GROUP"


def free_udp_ports(count: int) -> list[int]:
    """``count`` consecutive free UDP ports on loopback (best effort)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            base = probe.getsockname()[1]
        if base + count > 65535:
            continue
        socks = []
        try:
            for port in range(base, base + count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", port))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
        return list(range(base, base + count))
    pytest.skip("no free UDP port range on loopback")


def env_for(prefix: str | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RINIONS_")}
    env.update(PYTHONPATH=str(ROOT), XDG_CONFIG_HOME=str(ROOT / "build" / "no-config"))
    if prefix is not None:
        env["RINIONS_SHM_PREFIX"] = prefix
    return env


def spawn(*args: str, prefix: str | None = None, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "rinions", *args],
        cwd=ROOT, env=env_for(prefix), stdout=subprocess.DEVNULL,
        stderr=log.open("w"),
    )


def monitor(prefix: str) -> dict:
    result = subprocess.run(
        [sys.executable, "-m", "rinions", "monitor", "--once", "--json", "--window", "0.2"],
        cwd=ROOT, env=env_for(prefix), capture_output=True, text=True, timeout=30,
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def channel_of(snapshot: dict, uuid: str) -> dict | None:
    for channel in snapshot["channels"]:
        if channel["uuid"].lower() == uuid and channel["channel"] >= 1:
            return channel
    return None


def wait_for(predicate, timeout: float, what: str, logs: list[Path]):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    details = "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in logs if p.exists())
    pytest.fail(f"timed out waiting for {what}\n{details}")


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return -9
    return proc.returncode


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["auto", "python"])
def test_two_runs_see_each_other_through_a_relay(tmp_path, shm_prefix, engine):
    """Real processes; with engine "python" every concern but shared memory (the solver with
    its filters and limits, the wire codec, the client's receive path) runs its pure-Python
    reference, end to end."""
    login, *data = free_udp_ports(4)
    relay_log, a_log, b_log = (tmp_path / n for n in ("relay.log", "a.log", "b.log"))
    logs = [relay_log, a_log, b_log]
    relay = spawn("relay", "--bind", "127.0.0.1", "--port", str(login),
                  "--min-port", str(data[0]), "--max-port", str(data[-1]), log=relay_log)
    procs = [relay]
    try:
        time.sleep(0.5)
        prefix_a, prefix_b = shm_prefix + "a", shm_prefix + "b"
        common = ["run", "--driver", "synthetic", "--relay", f"127.0.0.1:{login}",
                  "--group", GROUP, "--client-port", "0", "--quiet", "--seconds", "60",
                  "--engine", engine]
        run_a = spawn(*common, "--uuid", UUID_A, prefix=prefix_a, log=a_log)
        run_b = spawn(*common, "--uuid", UUID_B, prefix=prefix_b, log=b_log)
        procs += [run_a, run_b]

        # each one's monitor shows the other's animation, moving, in a network channel
        for prefix, other in ((prefix_a, UUID_B), (prefix_b, UUID_A)):
            first = wait_for(lambda p=prefix, o=other: channel_of(monitor(p), o), 30,
                             f"{other} in {prefix}", logs)
            assert len(first["live_joints"]) >= 10
            assert first["viewer_visible"]

            def moved(p=prefix, o=other, before=first["rotations"]):
                now = channel_of(monitor(p), o)
                return now is not None and now["rotations"] != before

            wait_for(moved, 10, f"{other} moving in {prefix}", logs)

        # stopping A clears A's channel in B within a second (timed in-process)
        watch_b = Monitor(prefix_b)
        try:
            def a_in_b() -> bool:
                return any(v.uuid.lower() == UUID_A and v.channel >= 1 for v in watch_b.sample())

            assert a_in_b()
            run_a.send_signal(signal.SIGTERM)
            stopped_at = time.monotonic()
            while a_in_b() and time.monotonic() - stopped_at < 5.0:
                time.sleep(0.01)
            elapsed = time.monotonic() - stopped_at
        finally:
            watch_b.close()
        assert elapsed < 1.0, f"A's channel was still in B after {elapsed:.2f} s"
        assert run_a.wait(timeout=15) == 0, a_log.read_text()
        assert monitor(prefix_a)["channels"] == []  # A cleaned its own segments
        assert channel_of(monitor(prefix_b), UUID_B) is not None  # B keeps going
    finally:
        for proc in reversed(procs):
            stop(proc)


@pytest.mark.slow
def test_first_command_plays_the_demo_into_channel_zero(tmp_path, shm_prefix):
    log = tmp_path / "demo.log"
    take = tmp_path / "take.bvh"
    run = spawn("--seconds", "30", "--record", str(take), prefix=shm_prefix, log=log)
    try:
        def live_channel_zero():
            snapshot = monitor(shm_prefix)
            zero = [c for c in snapshot["channels"] if c["channel"] == 0]
            return zero[0] if zero and len(zero[0]["live_joints"]) >= 10 else None

        first = wait_for(live_channel_zero, 30, "channel 0 live", [log])
        assert first["viewer_visible"] and first["age_s"] is not None  # it is updating
        second = wait_for(live_channel_zero, 10, "channel 0 again", [log])
        assert second["rotations"] != first["rotations"]
        assert "demo" in log.read_text()  # auto fell back to the demo, with a notice
    finally:
        assert stop(run) == 0, log.read_text()
    assert monitor(shm_prefix)["channels"] == []
    from rinions.files.bvh import read_bvh

    assert read_bvh(take).frame_count > 10  # SIGTERM left a finished, valid recording


@pytest.mark.slow
def test_ctrl_c_is_a_clean_exit(tmp_path, shm_prefix):
    log = tmp_path / "run.log"
    run = spawn("--driver", "synthetic", "--quiet", prefix=shm_prefix, log=log)
    try:
        wait_for(lambda: monitor(shm_prefix)["channels"], 30, "channel 0 in use", [log])
        run.send_signal(signal.SIGINT)
        assert run.wait(timeout=15) == 0, log.read_text()
    finally:
        stop(run)
    assert monitor(shm_prefix)["channels"] == []
    assert "Traceback" not in log.read_text()
