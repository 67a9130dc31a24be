"""Relay nodes joined through NATS: what crossing from one node to another costs.

Side by side in one run, on loopback, each relay in its own process (``python -m
rinions.relay``) and a real ``nats-server -js``:

* **alone**: one relay; the sender and the timed receiver are members at it;
* **pair**: two nodes (``--cluster``) sharing the group; the sender is a member at node A,
  the receivers at node B, so every datagram crosses NATS.

Printed: member datagrams per second carried from A to B at the highest rate the receiver
got (nearly) all of with no backlog left (the last datagram in within ``MAX_LAG`` of the
feed's end: deep buffers would otherwise pass off a queue growing for seconds as carried),
504-byte TRANSFERs, a 21-member group's frame size, and the same for one relay alone; how
many shared one NATS message; the delay p50/p99 (feeder send -> the member's socket) at half the
pair's rate, at half one relay's and at a light 5000/s for both set-ups and the difference
(the added delay); the CPU per datagram of the nodes, NATS and the load generator; and the
bytes crossing NATS per member
datagram, counted by the NATS server itself (``/varz``): into it once, out of it once per
remote *node*, with three members at node B (not once per remote member).

The load comes from :mod:`batched_load` (C, ``UDP_SEGMENT``/``recvmmsg``, arrival times from
the kernel): a Python ``sendto`` per datagram would take half the machine at these rates.
It runs at ``--load-nice`` (10): it yields the cores to the relays and NATS, as clients on
other machines take none of theirs.

The floor, in the same alternating turns: one minimal C forwarder (``rn_forward_loop``:
``recvmmsg``, then ``sendmmsg`` to one address) against three of them in series, each its
own process. A datagram crossing a node pair passes three processes (node a, nats-server,
node b) where within one relay it passes one; what the three minimal forwarders add is the
least any such path adds on this machine, whatever each process does. And the least a path
through NATS adds: two minimal NATS clients in C (``batched_load.c``: blocking calls, the
protocol's text frames, no library), one from UDP into a subject (each receive batch one
message, packed as a node packs it, then each datagram back to its sender as a relay's rule
has it) and one from the subject to the member, with the same nats-server between: what a
node pair does, and nothing more. Also printed: the CPU one timer wake-up costs here (about
30 us on the 2-core virtual machine this was written on).

Usage: python benchmarks/bench_cluster.py [--quick] [--engine c|python]
       [--cluster-engine c|python|auto]
Needs nats-server (Debian package), nats-py (``pip install 'rinions[cluster]'``) and, for
the C data link, the NATS C client (Debian: libnats3.4).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.request import urlopen

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batched_load import Datagrams, carried, measure_interleaved, wake_cost  # noqa: E402
from bench_relay import (  # noqa: E402
    HOST,
    Relay,
    fine_timer_slack,
    free_port,
    login,
    packets,
    start_c_forwarder,
)

from rinions.formats import Command, Reply  # noqa: E402
from rinions.net import codec as protocol  # noqa: E402

LOSSLESS = 0.995  #: share of the datagrams the receiver must get for a rate to count
MAX_LAG = 0.05  #: s after the feed's end by which the last datagram must be in
DELAY_COUNT = 20000
REPEATS = 5  #: delay runs per set-up (the median is printed)
TARGET_ADDED_US = 1000.0  #: the issue's: added p99 at half the pair's rate
LIGHT = 5000.0  #: a light load too: 8 full groups (21 members at 30 fps) crossing
#: The load yields the cores to the relays, as clients on other machines take none of theirs
#: (its sends are stamped as they leave: a late feeder delays no figure).
LOAD_NICE = 10


class Floor:
    """Minimal C forwarders to ``dest``: ``one`` alone, and ``three`` in series (the address
    of the first), each in its own process; and ``nats``, the address of the least a path
    through the nats-server at ``nats_port`` costs: a minimal NATS client from UDP into a
    subject, nats-server, and one from the subject to ``dest`` (three processes, as a node
    pair; ``batched_load.nats_hop``)."""

    def __init__(self, dest: tuple[str, int], nats_port: int) -> None:
        self.procs: list[subprocess.Popen] = []
        self.one = self._forwarder(dest)
        self.three = dest
        for _ in range(3):
            self.three = self._forwarder(self.three)
        self._nats_hop(nats_port, to=dest)  # subscribed before the first datagram comes
        listen = free_port()
        self._nats_hop(nats_port, listen=listen)
        self.nats = HOST, listen

    def _forwarder(self, dest: tuple[str, int]) -> tuple[str, int]:
        proc, port = start_c_forwarder([dest], 1 << 40, idle_ms=1 << 30)
        self.procs.append(proc)
        return HOST, port

    def _nats_hop(self, nats_port: int, **where: object) -> None:
        code = (f"import sys;sys.path.insert(0,{str(Path(__file__).resolve().parent)!r});"
                f"import batched_load;batched_load.nats_hop({nats_port},'floor',**{where!r})")
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        self.procs.append(proc)
        if proc.stdout.readline().strip() != "ready":
            raise SystemExit("a minimal NATS client of the floor did not start")

    def close(self) -> None:
        for proc in self.procs:
            proc.kill()
            proc.wait(5)


class Nats:
    """``nats-server -js`` on free ports; ``varz()`` reads its counters."""

    def __init__(self, folder: str, procs: int = 0) -> None:
        binary = shutil.which("nats-server") or shutil.which("nats-server", path="/usr/sbin")
        if binary is None:
            raise SystemExit("nats-server is not installed (Debian: apt install nats-server)")
        self.port, self.monitor = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
        self.url = f"nats://{HOST}:{self.port}"
        command = [binary, "-a", HOST, "-p", str(self.port), "-js", "-sd", folder, "-m",
                   str(self.monitor)]  # fmt: skip
        quiet = subprocess.DEVNULL
        env = dict(os.environ, **({"GOMAXPROCS": str(procs)} if procs else {}))
        self.proc = subprocess.Popen(command, stdout=quiet, stderr=quiet, env=env)
        for _ in range(100):
            try:
                self.varz()
                return
            except OSError:
                time.sleep(0.05)
        raise SystemExit("nats-server did not start")

    def varz(self) -> dict:
        with urlopen(f"http://{HOST}:{self.monitor}/varz", timeout=2) as answer:
            return json.load(answer)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


def member(relay: Relay, uuid: str, group: str = "BENCH",
           sock: socket.socket | None = None) -> tuple[socket.socket, bytes, tuple]:  # fmt: skip
    """A socket (new, or ``sock``) registered at ``relay``: (socket, relay key, data address,
    NAT port)."""
    if sock is None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        sock.bind((HOST, 0))
    joined = login(sock, relay, group)
    key, data = joined.key, (HOST, joined.port)
    sock.sendto(protocol.regist(key, uuid), data)
    while True:
        reply = protocol.decode_header(sock.recv(2048))
        if reply.command == Command.REGIST:
            break
    assert reply.reply == Reply.OK, reply
    # as an original client: an ALIVE proves the member receives (a relay sends a new member
    # nothing before one) and asks for no rate limit
    sock.sendto(protocol.alive(key, uuid, reply.port, 0), data)
    return sock, key, (data, reply.port)




def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_of(pids: list[int]) -> np.ndarray:
    return np.array([cpu_seconds(pid) for pid in pids])


def nats_floor(url: str, count: int = 3000) -> tuple[float, float]:
    """p50/p99 (us) of one nats-py publish -> callback hop between two connections of one
    process: what any NATS message costs here, before the relay does anything."""
    import asyncio

    import nats

    async def run() -> list[int]:
        pub, sub = await nats.connect(url), await nats.connect(url)
        lat: list[int] = []

        async def arrived(msg) -> None:
            lat.append(time.perf_counter_ns() - int(msg.data))

        await sub.subscribe("bench.floor", cb=arrived)
        await sub.flush()
        for _ in range(count):
            await pub.publish("bench.floor", str(time.perf_counter_ns()).encode())
            await asyncio.sleep(0.0005)
        await asyncio.sleep(0.5)
        await pub.close()
        await sub.close()
        return lat

    p50, p99 = np.percentile(np.array(asyncio.run(run())) / 1000.0, [50, 99])
    return float(p50), float(p99)


def drain(sock: socket.socket) -> None:
    sock.setblocking(False)
    try:
        while True:
            sock.recv(2048)
    except OSError:
        pass
    sock.settimeout(0.5)


def load_cpu() -> float:
    """CPU seconds of this process (the feeder) and its ended children (the receivers)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


