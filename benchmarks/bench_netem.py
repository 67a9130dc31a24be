"""How faithfully ``rinions netem`` applies what it is told: configured vs measured delay,
jitter, loss and reordering for the network conditions of issue 17, on loopback.

The proxy runs as a real ``rinions netem`` process. A probe sender in this process sends
stamped datagrams (sequence number, 300 bytes, like a TRANSFER) at ``--pps`` through it to
a receiver here, which stamps each arrival (CLOCK_MONOTONIC is system-wide, so the stamps
compare across processes). Only the up direction is impaired and measured.

Two references per figure:

* **configured**: what the options say (delay = mean, jitter = standard deviation).
* **model**: the same seeded model replayed offline on the same send times
  (:func:`rinions.net.netem.models.replay`): exactly which datagrams it loses and when it
  sends each one. ``measured - model`` per datagram is the proxy's own timing error.

Each condition runs twice: with ``--jitter-reorders`` (delays drawn alone: the configured
distribution is by definition what should come out, so measured vs configured is the
proxy's accuracy, the issue's "within 10%" target), and with the default order-kept
jitter (a datagram never overtakes the one ahead), whose delays are shaped by the queue
and are compared against the model. The reorder fraction (datagrams arriving after one
sent later, RFC 4737) is read from the order-kept run, where only ``--reorder`` reorders.

A later step adds the end-to-end rows (sender's frame -> receiver's shared memory, stalls,
motion error, largest jump, ``--playout off|auto``): :data:`CONDITIONS` and
:func:`start_netem` are shared for that.

    python benchmarks/bench_netem.py [--seconds 30] [--pps 100] [--kept-pps 30] [--seed 1]
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rinions.net.netem.command import OPTIONS
from rinions.net.netem.models import LinkConfig, replay
from rinions.net.netem.proxy import link_seed

ROOT = Path(__file__).resolve().parents[1]
SIZE = 300
_STAMP = struct.Struct("!I")


@dataclass(frozen=True)
class Condition:
    name: str
    link: dict  #: LinkConfig fields
    note: str = ""


#: The conditions of issue 17. The Wi-Fi row uses the Pareto jitter (a long tail of late
#: datagrams, none early by more than 0.77 x jitter): a normal 20 +- 15 ms would be cut at
#: 0 ms one datagram in eleven, which is not what the row means.
CONDITIONS: tuple[Condition, ...] = (
    Condition("LAN", {}),
    Condition("same continent 40+-5", {"delay_ms": 40, "jitter_ms": 5}),
    Condition("intercontinental 150+-30, 1% loss",
              {"delay_ms": 150, "jitter_ms": 30, "loss": 0.01}),
    Condition("home Wi-Fi 20+-15, 3% bursty loss, 1% reorder",
              {"delay_ms": 20, "jitter_ms": 15, "jitter_dist": "pareto", "loss": 0.03,
               "loss_burst": 3, "reorder": 0.01}, "pareto jitter, loss bursts of 3"),
)  # fmt: skip


def netem_args(link: dict) -> list[str]:
    """Command-line options of ``rinions netem`` for LinkConfig fields."""
    out: list[str] = []
    for name, value in link.items():
        flag = OPTIONS[name][0]
        if isinstance(value, bool):
            if value:
                out.append(flag)
        else:
            out += [flag, str(value)]
    return out


def start_netem(to: tuple[str, int], link: dict, seed: int, *extra: str,
                direction: str = "") -> tuple[subprocess.Popen, int]:  # fmt: skip
    """A ``rinions netem`` process in front of ``to``; returns it and its listening port.
    ``direction`` "up"/"down" applies ``link`` to that direction only."""
    opts = netem_args(link)
    if direction:
        opts = [f"--{direction}-{o[2:]}" if o.startswith("--") else o for o in opts]
    proc = subprocess.Popen(
        [sys.executable, "-m", "rinions", "netem", "--listen", "127.0.0.1:0",
         "--to", f"{to[0]}:{to[1]}", "--seed", str(seed), *opts, *extra],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    first = proc.stderr.readline()
    match = re.search(r":(\d+) -> ", first)
    if match is None:
        proc.kill()
        raise SystemExit(f"rinions netem did not start: {first}{proc.stderr.read()}")
    return proc, int(match.group(1))


def stop_netem(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    _, rest = proc.communicate(timeout=15)
    return rest


def probe(link: dict, seconds: float, pps: float, seed: int, free: bool) -> dict:
    """Send stamped datagrams through a proxy; send and arrival times per sequence number."""
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    receiver.settimeout(0.2)
    extra = ("--jitter-reorders",) if free else ()
    proc, port = start_netem(receiver.getsockname(), link, seed, *extra, direction="up")
    arrivals: list[tuple[int, float]] = []
    done = threading.Event()

    def receive() -> None:
        while not done.is_set():
            try:
                data = receiver.recv(2048)
            except socket.timeout:
                continue
            arrivals.append((_STAMP.unpack_from(data)[0], time.monotonic()))

    thread = threading.Thread(target=receive, daemon=True)
    thread.start()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n = int(seconds * pps)
    sent = np.zeros(n)
    payload = bytearray(SIZE)
    start = time.monotonic() + 0.2
    for i in range(n):
        due = start + i / pps
        while (wait := due - time.monotonic()) > 0:
            time.sleep(wait)
        _STAMP.pack_into(payload, 0, i)
        sent[i] = time.monotonic()
        sender.sendto(payload, ("127.0.0.1", port))
    time.sleep(1.0 + link.get("delay_ms", 0) / 1000 * 3 + link.get("jitter_ms", 0) / 100)
    done.set()
    thread.join()
    stats = stop_netem(proc)
    sender.close()
    receiver.close()
    return {"sent": sent, "arrivals": arrivals, "stats": stats}


def figures(link: dict, run: dict, seed: int, free: bool) -> dict:
    sent, arrivals = run["sent"], run["arrivals"]
    config = LinkConfig(**link, jitter_reorders=free)
    model_events, model_stats = replay(
        config, [(float(t), _STAMP.pack(i) + bytes(SIZE - 4)) for i, t in enumerate(sent)],
        link_seed(seed, 0, "up"),
    )  # fmt: skip
    model_send: dict[int, float] = {}
    for t, data in model_events:
        model_send.setdefault(_STAMP.unpack_from(data)[0], t)
    first: dict[int, float] = {}
    order = []
    for seq, t in arrivals:
        if seq not in first:
            first[seq] = t
            order.append(seq)
    seqs = np.array(sorted(first))
    delay = np.array([first[s] - sent[s] for s in seqs]) * 1000
    common = [s for s in seqs if s in model_send]
    error = np.array([first[s] - model_send[s] for s in common]) * 1000
    highest, late = -1, 0
    for seq in order:
        late += seq < highest
        highest = max(highest, seq)
    lost = np.ones(len(sent), bool)
    lost[seqs] = False
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate(([0], lost.astype(np.int8), [0])))))
    bursts = runs[::2]
    return {
        "mean": float(delay.mean()), "sd": float(delay.std()),
        "model_mean": float(np.mean([model_send[s] - sent[s] for s in common]) * 1000),
        "model_sd": float(np.std([model_send[s] - sent[s] for s in common]) * 1000),
        "loss": float(lost.mean()), "model_loss": model_stats.lost / max(model_stats.received, 1),
        "burst": float(bursts.mean()) if len(bursts) else 0.0,
        "reorder": late / max(len(order), 1),
        "err_p50": float(np.percentile(np.abs(error), 50)),
        "err_p99": float(np.percentile(np.abs(error), 99)),
        "n": len(sent),
    }  # fmt: skip


def _within(measured: float, configured: float, floor: float = 10.0) -> bool:
    """Within 10% of the configured value, or 1 ms for values below 10 ms (LAN: a
    tenth of 0 ms is no tolerance at all)."""
    return abs(measured - configured) <= 0.10 * max(abs(configured), floor)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="per run (default 30)")
    parser.add_argument(
        "--pps",
        type=float,
        default=100.0,
        help="probe datagrams per second, --jitter-reorders runs (default 100)",
    )
    parser.add_argument(
        "--kept-pps",
        type=float,
        default=30.0,
        help="the same for the order-kept runs (default 30: one sender's "
        "frame rate, whose spacing shapes the delays)",
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--only", help="run the conditions whose name contains this")
    parser.add_argument("--e2e-only", action="store_true", help="only the end-to-end rows")
    parser.add_argument(
        "--playout",
        default="off,auto",
        help="receiver --playout values, comma-separated (default off,auto)",
    )
    parser.add_argument(
        "--e2e-seconds",
        type=float,
        default=30.0,
        help="end-to-end run per condition (0: skip; default 30)",
    )
    args = parser.parse_args()
    if args.e2e_only:
        end_to_end(args)
        return
    print(
        f"rinions netem accuracy on loopback: {args.pps:g} ('free') and {args.kept_pps:g} "
        f"('kept') datagrams/s of {SIZE} bytes, {args.seconds:g} s per run, seed {args.seed}, "
        f"load {os.getloadavg()[0]:.2f}"
    )
    print(
        "  delay and sd in ms (configured / measured); loss and reorder in % "
        "(configured / model / measured); error = |measured - model| per datagram, ms"
    )
    head = (
        f"  {'condition':46} {'order':5} {'delay':>13} {'sd':>11} {'loss %':>15} "
        f"{'burst':>9} {'reorder %':>10} {'err p50/p99':>12}  within 10%"
    )
    print(head)
    verdicts = []
    for cond in CONDITIONS:
        if args.only and args.only not in cond.name:
            continue
        for free in (True, False):
            pps = args.pps if free else args.kept_pps
            run = probe(cond.link, args.seconds, pps, args.seed, free)
            f = figures(cond.link, run, args.seed, free)
            d, j = cond.link.get("delay_ms", 0.0), cond.link.get("jitter_ms", 0.0)
            loss, burst = cond.link.get("loss", 0.0), cond.link.get("loss_burst", 0.0)
            reorder = cond.link.get("reorder", 0.0)
            if free:  # the configured distribution is what should come out
                checks = {"delay": _within(f["mean"], d), "sd": _within(f["sd"], j),
                          "loss": f["loss"] == f["model_loss"]}  # fmt: skip
            else:  # the queue shapes the delays: compare with the model
                checks = {"delay": _within(f["mean"], f["model_mean"]),
                          "sd": _within(f["sd"], f["model_sd"]),
                          "loss": f["loss"] == f["model_loss"]}  # fmt: skip
            verdict = ", ".join(k for k, ok in checks.items() if not ok)
            verdicts.append(not verdict)
            ref_d, ref_j = (d, j) if free else (f["model_mean"], f["model_sd"])
            print(f"  {cond.name:46} {'free' if free else 'kept':5} "
                  f"{ref_d:6.1f}/{f['mean']:6.1f} {ref_j:5.1f}/{f['sd']:5.1f} "
                  f"{100 * loss:3.1f}/{100 * f['model_loss']:4.2f}/{100 * f['loss']:4.2f} "
                  f"{burst:3.1f}/{f['burst']:4.2f} "
                  f"{100 * reorder:3.1f}/{100 * f['reorder']:5.2f} "
                  f"{f['err_p50']:5.2f}/{f['err_p99']:5.2f}  "
                  f"{'yes' if not verdict else 'NO: ' + verdict}", flush=True)  # fmt: skip
    print(
        "  'free': --jitter-reorders, measured vs configured; 'kept': the default (order "
        "kept), measured vs the model; loss: measured = model, datagram by datagram"
    )
    print(f"  target (proxy within 10%): {'met' if all(verdicts) else 'NOT met'}")
    if args.e2e_seconds > 0:
        end_to_end(args)


def _free_range(count: int) -> tuple[int, int]:
    for base in range(47200, 60000, count):
        socks = []
        try:
            for port in range(base, base + count):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(sock)
                sock.bind(("127.0.0.1", port))
        except OSError:
            continue
        finally:
            for sock in socks:
                sock.close()
        return base, base + count - 1
    raise SystemExit("no free UDP port range for the relay")


def end_to_end(args: argparse.Namespace) -> None:
    """Sender behind the proxy -> relay -> receiver's shared memory (benchmarks/netem_e2e.py),
    each condition with every --playout value side by side, and the issue's targets."""
    import netem_e2e

    print(
        f"end to end: sender ({netem_e2e.FPS:g} fps, turning {netem_e2e.SPEED_DEG:g} deg/s) "
        f"behind rinions netem -> relay -> receiver's shared memory, {args.e2e_seconds:g} s "
        f"per row, load {os.getloadavg()[0]:.2f}"
    )
    print(
        f"  {'condition':46} {'playout':7} {'p50 ms':>7} {'p99 ms':>7} {'stalls/min':>10} "
        f"{'error deg':>9} {'jump deg':>8} {'own step':>8} {'rx jit95':>8} {'rx po':>6} "
        f"{'shown':>11}"
    )
    period_ms = 1000 / netem_e2e.FPS
    verdicts: list[str] = []
    for cond in CONDITIONS:
        if args.only and args.only not in cond.name:
            continue
        rows = {}
        for playout in args.playout.split(","):
            f = netem_e2e.run(start_netem, cond.link, args.e2e_seconds, args.seed,
                              _free_range(20), playout)  # fmt: skip
            rows[playout] = f
            print(f"  {cond.name:46} {playout:7} {f['p50']:7.1f} {f['p99']:7.1f} "
                  f"{f['stalls_min']:10.1f} {f['error']:9.2f} {f['jump']:8.1f} "
                  f"{f['own_step']:8.1f} {f.get('rx_jitter_p95', np.nan):8.1f} "
                  f"{f.get('rx_playout', np.nan):6.1f} "
                  f"{f.get('shown', 0):5d}/{f.get('sent', 0):<5d}", flush=True)  # fmt: skip
        off, auto = rows.get("off"), rows.get("auto")
        if auto is None:
            continue
        checks = {
            "jump": auto["jump"] <= auto["own_step"] + 2.0,
            "playout<=jit95+period": auto["rx_playout"] <= auto["rx_jitter_p95"] + period_ms,
        }
        if off is not None and ("intercontinental" in cond.name or "Wi-Fi" in cond.name):
            checks["stalls 10x fewer"] = auto["stalls_min"] * 10 <= max(off["stalls_min"], 0.0)
        if cond.name == "LAN":
            checks["LAN p99 < 2 ms"] = auto["p99"] < 2.0
        failed = [k for k, ok in checks.items() if not ok]
        verdicts += failed
        print(
            f"    targets ({', '.join(checks)}): "
            f"{'met' if not failed else 'NOT met: ' + ', '.join(failed)}",
            flush=True,
        )
        if "jump" in failed:
            a, b, at = auto["jump_where"]
            print(f"    largest jump: shown frame {a:.1f} -> {b:.1f}, {at:.2f} s after the "
                  f"sender's first frame; the sender's longest pause between two sends "
                  f"{auto['sender_gap_ms']:.0f} ms")  # fmt: skip
    if verdicts:
        print(f"  end-to-end targets NOT met: {', '.join(verdicts)}")


if __name__ == "__main__":
    main()
