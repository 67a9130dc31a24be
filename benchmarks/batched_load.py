"""A load generator and receivers that cost the machine little, for bench_cluster.py.

On this 2-core machine the relays share the cores with the load that measures them. A
Python feeder waking every 100 us and a Python receiver took 11.3 us of CPU per datagram at
75k/s, 0.85 of a core. Here both are C (``batched_load.c``, built with cffi on first use
into the temporary folder) and run without the GIL: 7.4 us, most of it the feeder's 10,000
timer wake-ups a second (about 30 us of CPU each on this virtual machine), and the
receiver's wake-ups are no longer in the figures:

* the feeder wakes every ``TICK`` seconds (absolute ticks, no drift) and sends every
  datagram then due at once, stamped as it leaves: runs of one size as UDP segmentation
  offload (one ``sendmsg`` with ``UDP_SEGMENT`` for up to 64 datagrams, which the kernel
  cuts into the same datagrams before the relay's socket gets them), else one ``sendmmsg``;
* the receiver (a thread) drains its socket every ``LAZY`` seconds with ``recvmmsg``, and
  takes each datagram's arrival from the kernel (``SO_TIMESTAMPNS``): the delay runs from
  the feeder's send to the datagram reaching the member's socket, and the receiver's own
  wake-up neither adds to it nor competes with the relays for a core while they forward.

Arrivals at a relay come in bursts of at most ``TICK`` of traffic, as from many clients
whose frames fall into the same instant.
"""

from __future__ import annotations

import hashlib
import importlib
import resource
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

TICK = 100e-6  #: s between the feeder's wake-ups
LAZY = 1e-3  #: s between the receiver's drains (the kernel's timestamps keep the delays)
QUIET_MS = 1000  #: the receiver gives up after this much silence

_CDEF = """
double ld_feed(int fd, const uint32_t *ip_be, const uint16_t *port_be, int n_dest,
               unsigned char *const *data, const int32_t *len, int n_data, long count,
               double rate, long tick_ns, int64_t *stamps);
long ld_receive(int fd, long count, int quiet_ms, long lazy_us, int64_t *arrivals,
                int64_t *last);
long ld_nats_in(int udp, int tcp, const char *subject, const char *magic, int echo);
long ld_nats_out(int tcp, int udp, uint32_t ip_be, uint16_t port_be, size_t magic_len);
"""
_SOURCE = Path(__file__).with_suffix(".c")
_built = None


def _lib():
    """The compiled load generator (ffi, lib), built once per version of its source."""
    global _built
    if _built is None:
        if not sys.platform.startswith("linux"):
            raise SystemExit("the benchmarks' load generator needs Linux (recvmmsg, UDP_SEGMENT)")
        from cffi import FFI

        source = _SOURCE.read_text()
        name = "_rinions_bench_load_" + hashlib.sha1((_CDEF + source).encode()).hexdigest()[:12]
        folder = Path(tempfile.gettempdir()) / "rinions-bench-load"
        folder.mkdir(exist_ok=True)
        if not any(folder.glob(name + ".*so")):
            ffi = FFI()
            ffi.cdef(_CDEF)
            ffi.set_source(name, source, extra_compile_args=["-O2"])
            ffi.compile(tmpdir=str(folder), verbose=False)
        sys.path.insert(0, str(folder))
        module = importlib.import_module(name)
        _built = module.ffi, module.lib
    return _built


class Datagrams:
    """``pkts`` as the C feeder takes them (pointers and lengths, made once)."""

    def __init__(self, pkts: list[bytes]) -> None:
        ffi, _ = _lib()
        self._keep = [ffi.from_buffer("unsigned char[]", p) for p in pkts]
        self.data = ffi.new("unsigned char *[]", self._keep)
        self.lens = ffi.new("int32_t[]", [len(p) for p in pkts])
        self.count = len(pkts)


def _ipv4(host: str) -> int:
    return int.from_bytes(socket.inet_aton(host), "little")  # network order in memory


def feed(sock: socket.socket, dest: tuple[str, int] | list[tuple[str, int]], pkts: Datagrams,
         rate: float, count: int, stamps: np.ndarray | None = None, tick: float = TICK,
         first: int = 0) -> float:  # fmt: skip
    """Send ``count`` of ``pkts`` from ``first`` on (cycling) paced at ``rate``/s, waking every
    ``tick`` s, to ``dest``, or datagram i to dest[i % len(dest)] for a list; the achieved
    rate. When ``stamps`` is given, stamps[i] gets the send time (CLOCK_REALTIME ns) of
    datagram first + i."""
    ffi, lib = _lib()
    out = ffi.NULL if stamps is None else ffi.from_buffer("int64_t[]", stamps)
    dests = dest if isinstance(dest, list) else [dest]
    ips = ffi.new("uint32_t[]", [_ipv4(host) for host, _ in dests])
    ports = ffi.new("uint16_t[]", [socket.htons(port) for _, port in dests])
    seconds = lib.ld_feed(sock.fileno(), ips, ports, len(dests), pkts.data + first,
                          pkts.lens + first, pkts.count - first, count, rate, int(tick * 1e9),
                          out)  # fmt: skip
    return count / seconds


