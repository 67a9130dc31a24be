"""The animation relay server (``rinions relay``): sockets, threads, event loop, CLI.

The protocol itself lives in :mod:`rinions.net.relay.state` (sans-I/O); this module only moves
datagrams. One process serves every group. The login port runs on an asyncio loop (uvloop
when installed). With the C core built, each group's data port gets its own thread that
runs ``rn_relay_serve``: it waits (``recvmmsg`` batches, without the GIL) and forwards a
good TRANSFER, nearly all traffic, in C (``rn_relay_transfers``: key, sender and UUID
check, rate limits, one ``sendmmsg`` to the group), so Python runs neither per datagram
nor per wake-up. Any other datagram stops the fast path and comes back to the relay
logic, in arrival order, with the group's lock (a C mutex, ``_GroupLock``) held; the
housekeeping takes the same lock. Several groups' threads use both cores. When one
receive batch of a big group holds enough sends (``SPLIT_MIN_SENDS``: a backlog built up),
the fast path and the relay logic only decide every datagram's destinations, then the
sends of the whole batch are split by receiver between the group thread and a helper
sender thread (``rn_fanout_batch``, both halves without the GIL): one group's fan-out then
uses both cores, and each receiver still gets its datagrams in order from one thread.
Without the C core every port is a plain asyncio endpoint.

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
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rinions import __version__, _native
from rinions.errors import ConfigError, RinionsError
from rinions.formats import KEY_LENGTH
from rinions.net.relay.config import DEFAULT_CONFIG_FILE, RelayConfig, ip_to_int
from rinions.net.relay.datalog import DataLog
from rinions.net.relay.state import Destinations, Group, RelayCore, Stats, int_to_ip

log = logging.getLogger("rinions.relay")

DEFAULT_DATALOG_DIR = "/var/anm_server/datalog/"
SOCKET_BUFFER = 4 * 1024 * 1024  #: receive/send buffer asked for on data ports
WAIT_MS = 50  #: a data-port thread checks for shutdown this often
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

__all__ = ["RelayServer", "RelayThread", "add_arguments", "main", "run", "serve"]


def _install_uvloop() -> bool:
    try:
        import uvloop  # type: ignore[import-not-found]
    except ImportError:
        return False
    asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    return True


def _new_loop() -> asyncio.AbstractEventLoop:
    try:
        import uvloop  # type: ignore[import-not-found]
    except ImportError:
        return asyncio.new_event_loop()
    return uvloop.new_event_loop()


def _data_socket(host: str, port: int) -> socket.socket | None:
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


def _count_internal_error(stats: Stats) -> None:
    stats.drops["internal_error"] += 1
    log.exception("relay: unexpected error while handling a datagram")


# --------------------------------------------------------------------------------------
# Data ports
# --------------------------------------------------------------------------------------


def _fold_counters(g: Any, group: Group) -> None:
    """Move the C fast path's counts (an ``rn_relay_group``) into the group's Stats, and its
    latest activity time (the caller holds the group's lock)."""
    if g.datagrams_in or g.send_failed:
        stats = group.stats
        stats.datagrams_in += g.datagrams_in
        stats.bytes_in += g.bytes_in
        stats.datagrams_out += g.datagrams_out
        stats.bytes_out += g.bytes_out
        if g.send_failed:
            stats.drops["send_failed"] += g.send_failed
        g.datagrams_in = g.bytes_in = g.datagrams_out = g.bytes_out = g.send_failed = 0
    group.last_activity = max(group.last_activity, g.last_activity)


class _GroupLock:
    """A group's lock while a C data-port thread serves it: the mutex ``rn_relay_serve``
    holds while it forwards. Taking it folds the fast path's counters into the group;
    leaving it hands the group's (maybe new) tables to C."""

    def __init__(self, port: NativeDataPort) -> None:
        self._port, self._lib, self._lock = port, port._lib, port._clock

    def acquire(self) -> bool:
        self._lib.rn_relay_lock_acquire(self._lock)  # without the GIL while it waits
        self._port._sync()
        return True

    def release(self) -> None:
        try:
            self._port._sync()
        finally:
            self._lib.rn_relay_lock_release(self._lock)

    def __enter__(self) -> _GroupLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class NativeDataPort:
    """A data port served by its own thread: ``recvmmsg`` batches and one ``sendmmsg``
    per forward (C core). Both C calls run without the GIL, so the kernel work of
    different groups' fan-outs proceeds on both cores in parallel; only the few
    microseconds of Python per datagram are serialised."""

    def __init__(self, server: RelayServer, sock: socket.socket, port: int) -> None:
        ffi, lib = _native.require("relay")
        self._ffi, self._lib = ffi, lib
        self.server = server
        self.sock = sock
        self.port = port
        self.fd = sock.fileno()
        self.group: Group | None = None
        self._slot = lib.RN_FANOUT_SLOT
        self._batch = lib.RN_FANOUT_BATCH
        self._buf = ffi.new("unsigned char[]", self._slot * self._batch)
        self._view = memoryview(ffi.buffer(self._buf))
        self._lens = ffi.new("int32_t[]", self._batch)
        self._ips = ffi.new("uint32_t[]", self._batch)
        self._ports = ffi.new("uint16_t[]", self._batch)
        self._stop = False
        self._thread = threading.Thread(target=self._serve, name=f"relay-{port}", daemon=True)
        # split fan-out: sends of one receive batch collected, then sent by two threads
        self.split_min = server.split_min if os.cpu_count() and os.cpu_count() > 1 else 0
        self._collect = False
        self._items = 0  # sends collected in the _b_* arrays (split fan-out)
        self._keep: list[Any] = []  # what those arrays point into
        self._pending_tables: Any = None
        self._pending_dests = 0
        cap = self._batch
        self._b_data = ffi.new("void *[]", cap)
        self._b_len = ffi.new("size_t[]", cap)
        self._b_idx = ffi.new("int32_t *[]", cap)
        self._b_count = ffi.new("int32_t[]", cap)
        self._b_failed = (ffi.new("int32_t[]", cap), ffi.new("int32_t[]", cap))
        self._helper: threading.Thread | None = None
        self._go = threading.Lock()  # released to hand the helper a job
        self._done = threading.Lock()  # released by the helper when the job is sent
        self._job: tuple[Any, ...] | None = None
        self._job_sent = 0
        self._g: Any = None  # the C view of the group (rn_relay_group), updated in place
        self._g_arrays: tuple[Any, ...] | None = None  # the group arrays it points into
        self._g_keep: tuple[Any, ...] = ()
        out = ffi.new("rn_relay_lock **")
        if lib.rn_relay_lock_create(out) != 0:
            raise MemoryError("cannot create a relay group lock")
        self._clock = ffi.gc(out[0], lib.rn_relay_lock_destroy)

    def attach(self, group: Group) -> None:
        self.group = group
        group.lock = _GroupLock(self)  # type: ignore[assignment]  # before the thread runs
        self._thread.start()

    def _serve(self) -> None:
        """The data-port thread: ``rn_relay_serve`` waits and forwards good TRANSFERs in
        C; it comes back, holding the group's lock, only for what needs the relay logic."""
        group = self.group
        assert group is not None
        ffi, lib, fd, lock = self._ffi, self._lib, self.fd, self._clock
        buf, slot, batch = self._buf, self._slot, self._batch
        lens, ips, ports = self._lens, self._ips, self._ports
        state, when = ffi.new("int[2]"), ffi.new("double *")
        need_python, spin = lib.RN_RELAY_PYTHON, self.server.spin_us
        with group.lock:  # tables ready before the first datagram
            g = self._g
        try:
            while not self._stop:
                r = lib.rn_relay_serve(fd, g, lock, buf, slot, batch, lens, ips, ports,
                                       self.split_min, spin, WAIT_MS, state, state + 1,
                                       when)  # fmt: skip
                if r == need_python:  # rn_relay_serve holds the lock
                    try:
                        self._sync()
                        self._handle_batch(group, state[0], when[0], start=state[1])
                    finally:
                        self._sync()
                        lib.rn_relay_lock_release(lock)
                elif r < 0:
                    log.debug("recv on port %d failed: %s", self.port, os.strerror(-r))
                    time.sleep(0.01)
        finally:
            self._stop_helper()
            self.sock.close()

    def _handle_batch(self, group: Group, n: int, now: float, start: int = 0) -> None:
        """The n datagrams in the receive buffers, in order (the caller holds the lock).

        Good TRANSFERs go through the C fast path; every other datagram through the relay
        logic. A big batch instead has all its sends collected and split by receiver.
        """
        lens, ips, ports, view, slot = self._lens, self._ips, self._ports, self._view, self._slot
        collect = self.split_min > 0 and n * group.dests.count >= self.split_min
        self._collect = collect
        try:
            i = start
            while i < n:
                i = self._fast_path(group, i, n, now)  # TRANSFERs in C, then the logic
                if i >= n:
                    break
                if self._items >= self._batch:  # the fast path stopped: the arrays are full
                    self._flush()
                    continue
                size = lens[i]
                if size < 0:
                    group.stats.datagrams_in += 1
                    group.drop("oversize", socket.ntohl(ips[i]))
                else:
                    at = i * slot
                    data = view[at : at + size]
                    group.handle(data, socket.ntohl(ips[i]), socket.ntohs(ports[i]), now)
                i += 1
        except Exception:  # never let one datagram stop the relay
            _count_internal_error(group.stats)
        finally:
            if collect:
                self._collect = False
                self._flush_guarded(group)

    # -- TRANSFER fast path ---------------------------------------------------------------

    def _fast_path(self, group: Group, start: int, n: int, now: float) -> int:
        """Forward datagrams start.. in C (``rn_relay_transfers``) while they are good
        TRANSFERs; returns the index of the first one the relay logic must handle."""
        g = self._fast_tables(group)
        if g is None:
            return start
        g.throttled = group.throttled
        g.last_activity = group.last_activity
        g.collect = self._collect
        if self._collect:
            self._collect_for(group.dests)
            g.items = self._items
        end = self._lib.rn_relay_transfers(self.fd, g, self._buf, self._slot, self._lens,
                                           self._ips, self._ports, start, n, now)  # fmt: skip
        if self._collect:
            self._items = g.items
        if end > start:
            _fold_counters(g, group)
        return end

    def _fast_tables(self, group: Group) -> Any:
        """The C view of the group's tables (one struct, updated in place when membership
        replaced an array); None while the fast path has nothing to do (no members)."""
        ffi = self._ffi
        g = self._g
        if g is None:
            g = self._g = ffi.new("rn_relay_group *")
            self._g_key = ffi.from_buffer(group.key.ljust(KEY_LENGTH, b"\0")[:KEY_LENGTH])
            g.key = self._g_key
            g.max_items = self._batch
            g.item_data, g.item_len, g.item_idx, g.item_count = (
                self._b_data, self._b_len, self._b_idx, self._b_count,
            )  # fmt: skip
        dests = group.dests
        arrays = (dests.ip_be, group.last_seen, group.period, group.due)
        cached = self._g_arrays
        if cached is None or not all(a is b for a, b in zip(cached, arrays)):
            self._g_arrays = arrays
            if dests.count == 0 or len(group.key) != KEY_LENGTH:
                g.members = 0  # every datagram goes to the relay logic
                self._g_keep = ()
            else:
                ip_c, port_c = self._tables(dests)
                keep = (
                    ip_c,
                    port_c,
                    ffi.from_buffer(dests.uuid_fields),
                    ffi.from_buffer(dests.uuid_keys),
                    ffi.from_buffer("double[]", group.period),
                    ffi.from_buffer("double[]", group.last_seen),
                    ffi.from_buffer("double[]", group.due),
                    ffi.new("int32_t[]", dests.count),
                    ffi.new("int32_t[]", dests.count * self._batch),
                )
                g.ip_be, g.port_be, g.uuid_field, g.uuid_key = keep[:4]
                g.period, g.last_seen, g.due, g.picks, g.item_picks = keep[4:]
                g.members = dests.count
                self._g_keep = keep
        return g if g.members else None

    def _sync(self) -> None:
        """Under the group's lock: the C fast path's counts into the group's Stats, then the
        group's tables, rate-limit flag and activity time into C."""
        group = self.group
        g = self._g
        if group is None:
            return
        if g is not None:
            _fold_counters(g, group)
        g = self._fast_tables(group) or self._g
        g.throttled = group.throttled
        g.last_activity = group.last_activity

    def _collect_for(self, dests: Destinations) -> None:
        """Collected sends all go to one destination table: send those decided for an older
        table (membership changed) or filling the arrays first."""
        tables = self._tables(dests)
        if self._items and (tables is not self._pending_tables or self._items >= self._batch):
            self._flush()
        self._pending_tables, self._pending_dests = tables, dests.count

    def _tables(self, dests: Destinations) -> tuple[Any, Any]:
        """C pointers to a destination table, cached on it until membership changes (its
        identity also tells collected sends which table they were decided for)."""
        tables = dests.native
        if tables is None:
            ffi = self._ffi
            tables = dests.native = (
                ffi.from_buffer("uint32_t[]", dests.ip_be),
                ffi.from_buffer("uint16_t[]", dests.port_be),
            )
        return tables  # type: ignore[return-value]

    # -- split fan-out -----------------------------------------------------------------

    def _flush_guarded(self, group: Group) -> None:
        try:
            self._flush()
        except Exception:
            _count_internal_error(group.stats)

    def _flush(self) -> None:
        """Send the collected datagrams of this batch: split by receiver between this
        thread and the helper when there are enough sends, else in one call."""
        k = self._items
        if not k:
            return
        self._items = 0
        keep, self._keep = self._keep, []  # alive until the sends are done
        lib = self._lib
        b_data, b_len, b_idx, b_count = self._b_data, self._b_len, self._b_idx, self._b_count
        total = sum(b_count[j] for j in range(k))
        ip_c, port_c = self._pending_tables
        nd = self._pending_dests
        fa, fb = self._b_failed
        if total >= self.split_min and nd >= 2 and self._start_helper():
            mid = (nd + 1) // 2
            self._job = (self.fd, b_data, b_len, b_idx, b_count, k, ip_c, port_c, mid, nd, fb)
            self._go.release()
            sent = lib.rn_fanout_batch(self.fd, b_data, b_len, b_idx, b_count, k, ip_c, port_c,
                                       0, mid, fa)  # fmt: skip
            self._done.acquire()
            sent += self._job_sent
            split = True
        else:
            sent = lib.rn_fanout_batch(self.fd, b_data, b_len, b_idx, b_count, k, ip_c, port_c,
                                       0, nd, fa)  # fmt: skip
            split = False
        if sent < total and self.group is not None:  # collected sends counted as sent
            stats = self.group.stats
            for j in range(k):
                failed = fa[j] + (fb[j] if split else 0)
                if failed:
                    stats.datagrams_out -= failed
                    stats.bytes_out -= failed * b_len[j]
                    stats.drops["send_failed"] += failed
        del keep

    def _start_helper(self) -> bool:
        if self._helper is None:
            if self._stop:
                return False
            self._go.acquire()
            self._done.acquire()
            self._helper = threading.Thread(
                target=self._help, name=f"relay-{self.port}-send", daemon=True
            )
            self._helper.start()
        return True

    def _help(self) -> None:
        lib = self._lib
        while True:
            self._go.acquire()
            job = self._job
            if job is None:
                return
            try:
                self._job_sent = lib.rn_fanout_batch(*job)
            except Exception:  # pragma: no cover - never leave the group thread waiting
                self._job_sent = 0
                log.exception("relay: helper sender failed")
            self._done.release()

    def _stop_helper(self) -> None:
        helper = self._helper
        if helper is not None:
            self._job = None
            self._go.release()
            helper.join(1.0)
            self._helper = None

    def fanout(self, data: bytes | memoryview, dests: Destinations, idx: np.ndarray | None) -> int:
        count = dests.count if idx is None else len(idx)
        if count == 0:
            return 0
        ffi = self._ffi
        picks = ffi.NULL if idx is None else ffi.from_buffer("int32_t[]", idx.astype(np.int32))
        if self._collect:  # sent with the rest of the batch (counted as sent; see _flush)
            self._collect_for(dests)
            j = self._items
            cdata = ffi.from_buffer(data)
            self._keep.append((cdata, picks))
            self._b_data[j], self._b_len[j] = cdata, len(data)
            self._b_idx[j], self._b_count[j] = picks, count
            self._items = j + 1
            return count
        ip_c, port_c = self._tables(dests)
        sent = self._lib.rn_fanout_send(
            self.fd, ffi.from_buffer(data), len(data), ip_c, port_c, picks, count
        )
        if sent < count and self.group is not None:
            self.group.stats.drops["send_failed"] += count - max(sent, 0)
        return max(sent, 0)

    def sendto(self, data: bytes, ip: int, port: int) -> None:
        if self._items:  # a reply goes out after the datagrams handled before it
            self._flush()
        with contextlib.suppress(OSError):
            self.sock.sendto(data, (int_to_ip(ip), port))

    def close(self) -> None:
        """Stop the thread (within ``WAIT_MS``); it closes the socket on its way out."""
        self._stop = True
        if not self._thread.is_alive() and self._thread.ident is None:
            self.sock.close()

    def join(self, timeout: float = 2.0) -> None:
        if self._thread.ident is not None:
            self._thread.join(timeout)

    @property
    def finished(self) -> bool:
        return self._stop and not self._thread.is_alive()


class PythonDataPort(asyncio.DatagramProtocol):
    """The same data port in pure Python on the event loop (no C core)."""

    def __init__(self, server: RelayServer, sock: socket.socket, port: int) -> None:
        self.server = server
        self.sock = sock
        self.port = port
        self.group: Group | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self._closed = False
        self._task = server.loop.create_task(
            server.loop.create_datagram_endpoint(lambda: self, sock=sock)
        )

    def attach(self, group: Group) -> None:
        self.group = group

    def join(self, timeout: float = 0.0) -> None:
        """Nothing to wait for: the endpoint closes on the loop."""

    @property
    def finished(self) -> bool:
        return self._closed

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.group is None:
            return
        try:
            self.group.handle(data, ip_to_int(addr[0]), addr[1], time.monotonic())
        except Exception:
            _count_internal_error(self.group.stats)

    def error_received(self, exc: Exception) -> None:  # ICMP errors of earlier sends
        log.debug("data port %d: %s", self.port, exc)

    def fanout(self, data: bytes | memoryview, dests: Destinations, idx: np.ndarray | None) -> int:
        transport = self.transport
        if transport is None:
            return 0
        addresses = dests.addresses
        targets = addresses if idx is None else [addresses[i] for i in idx.tolist()]
        for address in targets:
            transport.sendto(data, address)
        return len(targets)

    def sendto(self, data: bytes, ip: int, port: int) -> None:
        if self.transport is not None:
            self.transport.sendto(data, (int_to_ip(ip), port))

    def close(self) -> None:
        self._closed = True
        if self.transport is not None:
            self.transport.close()
        else:
            self._task.cancel()
            self.sock.close()


class _LoginProtocol(asyncio.DatagramProtocol):
    def __init__(self, server: RelayServer) -> None:
        self.server = server
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            out = self.server.core.login(data, ip_to_int(addr[0]), time.monotonic())
        except Exception:
            _count_internal_error(self.server.core.stats)
            return
        if out is not None and self.transport is not None:
            self.transport.sendto(out, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("login port: %s", exc)


# --------------------------------------------------------------------------------------
# Server
# --------------------------------------------------------------------------------------


class RelayServer:
    """A running relay on the current event loop; create it with :func:`serve`."""

    def __init__(
        self,
        config: RelayConfig,
        *,
        native: bool | None = None,
        spin_us: int = DEFAULT_SPIN_US,
        split_min: int | None = None,
    ) -> None:
        self.config = config
        self.spin_us = spin_us
        self.split_min = max(0, SPLIT_MIN_SENDS if split_min is None else split_min)
        self.loop = asyncio.get_running_loop()
        use_native = _native.lib is not None if native is None else native
        if use_native and not hasattr(_native.lib, "rn_recv_batch"):
            use_native = False
        self.native = use_native
        datalog = DataLog(config.datalog_dir) if config.datalog_dir else None
        self.datalog = datalog
        self.core = RelayCore(config, self._open_port, datalog=datalog)
        self.login_port = 0
        self._login_transport: asyncio.DatagramTransport | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._ports: list[NativeDataPort | PythonDataPort] = []
        self._closed = asyncio.Event()

    async def _start(self) -> None:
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
            lambda: _LoginProtocol(self), sock=sock
        )
        self._login_transport = transport
        self.login_port = transport.get_extra_info("sockname")[1]
        self._tasks.append(self.loop.create_task(self._housekeeping()))
        log.info(
            "relay listening on %s:%d, data ports %d-%d, %s fan-out",
            cfg.bind, self.login_port, cfg.min_data_port, cfg.max_data_port,
            "sendmmsg" if self.native else "python",
        )  # fmt: skip

    def _open_port(self, port: int) -> NativeDataPort | PythonDataPort | None:
        sock = _data_socket(self.config.bind, port)
        if sock is None:
            return None
        handle = (
            NativeDataPort(self, sock, port) if self.native else PythonDataPort(self, sock, port)
        )
        self._ports.append(handle)
        self.loop.call_soon(self._attach, port, handle)
        return handle

    def _attach(self, port: int, handle: NativeDataPort | PythonDataPort) -> None:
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
        return self.core.snapshot()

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
        self._closed.set()

    async def wait_closed(self) -> None:
        await self._closed.wait()


async def serve(
    host: str = "127.0.0.1",
    login_port: int = 0,
    *,
    config: RelayConfig | None = None,
    native: bool | None = None,
    spin_us: int = DEFAULT_SPIN_US,
    split_min: int | None = None,
) -> RelayServer:
    """Start a relay on the running loop; ``host``/``login_port`` override ``config``.

    ``native`` forces the C fan-out on (True) or off (False); default: use it if built.
    ``spin_us`` lets data-port threads busy-poll that long after traffic before sleeping.
    ``split_min``: sends of one receive batch from which they are split between two
    threads (0: never; default ``SPLIT_MIN_SENDS``).
    """
    cfg = replace(config or RelayConfig(), bind=host, login_port=login_port)
    server = RelayServer(cfg, native=native, spin_us=spin_us, split_min=split_min)
    await server._start()
    return server


class RelayThread:
    """A relay on its own thread and event loop, for tests and embedding.

    ``start()`` returns once the login port is bound (``login_port`` then holds it);
    ``stop()`` closes every socket before returning, so a new ``RelayThread`` can bind
    the same ports straight away.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        login_port: int = 0,
        *,
        config: RelayConfig | None = None,
        native: bool | None = None,
    ) -> None:
        self.host = host
        self.requested_port = login_port
        self.config = config
        self.native = native
        self.server: RelayServer | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def login_port(self) -> int:
        return self.server.login_port if self.server else 0

    def start(self, timeout: float = 10.0) -> RelayThread:
        self._ready.clear()
        self._thread = threading.Thread(target=self._run, name="rinions-relay", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RinionsError("relay thread did not start")
        if self._error is not None:
            raise self._error
        return self

    def _run(self) -> None:
        loop = self.loop = _new_loop()
        asyncio.set_event_loop(loop)
        try:
            self.server = loop.run_until_complete(
                serve(self.host, self.requested_port, config=self.config, native=self.native)
            )
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_until_complete(self.server.wait_closed())
            loop.run_until_complete(asyncio.sleep(0.01))  # let closed transports drop sockets
        finally:
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    def call(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` on the relay's loop and return its result."""
        if self.loop is None:
            raise RinionsError("relay thread is not running")

        async def invoke() -> Any:
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(invoke(), self.loop).result(10)

    def stats(self) -> dict[str, Any]:
        assert self.server is not None
        return self.call(self.server.stats)

    def stop(self) -> None:
        if self.loop is not None and self.server is not None and self._thread is not None:
            with contextlib.suppress(RuntimeError):
                self.loop.call_soon_threadsafe(self.server.close)
            self._thread.join(10)
        self._thread = None

    def __enter__(self) -> RelayThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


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
    parser.add_argument("--min-port", type=int, help="first data port (MinUdpDataPort)")
    parser.add_argument("--max-port", type=int, help="last data port (MaxUdpDataPort)")
    parser.add_argument("--max-idle-time", type=float, help="seconds an empty group lives")
    parser.add_argument(
        "--registrant-timeout", type=float, help="seconds without TRANSFER/ALIVE before expiry"
    )
    parser.add_argument("--prefix", help="required group name prefix (GroupKeyPrefix)")
    parser.add_argument("--allow-file", help="hosts allow list (Hosts_Allow_File)")
    parser.add_argument("--max-registrants", type=int, help="members per group (default 64)")
    parser.add_argument(
        "-l", "--log-file", nargs="?", const="", metavar="FILE",
        help="event log file (default <Temp_File_Dir>/anm_server.log)",
    )  # fmt: skip
    parser.add_argument(
        "-ld", "--data-log", nargs="?", const=DEFAULT_DATALOG_DIR, metavar="DIR",
        help=f"log TRANSFER_LOG/LOG frames under DIR (default {DEFAULT_DATALOG_DIR})",
    )  # fmt: skip
    parser.add_argument("--stats", type=float, metavar="SECONDS", help="print counters every N s")
    parser.add_argument("--pid-file", "-pid", metavar="FILE", help="write the process id here")
    parser.add_argument("-u", "--user", help="drop privileges to this user after binding")
    parser.add_argument("-d", "--debug", action="store_true", help="debug output")
    parser.add_argument("--no-native", action="store_true", help="pure-Python fan-out")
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


def config_from_args(args: argparse.Namespace) -> RelayConfig:
    """Config file (if any) then command-line overrides, then the allow list."""
    overrides: dict[str, Any] = {}
    for option, name in (
        ("port", "login_port"), ("bind", "bind"), ("min_port", "min_data_port"),
        ("max_port", "max_data_port"), ("max_idle_time", "max_idle_time"),
        ("registrant_timeout", "registrant_timeout"), ("allow_file", "hosts_allow_file"),
        ("max_registrants", "max_registrants"), ("data_log", "datalog_dir"),
    ):  # fmt: skip
        value = getattr(args, option, None)
        if value is not None:
            overrides[name] = value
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
                         native=False if args.no_native else None,
                         spin_us=args.spin_us, split_min=args.split_min)  # fmt: skip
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


def run(args: argparse.Namespace) -> int:
    """Run the relay until SIGINT/SIGTERM; returns the exit status."""
    config = config_from_args(args)
    _setup_logging(args, config)
    if args.pid_file:
        Path(args.pid_file).write_text(f"{os.getpid()}\n")
    _install_uvloop()
    try:
        return asyncio.run(_serve_until_signalled(args, config))
    except KeyboardInterrupt:
        return 0
    finally:
        if args.pid_file:
            with contextlib.suppress(OSError):
                os.unlink(args.pid_file)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rinions relay", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ConfigError, OSError) as exc:
        parser.exit(2, f"rinions relay: {exc}\n")
    return 2


if __name__ == "__main__":
    sys.exit(main())
