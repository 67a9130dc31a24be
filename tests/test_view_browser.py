"""``rinions view`` in a real headless Chromium (Debian's, driven by Playwright; no download).

The first test runs the whole thing as a user would: ``rinions view`` first (the page must say
that no Rinions is running), then a relay and two ``rinions run`` in one group, one playing the
demo into channel 0; the page must list channel 0 with its UUID, show it moving (two screenshots
a second apart differ inside the avatar's area, and hold both the left and the right colour),
draw what Python's forward kinematics computes, and show the other member as another skeleton.
The second test writes all 22 channels itself, as a client's receive path would, with known
poses: every skeleton's drawn joints must be Python's forward kinematics of what was written
within 1 mm, channel 21 is marked "not visible to viewers", and channels come and go.

``RINIONS_VIEW_SCREENSHOT=path.png`` saves the first test's page (tools/screenshot_view.py).
"""

from __future__ import annotations

import concurrent.futures
import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rinions.formats import JOINT, JOINT_COUNT, VIEWER_JOINT_NUMBERS, Flag
from rinions.frame import PoseFrame
from rinions.motion.skeleton import ROOT as ROOT_JOINT
from rinions.motion.skeleton import SL_SKELETON
from rinions.shm.segments import SegmentSet
from rinions.view import status

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = os.environ.get("RINIONS_CHROMIUM", "/usr/bin/chromium")
#: No GPU here: WebGL through ANGLE's software renderer.
CHROMIUM_ARGS = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist")
VIEWPORT = {"width": 1200, "height": 600}
BACKGROUND = np.array([0x16, 0x18, 0x1D])
LEFT, RIGHT = np.array([0x4D, 0xA3, 0xFF]), np.array([0xFF, 0x6A, 0x4D])
UUID_A = "aaaaaaaa-0000-4000-8000-0000000000a1"
UUID_B = "bbbbbbbb-0000-4000-8000-0000000000b2"


# -- helpers (also used by benchmarks/bench_view.py) -------------------------------------------


