"""A load generator and receivers that cost the machine little, for bench_cluster.py.

On this 2-core machine one Python ``sendto`` per datagram costs about 10 us and one
``recv`` about 5 us: at 100k datagrams/s the harness alone would take 1.5 cores from the
relays it measures. Here the feeder wakes every ``TICK`` seconds and sends every datagram
then due at once, stamped as it leaves: on Linux as UDP segmentation offload (one
``sendmsg`` with ``UDP_SEGMENT`` for up to 64 datagrams of one size, which the kernel cuts
into the same datagrams before the relay's socket gets them), else in one ``sendmmsg`` (the
C core's ``rn_fanout_batch``); the receivers read with ``recvmmsg`` (``rn_recv_wait``).
Arrivals at the relay come in bursts of at most ``TICK`` of traffic, as from many clients
whose frames fall into the same instant.
"""

from __future__ import annotations

import multiprocessing as mp
import socket
import time

import numpy as np

from rinions import _native

TICK = 100e-6  #: s between the feeder's wake-ups
_CAP = 256  #: datagrams per sendmmsg call
_SEGMENTS = 64  #: datagrams per UDP_SEGMENT send (the kernel's limit)
_UDP_SEGMENT = 103  #: linux/udp.h


def _segmenter(sock: socket.socket, dest: tuple[str, int]):
    """A function sending datagrams of one size in one UDP_SEGMENT send, or None where the
    kernel has none (then sendmmsg is used)."""
    if not hasattr(socket, "SOL_UDP"):
        return None
    import struct

    def send(datagrams: list[bytes]) -> None:
        size = struct.pack("H", len(datagrams[0]))
        sock.sendmsg([b"".join(datagrams)], [(socket.SOL_UDP, _UDP_SEGMENT, size)], 0, dest)

    try:
        send([b"\0"] * 2)  # probe (the relay drops it: shorter than a header)
    except OSError:
        return None
    return send


def _ipv4(host: str) -> int:
    return int.from_bytes(socket.inet_aton(host), "little")  # network order in memory


def feed(sock: socket.socket, dest: tuple[str, int], pkts: list[bytes], rate: float,
         count: int, stamps: np.ndarray | None = None, tick: float = TICK) -> float:  # fmt: skip
    """Send ``count`` of ``pkts`` (cycling) paced at ``rate``/s, waking every ``tick`` s;
    the achieved rate. When ``stamps`` is given, stamps[i] gets datagram i's send time
    (perf_counter_ns)."""
    ffi, lib = _native.require("fanout")
    keep = [ffi.from_buffer(p) for p in pkts]
    data, lens = ffi.new("void *[]", _CAP), ffi.new("size_t[]", _CAP)
    idx, counts = ffi.new("int32_t *[]", _CAP), ffi.new("int32_t[]", _CAP)
    failed = ffi.new("int32_t[]", _CAP)
    ip = ffi.new("uint32_t[]", [_ipv4(dest[0])])
    port = ffi.new("uint16_t[]", [socket.htons(dest[1])])
    for j in range(_CAP):
        idx[j], counts[j] = ffi.NULL, 1
    fd, n_pkts, interval = sock.fileno(), len(pkts), 1.0 / rate
    clock, now_ns = time.perf_counter, time.perf_counter_ns
    segmented = _segmenter(sock, dest)
    t0, i = clock(), 0
    while i < count:
        due = min(count, int((clock() - t0) / interval) + 1)
        if due <= i:
            time.sleep(tick)
            continue
        while segmented is not None and i < due:
            chunk = [pkts[(i + j) % n_pkts] for j in range(min(_SEGMENTS, due - i))]
            chunk = chunk[: next((j for j, p in enumerate(chunk) if len(p) != len(chunk[0])),
                                 len(chunk))]  # fmt: skip
            if stamps is not None:
                stamps[i : i + len(chunk)] = now_ns()
            try:
                segmented(chunk)
            except BlockingIOError:  # the send buffer is full: wait for room
                time.sleep(TICK)
                continue
            i += len(chunk)
        while i < due:
            k = min(_CAP, due - i)
            for j in range(k):
                p = keep[(i + j) % n_pkts]
                data[j], lens[j] = p, len(p)
            if stamps is not None:
                stamps[i : i + k] = now_ns()
            if lib.rn_fanout_batch(fd, data, lens, idx, counts, k, ip, port, 0, 1, failed) < k:
                for j in range(k):  # the send buffer was full (sendmmsg does not wait)
                    if failed[j]:
                        sock.sendto(pkts[(i + j) % n_pkts], dest)
            i += k
    return count / (clock() - t0)


