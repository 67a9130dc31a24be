"""Relay fan-out benchmark: one group of 21 receivers, 504-byte TRANSFERs on loopback.

For the relay (``python -m rinions.relay`` in its own process) and, in the same run, a
minimal C forwarder (``rn_forward_loop`` in csrc/fanout.c: recvmmsg + sendmmsg to the same
21 addresses, the ceiling), the feeder sends at increasing rates; a step is lossless when
the forwarder received every datagram (and the relay sent 21 copies of each); each
forwarder's highest lossless rate is then confirmed over a 6 s step (stepping down until
it holds), so socket buffers cannot hide a deficit. Printed:
datagrams forwarded per second at the highest lossless rate, side by side and as a ratio,
and the forwarding delay p50/p99 (feeder send -> last receiver) at half that rate.

Receivers other than the timed one are not drained (their kernel queues drop once full);
that costs the forwarder the same as delivery and is the same for both forwarders.

Usage: python benchmarks/bench_relay.py [--quick] [--engine c|python] [--compare OPTIONS]
       [--delay-at RATE]

``--compare '--split-min 42'`` runs a second relay with those options side by side (same
ramp, same delay runs, alternating), e.g. to choose the split threshold or spin window.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rinions.formats import Flag  # noqa: E402
from rinions.frame import PoseFrame  # noqa: E402
from rinions.net import codec as protocol  # noqa: E402

RECEIVERS = 21
REPEATS = 5  #: delay runs per forwarder (the median is printed)
HOST = "127.0.0.1"
ROT15 = [0, 1, 2, 3, 4, 10, 11, 12, 13, 15, 16, 17, 18, 20, 21]


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def paper_frame() -> PoseFrame:
    f = PoseFrame()
    f.flags[ROT15] = Flag.ROTATION | Flag.TRACKING | Flag.AVATAR_TRAILER
    f.flags[0] |= Flag.POSITION
    return f


def packets(key: bytes, uuid: bytes, nat_port: int) -> list[bytes]:
    """65536 TRANSFERs whose msec field carries a sequence number (timing)."""
    base = bytearray(protocol.encode_transfer(key, uuid, nat_port, 0, paper_frame(), reserved=True))
    assert len(base) == 504
    out = []
    for seq in range(65536):
        base[2:4] = seq.to_bytes(2, "big")
        out.append(bytes(base))
    return out


def make_receivers() -> list[socket.socket]:
    socks = []
    for _ in range(RECEIVERS):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind((HOST, 0))
        socks.append(s)
    return socks


def fine_timer_slack() -> None:
    """Let short sleeps end on time (Linux timer slack is 50 us by default)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK, 1 ns
    except (OSError, AttributeError):
        pass


#: Placement on the 2-core machine: the feeder and the timed receiver stay on core 1 and
#: sleep between datagrams; each forwarder (relay or C) may run on both cores, so that the
#: relay's helper sender thread is not starved. The C ceiling is single-threaded and uses
#: one core either way; both are placed the same way.
FEEDER_CPUS = {1}
FORWARDER_CPUS = {0, 1}


def pin(pid: int, cpus: set[int]) -> None:
    """Restrict ``pid`` to ``cpus`` (only on machines with 2 or more cores)."""
    if hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) >= 2:
        os.sched_setaffinity(pid, cpus)


def feed(sock: socket.socket, dest: tuple[str, int], pkts: list[bytes], rate: float,
         count: int, stamps: np.ndarray | None = None) -> float:  # fmt: skip
    """Send ``count`` datagrams paced at ``rate``/s; returns the achieved rate.

    The feeder sleeps between datagrams (sending every datagram that is due on waking),
    so that it leaves its core to the forwarder's threads and the timed receiver."""
    interval = 1.0 / rate
    clock = time.perf_counter
    send = sock.sendto
    t0 = clock()
    i = 0
    while i < count:
        now = clock()
        due = t0 + i * interval
        if now < due:
            time.sleep(max(due - now - (0.00002 if stamps is not None else 0.0), 0))
            continue
        while i < count and t0 + i * interval <= now:
            if stamps is not None:
                stamps[i] = time.perf_counter_ns()
            send(pkts[i & 0xFFFF], dest)
            i += 1
    return count / (clock() - t0)