Step = tuple[float, float, np.ndarray, float]  #: rate asked, achieved, CPU of pids, of the load


def ramp(name: str, rx: socket.socket, tx: socket.socket, dest, pkts, pids: list[int],
         rates, seconds: float, nats: Nats) -> list[Step]:  # fmt: skip
    """Offer each rate in turn until the receiver no longer gets (nearly) all of it, or gets
    it late. The steps kept up with: (rate asked, rate achieved, CPU per datagram of each of
    ``pids``, of the load). Each step is tried twice: a step can meet a burst of other work."""
    kept = []
    for rate in rates:
        count = int(rate * seconds)
        for _ in range(2):
            before, cpu0, load0 = nats.varz(), cpu_of(pids), load_cpu()
            achieved, got, lag = carried(rx, dest, pkts, rate, count)
            after, cpu1, load1 = nats.varz(), cpu_of(pids), load_cpu()
            kept_up = got / count >= LOSSLESS and lag <= MAX_LAG
            if kept_up:
                break
            drain(rx)
        drain(tx)  # (a relay echoes a member's datagrams to it)
        line = (f"  {name:5s} {achieved:9.0f}/s offered: {got / count:6.1%} received, last "
                f"{lag * 1e3:6.1f} ms after the feed")  # fmt: skip
        if name == "pair":
            ins = after["in_bytes"] - before["in_bytes"]
            outs = after["out_bytes"] - before["out_bytes"]
            msgs = after["in_msgs"] - before["in_msgs"]
            line += (f", NATS in {ins / count:5.0f} B, out {outs / count:5.0f} B per datagram, "
                     f"{count / max(msgs, 1):5.1f} datagrams per NATS message")  # fmt: skip
        print(line, flush=True)
        if not kept_up:
            break
        kept.append((rate, achieved, (cpu1 - cpu0) / count, (load1 - load0) / count))
    return kept


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter steps")
    parser.add_argument("--engine", default="c", choices=("c", "python"))
    parser.add_argument("--cluster-engine", default="auto", choices=("auto", "c", "python"),
                        help="what carries datagrams between the nodes")
    parser.add_argument("--load-nice", type=int, default=LOAD_NICE, metavar="N",
                        help="the feeder's and receiver's niceness (0: as the relays)")
    parser.add_argument("--nats-procs", type=int, default=1, metavar="N",
                        help="GOMAXPROCS of nats-server (0: Go's default, one per core); "
                        "default 1: it shares the 2 cores with both nodes and the load")
    args = parser.parse_args()
    fine_timer_slack()
    seconds = 1.0 if args.quick else 2.0
    folder = tempfile.mkdtemp(prefix="bench-cluster-")
    nats = Nats(folder, args.nats_procs)
    alone = Relay(args.engine)
    link = ["--cluster-engine", args.cluster_engine]
    node_a = Relay(args.engine, ["--cluster", nats.url, "--node-name", "a", *link])
    node_b = Relay(args.engine, ["--cluster", nats.url, "--node-name", "b", *link])
    floor: Floor | None = None
    try:
        # pair: the sender at node a, the timed member at node b (two more join later)
        tx_pair, key_pair, (data_pair, nat_pair) = member(node_a, f"{1:036d}")
        rx_pair = [member(node_b, f"{2:036d}")[0]]
        # alone: a sender, and the same receiving socket, at one relay (the delay runs feed
        # both set-ups in alternating turns to that one receiver)
        tx_alone, key_alone, (data_alone, nat_alone) = member(alone, f"{1:036d}")
        rx_alone = member(alone, f"{2:036d}", sock=rx_pair[0])[0]
        time.sleep(0.5)  # node b's subscription to the group's subject
        pkts_alone = Datagrams(packets(key_alone, f"{1:036d}".encode(), nat_alone))
        pkts_pair = Datagrams(packets(key_pair, f"{1:036d}".encode(), nat_pair))

        floor = Floor(rx_pair[0].getsockname(), nats.port)
        if args.load_nice:  # after every process of the set-ups has started (they inherit it)
            os.nice(args.load_nice)

        rates = (10e3, 25e3, 50e3, 75e3, 100e3, 115e3, 130e3, 150e3, 175e3, 200e3)
        pair_pids = [node_a.proc.pid, node_b.proc.pid, nats.proc.pid]
        pair = ramp("pair", rx_pair[0], tx_pair, data_pair, pkts_pair, pair_pids, rates, seconds,
                    nats)  # fmt: skip
        if not pair:
            raise SystemExit("node b got too little even at the lowest rate")
        lone = ramp("alone", rx_alone, tx_alone, data_alone, pkts_alone, [alone.proc.pid], rates,
                    seconds, nats)  # fmt: skip
        asked, best, cpu_parts, load_cpu_pair = pair[-1]
        cpu_pair = float(cpu_parts.sum())
        best_alone = lone[-1][1] if lone else 0.0
        # CPU per datagram of one relay at the pair's best rate, or at its own when lower
        same = [row for row in lone if row[0] == asked] or lone[-1:]
        cpu_alone_at = same[0][1] if same else float("nan")
        cpu_alone = float(same[0][2].sum()) if same else float("nan")
        half = best / 2
        drain(rx_alone)
        drain(rx_pair[0])
        delays = {}  # rate -> (alone, pair, one forwarder, three in series, the
        # minimal NATS path: p50/p99 each)
        turns = [(data_alone, pkts_alone), (data_pair, pkts_pair), (floor.one, pkts_alone),
                 (floor.three, pkts_alone), (floor.nats, pkts_alone)]  # fmt: skip
        # half the pair's rate (the issue's), half one relay's (both well within what they
        # carry), and a light load
        rows = {half: f"half the pair's {best:.0f}/s", best_alone / 2: f"half one relay's "
                f"{best_alone:.0f}/s", LIGHT: "8 full groups"}  # fmt: skip
        added = {}  # rate -> added p99 of the pair, of three forwarders (median of the runs)
        for rate in rows:
            runs = []  # each alternating 0.2 s turns, the median of the runs
            for _ in range(REPEATS):
                runs.append(measure_interleaved(rx_pair[0], turns, rate, DELAY_COUNT))
                drain(rx_pair[0])
            delays[rate] = np.median(np.array(runs), axis=0)  # (set-up, p50|p99)
            added[rate] = np.median([(r[1][1] - r[0][1], r[3][1] - r[2][1], r[4][1] - r[2][1])
                                     for r in runs], axis=0)  # fmt: skip
        # bytes through NATS with three members at node b: still one copy per remote node
        rx_pair += [member(node_b, f"{i:036d}")[0] for i in (3, 4)]
        time.sleep(0.3)
        count = int(min(half, 25e3) * seconds)
        before = nats.varz()
        carried(rx_pair[0], data_pair, pkts_pair, min(half, 25e3), count)
        after = nats.varz()
        in_b = (after["in_bytes"] - before["in_bytes"]) / count
        out_b = (after["out_bytes"] - before["out_bytes"]) / count
        stats_a = node_a.stats()["cluster"]
        hop = nats_floor(nats.url)
        wake = wake_cost()
        print()
        procs = args.nats_procs or "Go's default"
        print(f"engine {args.engine}, data between nodes by {stats_a.get('data', 'python')} "
              "(c: the NATS C client), 504-byte TRANSFERs, loopback, 2 cores shared by every "
              f"process of the run, nats-server with GOMAXPROCS={procs}, the load at nice "
              f"{args.load_nice}")  # fmt: skip
        print(f"carried node a -> node b:   {best:9.0f} datagrams/s  (target >= 100000); one "
              f"relay alone: {best_alone:.0f}/s")  # fmt: skip
        print(f"delay (us, feeder send -> the member's socket; added = pair p99 - alone p99, "
              f"median of {REPEATS} runs of alternating 0.2 s turns; target < 1000 at half the "
              "pair's rate):")  # fmt: skip
        for rate, label in rows.items():
            (a50, a99), (p50, p99), (o50, o99), (t50, t99), (n50, n99) = delays[rate]
            print(f"  {rate:7.0f}/s ({label}): alone p50 {a50:7.1f} p99 {a99:7.1f}; pair p50 "
                  f"{p50:7.1f} p99 {p99:7.1f}; added p99 {added[rate][0]:7.1f}")  # fmt: skip
            print(f"  {'':7s}   floor: one forwarder p50 {o50:7.1f} p99 {o99:7.1f}; three in "
                  f"series p50 {t50:7.1f} p99 {t99:7.1f}; "
                  f"added p99 {added[rate][1]:7.1f}")  # fmt: skip
            print(f"  {'':7s}   minimal NATS path: p50 {n50:7.1f} p99 {n99:7.1f}; added p99 "
                  f"{added[rate][2]:7.1f}")  # fmt: skip
        pair_added, floor_added, nats_added = added[half]
        verdict = "met" if pair_added < TARGET_ADDED_US else "not met"
        if half > 0.8 * best_alone:  # then one relay's own queueing makes its p99
            verdict += (f" (but one relay alone runs at {half / best_alone:.0%} of what it "
                        "carries here, so its p99 is its own queueing)")  # fmt: skip
        print(f"added p99 at half the pair's rate: {pair_added:.0f} us, target {verdict}; "
              f"three minimal forwarders add {floor_added:.0f} us here ("
              + ("below the target: the rest is the nodes' and NATS's" if floor_added <
                 TARGET_ADDED_US else "over the target: in this run no path through three "
                 "processes could meet it") + f"), the minimal NATS path {nats_added:.0f} us ("
              + ("below" if nats_added < TARGET_ADDED_US else "over") + " the target)")
        print(f"CPU per datagram: pair {cpu_pair * 1e6:5.1f} us at {best:.0f}/s (both nodes and "
              f"nats-server), i.e. about {2 / max(cpu_pair, 1e-9):.0f} datagrams/s on 2 idle "
              f"cores; one relay {cpu_alone * 1e6:5.1f} us at {cpu_alone_at:.0f}/s (one "
              "thread serves a group)")  # fmt: skip
        print("  of which node a {:.1f} us, node b {:.1f} us, nats-server {:.1f} us".format(
              *(cpu_parts * 1e6)))  # fmt: skip
        print(f"  and the load (feeder, receiver) {load_cpu_pair * 1e6:.1f} us: at {best:.0f}/s "
              f"{(cpu_pair + load_cpu_pair) * best:.2f} of the 2 cores in all")  # fmt: skip
        print(f"one nats-py hop:            p50 {hop[0]:7.1f} us  p99 {hop[1]:7.1f} us "
              "(publish -> callback, no relay)")  # fmt: skip
        print(f"one timer wake-up costs     {wake:7.1f} us of CPU here (a thread sleeping "
              "100 us at a time)")  # fmt: skip
        print(f"NATS bytes per datagram:    in {in_b:.0f}, out {out_b:.0f} (504-byte datagram; "
              f"3 members at the one remote node: {out_b / 504:.2f} copies)")  # fmt: skip
        per_message = stats_a["datagrams_out"] / max(stats_a["messages_out"], 1)
        print(f"datagrams per NATS message: {per_message:.1f} (whole run, node a)")
    finally:
        for relay in (alone, node_a, node_b):
            relay.close()
        if floor is not None:
            floor.close()
        nats.close()
        shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
