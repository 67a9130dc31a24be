"""The animation relay server (``rinions relay``): ``serve()``, ``RelayThread`` and the CLI.

The relay is built from parts in :mod:`rinions.net.relay`: ``state`` (the sans-I/O protocol:
groups, registrants, throttles, expiry), ``server`` (:class:`RelayServer`: login port,
housekeeping, counters), and two engines for the data ports, chosen once with
``engine="auto" | "c" | "python"``: ``relay_native`` (C: each group's data port on its own
thread in ``rn_relay_serve``, good TRANSFERs forwarded by ``sendmmsg`` without Python, big
backlogs split between two sender threads) and ``ports`` (pure Python asyncio endpoints).

In-process use (tests, the client's tests)::

    server = await serve("127.0.0.1", 0, config=RelayConfig(min_data_port=..., ...))
    server.login_port; server.stats(); server.close()

    with RelayThread(config=...) as relay:      # its own thread and loop; restartable
        relay.login_port
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import json
import logging
import os
import signal
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from rinions import __version__
from rinions._native import ENGINES
from rinions.errors import ConfigError, RelayError, RinionsError
from rinions.formats import DEFAULT_DATA_PORT_MAX, DEFAULT_DATA_PORT_MIN, DEFAULT_MAX_IDLE_TIME
from rinions.net.relay.config import DEFAULT_CONFIG_FILE, DEFAULT_REGISTRANT_TIMEOUT, RelayConfig
from rinions.net.relay.embed import RelayThread, install_uvloop, serve
from rinions.net.relay.ports import SOCKET_BUFFER, PythonDataPort
from rinions.net.relay.relay_native import WAIT_MS, NativeDataPort
from rinions.net.relay.server import (
    DEFAULT_SPIN_US,
    SPLIT_MIN_SENDS,
    RelayServer,
)

log = logging.getLogger("rinions.relay")

DEFAULT_DATALOG_DIR = "/var/anm_server/datalog/"

__all__ = [
    "DEFAULT_SPIN_US",
    "SOCKET_BUFFER",
    "SPLIT_MIN_SENDS",
    "WAIT_MS",
    "NativeDataPort",
    "PythonDataPort",
    "RelayServer",
    "RelayThread",
    "add_arguments",
    "config_from_args",
    "main",
    "run",
    "serve",
]




# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``rinions relay`` (the original ``anm_server`` options plus ours)."""
    parser.add_argument("-p", "--port", type=int, help="login port (default 8200)")
    parser.add_argument(
        "-f", "--config", metavar="FILE", help=f"config file (default {DEFAULT_CONFIG_FILE})"
    )
    parser.add_argument("--bind", metavar="ADDR", help="address to bind (default all)")
    parser.add_argument("--min-port", type=int,
                        help=f"first data port (MinUdpDataPort, default {DEFAULT_DATA_PORT_MIN})")
    parser.add_argument("--max-port", type=int,
                        help=f"last data port (MaxUdpDataPort, default {DEFAULT_DATA_PORT_MAX})")
    parser.add_argument("--max-idle-time", type=float, metavar="SECONDS",
                        help=f"seconds an empty group lives (MaxIdleTime, default "
                             f"{DEFAULT_MAX_IDLE_TIME})")
    parser.add_argument(
        "--registrant-timeout", type=float, metavar="SECONDS",
        help=f"seconds without TRANSFER/ALIVE before expiry (default "
             f"{DEFAULT_REGISTRANT_TIMEOUT:g})",
    )  # fmt: skip
    parser.add_argument("--prefix", help="required group name prefix (GroupKeyPrefix)")
    parser.add_argument("--allow-file", help="hosts allow list (Hosts_Allow_File)")
    parser.add_argument("--max-registrants", type=int, help="members per group (default 64)")
    parser.add_argument(
        "--pending-timeout", type=float, metavar="SECONDS",
        help="close a group nobody REGISTered into after this long (default 4)",
    )  # fmt: skip
    parser.add_argument(
        "--max-groups-per-source", type=int, metavar="N",
        help="groups one source address may have opened at once (default 8)",
    )  # fmt: skip
    parser.add_argument(
        "--max-members-per-source", type=int, metavar="N",
        help="members of a plain group behind one source address (default 24)",
    )  # fmt: skip
    parser.add_argument(
        "-l", "--log-file", nargs="?", const="", metavar="FILE",
        help="event log file (default <Temp_File_Dir>/anm_server.log)",
    )  # fmt: skip
    parser.add_argument(
        "-ld", "--data-log", nargs="?", const=DEFAULT_DATALOG_DIR, metavar="DIR",
        help=f"log TRANSFER_LOG/LOG frames under DIR (default {DEFAULT_DATALOG_DIR})",
    )  # fmt: skip
    parser.add_argument(
        "--data-log-max-files", type=int, metavar="N", dest="datalog_max_files",
        help="files the data log may create per run (default 1000)",
    )  # fmt: skip
    parser.add_argument(
        "--data-log-max-folders", type=int, metavar="N", dest="datalog_max_folders",
        help="folders the data log may create per run (default 200)",
    )  # fmt: skip
    parser.add_argument(
        "--data-log-max-mb", type=float, metavar="MB", dest="datalog_max_mb",
        help="megabytes the data log may write per run (default 1024)",
    )  # fmt: skip
    parser.add_argument("--stats", type=float, metavar="SECONDS", help="print counters every N s")
    parser.add_argument("--pid-file", "-pid", metavar="FILE", help="write the process id here")
    parser.add_argument("-u", "--user", help="drop privileges to this user after binding")
    parser.add_argument("-d", "--debug", action="store_true", help="debug output")
    parser.add_argument(
        "--engine", choices=ENGINES, default=None,
        help="data ports in C (sendmmsg, a thread per group) or pure Python "
             "(default auto: C when built)",
    )  # fmt: skip
    parser.add_argument("--no-native", action="store_true", help=argparse.SUPPRESS)  # deprecated
    parser.add_argument("-i", dest="interface", help=argparse.SUPPRESS)  # init script; ignored
    parser.add_argument("--ver", action="version", version=f"rinions relay {__version__}")
    parser.add_argument(
        "--spin-us", type=int, default=DEFAULT_SPIN_US, metavar="US",
        help="busy-poll a data port this long after traffic (lower delay, more CPU)",
    )  # fmt: skip
    parser.add_argument(
        "--split-min", type=int, default=SPLIT_MIN_SENDS, metavar="SENDS",
        help="split a receive batch's fan-out between two threads from this many sends "
             f"(0: never; default {SPLIT_MIN_SENDS})",
    )  # fmt: skip
    parser.add_argument("--cluster", metavar="nats://HOST:4222",
                        help="be one relay node of those joined through this NATS server")
    parser.add_argument("--cluster-file", metavar="FILE",
                        help="as --cluster, with the NATS URL (and its password) on FILE's "
                        "first line: not in the process list")
    parser.add_argument("--cluster-engine", choices=ENGINES, default="auto",
                        help="what carries datagrams between nodes: c (the NATS C client, "
                        "libnats, with --engine c), python (nats-py) or auto (c when "
                        "both are there; default)")
    parser.add_argument("--cluster-batch-us", type=int, default=0, metavar="US",
                        help="with the NATS C client: let a group's datagrams for the other "
                        "nodes wait up to this long for more, so that fewer, bigger NATS "
                        "messages carry them (adds at most that delay; default 0)")
    parser.add_argument("--node-name", metavar="NAME",
                        help="this node's name in the cluster (default host name and pid)")


