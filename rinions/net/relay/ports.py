"""The relay's Python engine: asyncio endpoints for the login port and each group's data port.

Each datagram goes to the sans-I/O core (:mod:`rinions.net.relay.state`) with the arrival time,
and its sends go out through the endpoint. :class:`PythonDataPort` offers the server the same
interface as the C engine's :class:`rinions.net.relay.relay_native.NativeDataPort`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np

from rinions.net.relay.cluster_rules import unpack_body
from rinions.net.relay.config import ip_to_int
from rinions.net.relay.core import RelayCore
from rinions.net.relay.state import Destinations, Group, Stats, Transport, int_to_ip

if TYPE_CHECKING:
    from collections.abc import Callable

log = logging.getLogger("rinions.relay")

SOCKET_BUFFER = 4 * 1024 * 1024  #: receive/send buffer asked for on data ports


class DataPort(Transport, Protocol):
    """What either engine's data port offers the server, beyond the core's Transport."""

    port: int

    def attach(self, group: Group, *, serve: bool = True) -> None:
        """Wire the port's group; ``serve`` starts receiving (else only :meth:`feed`)."""

    def feed(self, batch: Iterable[tuple[bytes, tuple[str, int]]], now: float) -> None:
        """Handle ``(datagram, (source ip, source port))`` pairs as one receive batch."""

    def fanout_many(
        self, datagrams: Sequence[bytes | memoryview], dests: Destinations, idx: np.ndarray | None
    ) -> int:
        """:meth:`fanout` of each datagram in order; returns the datagrams sent."""

    def fanout_packed(
        self,
        body: bytes | memoryview,
        dests: Destinations,
        idx: np.ndarray | None,
        key: bytes | None = None,
    ) -> tuple[int, int]:
        """:meth:`fanout_many` of the datagrams of a packed batch body
        (:func:`~rinions.net.relay.cluster_rules.unpack_body`, with the group's ``key``):
        (sends, datagrams); ValueError, nothing sent, when it is cut or holds a datagram no
        relay forwards."""

    def tap_outbox(self, capacity: int = 4 << 20) -> bool:
        """Collect the pinned member's copies in memory (True), or keep sending them to it
        (False: the Python engine)."""

    def take_tapped(self, limit: int, prefix: bytes = b"") -> list[tuple[bytes, int]]:
        """The collected copies as (``prefix`` + packed entries, count), each <= ``limit``."""

    def tap_direct(self, magic: bytes, capacity: int, window: float = 0.0) -> bool:
        """Hand the pinned member's copies, packed after ``magic``, to a publisher in C
        (True), or not (False: the Python engine)."""

    def join(self, timeout: float = 2.0) -> None:
        """Wait until the port has let go of its socket (after :meth:`close`)."""

    @property
    def finished(self) -> bool: ...


def data_socket(host: str, port: int) -> socket.socket | None:
    """A bound, non-blocking UDP socket with big buffers, or None when the port is taken."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        return None
    sock.setblocking(False)
    for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, option, SOCKET_BUFFER)
    return sock


def count_internal_error(stats: Stats) -> None:
    stats.drops["internal_error"] += 1
    log.exception("relay: unexpected error while handling a datagram")


class PythonDataPort(asyncio.DatagramProtocol):
    """A data port in pure Python on the event loop (no C)."""

    def __init__(self, sock: socket.socket, port: int) -> None:
        self.sock = sock
        self.port = port
        self.group: Group | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self._task: asyncio.Task | None = None
        self._closed = False

    def attach(self, group: Group, *, serve: bool = True) -> None:
        """Wire the group and (``serve``) start receiving on the running loop; without
        ``serve`` only :meth:`feed` brings datagrams in and sends go out on the socket."""
        self.group = group
        if serve:
            loop = asyncio.get_running_loop()
            self._task = loop.create_task(
                loop.create_datagram_endpoint(lambda: self, sock=self.sock)
            )

    def hold(self) -> contextlib.nullcontext[None]:
        """Nothing to hold: the group is only touched on the loop's thread."""
        return contextlib.nullcontext()

    def feed(self, batch: Iterable[tuple[bytes, tuple[str, int]]], now: float) -> None:
        """Handle ``(datagram, (source ip, source port))`` pairs as if they had arrived at
        ``now`` (the test seam shared with NativeDataPort)."""
        for data, addr in batch:
            self._deliver(data, addr, now)

    def join(self, timeout: float = 0.0) -> None:
        """Nothing to wait for: the endpoint closes on the loop."""

    @property
    def finished(self) -> bool:
        return self._closed

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._deliver(data, addr, time.monotonic())

    def _deliver(self, data: bytes, addr: tuple[str, int], now: float) -> None:
        group = self.group
        if group is None:
            return
        try:
            group.handle(data, ip_to_int(addr[0]), addr[1], now)
        except Exception:
            count_internal_error(group.stats)

    def error_received(self, exc: Exception) -> None:  # ICMP errors of earlier sends
        log.debug("data port %d: %s", self.port, exc)

    def _send(self, data: bytes | memoryview, address: tuple[str, int]) -> None:
        if self.transport is not None:
            self.transport.sendto(data, address)
        elif not self._closed:
            with contextlib.suppress(OSError):
                self.sock.sendto(data, address)

    def fanout(self, data: bytes | memoryview, dests: Destinations, idx: np.ndarray | None) -> int:
        addresses = dests.addresses
        targets = addresses if idx is None else [addresses[i] for i in idx.tolist()]
        for address in targets:
            self._send(data, address)
        return len(targets)

    def fanout_many(
        self, datagrams: Sequence[bytes | memoryview], dests: Destinations, idx: np.ndarray | None
    ) -> int:
        return sum(self.fanout(data, dests, idx) for data in datagrams)

    def fanout_packed(
        self,
        body: bytes | memoryview,
        dests: Destinations,
        idx: np.ndarray | None,
        key: bytes | None = None,
    ) -> tuple[int, int]:
        datagrams = unpack_body(body, key)
        return self.fanout_many(datagrams, dests, idx), len(datagrams)

    def tap_outbox(self, capacity: int = 4 << 20) -> bool:
        return False  # the pinned member's copies travel by UDP, as every member's

    def take_tapped(self, limit: int, prefix: bytes = b"") -> list[tuple[bytes, int]]:
        return []

    def tap_direct(self, magic: bytes, capacity: int, window: float = 0.0) -> bool:
        return False

    def sendto(self, data: bytes, ip: int, port: int) -> None:
        self._send(data, (int_to_ip(ip), port))

    def close(self) -> None:
        self._closed = True
        if self.transport is not None:
            self.transport.close()
        else:
            if self._task is not None:
                self._task.cancel()
            self.sock.close()


class LoginProtocol(asyncio.DatagramProtocol):
    """The login port: every datagram to :meth:`RelayCore.login`, its reply sent back."""

    def __init__(self, core: RelayCore, clock: Callable[[], float] = time.monotonic) -> None:
        self.core = core
        self.clock = clock
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            out = self.core.login(data, ip_to_int(addr[0]), self.clock())
        except Exception:
            count_internal_error(self.core.stats)
            return
        if out is not None and self.transport is not None:
            self.transport.sendto(out, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("login port: %s", exc)


__all__ = ["SOCKET_BUFFER", "DataPort", "LoginProtocol", "PythonDataPort", "count_internal_error",
           "data_socket"]  # fmt: skip
