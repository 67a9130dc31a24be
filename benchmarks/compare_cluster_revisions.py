"""Two revisions' relay node pairs side by side, under the same machine noise.

``bench_cluster.py`` measures one revision; run twice, the machine has changed in between
(on this VM a run's delays differ by a factor of two from an hour earlier). Here one NATS
server joins four nodes: a pair from an old checkout (with its own Python) and a pair from
this one, each pair sharing a group; one relay alone of this checkout is the floor. The
feeder sends in alternating 0.2 s turns to the three set-ups and one receiver, so bursts of
other work hit all alike. Printed for each rate: delay p50/p99 (feeder send -> the member's
socket) of each set-up, median of ``--runs``, and new/old ratios; then CPU per datagram of
each pair's nodes (and NATS) at ``--cpu-rate``, in alternating rounds, with the share
received.

    python -m venv --system-site-packages /tmp/venv-old
    git worktree add /tmp/old-main <revision>
    (cd /tmp/old-main && /tmp/venv-old/bin/pip install --no-build-isolation -e .)
    python benchmarks/compare_cluster_revisions.py --old /tmp/old-main \\
        --old-python /tmp/venv-old/bin/python

Or one checkout with two settings: ``--new-options '--cluster-batch-us 150'`` (no ``--old``).
``--local-members N`` adds N members at each node a, as in a group spread over nodes: node a
then sends each datagram to them too, and the delay to node b tells whether those sends
hold the other nodes' copy back.

Needs what bench_cluster.py needs (nats-server; the NATS C client for the C link).
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batched_load import Datagrams, carried, measure_interleaved  # noqa: E402
from bench_cluster import LOAD_NICE, Nats, cpu_of, drain, member  # noqa: E402
from bench_relay import ROOT, Relay, fine_timer_slack, packets  # noqa: E402

DELAY_COUNT = 20000  #: datagrams per set-up and run


#: members that only receive stay registered however long the runs take (at 1000/s, seven
#: runs of three set-ups outlast the default 600 s)
LONG_RUN = ["--registrant-timeout", "86400"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", type=Path, default=ROOT,
                        help="the old checkout (default: this one, to compare options)")
    parser.add_argument("--old-options", default="", metavar="OPTIONS",
                        help="relay options of the old pair, e.g. '--cluster-batch-us 150'")
    parser.add_argument("--new-options", default="", metavar="OPTIONS",
                        help="relay options of the new pair")
    parser.add_argument("--old-python", default=sys.executable,
                        help="a Python with the old checkout installed")  # fmt: skip
    parser.add_argument("--rates", type=float, nargs="+", default=[5000.0, 20000.0, 37500.0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--cpu-rate", type=float, default=60000.0)
    parser.add_argument("--nats-procs", type=int, default=1, metavar="N")
    parser.add_argument("--local-members", type=int, default=0, metavar="N",
                        help="members at each pair's node a besides the sender: each datagram "
                        "also goes to them (their sockets are not read)")
    parser.add_argument("--load-nice", type=int, default=LOAD_NICE, metavar="N",
                        help="the feeder's and receiver's niceness (0: as the relays)")
    args = parser.parse_args()
    fine_timer_slack()
    nats = Nats(tempfile.mkdtemp(prefix="compare-cluster-"), args.nats_procs)
    low = 30000 + os.getpid() % 20000
    made: list[Relay] = []
    setups: dict[str, tuple] = {}  # name -> (destination, datagrams, pids)
    rx: socket.socket | None = None
    local: list[socket.socket] = []  # kept open: node a sends to them
    try:
        checkouts = {"old": (args.old_python, args.old.resolve(), args.old_options.split()),
                     "new": (sys.executable, ROOT, args.new_options.split())}  # fmt: skip
        for k, (name, (python, checkout, options)) in enumerate(checkouts.items()):
            options = [*LONG_RUN, *options]
            pair = [Relay("c", ["--cluster", nats.url, "--node-name", name + side, *options],
                          python=python, checkout=checkout, low=low + 100 * k + 50 * i,
                          ports=40) for i, side in enumerate("ab")]  # fmt: skip
            made += pair
            tx, key, (data, nat) = member(pair[0], f"{1:036d}", "P" + name.upper())
            rx = member(pair[1], f"{2:036d}", "P" + name.upper(), sock=rx)[0]
            local += [member(pair[0], f"{3 + i:036d}", "P" + name.upper())[0]
                      for i in range(args.local_members)]  # fmt: skip
            pids = [pair[0].proc.pid, pair[1].proc.pid, nats.proc.pid]
            setups[name] = (data, Datagrams(packets(key, f"{1:036d}".encode(), nat)), pids)
        alone = Relay("c", LONG_RUN, low=low + 250, ports=40)
        made.append(alone)
        tx, key, (data, nat) = member(alone, f"{1:036d}", "ALONE")
        member(alone, f"{2:036d}", "ALONE", sock=rx)
        setups["alone"] = (data, Datagrams(packets(key, f"{1:036d}".encode(), nat)),
                           [alone.proc.pid])
        assert rx is not None
        time.sleep(1.0)  # the nodes' subscriptions
        if args.load_nice:  # after the set-ups' processes started (they would inherit it)
            os.nice(args.load_nice)
        names = list(setups)
        turns = [(setups[n][0], setups[n][1]) for n in names]
        print(f"delay (us, feeder send -> the member's socket), median of {args.runs} runs of "
              f"alternating 0.2 s turns; old: {args.old}; {args.local_members} more members at "
              "each node a")  # fmt: skip
        for rate in args.rates:
            runs = []
            for _ in range(args.runs):
                runs.append(measure_interleaved(rx, turns, rate, DELAY_COUNT))
                drain(rx)
            med = dict(zip(names, np.median(np.array(runs), axis=0)))
            line = "  ".join(f"{n} p50 {med[n][0]:7.1f} p99 {med[n][1]:7.1f}" for n in names)
            ratio = med["new"] / med["old"]
            print(f"  {rate:8.0f}/s  {line}  new/old p50 {ratio[0]:.2f} p99 {ratio[1]:.2f}",
                  flush=True)  # fmt: skip
        count = int(args.cpu_rate * 2)
        rows: dict[str, list] = {"old": [], "new": []}
        for _ in range(4):
            for name in rows:
                data, pkts, pids = setups[name]
                before = cpu_of(pids)
                _, got, _ = carried(rx, data, pkts, args.cpu_rate, count)
                rows[name].append(((cpu_of(pids) - before) / count * 1e6, got / count))
                drain(rx)
        print(f"CPU per datagram at {args.cpu_rate:.0f}/s (us; node a, node b, nats-server), "
              "median of 4 alternating rounds, and the share received:")  # fmt: skip
        cpu = {n: np.median(np.array([r[0] for r in rows[n]]), axis=0) for n in rows}
        for name in rows:
            shares = ", ".join(f"{r[1]:.3f}" for r in rows[name])
            print(f"  {name}: {np.array2string(cpu[name], precision=2)}  received {shares}")
        print(f"  new/old: {np.array2string(cpu['new'] / cpu['old'], precision=2)}")
    finally:
        for node in made:
            node.close()
        for sock in local:
            sock.close()
        nats.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
