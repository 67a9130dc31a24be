"""``rinions view`` without a browser: the sampler's messages, the status channel, the server's
rules (read-only, loopback names, same origin) and the vendored three.js files."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import re
import socket
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rinions.formats import JOINT, LAST_NETWORK_CHANNEL, VIEWER_JOINTS, Flag
from rinions.frame import PoseFrame
from rinions.motion.skeleton import SL_SKELETON
from rinions.shm.segments import SegmentSet
from rinions.view import sampler as view_sampler
from rinions.view import server, status

ROOT = Path(__file__).resolve().parents[1]
STATIC = ROOT / "rinions" / "view" / "static"
UUID_A = "aaaaaaaa-1111-2222-3333-444444444444"
UUID_B = "bbbbbbbb-1111-2222-3333-444444444444"


@pytest.fixture
def writer(shm_prefix):
    segments = SegmentSet(shm_prefix)
    yield segments
    segments.close()


def pose(seed: int) -> PoseFrame:
    rng = np.random.default_rng(seed)
    frame = PoseFrame()
    frame.flags[:] = Flag.ROTATION | Flag.TRACKING
    frame.flags[0] |= Flag.POSITION
    frame.positions[0] = rng.uniform(-0.3, 0.3, 3)
    frame.rotations[:] = Rotation.random(len(frame.rotations), random_state=seed).as_quat()
    return frame


def test_frame_carries_each_channel_as_the_viewer_reads_it(writer, tmp_path):
    frame = pose(1)
    writer.set_local_uuid(UUID_A)
    writer.publish(0, frame)
    writer.allocate_channel(UUID_B, pose(2))
    sampler = view_sampler.Sampler(writer.prefix, tmp_path / "none.json")
    message = sampler.frame()
    assert message["running"] and message["error"] is None
    assert [c["channel"] for c in message["channels"]] == [0, 1]
    ch0 = message["channels"][0]
    assert ch0["uuid"] == UUID_A and ch0["visible"] and ch0["hidden"] is None
    expected = frame.rotations[[JOINT[n] for n in VIEWER_JOINTS]].reshape(-1)
    np.testing.assert_allclose(ch0["rot"], expected, atol=1e-6)
    np.testing.assert_allclose(ch0["root"], frame.positions[0], atol=1e-4)
    assert ch0["status"] is None and message["status_source"]["state"] == "absent"
    json.loads(view_sampler.encode(message))  # plain JSON


def test_channel_21_and_shadowed_duplicates_are_marked_not_visible(writer, tmp_path):
    writer.set_local_uuid(UUID_A)
    writer.set_uuid(3, UUID_A.upper())  # an echo of the local animation: slot 0 wins
    writer.set_uuid(LAST_NETWORK_CHANNEL, UUID_B)
    message = view_sampler.Sampler(writer.prefix, tmp_path / "none.json").frame()
    by_channel = {c["channel"]: c for c in message["channels"]}
    assert by_channel[0]["visible"]
    assert not by_channel[3]["visible"] and "channel 0" in by_channel[3]["hidden"]
    assert not by_channel[21]["visible"]
    assert by_channel[21]["hidden"].startswith("not visible to viewers (channel 21")


def test_rate_counts_changes_and_channels_come_and_go(writer, tmp_path):
    sampler = view_sampler.Sampler(writer.prefix, tmp_path / "none.json")
    assert sampler.frame(now=0.0)["running"] is False
    writer.set_local_uuid(UUID_A)
    for k in range(21):  # 20 changes at 10 Hz
        writer.publish(0, pose(k))
        message = sampler.frame(now=k / 10)
    assert message["channels"][0]["rate_hz"] == pytest.approx(10.0, abs=0.5)
    message = sampler.frame(now=5.0)  # no change for 3 s
    assert message["channels"][0]["rate_hz"] == 0.0
    writer.set_local_uuid(None)
    assert sampler.frame(now=5.1)["channels"] == []


def test_no_shared_memory_at_all_is_not_an_error(shm_prefix, tmp_path):
    sampler = view_sampler.Sampler(shm_prefix + "none", tmp_path / "none.json")
    message = sampler.frame()
    assert message["running"] is False and message["channels"] == []


def test_non_finite_values_become_null():
    text = view_sampler.encode({"rot": [float("nan"), 1.0], "root": [float("inf")]})
    assert json.loads(text) == {"rot": [None, 1.0], "root": [None]}


def test_hello_carries_the_python_skeleton():
    hello = view_sampler.hello_message("p")
    skel = hello["skeleton"]
    assert skel["names"] == list(SL_SKELETON.names)
    np.testing.assert_array_equal(skel["parents"], SL_SKELETON.parents)
    np.testing.assert_array_equal(skel["offsets"], SL_SKELETON.offsets)
    assert hello["viewer_joint_names"] == list(VIEWER_JOINTS)


# -- the status channel ------------------------------------------------------------------------


def test_status_figures_reach_their_channel_by_uuid(writer, tmp_path):
    path = tmp_path / "status.json"
    status.write_status(path, [
        {"channel": 1, "uuid": UUID_B.upper(), "delay_ms": 41.5, "jitter_ms": 4.0, "drops": 7},
        {"channel": 9, "uuid": "cccccccc-1111-2222-3333-444444444444", "delay_ms": 1.0},
    ])
    writer.set_local_uuid(UUID_A)
    writer.allocate_channel(UUID_B, pose(3))
    message = view_sampler.Sampler(writer.prefix, path).frame()
    assert message["status_source"]["state"] == "ok"
    ch0, ch1 = message["channels"]
    assert ch0["status"] is None
    assert ch1["status"]["delay_ms"] == 41.5 and ch1["status"]["drops"] == 7
    assert ch1["status"]["loss"] is None  # not published: unknown


def test_status_file_stale_invalid_or_absent_gives_no_figures(tmp_path):
    path = tmp_path / "status.json"
    reader = status.StatusReader(path)
    assert reader.poll() == "absent"
    status.write_status(path, [{"channel": 1, "delay_ms": 5.0}], now=1000.0)
    assert reader.poll(now=1000.0 + status.STALE_AFTER_S + 1) == "stale"
    assert reader.figures(1, UUID_A) is None
    assert reader.poll(now=1001.0) == "ok"
    assert reader.figures(1, UUID_A) == {**dict.fromkeys(status.FIGURES), "delay_ms": 5.0}
    body = json.loads(path.read_text())
    body["pid"] = _dead_pid()
    path.write_text(json.dumps(body))
    os.utime(path, (2000, 2000))
    assert reader.poll(now=1001.0) == "stale"
    path.write_text("{not json")
    os.utime(path, (3000, 3000))
    assert reader.poll() == "invalid" and reader.figures(1, UUID_A) is None


def _dead_pid() -> int:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    return int(proc.stdout)


def test_status_path_follows_the_prefix_and_the_env(monkeypatch, tmp_path):
    monkeypatch.setenv(status.STATUS_DIR_ENV, str(tmp_path))
    assert status.status_path("") == tmp_path / "rinions-status-default.json"
    assert status.status_path("t1x2_") == tmp_path / "rinions-status-t1x2_.json"
    assert status.status_path("a/b").parent == tmp_path


# -- the server's rules ------------------------------------------------------------------------


@pytest.mark.parametrize(("host", "loopback"), [
    ("127.0.0.1", True), ("localhost", True), ("::1", True), ("[::1]", True),
    ("127.5.0.1", True), ("0.0.0.0", False), ("192.0.2.7", False), ("example.org", False),
])
def test_is_loopback(host, loopback):
    assert server.is_loopback(host) is loopback


def test_host_name_strips_the_port():
    assert server.host_name("127.0.0.1:8765") == "127.0.0.1"
    assert server.host_name("[::1]:8765") == "::1"
    assert server.host_name("localhost") == "localhost"


def test_requests_are_read_only_local_and_same_origin():
    ok = {"Host": "127.0.0.1:8765"}
    assert server.check_request("GET", "/", ok, loopback=True) is None
    assert server.check_request("POST", "/", ok, loopback=True)[0] == 405
    assert server.check_request("GET", "/", {"Host": "evil.example:8765"}, True)[0] == 403
    assert server.check_request("GET", "/", {"Host": "evil.example:8765"}, False) is None
    same = {**ok, "Origin": "http://127.0.0.1:8765"}
    assert server.check_request("GET", "/ws", same, loopback=True) is None
    other = {**ok, "Origin": "http://evil.example"}
    assert server.check_request("GET", "/ws", other, loopback=True)[0] == 403


def test_served_over_http_and_websocket(writer, tmp_path):
    """The real server in-process: page, module files with a JavaScript type, 405, 404, frames."""
    from websockets.asyncio.client import connect

    frame = pose(4)
    writer.set_local_uuid(UUID_A)
    writer.publish(0, frame)

    async def scenario() -> None:
        urls: list[str] = []
        task = asyncio.create_task(server.serve(
            prefix=writer.prefix, port=0, status_file=tmp_path / "none.json", ready=urls.append))
        while not urls:
            await asyncio.sleep(0.01)
        url = urls[0]
        assert url.startswith("http://127.0.0.1:")  # loopback unless --host says otherwise
        try:
            page = await asyncio.to_thread(_get, url)
            assert page[0] == 200 and b'type="importmap"' in page[2]
            module = await asyncio.to_thread(_get, url + "static/vendor/three/three.module.js")
            assert module[0] == 200 and module[1].startswith("text/javascript")
            assert (await asyncio.to_thread(_get, url + "static/nothing.js"))[0] == 404
            assert (await asyncio.to_thread(_get, url, "POST"))[0] == 405  # read-only
            async with connect(url.replace("http", "ws") + "ws") as ws:
                hello = json.loads(await ws.recv())
                meta = json.loads(await ws.recv())
                poses = np.frombuffer(await ws.recv(), dtype="<f4")
            assert hello["type"] == "hello" and meta["type"] == "meta"
            assert meta["channels"][0]["uuid"] == UUID_A
            assert poses[0] == 1 and len(poses) == 1 + view_sampler.POSE_FLOATS
            assert poses[1] == 0  # channel 0
            np.testing.assert_allclose(poses[2:5], frame.positions[0], atol=1e-6)
            expected = frame.rotations[[JOINT[n] for n in VIEWER_JOINTS]].reshape(-1)
            np.testing.assert_allclose(poses[5:], expected, atol=1e-6)
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

    asyncio.run(scenario())


def _get(url: str, method: str = "GET") -> tuple[int, str, bytes]:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, method=method), timeout=10) as r:
            return r.status, r.headers["Content-Type"], r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers["Content-Type"], exc.read()


def test_port_in_use_is_one_line(shm_prefix):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = subprocess.run(
            [sys.executable, "-m", "rinions", "view", "--port", str(port), "--prefix", shm_prefix],
            capture_output=True, text=True, timeout=60, cwd=ROOT,
        )
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1 and "--port" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


# -- the page's files --------------------------------------------------------------------------


def test_vendored_three_matches_its_readme():
    readme = (STATIC / "vendor" / "three" / "README.md").read_text()
    rows = re.findall(r"\| `([^`]+)` \| `[^`]+`[^|]*\| `([0-9a-f]{64})` \|", readme)
    assert len(rows) == 3
    for name, digest in rows:
        data = (STATIC / "vendor" / "three" / name).read_bytes()
        assert hashlib.sha256(data).hexdigest() == digest, name
    assert f"**{server.THREE_VERSION}**" in readme
    assert "REVISION = '" + server.THREE_VERSION.split(".")[1] + "'" in (
        STATIC / "vendor" / "three" / "three.core.js").read_text()
    assert (STATIC / "vendor" / "three" / "LICENSE").read_text().startswith("The MIT License")


def test_page_needs_no_cdn_and_its_import_map_resolves():
    html = (STATIC / "index.html").read_text()
    assert "http://" not in html and "https://" not in html
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', html, re.S)[1])
    files = server.static_files()
    assert imports["imports"]["three"] in files
    assert imports["imports"]["three/addons/"] + "controls/OrbitControls.js" in files
    assert "/static/view.js" in files and files["/"] == files["/static/index.html"]


def test_reads_what_rinions_monitor_reads(writer, tmp_path):
    """The sampler's lean read against the monitor's, on the same shared memory."""
    from rinions.monitor import Monitor

    writer.set_local_uuid(UUID_A)
    writer.publish(0, pose(5))
    writer.allocate_channel(UUID_B, pose(6))
    writer.set_uuid(7, UUID_A)  # a shadowed echo, never written: all-zero records
    writer.set_uuid(LAST_NETWORK_CHANNEL, "dddddddd-1111-2222-3333-444444444444")
    message = view_sampler.Sampler(writer.prefix, tmp_path / "none.json").frame()
    monitor = Monitor(writer.prefix)
    try:
        views = monitor.sample()
    finally:
        monitor.close()
    assert [c["channel"] for c in message["channels"]] == [v.channel for v in views]
    for entry, view in zip(message["channels"], views):
        assert (entry["uuid"], entry["visible"], entry["tracking"]) == (
            view.uuid, view.viewer_visible, view.tracking)
        expected = [q for name in VIEWER_JOINTS for q in view.rotations[name]]
        np.testing.assert_allclose(entry["rot"], expected, atol=2e-6)
        np.testing.assert_allclose(entry["root"], view.root_position, atol=1e-4)
