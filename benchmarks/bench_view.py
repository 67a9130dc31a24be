"""``rinions view`` with all 22 channels live: browser frame rate and server CPU.

A writer process publishes 22 moving channels (0 local, 1..21 as a client's receive path
would) at ``--fps``; ``rinions view`` runs as its own process; headless Chromium (Debian's,
software WebGL: no GPU here) shows the page. Over ``--seconds`` it reports the page's render
rate (the page renders when a pose message arrived or the camera moved), the pose messages it
received and drew per second (a page slower than the server skips to the newest), the server's
CPU (user + system time of its process over wall time, from /proc) and the update rate the
server saw per channel (what the writer achieved), and the page's own time per frame: posing
22 skeletons in JavaScript and the WebGL render call (where software WebGL spends it); then
the server's own cost per frame and per meta message, in-process, and the messages' sizes.

    python benchmarks/bench_view.py [--seconds 10] [--fps 30] [--rate 60]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rinions.formats import CHANNEL_COUNT, Flag  # noqa: E402
from rinions.frame import PoseFrame  # noqa: E402
from rinions.shm.segments import SegmentSet  # noqa: E402
from rinions.view.sampler import Sampler, encode  # noqa: E402
from tests.test_view_browser import (  # noqa: E402
    launch_browser,
    open_page,
    start_view,
    stop,
)


def uuid_of(channel: int) -> str:
    return f"dddddddd-0000-4000-8000-{channel:012d}"


def moving_pose(channel: int, t: float, out: PoseFrame) -> PoseFrame:
    """Every joint swinging about a different axis, phase-shifted per channel."""
    out.flags[:] = Flag.ROTATION | Flag.TRACKING
    out.flags[0] |= Flag.POSITION
    joints = np.arange(len(out.rotations))
    angle = 0.4 * np.sin(2 * np.pi * 0.5 * t + channel + joints)
    axis = np.stack([np.sin(joints), np.cos(joints), np.sin(2 * joints)], axis=1)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    out.rotations[:, :3] = axis * np.sin(angle / 2)[:, None]
    out.rotations[:, 3] = np.cos(angle / 2)
    out.positions[0] = (0.1 * np.sin(t + channel), 0.0, 0.02 * np.sin(3 * t))
    return out


def write_channels(prefix: str, fps: float, ready: Any, stopping: Any) -> None:
    """All 22 channels, moving, at ``fps`` (run in its own process: no GIL shared with the
    browser driver or the measurement)."""
    frames = [PoseFrame() for _ in range(CHANNEL_COUNT)]
    with SegmentSet(prefix) as shm:
        shm.set_local_uuid(uuid_of(0))
        shm.publish(0, moving_pose(0, 0.0, frames[0]))
        for ch in range(1, CHANNEL_COUNT):
            shm.allocate_channel(uuid_of(ch), moving_pose(ch, 0.0, frames[ch]))
        ready.set()
        start = time.monotonic()
        due = start
        while not stopping.is_set():
            t = time.monotonic() - start
            for ch in range(CHANNEL_COUNT):
                shm.publish(ch, moving_pose(ch, t, frames[ch]))
            due += 1.0 / fps
            time.sleep(max(0.0, due - time.monotonic()))


class Writer:
    """:func:`write_channels` in a child process."""

    def __init__(self, prefix: str, fps: float) -> None:
        self.ready, self.stopping = mp.Event(), mp.Event()
        self.process = mp.Process(target=write_channels,
                                  args=(prefix, fps, self.ready, self.stopping), daemon=True)

    def start(self) -> None:
        self.process.start()
        if not self.ready.wait(30):
            raise SystemExit("the writer process did not start")

    def stop(self) -> None:
        self.stopping.set()
        self.process.join(10)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure_page(browser, url: str, pid: int, seconds: float) -> dict:  # noqa: ANN001
    page, errors = open_page(browser, url)
    page.wait_for_function("window.__rinionsStats.channels === 22", timeout=30000)
    time.sleep(1.0)  # settle
    stats_0, cpu_0, t_0 = page.evaluate("({...window.__rinionsStats})"), cpu_seconds(pid), \
        time.monotonic()
    time.sleep(seconds)
    stats_1, cpu_1, t_1 = page.evaluate("({...window.__rinionsStats})"), cpu_seconds(pid), \
        time.monotonic()
    rates = page.evaluate("window.__rinionsMeta.channels.map(c => c.rate_hz)")
    wall = t_1 - t_0
    page.close()
    return {
        "render_fps": (stats_1["renders"] - stats_0["renders"]) / wall,
        "received_per_s": (stats_1["messages"] - stats_0["messages"]) / wall,
        "applied_per_s": (stats_1["applied"] - stats_0["applied"]) / wall,
        "server_cpu_pct": 100.0 * (cpu_1 - cpu_0) / wall,
        "channel_rate_hz": sum(rates) / len(rates),
        "pose_ms": (stats_1["apply_ms"] - stats_0["apply_ms"])
        / max(1, stats_1["applied"] - stats_0["applied"]),
        "render_ms": (stats_1["render_ms"] - stats_0["render_ms"])
        / max(1, stats_1["renders"] - stats_0["renders"]),
        "errors": errors,
    }


def server_cost(prefix: str, repeats: int = 600) -> tuple[float, float, int, int]:
    """Microseconds per frame (sample 22 channels + binary poses), per meta message (JSON), and
    the two messages' sizes in bytes."""
    sampler = Sampler(prefix, Path(tempfile.gettempdir()) / "rinions-bench-none.json")
    try:
        sampler.sample()
        start = time.perf_counter()
        for _ in range(repeats):
            sampler.sample()
            poses = sampler.poses()
        frame_us = 1e6 * (time.perf_counter() - start) / repeats
        start = time.perf_counter()
        for _ in range(repeats // 10):
            meta = encode(sampler.meta())
        meta_us = 1e6 * (time.perf_counter() - start) / (repeats // 10)
        return frame_us, meta_us, len(poses), len(meta)
    finally:
        sampler.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--fps", type=float, default=30.0, help="writer's frames per second")
    parser.add_argument("--rate", type=float, default=60.0, help="rinions view --rate")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    prefix = f"bview{os.getpid()}_"
    writer = Writer(prefix, args.fps)
    writer.start()
    with tempfile.TemporaryDirectory() as tmp:
        view, url = start_view(prefix, Path(tmp) / "status.json", "--rate", str(args.rate))
        try:
            cpu_0, t_0 = cpu_seconds(view.pid), time.monotonic()
            time.sleep(3.0)
            idle = 100.0 * (cpu_seconds(view.pid) - cpu_0) / (time.monotonic() - t_0)
            rows = []
            with sync_playwright() as playwright:
                browser = launch_browser(playwright)
                for label, query in (("default (no AA: software)", ""),
                                     ("antialias forced on", "?aa=1")):
                    rows.append((label, measure_page(browser, url + query, view.pid,
                                                     args.seconds)))
                browser.close()
        finally:
            stop(view)
    frame_us, meta_us, pose_bytes, meta_bytes = server_cost(prefix)
    writer.stop()

    print(f"rinions view, 22 channels live at {args.fps:.0f} fps, server --rate "
          f"{args.rate:.0f}, {args.seconds:.0f} s per row, headless Chromium (SwiftShader)")
    print(f"{'page':24s} {'render fps':>10s} {'frames/s in':>11s} {'drawn/s':>9s} "
          f"{'server CPU':>10s} {'channel Hz':>10s} {'JS pose ms':>10s} {'render() ms':>11s}")
    for label, r in rows:
        print(f"{label:24s} {r['render_fps']:10.1f} {r['received_per_s']:11.1f} "
              f"{r['applied_per_s']:9.1f} {r['server_cpu_pct']:9.1f}% {r['channel_rate_hz']:10.1f} "
              f"{r['pose_ms']:10.1f} {r['render_ms']:11.1f}")
        if r["errors"]:
            print(f"  JavaScript errors: {r['errors']}")
    print(f"server with no page connected (samples at 2 Hz): {idle:.1f}% CPU")
    print(f"server cost, in-process: {frame_us:.0f} us per frame (sample 22 channels + binary "
          f"poses, {pose_bytes} bytes), {meta_us:.0f} us per meta message ({meta_bytes} bytes "
          "JSON, 4 per second)")
    print(f"machine load average (1 min): {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