def env_for(prefix: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RINIONS_")}
    env.update(PYTHONPATH=str(ROOT), XDG_CONFIG_HOME=str(ROOT / "build" / "no-config"),
               RINIONS_SHM_PREFIX=prefix)
    return env


def spawn(*args: str, prefix: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rinions", *args], cwd=ROOT,
                            env=env_for(prefix), stdout=subprocess.DEVNULL, stderr=log.open("w"))


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()
    return proc.returncode


def start_view(prefix: str, status_file: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    """``rinions view --port 0``; returns the process and the URL it printed."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "rinions", "view", "--port", "0", "--status-file",
         str(status_file), *extra], cwd=ROOT, env=env_for(prefix), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        try:
            line = pool.submit(proc.stdout.readline).result(timeout=30)
        except concurrent.futures.TimeoutError:
            line = ""
    if not line.startswith("rinions view: http://"):
        stop(proc)
        pytest.fail(f"rinions view did not start: {line!r} {proc.stderr.read()}")
    return proc, line.split()[2]


def launch_browser(playwright):  # noqa: ANN001, ANN201 - playwright types are optional
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium)")
    return playwright.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))


def open_page(browser, url: str):  # noqa: ANN001, ANN201
    """A page on ``url`` and the list its JavaScript errors go to."""
    page = browser.new_page(viewport=VIEWPORT)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(f"pageerror: {exc}"))
    page.on("console", lambda m: errors.append(f"console: {m.text}") if m.type == "error" else None)
    page.goto(url)
    page.wait_for_function("window.__rinionsStats && window.__rinionsStats.connected",
                           timeout=20000)
    return page, errors


def python_joints(rotations: np.ndarray, root_position: np.ndarray) -> np.ndarray:
    """World joint positions as the viewer poses the SL skeleton: the 19 viewer joints take the
    channel's rotations, every other joint identity; the root sits at its rest offset plus the
    channel's position."""
    local = np.tile([0.0, 0.0, 0.0, 1.0], (JOINT_COUNT, 1))
    local[list(VIEWER_JOINT_NUMBERS)] = rotations[list(VIEWER_JOINT_NUMBERS)]
    root = SL_SKELETON.offsets[ROOT_JOINT] + root_position
    return SL_SKELETON.forward_kinematics(local, root)[0]


def drawn(page) -> dict:  # noqa: ANN001
    return page.evaluate("window.__rinionsJoints")


def fk_error_m(entry: dict, rotations: np.ndarray, root_position: np.ndarray) -> float:
    """Largest distance between the page's drawn joints and Python's forward kinematics."""
    expected = python_joints(rotations, root_position)
    got = np.array(entry["positions"])
    want = expected[[JOINT[name] for name in entry["names"]]]
    return float(np.max(np.linalg.norm(got - want, axis=1)))


def rows(page) -> dict[int, str]:  # noqa: ANN001
    return {int(k): v for k, v in page.evaluate(
        "Object.fromEntries([...document.querySelectorAll('#channels tbody tr')]"
        ".map(tr => [tr.dataset.channel, tr.innerText]))").items()}


def wait_until(predicate, timeout: float, what: str, logs: tuple[Path, ...] = ()):  # noqa: ANN001, ANN201
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    details = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in logs if p.exists())
    pytest.fail(f"timed out waiting for {what}\n{details}")


def crop(page, box: dict) -> np.ndarray:  # noqa: ANN001
    from PIL import Image

    png = page.screenshot(clip=box)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def near(pixels: np.ndarray, colour: np.ndarray, tolerance: int = 60) -> int:
    """How many pixels lie within ``tolerance`` (sum of channel differences) of ``colour``."""
    return int(np.sum(np.abs(pixels - colour).sum(axis=-1) < tolerance))


def avatar_box(entry: dict, margin: float = 30.0) -> dict:
    s = entry["screen"]
    x, y = max(0.0, s["x"] - margin), max(0.0, s["y"] - margin)
    width = min(VIEWPORT["width"] - x, s["width"] + 2 * margin)
    height = min(VIEWPORT["height"] - y, s["height"] + 2 * margin)
    return {"x": x, "y": y, "width": width, "height": height}


# -- fixtures ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as playwright:
        chromium = launch_browser(playwright)
        yield chromium
        chromium.close()


# -- the tests ---------------------------------------------------------------------------------


def test_demo_and_a_second_group_member(browser, tmp_path, shm_prefix):
    from test_e2e import free_udp_ports  # tests/ is on sys.path (pytest, no __init__.py)

    view, url = start_view(shm_prefix, tmp_path / "status.json")
    procs = [view]
    logs = tuple(tmp_path / n for n in ("relay.log", "a.log", "b.log"))
    try:
        page, errors = open_page(browser, url)
        page.wait_for_function(
            "document.getElementById('banner').textContent.includes('No Rinions is running')")

        login, *data = free_udp_ports(4)
        procs.append(spawn("relay", "--bind", "127.0.0.1", "--port", str(login), "--min-port",
                           str(data[0]), "--max-port", str(data[-1]), prefix=shm_prefix,
                           log=logs[0]))
        time.sleep(0.3)
        common = ("--relay", f"127.0.0.1:{login}", "--group", "VIEW_GROUP", "--client-port", "0",
                  "--quiet", "--seconds", "120")
        procs.append(spawn("run", "--driver", "demo", "--output", "both", "--uuid", UUID_A,
                           *common, prefix=shm_prefix, log=logs[1]))
        procs.append(spawn("run", "--driver", "synthetic", "--uuid", UUID_B, *common,
                           prefix=shm_prefix + "b", log=logs[2]))

        # channel 0 listed with its UUID and drawn; the other member: another skeleton
        wait_until(lambda: UUID_A in rows(page).get(0, ""), 30, "channel 0 in the list", logs)
        wait_until(lambda: "0" in drawn(page), 10, "channel 0 drawn", logs)
        assert page.inner_text("#banner") == ""

        def member_b() -> int | None:
            return next((ch for ch, text in rows(page).items() if UUID_B in text), None)

        channel_b = wait_until(member_b, 30, "the second member in the list", logs)
        wait_until(lambda: str(channel_b) in drawn(page), 10, "the second member drawn", logs)
        assert len(drawn(page)) >= 2

        # channel 0 moves: two screenshots a second apart differ inside its area. A channel
        # that appears in between (A's echo) moves the camera: then look again.
        for _attempt in range(5):
            before = drawn(page)
            box = avatar_box(before["0"])
            shot_1 = crop(page, box)
            time.sleep(1.0)
            shot_2 = crop(page, box)
            if drawn(page).keys() == before.keys():
                break
        for shot in (shot_1, shot_2):
            assert np.sum(np.abs(shot - BACKGROUND).sum(axis=-1) > 40) > 400, "blank"
            assert near(shot, LEFT) > 30 and near(shot, RIGHT) > 30, "left/right colours"
        changed = np.sum(np.abs(shot_1 - shot_2).sum(axis=-1) > 40)
        assert changed > 100, f"only {changed} pixels changed in a second: not moving"

        # what was drawn is Python's forward kinematics of what the page received
        entry = drawn(page)["0"]
        rotations = np.zeros((JOINT_COUNT, 4))
        rotations[list(VIEWER_JOINT_NUMBERS)] = np.reshape(entry["input"]["rot"], (-1, 4))
        assert fk_error_m(entry, rotations, np.array(entry["input"]["root"])) < 1e-3
        time.sleep(0.5)
        if os.environ.get("RINIONS_VIEW_SCREENSHOT"):
            page.screenshot(path=os.environ["RINIONS_VIEW_SCREENSHOT"])
        assert errors == []
        page.close()
    finally:
        for proc in reversed(procs):
            stop(proc)


def known_pose(seed: int) -> PoseFrame:
    rng = np.random.default_rng(seed)
    frame = PoseFrame()
    frame.flags[:] = Flag.ROTATION | Flag.TRACKING
    frame.flags[ROOT_JOINT] |= Flag.POSITION
    frame.positions[ROOT_JOINT] = rng.uniform(-0.3, 0.3, 3)
    # moderate angles: a plausible body, and a fair test of the composition order
    rotvec = rng.normal(0.0, 0.5, (JOINT_COUNT, 3))
    frame.rotations[:] = Rotation.from_rotvec(rotvec).as_quat()
    return frame


def uuid_of(channel: int) -> str:
    return f"cccccccc-0000-4000-8000-{channel:012d}"


def test_all_channels_drawn_exactly_and_coming_and_going(browser, tmp_path, shm_prefix):
    status_file = tmp_path / "status.json"
    view, url = start_view(shm_prefix, status_file)
    try:
        page, errors = open_page(browser, url)
        poses = {ch: known_pose(ch) for ch in range(22)}
        with SegmentSet(shm_prefix) as writer:  # what a client's receive path does
            writer.set_local_uuid(uuid_of(0))
            writer.publish(0, poses[0])
            for ch in range(1, 22):
                assert writer.allocate_channel(uuid_of(ch), poses[ch]) == ch
            wait_until(lambda: len(drawn(page)) == 22, 20, "22 skeletons")
            joints = drawn(page)
            for ch, frame in poses.items():
                error = fk_error_m(joints[str(ch)], frame.rotations, frame.positions[ROOT_JOINT])
                assert error < 1e-3, f"channel {ch}: {error * 1000:.3f} mm from Python's FK"
            listed = wait_until(lambda: len(rows(page)) == 22 and rows(page), 5, "22 rows")
            assert "not visible to viewers" in listed[21]
            assert all("not visible" not in listed[ch] for ch in range(21))

            # a client's status channel: delay, jitter and drops shown for its channel
            status.write_status(status_file, [
                {"channel": 3, "uuid": uuid_of(3), "delay_ms": 42.0, "jitter_ms": 3.5,
                 "drops": 9}])
            wait_until(lambda: "42 ms" in rows(page)[3], 5, "delay of channel 3")
            assert "3.5 ms" in rows(page)[3] and "9" in rows(page)[3].split("ms")[-1]

            writer.release_uuid(uuid_of(5))  # a member leaves
            wait_until(lambda: "5" not in drawn(page) and 5 not in rows(page), 5, "5 gone")
            assert len(drawn(page)) == 21
        # the writer closed: nothing is running
        wait_until(lambda: drawn(page) == {}, 5, "no skeleton left")
        page.wait_for_function(
            "document.getElementById('banner').textContent.includes('No Rinions is running')")
        assert errors == []
        page.close()
    finally:
        stop(view)
