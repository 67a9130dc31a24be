"""End-to-end delay through our relay: N clients in one group on loopback, F fps each.

Every client runs in its own process (as real users would: one ``rinions run`` each) with
its own shared-memory namespace; the relay runs in another process. Each client stamps
its frames with (client index, frame number) in the root position and notes the
monotonic time just before ``send_frame``; every receiving client notes the monotonic
time right after the frame was published in its shared memory (the ``on_frame`` hook runs
after the seqlocked publish returned, so the frame is readable then). CLOCK_MONOTONIC is
system-wide, so the two stamps compare across processes.

Two client runs: with the default incoming limit (300 kbit/s: the ALIVE rate request
asks the relay for about 100 frames/s per receiver, as the original), and asking the relay
to forward everything (a request above 1000 fps), so each client receives N x F datagrams
per second: the full fan-out load.

The clients use the C receive path (csrc/net_rx.c, the default); a third run uses the
Python reference path, side by side. The same topology with bare sockets (the same
TRANSFER bytes sent; the receivers only ``recv`` and stamp, no decoding, no shared memory)
shows what the relay, loopback and process wake-ups alone cost on this machine.

    python benchmarks/bench_e2e.py [--clients 20] [--fps 30] [--seconds 30] [--no-baseline]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import socket
import struct
import threading
import time

import numpy as np

from rinions.formats import (
    DEFAULT_MAX_KBPS,
    HEADER_SIZE,
    JOINT_HEAD_STRUCT,
    VIEWER_JOINT_NUMBERS,
    Flag,
)
from rinions.frame import PoseFrame
from rinions.net import codec as protocol
from rinions.net.client.network_client import ClientConfig, NetworkClient
from rinions.net.client.session import join
from rinions.net.client.stats import rate_request
from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread
from rinions.shm.segments import SegmentSet

GROUP = "BENCH_E2E"
FORWARD_ALL_KBPS = 65535  #: rate request 65535 // kbpf > 1000 fps -> relay period 0
#: the stamp (frame number, client index) as the first two root-position floats
_STAMP = struct.Struct("<2f")
_STAMP_OFFSET = HEADER_SIZE + JOINT_HEAD_STRUCT.size


def _uuid(index: int) -> str:
    return f"{index:08x}-be0c-4e2e-8000-{os.getppid():012x}"


def _frame(index: int) -> PoseFrame:
    """The 19 joints the viewer reads, with rotations; the root also with a position."""
    frame = PoseFrame()
    joints = np.array(VIEWER_JOINT_NUMBERS)
    frame.rotations[joints] = (0.1, 0.2, 0.3, 0.927)
    frame.flags[joints] = Flag.ROTATION | Flag.TRACKING | Flag.AVATAR_TRAILER
    frame.flags[0] |= Flag.POSITION
    frame.positions[0, 1] = index
    return frame


def _relay_main(ready, stop, result) -> None:
    config = RelayConfig(min_data_port=47000, max_data_port=47099)
    relay = RelayThread("127.0.0.1", 0, config=config).start()
    ready.put(relay.login_port)
    cpu0 = time.process_time()
    stop.wait()
    result.put(("relay", time.process_time() - cpu0, relay.stats()))
    relay.stop()


class Recorder:
    """Receive stamps in preallocated arrays (no allocation per frame)."""

    def __init__(self, capacity: int) -> None:
        self.senders = np.full(capacity, -1, np.int32)
        self.numbers = np.zeros(capacity, np.int32)
        self.stamps = np.zeros(capacity, np.int64)
        self.count = 0

    def add(self, number: float, sender: float, t: int) -> None:
        i = self.count
        if i < len(self.stamps):
            self.numbers[i], self.senders[i], self.stamps[i] = number, sender, t
            self.count = i + 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.count
        return self.senders[:n], self.numbers[:n], self.stamps[:n]


def _pace(index, args, start_at, send) -> tuple[np.ndarray, float]:
    """Call ``send(n)`` ``seconds * fps`` times at ``fps``; returns send stamps and CPU share."""
    frames = int(args.seconds * args.fps)
    sent_at = np.zeros(frames, np.int64)
    period = 1.0 / args.fps
    begin = start_at + index * period / args.clients  # spread the senders' phases
    time.sleep(max(0.0, begin - time.time()))
    cpu0, wall0 = time.process_time(), time.monotonic()
    for n in range(frames):
        sent_at[n] = time.monotonic_ns()
        send(n)
        delay = wall0 + (n + 1) * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    time.sleep(0.5)  # let the last frames arrive
    return sent_at, (time.process_time() - cpu0) / (time.monotonic() - wall0)


def _client_main(index, args, login_port, start_at, results, max_kbps, engine="c") -> None:
    recorder = Recorder(int(args.clients * args.seconds * args.fps * 1.2) + 1000)
    clock = time.monotonic_ns

    def on_frame(uuid, channel, msec, frame) -> None:
        recorder.add(frame.positions[0, 0], frame.positions[0, 1], clock())

    config = ClientConfig(
        host="127.0.0.1", port=login_port, group=GROUP, uuid=_uuid(index), client_port=0,
        fps=args.fps, max_kbps=max_kbps, regist_wait=0.0,
    )  # fmt: skip
    shm = SegmentSet(f"e2e{os.getpid()}_")
    client = NetworkClient(config, shm, on_frame=on_frame, engine=engine)
    frame = _frame(index)

    def send(n: int) -> None:
        frame.positions[0, 0] = n
        client.send_frame(frame)

    try:
        client.start()
        sent_at, cpu = _pace(index, args, start_at, send)
    finally:
        client.stop()
        shm.close()
    results.put((index, sent_at, *recorder.arrays(), cpu))


def _bare_main(index, args, login_port, start_at, results, max_kbps) -> None:
    """Baseline: the same datagrams through the relay, received by a bare socket."""
    recorder = Recorder(int(args.clients * args.seconds * args.fps * 1.2) + 1000)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    uuid = _uuid(index)
    session = join(sock, "127.0.0.1", login_port, GROUP, uuid, reply_timeout=5, regist_wait=0)
    sock.settimeout(None)
    fps = rate_request(max_kbps, None)
    sock.sendto(protocol.alive(session.key, uuid, session.nat_port, fps), session.data_addr)
    done = threading.Event()

    def receive() -> None:
        buf = bytearray(2048)
        while not done.is_set():
            n = sock.recv_into(buf)
            if n >= _STAMP_OFFSET + _STAMP.size:
                number, sender = _STAMP.unpack_from(buf, _STAMP_OFFSET)
                recorder.add(number, sender, time.monotonic_ns())

    threading.Thread(target=receive, daemon=True).start()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frame = _frame(index)

    def send(n: int) -> None:
        frame.positions[0, 0] = n
        datagram = protocol.encode_transfer(session.key, uuid, session.nat_port, 0, frame)
        out.sendto(datagram, session.data_addr)

    sent_at, cpu = _pace(index, args, start_at, send)
    done.set()
    sock.sendto(protocol.logout(session.key, uuid, session.nat_port), session.data_addr)
    results.put((index, sent_at, *recorder.arrays(), cpu))


def _run(target, args, max_kbps, *extra) -> tuple[dict, float, dict]:
    ctx = mp.get_context("spawn")
    ready, results, stop = ctx.Queue(), ctx.Queue(), ctx.Event()
    relay = ctx.Process(target=_relay_main, args=(ready, stop, results))
    relay.start()
    login_port = ready.get(timeout=30)
    start_at = time.time() + 3.0 + 0.15 * args.clients  # every client joined by then
    members = [
        ctx.Process(target=target, args=(i, args, login_port, start_at, results, max_kbps, *extra))
        for i in range(args.clients)
    ]
    for p in members:
        p.start()
    outcome = {}
    for _ in members:
        item = results.get(timeout=args.seconds + 120)
        outcome[item[0]] = item[1:]
    stop.set()
    _, relay_cpu, relay_stats = results.get(timeout=30)
    for p in [*members, relay]:
        p.join(30)
    return outcome, relay_cpu / (args.seconds + 0.5), relay_stats


def _figures(outcome: dict) -> dict[str, float]:
    """Delays (ms) of every frame received by a client other than its sender."""
    sent = {i: outcome[i][0] for i in outcome}
    delays, expected, cpu = [], 0, []
    for receiver, (_, senders, numbers, stamps, cpu_share) in outcome.items():
        cpu.append(cpu_share)
        others = senders != receiver
        s, k, t = senders[others], numbers[others], stamps[others]
        origin = np.array([sent[a][b] for a, b in zip(s.tolist(), k.tolist())], np.int64)
        delays.append((t - origin) / 1e6)
        expected += sum(len(sent[a]) for a in sent if a != receiver)
    delay = np.concatenate(delays)
    if not len(delay):
        delay = np.array([np.nan])
    p50, p99 = np.percentile(delay, [50, 99])
    return {
        "p50": p50, "p99": p99, "max": float(delay.max()), "frames": len(delay),
        "received": 100.0 * len(delay) / max(expected, 1),
        "cpu_mean": 100.0 * float(np.mean(cpu)), "cpu_max": 100.0 * float(np.max(cpu)),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--no-baseline", action="store_true", help="skip the bare-socket run")
    args = parser.parse_args()

    rows = [
        ("client 300kbit/s", _client_main, DEFAULT_MAX_KBPS, "c"),
        ("client all", _client_main, FORWARD_ALL_KBPS, "c"),
    ]
    if not args.no_baseline:
        rows.append(("python path all", _client_main, FORWARD_ALL_KBPS, "python"))
        rows.append(("bare sockets all", _bare_main, FORWARD_ALL_KBPS))
    print(f"end-to-end delay, {args.clients} clients x {args.fps:g} fps in one group, loopback, "
          f"{args.seconds:g} s per row (client A send_frame -> readable in client B's SHM)")
    print(f"  'all': each client receives all {args.clients * args.fps:g} datagrams/s; "
          f"'300kbit/s': the default rate request, about 100/s (recv % = share forwarded)")
    print(f"  {'':16} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'recv %':>7} "
          f"{'CPU/client %':>13} {'relay CPU %':>12}")  # fmt: skip
    results = {}
    for name, target, kbps, *extra in rows:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        outcome, relay_cpu, _ = _run(target, args, kbps, *extra)
        f = results[name] = _figures(outcome)
        print(f"  {name:16} {f['p50']:8.3f} {f['p99']:8.3f} {f['max']:8.2f} {f['received']:7.2f} "
              f"{f['cpu_mean']:6.1f} (max {f['cpu_max']:.1f}) {100 * relay_cpu:7.1f}"
              f"   (load before {load:.2f})", flush=True)  # fmt: skip
    for name in ("client 300kbit/s", "client all"):
        verdict = "met" if results[name]["p99"] < 2.0 else "NOT met"
        print(f"  target p99 < 2 ms, {name}: {verdict}")
    client = results["client all"]
    if "python path all" in results:
        py = results["python path all"]
        print(f"  C / Python receive path: p50 x{client['p50'] / py['p50']:.2f}, "
              f"p99 x{client['p99'] / py['p99']:.2f}, "
              f"CPU x{client['cpu_mean'] / py['cpu_mean']:.2f}")  # fmt: skip
    if "bare sockets all" in results:
        bare = results["bare sockets all"]
        print(f"  client / bare: p50 x{client['p50'] / bare['p50']:.2f}, "
              f"p99 x{client['p99'] / bare['p99']:.2f}, "
              f"CPU x{client['cpu_mean'] / bare['cpu_mean']:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
