"""End-to-end rows of ``bench_netem.py``: a sender behind ``rinions netem``, a relay, a receiver.

The sender (a NetworkClient in its own process, 30 fps) turns the 19 viewer joints about
one axis at a constant speed and stamps the frame number in the root position. The
receiver (another process) is a plain client whose shared memory this process reads the
way the viewer does (:class:`rinions.shm.segments.ViewerReader`) every millisecond or so.
Only the sender's uplink is impaired, so the sender -> receiver path has the condition's
one-way figures. Figures per condition:

* delay p50/p99: first read of frame n in the receiver's shared memory minus the moment
  the sender sent it (the motion time of what is shown against the wall clock);
* stalls per minute: the shown frame unchanged for longer than two frame periods;
* motion error: the shown rotation against the sender's motion at the shown frame's
  own motion time (today's client shows received frames as they are: 0 by construction;
  a playout buffer interpolates and this becomes its error);
* largest jump: the largest rotation between two successive shown poses, against the
  sender's own per-frame change, after the first ``WARM_UP`` s (before the receiver has
  any frames to measure the jitter from, ``auto`` goes straight through, and a frame lost
  then shows as a jump as with ``off``).

``playout`` is the receiver's ``--playout`` (off | auto | MS). With a playout buffer the
shown root position is an interpolated frame number (motion time), so the delay of a
read is its wall time minus the moment the sender sent that motion time (interpolated
between its sends). The receiver's own figures for the sender's channel (its jitter p95
and playout delay, from the client's status file) come with each row.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import numpy as np

from rinions.errors import ShmBusy
from rinions.formats import VIEWER_JOINT_NUMBERS, Flag
from rinions.frame import PoseFrame
from rinions.net.client.network_client import ClientConfig, NetworkClient
from rinions.net.client.status_file import read_status
from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread
from rinions.shm.segments import SegmentSet, ViewerReader

GROUP = "BENCH_NETEM"
FPS = 30.0
SPEED_DEG = 90.0  #: the sender's turn rate, degrees per second (3 degrees per frame)
FORWARD_ALL_KBPS = 65535
SENDER = "5e5d0000-be0c-4e2e-8000-000000000001"
RECEIVER = "5e5d0000-be0c-4e2e-8000-000000000002"


def pose(n: int) -> np.ndarray:
    """The sender's rotation (x y z w) at frame n: a turn about the vertical axis."""
    half = np.radians(SPEED_DEG * n / FPS) / 2
    return np.array([0.0, 0.0, np.sin(half), np.cos(half)])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    dot = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    return np.degrees(2 * np.arccos(dot))


def _relay_main(ready, stop, ports) -> None:
    relay = RelayThread("127.0.0.1", 0, config=RelayConfig(
        min_data_port=ports[0], max_data_port=ports[1])).start()  # fmt: skip
    ready.put(relay.login_port)
    stop.wait()
    relay.stop()


def _sender_main(port, seconds, start_at, results) -> None:
    config = ClientConfig(host="127.0.0.1", port=port, group=GROUP, uuid=SENDER, client_port=0,
                          fps=FPS, regist_wait=0.0)  # fmt: skip
    shm = SegmentSet(f"nse{os.getpid()}_")
    client = NetworkClient(config, shm)
    frame = PoseFrame()
    joints = np.array(VIEWER_JOINT_NUMBERS)
    frame.flags[joints] = Flag.ROTATION | Flag.TRACKING | Flag.AVATAR_TRAILER
    frame.flags[0] |= Flag.POSITION
    frames = int(seconds * FPS)
    sent = np.zeros(frames)
    try:
        client.start()
        time.sleep(max(0.0, start_at - time.time()))
        wall0 = time.monotonic()
        for n in range(frames):
            frame.rotations[joints] = pose(n)
            frame.positions[0, 0] = n
            sent[n] = time.monotonic()
            client.send_frame(frame)
            delay = wall0 + (n + 1) / FPS - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        time.sleep(1.0)
    finally:
        client.stop()
        shm.close()
    results.put(sent)


def _receiver_main(port, prefix, stop, playout) -> None:
    config = ClientConfig(host="127.0.0.1", port=port, group=GROUP, uuid=RECEIVER,
                          client_port=0, fps=FPS, max_kbps=FORWARD_ALL_KBPS,
                          regist_wait=0.0, playout=playout)  # fmt: skip
    shm = SegmentSet(prefix)
    client = NetworkClient(config, shm)
    try:
        client.start()
        stop.wait()
    finally:
        client.stop()
        shm.close()