def config_from_args(args: argparse.Namespace) -> RelayConfig:
    """Config file (if any) then command-line overrides, then the allow list."""
    overrides: dict[str, Any] = {}
    for option, name in (
        ("port", "login_port"), ("bind", "bind"), ("min_port", "min_data_port"),
        ("max_port", "max_data_port"), ("max_idle_time", "max_idle_time"),
        ("registrant_timeout", "registrant_timeout"), ("allow_file", "hosts_allow_file"),
        ("max_registrants", "max_registrants"), ("data_log", "datalog_dir"),
        ("pending_timeout", "pending_timeout"), ("max_groups_per_source", "max_groups_per_source"),
        ("max_members_per_source", "max_members_per_source"),
        ("datalog_max_files", "datalog_max_files"), ("datalog_max_folders", "datalog_max_folders"),
    ):  # fmt: skip
        value = getattr(args, option, None)
        if value is not None:
            overrides[name] = value
    if getattr(args, "datalog_max_mb", None) is not None:
        overrides["datalog_max_bytes"] = int(args.datalog_max_mb * (1 << 20))
    if getattr(args, "prefix", None) is not None:
        overrides["group_key_prefix"] = args.prefix.encode("latin-1")
    path = getattr(args, "config", None)
    if path:
        try:
            config = RelayConfig.from_file(path, **overrides)
        except OSError as exc:
            raise ConfigError(f"cannot read relay config {path}: {exc}") from exc
    else:
        default = Path(DEFAULT_CONFIG_FILE)
        base = RelayConfig.from_file(default) if default.is_file() else RelayConfig()
        config = replace(base, **overrides)
    return config.with_allow_file()