def _receive(sock: socket.socket, count: int, conn, timed: bool) -> None:  # pragma: no cover
    """Child process: until ``count`` datagrams or 1 s of silence. Timed: the arrival time
    (ns) of each sequence number (msec field); else how many came and when the last did."""
    ffi, lib = _native.require("fanout")
    slot, batch = lib.RN_FANOUT_SLOT, 64
    buf = ffi.new("unsigned char[]", slot * batch)
    view = np.frombuffer(ffi.buffer(buf), np.uint8).reshape(batch, slot)
    lens, ips = ffi.new("int32_t[]", batch), ffi.new("uint32_t[]", batch)
    ports = ffi.new("uint16_t[]", batch)
    arrivals = np.zeros(65536, np.int64) if timed else None
    got, last = 0, 0
    fd = sock.fileno()
    sock.setblocking(False)
    while got < count:
        r = lib.rn_recv_wait(fd, buf, slot, batch, lens, ips, ports, 0, 1000)
        if r <= 0:
            break
        last = time.perf_counter_ns()
        if arrivals is not None:
            seq = view[:r, 2].astype(np.int64) * 256 + view[:r, 3]
            arrivals[seq] = last
        got += r
    conn.send(arrivals if timed else (got, last))


def carried(receiver: socket.socket, dest: tuple[str, int], pkts: list[bytes], rate: float,
            count: int, tick: float = 2.5 * TICK) -> tuple[float, int, float]:  # fmt: skip
    """Feed ``count`` datagrams at ``rate``: (achieved rate, received, lag in s from the
    feed's end to the last arrival: a rate the relays keep up with leaves no backlog). The
    feeder wakes less often than for delays (``tick``): it costs the relays less CPU."""
    parent, child = mp.Pipe()
    proc = mp.Process(target=_receive, args=(receiver, count, child, False))
    proc.start()
    time.sleep(0.3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        achieved = feed(tx, dest, pkts, rate, count, tick=tick)
        ended = time.perf_counter_ns()
    got, last = parent.recv()
    proc.join(5)
    return achieved, got, max(0, last - ended) / 1e9


Turn = tuple[tuple[str, int], list[bytes]]  #: (destination, datagrams)


def measure_interleaved(receiver: socket.socket, turns: list[Turn], rate: float, count: int,
                        window: float = 0.2) -> list[tuple[float, float]]:  # fmt: skip
    """p50/p99 (us) of each set-up in ``turns`` ((destination, datagrams) each, all reaching
    ``receiver``), fed ``count`` datagrams each at ``rate`` in alternating ``window``-second
    turns, so that the machine's bursts of other work hit every set-up alike. Turn k uses
    the sequence numbers from k * 65536 // len(turns) on."""
    span = 65536 // len(turns)
    count = min(count, span)
    stamps = np.zeros(65536, np.int64)
    parent, child = mp.Pipe()
    proc = mp.Process(target=_receive, args=(receiver, count * len(turns), child, True))
    proc.start()
    time.sleep(0.3)
    per_turn, done = max(1, int(rate * window)), 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        while done < count:
            n = min(per_turn, count - done)
            for k, (dest, pkts) in enumerate(turns):
                at = k * span + done
                feed(tx, dest, pkts[at : at + n], rate, n, stamps[at : at + n])
            done += n
    arrivals = parent.recv()
    proc.join(5)
    out = []
    for k in range(len(turns)):
        got, sent = arrivals[k * span : k * span + count], stamps[k * span : k * span + count]
        ok = got > 0
        if not ok.any():
            out.append((float("nan"), float("nan")))
            continue
        p50, p99 = np.percentile((got[ok] - sent[ok]) / 1000.0, [50, 99])
        out.append((float(p50), float(p99)))
    return out
