"""``rinions netem``: the options, their checks, and the run until Ctrl-C / SIGTERM.

Every value is read as text and checked here, so a wrong one is a single line naming the
option (exit 2) rather than argparse's usage block; a port in use or a name that does not
resolve is a single line too (exit 1, from :class:`~rinions.net.netem.proxy.NetemError`).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from dataclasses import fields
from typing import Any

from rinions.errors import ConfigError
from rinions.net.netem.models import JITTER_DISTS, InvalidSetting, LinkConfig
from rinions.net.netem.proxy import Addr, NetemProxy

__all__ = ["add_arguments", "link_configs", "parse_address", "run"]

DEFAULT_LISTEN_HOST = "127.0.0.1"
DEFAULT_RELAY_PORT = 8200

DESCRIPTION = """\
A UDP impairment proxy to rehearse a distant connection on one machine: clients send to
--listen, the proxy forwards to --to and back, adding delay, jitter, loss, reordering,
duplication and a rate cap. Put it in front of a relay's login port and point a client at
it: the relay's LOGIN reply is rewritten to name a data port of the proxy's own, so the
client's REGIST, frames and keep-alives and the relay's forwarded frames all pass through
it, with the client unchanged. Each client address gets its own path (like a NAT).

"up" is client -> --to, "down" is back. Every option applies to both directions unless
--up-OPTION or --down-OPTION overrides it for one.

models (in this order):
  loss       --loss F is the long-run fraction lost. Alone, each datagram is lost
             independently. With --loss-burst B, the simple Gilbert-Elliott model (loss 0
             in Good, 1 in Bad, one step per datagram): Good->Bad with p, Bad->Good with
             r = 1/B; loss bursts are then geometric with mean B, and p = F*r/(1-F).
             B must be at least 1/(1-F), the mean burst of independent loss.
  duplicate  --duplicate F: a fraction F is sent twice (the copy has its own delay draw).
  rate cap   --rate-kbps K: a token bucket of K kbit/s (--rate-burst bytes) in front of a
             FIFO queue; a datagram that would wait more than --queue-ms there is dropped
             on arrival (tail drop).
  delay      --delay-ms D plus jitter: --jitter-ms J is the STANDARD DEVIATION of the
             delay for every --jitter-dist: normal; uniform (half-width 1.73 x J); pareto
             (shape 5, zero mean: at least D - 0.77 J, a long tail of late datagrams, like
             Wi-Fi retries). Delays below 0 are cut to 0. Jitter KEEPS ORDER by default (a
             datagram never leaves before the one ahead, like a queue; with J comparable to
             the datagram spacing the mean rises and the spread narrows a little);
             --jitter-reorders draws each delay alone, as Linux netem, so datagrams may
             overtake one another and the delays follow the distribution exactly.
  reorder    --reorder F (at most 0.5): a fraction F is held back and sent just after the
             next datagram of its path; if none comes within --reorder-hold-ms it leaves
             then, in order.
--seed makes a run repeatable (the seed is printed at start when not given).
"""

EPILOG = """\
examples:
  rinions relay --port 8300 &
  rinions netem --listen 8200 --to 127.0.0.1:8300 --delay-ms 75 --jitter-ms 15 --loss 0.01
  rinions --relay 127.0.0.1:8200 --group MY_GROUP     # this client sits behind the proxy
  rinions netem --listen 8200 --to relay.example.org --delay-ms 10 --jitter-ms 8 \\
      --jitter-dist pareto --loss 0.03 --loss-burst 3 --reorder 0.01 --down-rate-kbps 2000
"""

#: LinkConfig field -> (option, metavar, help); the per-direction flags follow from them.
OPTIONS: dict[str, tuple[str, str, str]] = {
    "delay_ms": ("--delay-ms", "MS", "mean one-way delay added (default 0)"),
    "jitter_ms": ("--jitter-ms", "MS", "standard deviation of the delay (default 0)"),
    "jitter_dist": ("--jitter-dist", "|".join(JITTER_DISTS), "distribution (default normal)"),
    "jitter_reorders": ("--jitter-reorders", "", "let jitter reorder (default: order kept)"),
    "loss": ("--loss", "F", "fraction of datagrams lost, 0-1 (default 0)"),
    "loss_burst": ("--loss-burst", "N", "mean loss burst length, Gilbert-Elliott (default: "
                   "independent loss)"),
    "duplicate": ("--duplicate", "F", "fraction duplicated, 0-1 (default 0)"),
    "reorder": ("--reorder", "F", "fraction sent after the next datagram, 0-0.5 (default 0)"),
    "reorder_hold_ms": ("--reorder-hold-ms", "MS", "longest a reordered datagram waits "
                        "(default 100)"),
    "rate_kbps": ("--rate-kbps", "K", "rate cap in kbit/s (default: none)"),
    "rate_burst": ("--rate-burst", "BYTES", "token bucket size (default 3000)"),
    "queue_ms": ("--queue-ms", "MS", "longest wait in the rate queue before tail drop "
                 "(default 200)"),
}  # fmt: skip
DIRECTIONS = ("up", "down")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``rinions netem`` (values checked by :func:`link_configs`)."""
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--listen", metavar="[HOST:]PORT",
                        help=f"where clients send (host default {DEFAULT_LISTEN_HOST})")
    parser.add_argument("--to", metavar="HOST[:PORT]",
                        help=f"where to forward: a relay's login port (default port "
                             f"{DEFAULT_RELAY_PORT})")  # fmt: skip
    parser.add_argument("--seed", metavar="N", help="seed of every random draw (repeatable runs)")
    parser.add_argument("--stats", metavar="S", help="print the counters every S seconds")
    parser.add_argument("--no-rewrite", action="store_true",
                        help="forward LOGIN replies unchanged (plain UDP forwarding)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no start-up and exit lines")
    both = parser.add_argument_group("impairments (both directions)")
    for name, (flag, metavar, text) in OPTIONS.items():
        _add(both, flag, name, metavar, text)
    per = parser.add_argument_group(
        "per direction", "--up-X and --down-X, for every X above (--up-delay-ms 60,\n"
        "--down-loss 0.02, --down-rate-kbps 500, ...), set X for one direction only."
    )
    for direction in DIRECTIONS:
        for name, (flag, metavar, _) in OPTIONS.items():
            _add(per, f"--{direction}-{flag[2:]}", f"{direction}_{name}", metavar,
                 argparse.SUPPRESS)  # fmt: skip