def engine_from_args(args: argparse.Namespace) -> str:
    """``--engine``, or ``python`` for the deprecated ``--no-native`` (one release)."""
    engine = getattr(args, "engine", None)
    if getattr(args, "no_native", False):
        if engine not in (None, "python"):
            raise ConfigError(f"--no-native contradicts --engine {engine}: drop --no-native")
        log.warning("--no-native is deprecated: use --engine python")
        return "python"
    return engine or "auto"


def _print_stats(server: RelayServer) -> None:
    print(json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%S"), **server.stats()}), flush=True)


def _drop_privileges(user: str) -> None:
    import pwd

    entry = pwd.getpwnam(user)
    os.setgroups([])
    os.setgid(entry.pw_gid)  # real, effective and saved ids: no way back (unlike 9.3.8)
    os.setuid(entry.pw_uid)


async def _serve_until_signalled(args: argparse.Namespace, config: RelayConfig) -> int:
    server = await serve(config.bind, config.login_port, config=config,
                         engine=engine_from_args(args), spin_us=args.spin_us,
                         split_min=args.split_min, cluster=args.cluster,
                         node_name=args.node_name, cluster_engine=args.cluster_engine,
                         cluster_batch_us=args.cluster_batch_us)  # fmt: skip
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    if hasattr(signal, "SIGUSR1"):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(signal.SIGUSR1, _print_stats, server)
    if args.user:
        _drop_privileges(args.user)
    ticker = None
    if args.stats:

        async def tick() -> None:
            while True:
                await asyncio.sleep(args.stats)
                _print_stats(server)

        ticker = loop.create_task(tick())
    try:
        await stop.wait()
    finally:
        if ticker is not None:
            ticker.cancel()
        server.close()
        await server.wait_closed()
        _print_stats(server)
        log.info("relay stopped")
    return 0


def _setup_logging(args: argparse.Namespace, config: RelayConfig) -> None:
    level = logging.DEBUG if args.debug else logging.INFO
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if args.log_file is not None:
        path = args.log_file or str(Path(config.temp_file_dir) / "anm_server.log")
        handlers.append(logging.FileHandler(path))
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(message)s")
    for handler in handlers:
        handler.setFormatter(fmt)
    relay_log = logging.getLogger("rinions.relay")
    relay_log.setLevel(level)
    for handler in handlers:
        relay_log.addHandler(handler)


def _check_options(args: argparse.Namespace) -> None:
    """Usage errors (exit 2) before anything is bound or written."""
    if args.stats is not None and not args.stats > 0:
        raise ConfigError(f"--stats {args.stats:g}: give the seconds between counters, above 0")
    if args.spin_us < 0:
        raise ConfigError(f"--spin-us {args.spin_us}: give 0 (no busy poll) or more")
    if args.split_min < 0:
        raise ConfigError(f"--split-min {args.split_min}: give 0 (never split) or more")
    if not 0 <= args.cluster_batch_us <= 100_000:
        raise ConfigError(f"--cluster-batch-us {args.cluster_batch_us}: give 0 (no waiting) "
                          "to 100000 microseconds")  # fmt: skip
    from rinions.net.relay.cluster_link import check_url, url_from_file

    option = "--cluster"
    if args.cluster_file is not None:
        if args.cluster is not None:
            raise ConfigError("--cluster and --cluster-file: give one of them")
        args.cluster = url_from_file(args.cluster_file)
        option = f"--cluster-file {args.cluster_file}:"
    if args.cluster is not None:
        check_url(args.cluster, option)
    if args.user:
        try:
            import pwd
        except ImportError:
            raise ConfigError("-u/--user: dropping privileges needs a POSIX system") from None
        try:
            pwd.getpwnam(args.user)
        except KeyError:
            raise ConfigError(f"-u/--user {args.user!r}: no such user on this system") from None


def _writable_file(path: str, option: str) -> None:
    """A runtime error (exit 1) naming the option when ``path``'s folder does not exist."""
    folder = Path(path).expanduser().resolve().parent
    if not folder.is_dir():
        raise RelayError(f"{option} {path}: the folder {folder} does not exist: create it or "
                         "give another path")  # fmt: skip


def _bind_error(exc: OSError, config: RelayConfig) -> RelayError:
    """One line for an OSError from binding the login port or resolving the address."""
    where = f"{config.bind}:{config.login_port}"
    if isinstance(exc, socket.gaierror):
        return RelayError(f"--bind {config.bind}: the host name does not resolve ({exc.strerror})")
    if exc.errno == errno.EADDRINUSE:
        return RelayError(f"--port {config.login_port}: UDP port already in use on {config.bind} "
                          "(another relay?): stop it or choose another --port")  # fmt: skip
    if exc.errno == errno.EADDRNOTAVAIL:
        return RelayError(f"--bind {config.bind}: not an address of this machine: give one of "
                          "its addresses, or 0.0.0.0 for all")  # fmt: skip
    if exc.errno == errno.EACCES:
        return RelayError(f"--port {config.login_port}: not allowed to bind {where} (ports "
                          "below 1024 need privileges)")  # fmt: skip
    return RelayError(f"cannot bind {where}: {exc.strerror or exc}")


def run(args: argparse.Namespace) -> int:
    """Run the relay until SIGINT/SIGTERM; returns the exit status."""
    _check_options(args)
    config = config_from_args(args)
    if args.log_file is not None:
        _writable_file(args.log_file or str(Path(config.temp_file_dir) / "anm_server.log"),
                       "-l/--log-file")  # fmt: skip
    if args.pid_file:
        _writable_file(args.pid_file, "--pid-file")
    try:
        _setup_logging(args, config)
    except OSError as exc:
        raise RelayError(f"-l/--log-file: cannot open the log: {exc.strerror or exc}") from None
    if args.pid_file:
        Path(args.pid_file).write_text(f"{os.getpid()}\n")
    install_uvloop()
    try:
        return asyncio.run(_serve_until_signalled(args, config))
    except KeyboardInterrupt:
        return 0
    except OSError as exc:
        raise _bind_error(exc, config) from None
    finally:
        if args.pid_file:
            with contextlib.suppress(OSError):
                os.unlink(args.pid_file)


def main(argv: Sequence[str] | None = None) -> int:
    from rinions.cli import OneLineParser

    parser = OneLineParser(prog="rinions relay", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ConfigError as exc:
        parser.exit(2, f"rinions relay: error: {exc}\n")
    except RinionsError as exc:
        parser.exit(1, f"rinions relay: error: {exc}\n")
    return 2


if __name__ == "__main__":
    sys.exit(main())
