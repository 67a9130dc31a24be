"""Many busy groups against one: what a relay and a node pair cost per datagram.

``bench_cluster.py`` sends one group's datagrams: at high rates a data-port thread then
receives dozens per wake-up and node a packs them into one NATS message. A community's
traffic is many groups, each of 21 members at 30 fps (630 datagrams/s): each group's thread
wakes for a datagram or two, and each of them becomes a NATS message of its own. Here the
same total rate goes once to one group and once spread over ``--groups`` groups (datagram i
to group i mod N, from one C feeder waking every 100 us), for one relay alone and for a
node pair (senders at node a, receivers at node b). Printed: the rate the feeder achieved,
the CPU per datagram of each process and the cores they took, and for the pair the share
of the datagrams node b got from NATS.

Members are spread over 127.x.y.1 addresses (a relay lets one address open only a few
groups); receivers do not read (their queues drop once full, which costs the relay what
delivery does). The load runs at nice 10, as in bench_cluster.py.

Usage: python benchmarks/bench_cluster_groups.py [--groups N] [--per-group R] [--seconds S]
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
from batched_load import Datagrams, feed  # noqa: E402
from bench_cluster import LOAD_NICE, Nats, cpu_of, member  # noqa: E402
from bench_relay import Relay, fine_timer_slack, packets  # noqa: E402

from rinions.net import codec as protocol  # noqa: E402

FULL_GROUP = 630.0  #: datagrams/s of a full group: 21 members at 30 fps

Setup = tuple[list[tuple[str, int]], Datagrams]  #: (each group's data address, datagrams)


class Groups:
    """``count`` groups, each with a receiver at ``at_receiver`` and a sender at ``at_sender``
    (the same relay, or node b and node a); their sockets are kept until :meth:`close`."""

    def __init__(self, at_sender: Relay, at_receiver: Relay, count: int, tag: str,
                 net: int) -> None:  # fmt: skip
        self.socks: list[socket.socket] = []
        dests, pkts = [], []
        for g in range(count):
            name, block = f"{tag}{g}", 1 + g // 4
            member(at_receiver, f"{g + 5000:036d}", name, self._sock(f"127.{net}.{block}.1"))
            opener = None
            if at_sender is not at_receiver:  # the group is not open at node a yet
                opener = member(at_sender, f"{g + 9000:036d}", name,
                                self._sock(f"127.{net + 1}.{block}.1"))  # fmt: skip
            _, key, (data, nat) = member(at_sender, f"{g + 10:036d}", name,
                                         self._sock("127.0.0.1"))  # fmt: skip
            if opener is not None:  # leaves: the sender and the receiver remain
                sock, okey, (odata, onat) = opener
                sock.sendto(protocol.logout(okey, f"{g + 9000:036d}", onat), odata)
            dests.append(data)
            pkts.append(packets(key, f"{g + 10:036d}".encode(), nat)[0])
        self.dests, self.pkts = dests, Datagrams(pkts)
        self.first = ([dests[0]], Datagrams(pkts[:1]))

    def _sock(self, host: str) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((host, 0))
        self.socks.append(sock)
        return sock

    def close(self) -> None:
        for sock in self.socks:
            sock.close()


def run(dests: list[tuple[str, int]], pkts: Datagrams, rate: float, count: int,
        pids: list[int]) -> tuple[float, np.ndarray, float]:  # fmt: skip
    """Feed ``count`` datagrams: (achieved rate, CPU per datagram of each pid, cores)."""
    before, started = cpu_of(pids), time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        achieved = feed(tx, dests, pkts, rate, count)
    time.sleep(0.3)  # what is queued is forwarded
    used = cpu_of(pids) - before
    return achieved, used / count, float(used.sum()) / (time.monotonic() - started)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--groups", type=int, default=50)
    parser.add_argument("--per-group", type=float, default=FULL_GROUP, metavar="R")
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    fine_timer_slack()
    ports = args.groups + 20
    nats = Nats(tempfile.mkdtemp(prefix="bench-groups-"), 1)
    alone = Relay("c", low=20000, ports=ports)
    node_a = Relay("c", ["--cluster", nats.url, "--node-name", "a"], low=21000, ports=ports)
    node_b = Relay("c", ["--cluster", nats.url, "--node-name", "b"], low=22000, ports=ports)
    made: list[Groups] = []
    try:
        made.append(Groups(alone, alone, args.groups, "ALONE", 10))
        made.append(Groups(node_a, node_b, args.groups, "PAIR", 20))
        time.sleep(1.0)  # node b's subscriptions
        os.nice(LOAD_NICE)
        rate = args.groups * args.per_group
        count = int(rate * args.seconds)
        pair_pids = [node_a.proc.pid, node_b.proc.pid, nats.proc.pid]
        print(f"{args.groups} groups of {args.per_group:.0f} datagrams/s against one group at "
              f"the same {rate:.0f}/s, 504-byte TRANSFERs, C engine, 2 cores shared by every "
              "process (nats-server with GOMAXPROCS=1, the load at nice 10):")  # fmt: skip
        rows = []
        for label, groups, pids in (("one relay", made[0], [alone.proc.pid]),
                                    ("node pair", made[1], pair_pids)):  # fmt: skip
            for spread in (False, True):
                dests, pkts = (groups.dests, groups.pkts) if spread else groups.first
                crossed = node_b.stats()["cluster"]["datagrams_in"] if label == "node pair" else 0
                achieved, per, cores = run(dests, pkts, rate, count, pids)
                plural = "s" if spread else " "
                line = (f"  {label}, {len(dests):3d} group{plural}: fed {achieved:8.0f}/s, CPU "
                        f"per datagram {per.sum() * 1e6:5.1f} us")  # fmt: skip
                if label == "node pair":
                    crossed = node_b.stats()["cluster"]["datagrams_in"] - crossed
                    line += (" (node a {:.1f}, node b {:.1f}, NATS {:.1f})".format(*(per * 1e6))
                             + f", {cores:.2f} cores, node b got {crossed / count:.1%}")
                else:
                    line += f", {cores:.2f} cores"
                print(line, flush=True)
                rows.append(per.sum())
        print(f"many groups / one group, CPU per datagram: one relay {rows[1] / rows[0]:.2f}, "
              f"node pair {rows[3] / rows[2]:.2f}; many groups, pair / one relay "
              f"{rows[3] / rows[1]:.2f}")  # fmt: skip
        print(f"so 2 idle cores carry about {2 / rows[1]:.0f}/s through one relay and "
              f"{2 / rows[3]:.0f}/s across a node pair ({2 / rows[3] / args.per_group:.0f} "
              "groups of this rate), the load aside")  # fmt: skip
    finally:
        for relay in (alone, node_a, node_b):
            relay.close()
        for groups in made:
            groups.close()
        nats.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