def _add(group: Any, flag: str, dest: str, metavar: str, text: str) -> None:
    if not metavar:  # a switch
        group.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction,
                           default=None, help=text)  # fmt: skip
    else:
        group.add_argument(flag, dest=dest, metavar=metavar, default=None, help=text)


def parse_address(text: str | None, option: str, default_host: str | None,
                  default_port: int | None) -> Addr:  # fmt: skip
    """``HOST:PORT``, ``PORT`` (with a default host) or ``HOST`` (with a default port)."""
    if not text:
        raise ConfigError(f"{option} is required ({option} HOST:PORT)")
    host, sep, port_text = text.rpartition(":")
    if not sep:
        if text.isdigit() and default_host is not None:
            host, port_text = default_host, text
        elif default_port is not None:
            host, port_text = text, str(default_port)
        else:
            raise ConfigError(f"{option} {text!r}: give HOST:PORT")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError(f"{option} {text!r}: the port must be a number 0-65535")
    return host or default_host or "", int(port_text)


def _convert(flag: str, name: str, raw: object) -> object:
    if isinstance(raw, bool) or raw is None:
        return raw
    if name == "jitter_dist":
        return raw
    try:
        value = float(str(raw))
    except ValueError:
        raise ConfigError(f"{flag}: {raw!r} is not a number") from None
    return int(value) if name == "rate_burst" else value


def link_configs(args: argparse.Namespace) -> tuple[LinkConfig, LinkConfig]:
    """(up, down) from the options: the per-direction value, else the shared one."""
    configs = []
    for direction in DIRECTIONS:
        values: dict[str, object] = {}
        used: dict[str, str] = {}
        for field in fields(LinkConfig):
            flag = OPTIONS[field.name][0]
            own = getattr(args, f"{direction}_{field.name}", None)
            shared = getattr(args, field.name, None)
            raw, used[field.name] = (
                (own, f"--{direction}-{flag[2:]}") if own is not None else (shared, flag)
            )
            value = _convert(used[field.name], field.name, raw)
            if value is not None:
                values[field.name] = value
        try:
            configs.append(LinkConfig(**values))  # type: ignore[arg-type]
        except InvalidSetting as exc:
            raise ConfigError(f"{used[exc.setting]} {exc}") from None
    return configs[0], configs[1]


def _number(text: str | None, option: str, integer: bool = False) -> float | None:
    if text is None:
        return None
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        kind = "a whole number" if integer else "a number"
        raise ConfigError(f"{option}: {text!r} is not {kind}") from None
    if value < 0:
        raise ConfigError(f"{option} must be >= 0, not {text}")
    return value


def run(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C or SIGTERM; returns the exit status."""
    up, down = link_configs(args)
    listen = parse_address(args.listen, "--listen", DEFAULT_LISTEN_HOST, None)
    target = parse_address(args.to, "--to", None, DEFAULT_RELAY_PORT)
    seed = _number(args.seed, "--seed", integer=True)
    every = _number(args.stats, "--stats")
    proxy = NetemProxy(listen, target, up, down, seed=None if seed is None else int(seed),
                       rewrite_login=not args.no_rewrite)  # fmt: skip
    say = (lambda text: None) if args.quiet else (lambda text: print(text, file=sys.stderr))
    host, port = proxy.address
    say(f"rinions netem: {host}:{port} -> {proxy.target[0]}:{proxy.target[1]}, seed {proxy.seed}")
    say(f"  up:   {up.describe()}")
    say(f"  down: {down.describe()}")
    stop = threading.Event()
    if every:
        def report() -> None:
            while not stop.wait(every):
                print(json.dumps(proxy.stats()), file=sys.stderr, flush=True)

        threading.Thread(target=report, daemon=True).start()
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, lambda *_: proxy.close()) if main else None
    try:
        proxy.serve()
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        if main:
            signal.signal(signal.SIGTERM, previous)
    say(f"rinions netem: stopped; {json.dumps(proxy.stats())}")
    return 0
