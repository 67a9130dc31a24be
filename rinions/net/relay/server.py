"""The running relay: one login port, one data port per group, housekeeping, counters.

The engine is chosen once, here: ``"c"`` serves each data port with
:class:`~rinions.net.relay.relay_native.NativeDataPort` (its own thread, forwarding in C),
``"python"`` with :class:`~rinions.net.relay.ports.PythonDataPort` (asyncio endpoints);
``"auto"`` takes C when it is built. Both feed the same sans-I/O core.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
import warnings
from typing import TYPE_CHECKING, Any

from rinions import _native
from rinions.errors import RelayError
from rinions.net.relay.config import RelayConfig
from rinions.net.relay.core import RelayCore
from rinions.net.relay.datalog import DataLog
from rinions.net.relay.ports import (
    SOCKET_BUFFER,
    DataPort,
    LoginProtocol,
    PythonDataPort,
    data_socket,
)
from rinions.net.relay.relay_native import NativeDataPort

if TYPE_CHECKING:
    from rinions.net.relay.cluster import Cluster

log = logging.getLogger("rinions.relay")

DEFAULT_SPIN_US = 0  #: busy-poll window after traffic (lower latency for CPU), --spin-us
#: A receive batch whose fan-out has at least this many sends is split by receiver between
#: the group thread and its helper sender thread. Waking the helper costs tens to hundreds
#: of microseconds on a virtual machine, and that delay lands on half the receivers: with
#: 42 (batches of 2+ datagrams of a 21-member group) benchmarks/bench_relay.py measured a
#: p99 of 0.7-1.2 ms at half rate, against ~0.1 ms without splitting on a quiet machine.
#: 336 (16 datagrams of a 21-member group, ~0.5 ms of sends) splits only a real backlog,
#: where halving the work outweighs the wake-up, and still forwarded 1.1x the
#: single-threaded C ceiling at full rate.
SPLIT_MIN_SENDS = 336


def legacy_engine(engine: str, native: bool | None, stacklevel: int = 3) -> str:
    """``engine``, or what the deprecated ``native`` keyword meant (True: "c", False: "python")."""
    if native is None:
        return engine
    warnings.warn(
        "native= is deprecated: pass engine='c' or engine='python'",
        DeprecationWarning,
        stacklevel=stacklevel,
    )
    return "c" if native else "python"


class RelayServer:
    """A running relay on the current event loop; create it with :func:`rinions.relay.serve`."""

    def __init__(
        self,
        config: RelayConfig,
        *,
        engine: str = "auto",
        native: bool | None = None,
        spin_us: int = DEFAULT_SPIN_US,
        split_min: int | None = None,
        cluster: Cluster | None = None,
    ) -> None:
        self.config = config
        self.cluster = cluster  #: the other relay nodes (``--cluster``), closed with us
        #: "c" or "python", chosen once (NativeUnavailable when "c" is asked for but not built)
        self.engine = _native.choose_engine(legacy_engine(engine, native), "relay")
        self.spin_us = spin_us
        self.split_min = max(0, SPLIT_MIN_SENDS if split_min is None else split_min)
        self.loop = asyncio.get_running_loop()
        datalog = (
            DataLog(
                config.datalog_dir,
                max_files=config.datalog_max_files,
                max_folders=config.datalog_max_folders,
                max_bytes=config.datalog_max_bytes,
            )
            if config.datalog_dir
            else None
        )
        self.datalog = datalog
        self.core = RelayCore(config, self._open_port, datalog=datalog, peers=cluster)
        self.login_port = 0
        self._login_transport: asyncio.DatagramTransport | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._ports: list[DataPort] = []
        self._closed = asyncio.Event()

    @property
    def native(self) -> bool:
        """True when the C engine serves the data ports (``engine == "c"``)."""
        return self.engine == "c"

    async def start(self) -> None:
        """Bind the login port and start housekeeping (:func:`rinions.relay.serve` calls it)."""
        cfg = self.config
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((cfg.bind, cfg.login_port))
        except OSError:
            sock.close()
            raise
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
        transport, _ = await self.loop.create_datagram_endpoint(
            lambda: LoginProtocol(self.core), sock=sock
        )
        self._login_transport = transport
        self.login_port = transport.get_extra_info("sockname")[1]
        if not self._a_data_port_is_free():
            transport.close()
            raise RelayError(
                f"no data port is free in {cfg.min_data_port}-{cfg.max_data_port}: other "
                "programs hold them all; choose another range with --min-port/--max-port"
            )
        self._tasks.append(self.loop.create_task(self._housekeeping()))
        log.info(
            "relay listening on %s:%d, data ports %d-%d, %s fan-out",
            cfg.bind, self.login_port, cfg.min_data_port, cfg.max_data_port,
            "sendmmsg" if self.engine == "c" else "python",
        )  # fmt: skip

    def _a_data_port_is_free(self) -> bool:
        """Whether a group could get a data port at all (probed once at start)."""
        for port in range(self.config.min_data_port, self.config.max_data_port + 1):
            sock = data_socket(self.config.bind, port)
            if sock is not None:
                sock.close()
                return True
        return False

    def _open_port(self, port: int) -> DataPort | None:
        sock = data_socket(self.config.bind, port)
        if sock is None:
            return None
        if self.engine == "c":
            split, spin = self.split_min, self.spin_us
            handle: DataPort = NativeDataPort(sock, port, split_min=split, spin_us=spin)
        else:
            handle = PythonDataPort(sock, port)
        self._ports.append(handle)
        self.loop.call_soon(self._attach, port, handle)
        return handle

    def _attach(self, port: int, handle: DataPort) -> None:
        group = self.core.by_port.get(port)
        if group is not None and group.transport is handle:
            handle.attach(group)
        else:  # the group was closed again before it was wired
            handle.close()

    async def _housekeeping(self) -> None:
        interval = self.config.housekeeping_interval
        while True:
            await asyncio.sleep(interval)
            try:
                self.core.housekeeping(time.monotonic())
            except Exception:
                log.exception("relay housekeeping failed")
            self._ports = [h for h in self._ports if not h.finished]

    def stats(self) -> dict[str, Any]:
        """Counters: datagrams/bytes in and out, drops by reason, groups, registrants."""
        figures = self.core.snapshot()
        if self.cluster is not None:
            figures["cluster"] = self.cluster.snapshot()
        return figures

    def group_ports(self) -> dict[bytes, int]:
        return {name: g.port for name, g in self.core.groups.items()}

    def close(self) -> None:
        """Stop serving: close the login port, every group's port and the data log."""
        if self._closed.is_set():
            return
        for task in self._tasks:
            task.cancel()
        if self._login_transport is not None:
            self._login_transport.close()
        self.core.close()
        for handle in self._ports:  # every data socket is closed when close() returns
            handle.join()
        self._ports.clear()
        if self.datalog is not None:
            self.datalog.close()
        if self.cluster is not None:
            self.cluster.close()
        self._closed.set()

    async def wait_closed(self) -> None:
        await self._closed.wait()
        if self.cluster is not None:
            await self.cluster.wait_closed()


__all__ = ["DEFAULT_SPIN_US", "SPLIT_MIN_SENDS", "RelayServer", "legacy_engine"]