def timed_receiver(sock, count: int, conn, span: int = 0) -> None:  # pragma: no cover
    """Child process: arrival time (ns) of each sequence number (below ``span``, default
    ``count``) on one receiver, until ``count`` arrived."""
    span = span or count
    arrivals = np.zeros(span, np.int64)
    sock.settimeout(2.0)
    got = 0
    try:
        while got < count:
            data = sock.recv(2048)
            t = time.perf_counter_ns()
            seq = int.from_bytes(data[2:4], "big")
            if seq < span:
                arrivals[seq] = t
                got += 1
    except OSError:
        pass
    conn.send(arrivals)


def drain(sock: socket.socket) -> None:
    sock.setblocking(False)
    try:
        while True:
            sock.recv(2048)
    except OSError:
        pass
    sock.setblocking(True)


class Relay:
    """``python -m rinions.relay`` in a child process; counters via SIGUSR1. ``python`` and
    ``checkout`` run another revision (its modules come first from its folder); ``low`` and
    ``ports``: its data ports."""

    def __init__(self, engine: str, extra: list[str] | None = None, *,
                 python: str = sys.executable, checkout: Path = ROOT, low: int | None = None,
                 ports: int = 50) -> None:  # fmt: skip
        self.login_port = free_port()
        low = 30000 + os.getpid() % 20000 if low is None else low
        args = [python, "-m", "rinions.relay", "-p", str(self.login_port),
                "--bind", HOST, "--min-port", str(low), "--max-port", str(low + ports)]  # fmt: skip
        args += ["--engine", engine, *(extra or [])]
        self.proc = subprocess.Popen(args, cwd=checkout, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True)  # fmt: skip
        pin(self.proc.pid, FORWARDER_CPUS)

    def stats(self) -> dict:
        self.proc.send_signal(signal.SIGUSR1)
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(10)


def login(sock: socket.socket, relay: Relay, group: str = "BENCH", tries: int = 60):
    """The relay's LOGIN reply to ``sock`` (the relay may still be starting on a busy
    machine: asked again every 0.5 s)."""
    sock.settimeout(0.5)
    for _ in range(tries):
        sock.sendto(protocol.login(group), (HOST, relay.login_port))
        try:
            return protocol.decode_header(sock.recv(2048))
        except socket.timeout:
            continue
    raise SystemExit("relay did not answer LOGIN")


def join_group(relay: Relay, receivers: list[socket.socket]) -> tuple[bytes, int]:
    h = login(receivers[0], relay)
    time.sleep(0.1)
    for i, r in enumerate(receivers):
        r.settimeout(2)
        r.sendto(protocol.regist(h.key, f"{i:036d}"), (HOST, h.port))
        reply = protocol.decode_header(r.recv(2048))
        assert reply.reply == 1
        # as an original client: an ALIVE from the receive socket proves it receives (the
        # relay sends a new member nothing before one), and asks for no rate limit
        r.sendto(protocol.alive(h.key, f"{i:036d}", reply.port, 0), (HOST, h.port))
    return h.key, h.port