def run(start_netem, link: dict, seconds: float, seed: int, ports: tuple[int, int],
        playout: str = "off") -> dict:  # fmt: skip
    """One condition end to end; ``start_netem(to, link, seed, direction=...)`` as in
    bench_netem; ``playout`` is the receiver's --playout."""
    ctx = mp.get_context("spawn")
    ready, stop, results, rstop = ctx.Queue(), ctx.Event(), ctx.Queue(), ctx.Event()
    relay = ctx.Process(target=_relay_main, args=(ready, stop, ports), daemon=True)
    procs = [relay]
    netem = None
    try:
        relay.start()
        login = ready.get(timeout=30)
        netem, proxy_port = start_netem(("127.0.0.1", login), link, seed, direction="up")
        prefix = f"nsr{os.getpid()}_"
        receiver = ctx.Process(target=_receiver_main, args=(login, prefix, rstop, playout),
                               daemon=True)  # fmt: skip
        receiver.start()
        start_at = time.time() + 3.0
        sender = ctx.Process(target=_sender_main, args=(proxy_port, seconds, start_at, results),
                             daemon=True)  # fmt: skip
        sender.start()
        procs += [receiver, sender]
        time.sleep(1.0)
        reads, net = _watch(prefix, start_at + seconds + 1.0)
        sent = results.get(timeout=60)
    finally:
        rstop.set()
        stop.set()
        for proc in reversed(procs):
            proc.join(30)
            if proc.is_alive():
                proc.terminate()
        if netem is not None:
            netem.terminate()
            netem.wait(15)
    out = figures(sent, reads)
    settled = net[len(net) // 3 :]  # after the buffer has measured and slewed in
    out["rx_jitter_p95"] = (
        float(np.median([r["jitter_ms"] for r in settled])) if settled else np.nan
    )
    out["rx_playout"] = float(np.median([r["playout_ms"] for r in settled])) if settled else np.nan
    out["rx_loss"] = float(settled[-1]["loss"]) if settled else np.nan
    return out


def _watch(prefix: str, end: float) -> tuple[list, list[dict]]:
    """Read the sender's channel as the viewer does, about every millisecond, until ``end``;
    and the receiver's figures for it from its status file every half second."""
    reads: list[tuple[float, float, np.ndarray]] = []
    net: list[dict] = []
    next_status = 0.0
    with ViewerReader(prefix) as viewer:
        while time.time() < end:
            if time.monotonic() >= next_status:
                next_status = time.monotonic() + 0.5
                record = read_status(prefix) or {}
                net += [c for c in record.get("channels", ()) if c.get("uuid") == SENDER]
            try:
                shown = viewer.read(SENDER)
            except ShmBusy:  # the writer was mid-frame on every retry: read again
                shown = None
            if shown is not None:
                reads.append((time.monotonic(), float(shown.positions[0, 0]),
                              shown.rotations[1].copy()))  # fmt: skip
            time.sleep(0.001)
    return reads, net


WARM_UP = 1.0  #: s after the sender's first frame that the jump figure leaves out


def figures(sent: np.ndarray, reads: list[tuple[float, float, np.ndarray]]) -> dict:
    if not reads:
        return {"p50": np.nan, "p99": np.nan, "stalls_min": np.nan, "error": np.nan,
                "jump": np.nan, "own_step": SPEED_DEG / FPS}  # fmt: skip
    t = np.array([r[0] for r in reads])
    n = np.array([r[1] for r in reads])  # motion time in frames (fractional when interpolated)
    rot = np.array([r[2] for r in reads])
    change = np.flatnonzero(np.diff(n) != 0) + 1
    first = np.concatenate(([0], change))
    shown_n, shown_t = n[first], t[first]
    valid = (shown_n >= 0) & (shown_n <= len(sent) - 1)
    frames = np.arange(len(sent))
    delay = (shown_t[valid] - np.interp(shown_n[valid], frames, sent)) * 1000
    # stalls while the sender moves: from its first to its last frame as shown here
    gaps = np.diff(shown_t[(shown_t >= sent[0]) & (shown_t <= sent[-1])])
    stalls = int(np.sum(gaps > 2 / FPS))
    minutes = max((sent[-1] - sent[0]) / 60, 1e-9)
    expected = np.array([_pose_at(k) for k in shown_n[valid]])
    error = _angle_deg(rot[first][valid], expected)
    jumps = _angle_deg(rot[first][1:], rot[first][:-1])
    jumps[shown_t[1:] < sent[0] + WARM_UP] = 0.0
    at = int(np.argmax(jumps)) if len(jumps) else 0
    where = (float(shown_n[at]), float(shown_n[at + 1]) if len(jumps) else 0.0,
             float(shown_t[at] - sent[0]))  # fmt: skip
    return {
        "jump_where": where,
        # a loaded machine can stall the sender: it then sends the frames it owes in a
        # burst, stamped (minute clock) within a few ms of one another
        "sender_gap_ms": float(np.diff(sent).max() * 1000) if len(sent) > 1 else 0.0,
        "p50": float(np.percentile(delay, 50)), "p99": float(np.percentile(delay, 99)),
        "stalls_min": stalls / minutes, "error": float(error.max()),
        "jump": float(jumps.max()) if len(jumps) else 0.0, "own_step": SPEED_DEG / FPS,
        "shown": len(shown_n), "sent": len(sent),
    }  # fmt: skip


def _pose_at(n: float) -> np.ndarray:
    """The sender's rotation at motion time ``n`` frames (fractional: between frames)."""
    half = np.radians(SPEED_DEG * n / FPS) / 2
    return np.array([0.0, 0.0, np.sin(half), np.cos(half)])
