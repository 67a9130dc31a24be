"""Delay you can see: the status file, the status line, the --playout option."""

from __future__ import annotations

import json
import os
import time

import pytest
from client_support import pose, quick_config, running_client, wait_for
from conftest import unique_prefix

from rinions.errors import ConfigError
from rinions.net.client.status_file import read_status, status_path, write_atomically
from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread
from rinions.status import Status

pytestmark = pytest.mark.usefixtures("client_engine")


def test_status_path_derives_from_the_prefix(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert status_path("abc_") == tmp_path / "rinions-status-abc_.json"
    assert status_path("") == tmp_path / "rinions-status-default.json"
    write_atomically(status_path("abc_"), {"x": 1})
    assert read_status("abc_") == {"x": 1}
    assert read_status("nobody_") is None
    names = sorted(p.name for p in tmp_path.iterdir())  # no temp left; the readers' asks
    assert names == ["rinions-status-abc_.json", "rinions-status-abc_.want",
                     "rinions-status-nobody_.want"]  # fmt: skip


def test_the_client_rewrites_its_status_only_while_someone_reads(tmp_path) -> None:
    """Each write holds the client's GIL a little; with nobody reading it is not written."""
    from rinions.net.client.status_file import StatusWriter, ask_for

    path = tmp_path / "rinions-status-x.json"
    writes = []
    writer = StatusWriter(path, lambda: writes.append(1) or {"channels": []}, interval=0.02)
    writer.start()
    try:
        assert wait_for(lambda: len(writes) == 1)  # once at the start
        time.sleep(0.2)
        assert len(writes) == 1 and not writer.wanted()
        ask_for(path)
        assert writer.wanted()
        assert wait_for(lambda: len(writes) >= 4)
    finally:
        writer.stop()
    assert not path.exists()


def test_status_line_shows_the_slowest_remote_within_80_columns() -> None:
    remotes = [
        {"delay_ms": 12.0, "jitter_ms": 1.0, "playout_ms": 0.0, "loss": 0.0},
        {"delay_ms": 151.0, "jitter_ms": 31.0, "playout_ms": 47.0, "loss": 0.012},
    ]
    status = Status(driver="kinect-v2", tracking=True, input_fps=30, output_fps=30,
                    net_state="joined", net_out_kbps=90, net_in_kbps=200, rtt_ms=3.0,
                    channels_in_use=3, drops={"stale": 4}, remotes=remotes)  # fmt: skip
    line = status.line()
    assert len(line) <= 79
    assert "dly 151 jit 31 po 47 ms loss 1%" in line
    assert "dly" in status.line(200) and "ch 3" in status.line(200)
    assert json.loads(json.dumps(status.as_dict()))["remotes"][1]["playout_ms"] == 47.0


@pytest.mark.parametrize("value", ["never", -1, 6000])
def test_playout_option_is_checked(value) -> None:
    with pytest.raises(ConfigError, match="playout"):
        quick_config(1, playout=value)


def test_run_config_takes_playout() -> None:
    from rinions.config import load

    assert load({"playout": "80"}, environ={}).config.playout == 80.0
    assert load({}, environ={}).config.playout == "auto"
    assert load({}, environ={"RINIONS_PLAYOUT": "off"}).config.playout == "off"
    with pytest.raises(ConfigError, match="playout"):
        load({"playout": "soon"}, environ={})


def test_a_running_client_publishes_its_figures(shm_prefix) -> None:
    base = 31000 + (os.getpid() % 200) * 20
    ports = RelayConfig(min_data_port=base, max_data_port=base + 9)
    relay = RelayThread("127.0.0.1", 0, config=ports).start()
    try:
        config = quick_config(relay.login_port, silence_timeout=30.0)
        prefix = unique_prefix("st")
        with running_client(config, prefix) as (client, _shm):
            for n in range(40):  # our own echo is a remote channel too
                client.send_frame(pose(n * 0.01))
                time.sleep(0.01)
            assert wait_for(lambda: (read_status(prefix) or {}).get("channels"))
            record = read_status(prefix)
            assert record["version"] == 1 and record["playout"] == "auto"
            (channel,) = record["channels"]
            assert channel["uuid"] == config.uuid and channel["frames"] > 0
            assert channel["delay_ms"] is not None and 0 <= channel["loss"] <= 1
            assert sum(channel["histogram"]["counts"]) == channel["frames"]
            assert client.stats().remotes[0]["uuid"] == config.uuid
        assert read_status(prefix) is None  # removed at stop
    finally:
        relay.stop()


def test_monitor_json_carries_the_clients_figures(shm_prefix, tmp_path, monkeypatch) -> None:
    from rinions import monitor
    from rinions.shm.segments import SegmentSet

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    uuid = "5e5d0000-be0c-4e2e-8000-0000000000aa"
    shm = SegmentSet(shm_prefix)
    try:
        channel = shm.allocate_channel(uuid, pose(0.2))
        record = {"channel": channel, "uuid": uuid, "delay_ms": 150.0, "jitter_ms": 30.0,
                  "loss": 0.01, "playout_ms": 45.0, "histogram": {"edges_ms": [1],
                  "counts": [0, 3]}}  # fmt: skip
        write_atomically(status_path(shm_prefix), {"channels": [record], "rtt_ms": 300})
        mon = monitor.Monitor(shm_prefix)
        try:
            views = mon.watch(0.05)
        finally:
            mon.close()
        out = monitor.snapshot_dict(shm_prefix, views)
        (seen,) = [c for c in out["channels"] if c["uuid"] == uuid]
        assert seen["net"]["histogram"]["counts"] == [0, 3]
        assert out["network"]["rtt_ms"] == 300
        assert "jitter 30.0 ms" in monitor.format_text(views, monitor.network_figures(shm_prefix))
    finally:
        shm.close()