class _Receiver(threading.Thread):
    """Drains ``sock`` until ``count`` datagrams or ``QUIET_MS`` of silence (C, no GIL)."""

    def __init__(self, sock: socket.socket, count: int, timed: bool) -> None:
        super().__init__(daemon=True)
        self.sock, self.count = sock, count
        self.arrivals = np.zeros(65536, np.int64) if timed else None
        self.got, self.last = 0, 0

    def run(self) -> None:
        ffi, lib = _lib()
        last = ffi.new("int64_t *")
        out = ffi.NULL if self.arrivals is None else ffi.from_buffer("int64_t[]", self.arrivals)
        self.got = lib.ld_receive(self.sock.fileno(), self.count, QUIET_MS, int(LAZY * 1e6), out,
                                  last)  # fmt: skip
        self.last = last[0]

    def finish(self) -> None:
        """Wait for the end; OSError when the socket failed."""
        self.join()
        if self.got < 0:
            raise OSError(-self.got, "the receiver failed")


def wake_cost(seconds: float = 0.3, tick: float = TICK) -> float:
    """CPU (us) one timer wake-up of the feeder costs this machine: a thread sleeping ``tick``
    at a time for ``seconds``, sending two datagrams."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            before = resource.getrusage(resource.RUSAGE_THREAD)
            feed(tx, sink.getsockname(), Datagrams([bytes(8)]), 1 / seconds, 2, tick=tick)
            after = resource.getrusage(resource.RUSAGE_THREAD)
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    return cpu / (seconds / tick) * 1e6


def carried(receiver: socket.socket, dest: tuple[str, int], pkts: Datagrams, rate: float,
            count: int, tick: float = 2.5 * TICK) -> tuple[float, int, float]:  # fmt: skip
    """Feed ``count`` datagrams at ``rate``: (achieved rate, received, lag in s from the
    feed's end to the last arrival: a rate the relays keep up with leaves no backlog). The
    feeder wakes less often than for delays (``tick``): it costs the relays less CPU."""
    rx = _Receiver(receiver, count, timed=False)
    rx.start()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        achieved = feed(tx, dest, pkts, rate, count, tick=tick)
        ended = time.time_ns()
    rx.finish()
    return achieved, rx.got, max(0, rx.last - ended) / 1e9


def _nats_connection(port: int, subscribe: str | None) -> socket.socket:
    """A connection to the nats-server at 127.0.0.1:``port``, CONNECT sent (and SUB to
    ``subscribe``) and answered by the server's PONG: ready for ``ld_nats_in``/``_out``."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    hello = b'CONNECT {"verbose":false,"pedantic":false,"echo":false}\r\n'
    if subscribe is not None:
        hello += f"SUB {subscribe} 1\r\n".encode()
    sock.sendall(hello + b"PING\r\n")
    seen = b""
    while not seen.endswith(b"PONG\r\n"):
        chunk = sock.recv(4096)
        if not chunk or b"-ERR" in chunk:
            raise OSError(f"nats-server refused the connection: {(seen + chunk)[-200:]!r}")
        seen += chunk
    sock.settimeout(None)
    return sock


def nats_hop(nats_port: int, subject: str, listen: int | None = None,
             to: tuple[str, int] | None = None, magic: bytes = b"RN1",
             echo: bool = True) -> None:  # fmt: skip
    """One minimal NATS client (``batched_load.c``), in its own process until nats-server
    closes the connection: datagrams arriving at 127.0.0.1:``listen`` into ``subject``, or
    ``subject``'s messages to ``to``; batches as a relay node's (``magic``: its
    ``BATCH_MAGIC``, then the entries), and with ``echo`` each datagram also back to its
    source, as a node forwards a TRANSFER to its sender too. Prints ``ready`` once
    subscribed or listening."""
    ffi, lib = _lib()
    tcp = _nats_connection(nats_port, subject if to is not None else None)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    if to is None:
        udp.bind(("127.0.0.1", listen or 0))
    print("ready", flush=True)
    if to is None:
        lib.ld_nats_in(udp.fileno(), tcp.fileno(), subject.encode(), magic, echo)
    else:
        lib.ld_nats_out(tcp.fileno(), udp.fileno(), _ipv4(to[0]), socket.htons(to[1]), len(magic))


Turn = tuple[tuple[str, int], Datagrams]  #: (destination, datagrams)


def measure_interleaved(receiver: socket.socket, turns: list[Turn], rate: float, count: int,
                        window: float = 0.2) -> list[tuple[float, float]]:  # fmt: skip
    """p50/p99 (us) of each set-up in ``turns`` ((destination, datagrams) each, all reaching
    ``receiver``), fed ``count`` datagrams each at ``rate`` in alternating ``window``-second
    turns, so that the machine's bursts of other work hit every set-up alike. Turn k uses
    the sequence numbers from k * 65536 // len(turns) on."""
    span = 65536 // len(turns)
    count = min(count, span)
    stamps = np.zeros(65536, np.int64)
    rx = _Receiver(receiver, count * len(turns), timed=True)
    rx.start()
    per_turn, done = max(1, int(rate * window)), 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        while done < count:
            n = min(per_turn, count - done)
            for k, (dest, pkts) in enumerate(turns):
                at = k * span + done
                feed(tx, dest, pkts, rate, n, stamps[at : at + n], first=at)
            done += n
    rx.finish()
    out = []
    for k in range(len(turns)):
        got = rx.arrivals[k * span : k * span + count]
        sent = stamps[k * span : k * span + count]
        ok = got > 0
        if not ok.any():
            out.append((float("nan"), float("nan")))
            continue
        p50, p99 = np.percentile((got[ok] - sent[ok]) / 1000.0, [50, 99])
        out.append((float(p50), float(p99)))
    return out
