"""What open but quiet groups cost a relay: its CPU with none and with N idle groups.

A community's relay holds many groups whose members are logged in but send little (a lobby,
a break). Each group has a data-port thread (C engine); what it costs while nothing comes
is the wake-ups of those threads. The relay runs in its own process (``python -m
rinions.relay``); N groups are opened, each with one registered member that then stays
silent (members are spread over 127.0.x.1 addresses: a relay lets one address open only a
few groups). Printed: the relay's CPU, as a share of one core, over ``--seconds``, for no
group and for N groups, and per idle group.

Usage: python benchmarks/bench_idle_groups.py [--groups N] [--seconds S] [--engine c|python]
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_cluster import cpu_of, member  # noqa: E402
from bench_relay import Relay  # noqa: E402


def share_of_a_core(pid: int, seconds: float) -> float:
    before, started = cpu_of([pid])[0], time.monotonic()
    time.sleep(seconds)
    return (cpu_of([pid])[0] - before) / (time.monotonic() - started)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--groups", type=int, default=150)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--engine", default="c", choices=("c", "python"))
    args = parser.parse_args()
    relay = Relay(args.engine, low=20000, ports=args.groups + 50)  # one data port per group
    socks: list[socket.socket] = []
    try:
        time.sleep(1.0)
        empty = share_of_a_core(relay.proc.pid, args.seconds)
        for i in range(args.groups):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((f"127.0.{1 + i // 4}.1", 0))
            socks.append(member(relay, f"{i + 10:036d}", f"QUIET{i}", sock=sock)[0])
        time.sleep(2.0)  # past the groups' opening
        quiet = share_of_a_core(relay.proc.pid, args.seconds)
    finally:
        relay.close()
        for sock in socks:
            sock.close()
    print(f"engine {args.engine}, {args.groups} idle groups, {args.seconds:g} s each:")
    print(f"relay CPU, no group:        {100 * empty:6.2f} % of a core")
    print(f"relay CPU, {args.groups} idle groups: {100 * quiet:6.2f} % of a core "
          f"({100 * (quiet - empty) / args.groups:.3f} % per group)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
