"""VMC costs: frames decoded and mapped per second, encoding, and the delay it adds.

1. Decode + map: one frame as a real performer sends it (every humanoid bone with the
   fingers, blend shapes, OK and T, in several bundles; ``tests/fakes/vmc_performer.py``)
   and as our own ``--vmc-out`` sends it (mapped bones only), fed to the receiver state
   and mapped to a PoseFrame; with the struct fast path for Bone/Pos and Root/Pos and,
   side by side, with python-osc parsing every message. Also our encode-and-send.
2. Added delay at 60 fps: a performer process sends frames to ``--driver vmc`` on
   loopback and the live pipeline (pass-through solve with the default limits, publish
   into real shared memory) runs in the main thread; the delay is from the send of a
   frame's last datagram to the return of its shared-memory publish. p50/p99 in ms.

Run: ``python benchmarks/bench_vmc.py [--seconds 10]``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "fakes"))

import vmc_performer as fake  # noqa: E402

from rinions.config import RunConfig  # noqa: E402
from rinions.drivers.vmc import VmcDriver  # noqa: E402
from rinions.formats import JOINT  # noqa: E402
from rinions.frame import PoseFrame  # noqa: E402
from rinions.pipeline import Outputs, Pipeline, make_solver  # noqa: E402
from rinions.shm.segments import SegmentSet  # noqa: E402
from rinions.vmc.pose import PoseMapper  # noqa: E402
from rinions.vmc.receiver import VmcState  # noqa: E402
from rinions.vmc.sender import VmcSender  # noqa: E402


def best(fn, repeat: int, number: int) -> float:
    """Best per-call seconds over ``repeat`` runs of ``number`` calls."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return min(times)


def decode_and_map(datagrams: list[bytes], fast: bool = True) -> float:
    state, mapper = VmcState(fast=fast), PoseMapper()

    def frame() -> None:
        for d in datagrams:
            state.feed(d, 0.0)
        mapper.to_pose(*state.take(), 0.0)

    return best(frame, 5, 300)


def our_frame_datagrams() -> list[bytes]:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sender = VmcSender([sink.getsockname()])
    pose = PoseFrame()
    pose.flags[:] = 0x102
    n = sender.send(pose)
    datagrams = [sink.recv(65536) for _ in range(n)]
    per_send = best(lambda: sender.send(pose), 5, 300)
    sender.close()
    sink.close()
    return datagrams, per_send


def angle_of(k: int) -> float:
    return 5.0 + (k % 1000) * 0.1  #: degrees of LeftUpperArm about z: names frame k


class TimedOutputs(Outputs):
    """Notes when each frame's publish returned and which frame it was."""

    def __init__(self, shm) -> None:
        super().__init__(shm)
        self.published: list[tuple[float, float]] = []

    def emit(self, pose, stage_s, clock) -> None:
        super().emit(pose, stage_s, clock)
        done = time.monotonic()
        rotvec = Rotation.from_quat(pose.rotations[JOINT["mShoulderLeft"]]).as_rotvec()
        self.published.append((done, float(np.degrees(np.linalg.norm(rotvec)))))


def perform(address: tuple[str, int], seconds: float, rate: float, conn) -> None:
    """The performer, in its own process (no GIL shared with the receiver): sends frame k
    with its LeftUpperArm at angle_of(k) and reports when each frame's last datagram left."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = []
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        q = Rotation.from_euler("z", angle_of(k), degrees=True).as_quat()
        for d in fake.frame_datagrams({"LeftUpperArm": q}, k / rate):
            sock.sendto(d, address)
        sent.append((time.monotonic(), angle_of(k)))
        k += 1
        time.sleep(max(0.0, start + k / rate - time.monotonic()))
    conn.send(sent)
    conn.close()


def added_delay(seconds: float, rate: float = 60.0) -> dict:
    """CLOCK_MONOTONIC is one clock for every process, so times compare across them."""
    driver = VmcDriver(port=0, bind="127.0.0.1")
    driver.open()
    shm = SegmentSet(f"bench{os.getpid()}_")
    outputs = TimedOutputs(shm)
    cfg = RunConfig(fps=0.0)
    pipeline = Pipeline(driver, lambda js: make_solver(cfg, js), outputs, fps=0.0,
                        seconds=seconds + 5.0)  # fmt: skip
    runner = threading.Thread(target=pipeline.run, daemon=True)
    context = multiprocessing.get_context("spawn")  # no fork of a process with threads
    receive, send = context.Pipe(duplex=False)
    child = context.Process(target=perform, args=(driver.address, seconds, rate, send))
    try:
        runner.start()
        child.start()
        sent = receive.recv()
        child.join()
        time.sleep(0.3)
    finally:
        pipeline.stop_requested.set()
        driver.close()
        runner.join(5)
        shm.close()
    by_angle = {round(a, 3): t for t, a in sent}
    delays = [done - by_angle[round(a, 3)] for done, a in outputs.published
              if round(a, 3) in by_angle]  # fmt: skip
    ms = np.array(delays) * 1000.0
    return {"frames_sent": len(sent), "frames_published": len(delays),
            "p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
            "load": os.getloadavg()[0]}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="delay run length")
    args = parser.parse_args(argv)
    performer = fake.frame_datagrams({}, 0.0)
    ours, per_send = our_frame_datagrams()
    for label, datagrams in (("a performer's frame", performer), ("our --vmc-out frame", ours)):
        size = sum(len(d) for d in datagrams)
        print(f"decode + map, {label} ({len(datagrams)} datagrams, {size} bytes):")
        for path, fast in (("struct fast path", True), ("python-osc for all", False)):
            per_frame = decode_and_map(datagrams, fast)
            print(f"  {path:<20} {1.0 / per_frame:>8,.0f} frames/s "
                  f"({per_frame * 1e6:.0f} us/frame)")  # fmt: skip
    print(f"--vmc-out encode + send, one target: {per_send * 1e6:.0f} us/frame")
    result = added_delay(args.seconds)
    print(f"datagram -> shared memory at 60 fps: p50 {result['p50_ms']:.3f} ms, "
          f"p90 {result['p90_ms']:.3f} ms, p99 {result['p99_ms']:.3f} ms, "
          f"max {result['max_ms']:.3f} ms ({result['frames_published']} of "
          f"{result['frames_sent']} frames; load average {result['load']:.1f} "
          f"on {os.cpu_count()} cores)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