def start_c_forwarder(dests: list[tuple[str, int]], count: int,
                      idle_ms: int = 700) -> tuple[subprocess.Popen, int]:  # fmt: skip
    """The C ceiling forwarder in a child process (placed as the relay), for ``count``
    datagrams or until ``idle_ms`` pass without one."""
    port = free_port()
    code = (
        "import socket,sys;from rinions._native import ffi,lib;import numpy as np\n"
        f"s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM);s.setsockopt(1,8,{4 << 20})\n"
        f"s.bind(('{HOST}',{port}));s.setblocking(False)\n"
        f"d={dests!r}\n"
        "ip=np.array([int.from_bytes(socket.inet_aton(a),'little') for a,_ in d],np.uint32)\n"
        "pt=np.array([socket.htons(p) for _,p in d],np.uint16)\n"
        "print('ready',flush=True);sent=ffi.new('long*')\n"
        f"n=lib.rn_forward_loop(s.fileno(),ffi.from_buffer('uint32_t[]',ip),"
        f"ffi.from_buffer('uint16_t[]',pt),{len(dests)},{count},{idle_ms},sent)\n"
        "print(n,sent[0],flush=True)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)  # fmt: skip
    pin(proc.pid, FORWARDER_CPUS)
    proc.stdout.readline()
    return proc, port


def c_forwarder_step(dests: list[tuple[str, int]], count: int, rate: float, pkts) -> tuple:
    """One ramp step against the C ceiling forwarder."""
    proc, port = start_c_forwarder(dests, count)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        achieved = feed(tx, (HOST, port), pkts, rate, count)
    received, sent = map(int, proc.stdout.readline().split())
    proc.wait(10)
    return received, sent, achieved


def cpu_ticks() -> tuple[int, int]:
    """(all, stolen) CPU ticks of this machine so far (Linux /proc/stat; zeros elsewhere)."""
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return sum(fields[:8]), fields[7] if len(fields) > 7 else 0


def steal_share(before: tuple[int, int], after: tuple[int, int]) -> float:
    """Percent of CPU time the hypervisor took from this VM between two cpu_ticks()."""
    total = after[0] - before[0]
    return 100.0 * (after[1] - before[1]) / total if total > 0 else float("nan")


def measure_delay(timed: socket.socket, dest: tuple[str, int], pkts, rate: float,
                  count: int) -> tuple[float, float, int]:  # fmt: skip
    """p50/p99 (us) from the feeder's send to the timed receiver's arrival."""
    stamps = np.zeros(count, np.int64)
    parent, child = mp.Pipe()
    proc = mp.Process(target=timed_receiver, args=(timed, count, child))
    proc.start()
    time.sleep(0.3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        feed(tx, dest, pkts, rate, count, stamps)
    arrivals = parent.recv()
    proc.join(5)
    ok = arrivals > 0
    if not ok.any():
        return float("nan"), float("nan"), 0
    p50, p99 = np.percentile((arrivals[ok] - stamps[ok]) / 1000.0, [50, 99])
    return float(p50), float(p99), int(ok.sum())


def measure_interleaved(timed: socket.socket, relay_dest: tuple[str, int], rpkts, dests,
                        cpkts, rate: float, count: int, window: float = 0.25) -> dict:  # fmt: skip
    """p50/p99 (us) of the relay and the C forwarder fed in alternating ``window``-second
    turns, so that bursts of machine noise hit both alike. Relay datagrams carry sequence
    numbers 0.., the C forwarder's 32768.."""
    count = min(count, 32768)
    proc, cport = start_c_forwarder(dests, count)
    stamps = np.zeros(65536, np.int64)
    parent, child = mp.Pipe()
    rx = mp.Process(target=timed_receiver, args=(timed, 2 * count, child, 65536))
    rx.start()
    time.sleep(0.3)
    turns = (("relay", relay_dest, rpkts, 0), ("C", (HOST, cport), cpkts, 32768))
    per_turn, done = max(1, int(rate * window)), 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        while done < count:
            n = min(per_turn, count - done)
            for _, dest, pkts, base in turns:
                at = base + done
                feed(tx, dest, pkts[at : at + n], rate, n, stamps[at : at + n])
            done += n
    arrivals = parent.recv()
    rx.join(5)
    proc.wait(10)
    out = {}
    for name, _, _, base in turns:
        got, sent = arrivals[base : base + count], stamps[base : base + count]
        ok = got > 0
        delays = (got[ok] - sent[ok]) / 1000.0
        out[name] = tuple(np.percentile(delays, [50, 99])) if ok.any() else (np.nan, np.nan)
    return out


def ramp(steps: dict, rates: list[float], seconds: float) -> dict[str, tuple[float, float]]:
    """Highest lossless (input rate, forwarded/s) per forwarder; the forwarders take turns
    at each rate so that machine noise hits both alike."""
    best = {name: (0.0, 0.0) for name in steps}
    live = dict(steps)
    for rate in rates:
        if not live:
            break
        count = int(rate * seconds)
        for name, step in list(live.items()):
            received, sent, achieved = step(rate, count)
            lossless = received == count and sent == count * RECEIVERS
            print(f"  {name:8} in {rate:7.0f}/s (fed {achieved:7.0f}/s): received"
                  f" {received:6d}/{count:<6d} forwarded {sent / seconds:8.0f}/s"
                  f" {'ok' if lossless else 'LOSS'}")  # fmt: skip
            if not lossless or achieved < 0.97 * rate:
                del live[name]
            else:
                best[name] = (rate, sent / seconds)
    return best


CONFIRM_SECONDS = 6.0  #: a candidate maximum must also be lossless for this long


def confirm(steps: dict, best: dict, seconds: float = CONFIRM_SECONDS) -> dict:
    """Re-run each forwarder's highest lossless rate for ``seconds``, stepping down until
    it is lossless again: a short step can hide a deficit in socket buffers (the relay's
    4 MiB buffer holds about a quarter second at full rate)."""
    confirmed = {}
    for name, step in steps.items():
        rate, forwarded = best[name]
        while rate > 0:
            count = int(rate * seconds)
            received, sent, achieved = step(rate, count)
            lossless = received == count and sent == count * RECEIVERS
            print(f"  {name:8} confirm {rate:7.0f}/s for {seconds:g} s: received "
                  f"{received}/{count} {'ok' if lossless else 'LOSS'}")  # fmt: skip
            if lossless and achieved >= 0.97 * rate:
                forwarded = sent / seconds
                break
            rate -= 1000.0
        confirmed[name] = (rate, forwarded)
    return confirmed


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short steps")
    parser.add_argument("--engine", choices=("auto", "c", "python"), default="auto",
                        help="the relay's engine (default auto: C when built)")
    parser.add_argument("--delay-at", type=float, metavar="RATE",
                        help="skip the ramp: only the delays at RATE TRANSFERs/s in")
    parser.add_argument("--repeats", type=int, default=REPEATS, help="delay runs per forwarder")
    parser.add_argument("--compare", action="append", default=[], metavar="OPTIONS",
                        help="also run a relay with these options, e.g. '--split-min 42'")
    args = parser.parse_args()
    seconds = 0.5 if args.quick else 1.5
    rates = [1000.0 * k for k in range(2, 80)]

    fine_timer_slack()
    pin(0, FEEDER_CPUS)
    receivers = make_receivers()
    dests = [r.getsockname() for r in receivers]
    print(f"{RECEIVERS} receivers, 504-byte TRANSFERs, {seconds} s per rate step")

    cpkts = packets(b"K" * 16, b"0" * 36, dests[0][1])
    relays = {"relay": Relay(args.engine)}
    for options in args.compare:
        relays[options.strip("- ")] = Relay(args.engine, extra=options.split())
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        targets = {}
        for name, relay in relays.items():
            key, port = join_group(relay, receivers)
            targets[name] = (relay, port, packets(key, f"{0:036d}".encode(), dests[0][1]))

        def relay_step(name: str):
            relay, port, pkts = targets[name]

            def step(rate: float, count: int) -> tuple[int, int, float]:
                before = relay.stats()
                achieved = feed(tx, (HOST, port), pkts, rate, count)
                time.sleep(0.3)
                after = relay.stats()
                for r in receivers:
                    drain(r)
                return (after["datagrams_in"] - before["datagrams_in"],
                        after["datagrams_out"] - before["datagrams_out"], achieved)  # fmt: skip

            return step

        def c_step(rate: float, count: int) -> tuple[int, int, float]:
            result = c_forwarder_step(dests, count, rate, cpkts)
            for r in receivers:
                drain(r)
            return result

        steps = {name: relay_step(name) for name in relays}
        steps["C"] = c_step
        print(f"relay: engine {args.engine} fan-out;"
              " C: rn_forward_loop (recvmmsg + sendmmsg)")  # fmt: skip
        if args.delay_at:  # warm up every forwarder (an idle VM's cores start slow), no ramp
            for _ in range(3):
                for step in steps.values():
                    step(args.delay_at * 1.5, int(args.delay_at * 1.5 * seconds))
            best = {name: (2 * args.delay_at, 0.0) for name in steps}
        else:
            best = confirm(steps, ramp(steps, rates, seconds))

        half = max(best["relay"][0] / 2, 500.0)
        count = min(int(half * 2.0), 60000)
        timed = receivers[-1]  # the last one of the fan-out: the longest delay
        runs: dict[str, list] = {name: [] for name in steps}
        ticks = cpu_ticks()
        for _ in range(args.repeats):  # alternate: machine noise hits every forwarder alike
            for name, (_, port, pkts) in targets.items():
                runs[name].append(measure_delay(timed, (HOST, port), pkts, half, count))
                drain(timed)
            proc, cport = start_c_forwarder(dests, count)
            runs["C"].append(measure_delay(timed, (HOST, cport), cpkts, half, count))
            proc.wait(10)
            drain(timed)
        steal = steal_share(ticks, cpu_ticks())
        mixed = {}
        for name, (_, rport, rpkts) in targets.items():
            mixed[name] = measure_interleaved(timed, (HOST, rport), rpkts, dests, cpkts, half,
                                              int(half * args.repeats))  # fmt: skip
            drain(timed)
    finally:
        for relay in relays.values():
            relay.close()
    names = list(steps)
    p50 = {n: float(np.median([run[0] for run in runs[n]])) for n in names}
    p99 = {n: float(np.median([run[1] for run in runs[n]])) for n in names}
    timed_n = min(run[2] for run in runs["relay"])

    print()
    print(f"{'':34}" + "".join(f"{n:>14}" for n in names) + f"{'relay/C':>9}")
    fwd = {n: best[n][1] for n in names}
    ratio = fwd["relay"] / fwd["C"] if fwd["C"] else float("nan")
    if not args.delay_at:
        print(f"{'forwarded datagrams/s (lossless)':34}" + "".join(f"{fwd[n]:14.0f}" for n in names)
              + f"{ratio:9.2f}")  # fmt: skip
        print(f"{'input TRANSFERs/s (lossless)':34}"
              + "".join(f"{best[n][0]:14.0f}" for n in names))  # fmt: skip
    print(f"{'delay p50 at half rate, us':34}" + "".join(f"{p50[n]:14.0f}" for n in names))
    print(f"{'delay p99 at half rate, us':34}" + "".join(f"{p99[n]:14.0f}" for n in names))
    per_run = "; ".join(f"{n}: " + "/".join(f"{r[1]:.0f}" for r in runs[n]) for n in names)
    print(f"(half rate = {half:.0f} TRANSFERs/s in, {timed_n}/{count} timed at the last receiver;"
          f" median of {args.repeats} runs; p99 per run, us: {per_run};"
          f" CPU time stolen by the hypervisor meanwhile: {steal:.1f} %)")  # fmt: skip
    for name, pair in mixed.items():
        (m50, m99), (n50, n99) = pair["relay"], pair["C"]
        print(f"{name} and C interleaved in 0.25 s turns (the same noise for both): "
              f"p50 {m50:.0f} / {n50:.0f} us, p99 {m99:.0f} / {n99:.0f} us")  # fmt: skip
    if not args.delay_at:
        print(f"targets: >= 400000/s {'met' if fwd['relay'] >= 400000 else 'NOT met'}, "
              f">= 0.7x C {'met' if ratio >= 0.7 else 'NOT met'}, "
              f"p99 < 1 ms {'met' if p99['relay'] < 1000 else 'NOT met'}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
