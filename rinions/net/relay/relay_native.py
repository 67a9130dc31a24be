"""The relay's C engine: a data port served by its own thread (the only caller of the relay's C).

``csrc/net/relay_path.c`` and ``csrc/net/fanout.c`` are reached from here only. The thread runs
``rn_relay_serve``: it waits (``recvmmsg`` batches, without the GIL) and forwards a good
TRANSFER, nearly all traffic, in C (``rn_relay_transfers``: key, sender and UUID check, rate
limits, one ``sendmmsg`` to the group), so Python runs neither per datagram nor per wake-up.
Any other datagram stops the fast path and comes back to the relay logic
(:meth:`rinions.net.relay.state.Group.handle`), in arrival order, with the group's C mutex
held; :meth:`NativeDataPort.hold` takes the same mutex for the core's housekeeping.

The C fast path works on tables of its own (network-order addresses, UUIDs, and copies of the
group's ``last_seen``/``period``/``due``): they are pushed from the group after the relay logic
ran and pulled back before it runs, both under the mutex, so the group itself stays plain
Python state. When one receive batch of a big group holds enough sends (``split_min``), the
fast path and the relay logic only decide every datagram's destinations, then the sends of the
whole batch are split by receiver between the group thread and a helper sender thread
(``rn_fanout_batch``, both halves without the GIL), each receiver still served in order by one
thread.

It offers the server the same interface as :class:`rinions.net.relay.ports.PythonDataPort`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import numpy as np

from rinions import _native
from rinions.formats import KEY_LENGTH
from rinions.net.relay.config import ip_to_int
from rinions.net.relay.native_tables import Tables
from rinions.net.relay.ports import count_internal_error
from rinions.net.relay.state import Destinations, Group, int_to_ip

log = logging.getLogger("rinions.relay")

#: a data-port thread checks for shutdown this often; close() wakes it at once (an idle
#: group's thread wakes no more often than this: 50 ms cost 0.7 % of a core per idle group)
WAIT_MS = 1000


class NativeDataPort:
    """A data port served by its own thread: ``recvmmsg`` batches and one ``sendmmsg`` per
    forward. Both C calls run without the GIL, so the kernel work of different groups'
    fan-outs proceeds on both cores in parallel; only the few microseconds of Python per
    datagram that needs the relay logic are serialised."""

    def __init__(
        self, sock: socket.socket, port: int, *, split_min: int = 0, spin_us: int = 0
    ) -> None:
        ffi, lib = _native.require("relay")
        _native.require("fanout")
        self._ffi, self._lib = ffi, lib
        self.sock = sock
        self.port = port
        self.fd = sock.fileno()
        self.group: Group | None = None
        self.spin_us = spin_us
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
        self.split_min = split_min if os.cpu_count() and (os.cpu_count() or 0) > 1 else 0
        self._collect = False
        self._items = 0  # sends collected in the _b_* arrays (split fan-out)
        self._keep: list[Any] = []  # what those arrays point into
        self._pending: Tables | None = None  # the tables collected sends were decided for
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
        self._tables: Tables | None = None  # for the group's current membership
        self._g_tables: Tables | None = None  # the ones g points into
        g = self._g = ffi.new("rn_relay_group *")  # the C view of the group
        g.max_items = self._batch
        g.item_data, g.item_len, g.item_idx, g.item_count = (
            self._b_data, self._b_len, self._b_idx, self._b_count,
        )  # fmt: skip
        g.tap, g.bell = -1, 0
        self._outbox: Any = None  # the tap's copies, when tap_outbox is on
        self._direct = False  # tap_direct: the outbox is published by C
        self._taken: Any = None
        self._g_key: Any = None
        out = ffi.new("rn_relay_lock **")
        if lib.rn_relay_lock_create(out) != 0:
            raise MemoryError("cannot create a relay group lock")
        self._clock = ffi.gc(out[0], lib.rn_relay_lock_destroy)

    # -- the interface the server uses (as PythonDataPort) --------------------------------

    def attach(self, group: Group, *, serve: bool = True) -> None:
        """Wire the group (and start the port's thread, unless ``serve`` is False: then only
        :meth:`feed` brings datagrams in)."""
        self.group = group
        key = group.key.ljust(KEY_LENGTH, b"\0")[:KEY_LENGTH]
        self._g_key = self._ffi.from_buffer(key)
        self._g.key = self._g_key
        with self.hold():  # tables ready before the first datagram
            pass
        if serve:
            self._thread.start()

    def tap_outbox(self, capacity: int = 4 << 20) -> bool:
        """From now on the fast path gives the pinned member's copies to an outbox in memory
        (read with :meth:`take_tapped`) instead of sending each to it: the tap only gets a
        1-byte datagram, the bell, when the outbox was empty. Call before :meth:`attach`."""
        ffi = self._ffi
        self._outbox = ffi.new("unsigned char[]", capacity)
        g = self._g
        g.outbox, g.out_cap, g.out_used, g.out_head, g.bell = self._outbox, capacity, 0, 0, 1
        return True

    def tap_direct(self, magic: bytes, capacity: int, window: float = 0.0) -> bool:
        """The pinned member's copies packed after ``magic`` in an outbox of ``capacity``
        bytes and handed to a publisher in C (:mod:`.cluster_link_native`), one batch per
        receive batch, or per ``window`` seconds when they come quicker: no bell, no Python.
        Call before :meth:`attach`."""
        ffi = self._ffi
        self._outbox = ffi.new("unsigned char[]", capacity)
        ffi.memmove(self._outbox, magic, len(magic))
        g = self._g
        g.outbox, g.out_cap, g.bell = self._outbox, capacity, 0
        g.out_used = g.out_head = len(magic)
        g.flush_window, g.flushed_at = window, 0.0
        self._direct = True
        return True

    def cluster_handles(self) -> tuple[Any, Any, int]:
        """(the C group, its lock, the data socket) for the NATS link's route."""
        return self._g, self._clock, self.fd

    def take_tapped(self, limit: int, prefix: bytes = b"") -> list[tuple[bytes, int]]:
        """What the outbox holds, as (``prefix`` + whole entries, entries) of at most
        ``limit`` bytes each, in order; the bell rings again after it is empty."""
        if self._outbox is None or self._direct:  # (a direct outbox is published by C)
            return []
        ffi, lib = self._ffi, self._lib
        if self._taken is None or len(self._taken[0]) != limit:
            buf = ffi.new("unsigned char[]", limit)
            self._taken = (buf, memoryview(ffi.buffer(buf)), ffi.new("int32_t *"))
        buf, view, count = self._taken
        start = len(prefix)
        view[:start] = prefix
        out = []
        while True:
            size = lib.rn_relay_outbox_take(self._g, self._clock, buf + start, limit - start,
                                            count)  # fmt: skip
            if size <= 0:
                return out
            out.append((bytes(view[: start + size]), count[0]))

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """The group's mutex, which the data-port thread holds while C forwards: on entry the
        fast path's counts and times go into the group, on exit its tables go back to C."""
        self._lib.rn_relay_lock_acquire(self._clock)  # without the GIL while it waits
        try:
            self._pull()
            yield
        finally:
            try:
                self._push()
                if self._direct:  # what the relay logic forwarded meanwhile
                    self._lib.rn_relay_tap_flush(self._g)
            finally:
                self._lib.rn_relay_lock_release(self._clock)

    def feed(self, batch: Iterable[tuple[bytes, tuple[str, int]]], now: float) -> None:
        """Handle ``(datagram, (source ip, source port))`` pairs as one receive batch at
        ``now``, on the caller's thread, exactly as the serving thread handles one (the test
        seam shared with PythonDataPort; the port must be attached with ``serve=False``)."""
        if self.group is None or self._thread.ident is not None:
            raise RuntimeError("feed() needs a port attached with serve=False")
        n = 0
        for data, (host, sport) in batch:
            if n == self._batch:
                raise ValueError(f"a receive batch holds at most {self._batch} datagrams")
            size = len(data)
            if size > self._slot:
                self._lens[n] = -1
            else:
                self._view[n * self._slot : n * self._slot + size] = data
                self._lens[n] = size
            self._ips[n] = socket.htonl(ip_to_int(host))
            self._ports[n] = socket.htons(sport)
            n += 1
        self._lib.rn_relay_lock_acquire(self._clock)
        try:
            self._handle_batch(n, now)
        finally:
            self._lib.rn_relay_lock_release(self._clock)

    def fanout(self, data: bytes | memoryview, dests: Destinations, idx: np.ndarray | None) -> int:
        count = dests.count if idx is None else len(idx)
        if count == 0:
            return 0
        ffi = self._ffi
        tables = self._tables_for(dests)
        tapped = 0
        if self._direct and tables.tap >= 0:  # the tap's copy goes into the direct outbox
            idx, tapped = self._without_tap(idx, tables, data)
            count = len(idx)
            if count == 0:
                return tapped
        picks = ffi.NULL if idx is None else ffi.from_buffer("int32_t[]", idx.astype(np.int32))
        if self._collect:  # sent with the rest of the batch (counted as sent; see _flush)
            self._collect_for(tables)
            j = self._items
            cdata = ffi.from_buffer(data)
            self._keep.append((cdata, picks))
            self._b_data[j], self._b_len[j] = cdata, len(data)
            self._b_idx[j], self._b_count[j] = picks, count
            self._items = j + 1
            return count + tapped
        sent = self._lib.rn_fanout_send(
            self.fd, ffi.from_buffer(data), len(data), tables.ip_c, tables.port_c, picks, count
        )
        if sent < count and self.group is not None:
            self.group.stats.drops["send_failed"] += count - max(sent, 0)
        return max(sent, 0) + tapped

    def _without_tap(self, idx: np.ndarray | None, tables: Tables,
                     data: bytes | memoryview) -> tuple[np.ndarray, int]:  # fmt: skip
        """``idx`` (None: all) without the tap, whose copy went into the direct outbox:
        (the others, 1 when the copy was taken)."""
        tap = tables.tap
        if idx is None:
            others = tables.others
        elif (idx == tap).any():
            others = idx[idx != tap]
        else:
            return idx, 0
        cdata = self._ffi.from_buffer(data)
        return others, int(self._lib.rn_relay_tap_put(self._g, cdata, len(data)))

    def fanout_many(
        self, datagrams: Sequence[bytes | memoryview], dests: Destinations, idx: np.ndarray | None
    ) -> int:
        """:meth:`fanout` of each datagram in order, a few ``sendmmsg`` for them all (the
        cluster's deliveries from other nodes; called under :meth:`hold`)."""
        count = dests.count if idx is None else len(idx)
        if count == 0 or not datagrams:
            return 0
        ffi, lib, cap = self._ffi, self._lib, self._batch
        picks = ffi.NULL if idx is None else ffi.from_buffer("int32_t[]", idx.astype(np.int32))
        tables = self._tables_for(dests)
        b_data, b_len, b_idx, b_count = self._b_data, self._b_len, self._b_idx, self._b_count
        sent = 0
        for start in range(0, len(datagrams), cap):
            chunk = datagrams[start : start + cap]
            keep = [ffi.from_buffer(d) for d in chunk]  # alive until sent
            for j, cdata in enumerate(keep):
                b_data[j], b_len[j], b_idx[j], b_count[j] = cdata, len(chunk[j]), picks, count
            sent += lib.rn_fanout_batch(self.fd, b_data, b_len, b_idx, b_count, len(chunk),
                                        tables.ip_c, tables.port_c, 0, tables.count,
                                        ffi.NULL)  # fmt: skip
        failed = len(datagrams) * count - sent
        if failed and self.group is not None:
            self.group.stats.drops["send_failed"] += failed
        return sent

    def fanout_packed(self, body: bytes | memoryview, dests: Destinations, idx: np.ndarray | None,
                      key: bytes | None = None) -> tuple[int, int]:  # fmt: skip
        """Each datagram of a packed body ((u16 length, bytes) entries, a cluster batch after
        its magic) to ``idx`` (None: all) in order, parsed and sent in C: (sends, datagrams);
        ValueError (nothing sent) when the body is cut or holds a datagram no relay forwards
        (with ``key``: one of another group) (called under :meth:`hold`)."""
        count = dests.count if idx is None else len(idx)
        ffi = self._ffi
        picks = ffi.NULL if idx is None else ffi.from_buffer("int32_t[]", idx.astype(np.int32))
        tables = self._tables_for(dests)
        entries = ffi.new("int32_t *")
        keyed = ffi.NULL if key is None else ffi.from_buffer(key.ljust(KEY_LENGTH, b"\0"))
        sent = self._lib.rn_fanout_packed(self.fd, ffi.from_buffer(body), len(body), picks,
                                          count, tables.ip_c, tables.port_c, tables.count,
                                          keyed, entries)  # fmt: skip
        if sent < 0:
            raise ValueError("batch cut inside an entry, or one no relay forwards")
        failed = entries[0] * count - sent
        if failed and self.group is not None:
            self.group.stats.drops["send_failed"] += failed
        return sent, entries[0]

    def sendto(self, data: bytes, ip: int, port: int) -> None:
        if self._items:  # a reply goes out after the datagrams handled before it
            self._flush()
        with contextlib.suppress(OSError):
            self.sock.sendto(data, (int_to_ip(ip), port))

    def close(self) -> None:
        """Stop the thread (at once: an empty datagram to its own port wakes it; within
        ``WAIT_MS`` if that is lost); it closes the socket on its way out."""
        self._stop = True
        if self._thread.ident is None:
            self._stop_helper()
            self.sock.close()
            return
        with contextlib.suppress(OSError), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            host, port = self.sock.getsockname()[:2]
            s.sendto(b"", ("127.0.0.1" if host in ("0.0.0.0", "") else host, port))

    def join(self, timeout: float = 2.0) -> None:
        if self._thread.ident is not None:
            self._thread.join(timeout)

    @property
    def finished(self) -> bool:
        return self._stop and not self._thread.is_alive()

    # -- the serving thread ---------------------------------------------------------------

    def _serve(self) -> None:
        """``rn_relay_serve`` waits and forwards good TRANSFERs in C; it comes back, holding
        the group's mutex, only for what needs the relay logic."""
        ffi, lib, fd, lock = self._ffi, self._lib, self.fd, self._clock
        buf, slot, batch = self._buf, self._slot, self._batch
        lens, ips, ports, g = self._lens, self._ips, self._ports, self._g
        state, when = ffi.new("int[2]"), ffi.new("double *")
        need_python, spin = lib.RN_RELAY_PYTHON, self.spin_us
        try:
            while not self._stop:
                r = lib.rn_relay_serve(fd, g, lock, buf, slot, batch, lens, ips, ports,
                                       self.split_min, spin, WAIT_MS, state, state + 1,
                                       when)  # fmt: skip
                if r == need_python and self._stop:  # closing: close() woke it
                    lib.rn_relay_lock_release(lock)
                    break
                if r == need_python:  # rn_relay_serve holds the lock
                    try:
                        self._handle_batch(state[0], when[0], start=state[1])
                    finally:
                        lib.rn_relay_lock_release(lock)
                elif r < 0:
                    log.debug("recv on port %d failed: %s", self.port, os.strerror(-r))
                    time.sleep(0.01)
        finally:
            self._stop_helper()
            self.sock.close()

    def _handle_batch(self, n: int, now: float, start: int = 0) -> None:
        """The n datagrams in the receive buffers from ``start``, in order (the caller holds
        the mutex; C's tables are current). Good TRANSFERs go through the C fast path, every
        other datagram through the relay logic; a big batch has its sends collected and
        split by receiver."""
        group = self.group
        assert group is not None
        lens, ips, ports, view, slot = self._lens, self._ips, self._ports, self._view, self._slot
        collect = self.split_min > 0 and n * group.dests.count >= self.split_min
        self._collect = collect
        try:
            i = start
            while i < n:
                i = self._fast_path(i, n, now)  # TRANSFERs in C, then the logic
                if i >= n:
                    break
                if self._items >= self._batch:  # the fast path stopped: the arrays are full
                    self._flush()
                    continue
                self._pull()
                try:
                    size = lens[i]
                    ip = socket.ntohl(ips[i])
                    if size < 0:  # over the slot: its first 2048 bytes, as the original
                        group.stats.truncated += 1
                        size = slot
                    data = view[i * slot : i * slot + size]
                    group.handle(data, ip, socket.ntohs(ports[i]), now)
                finally:
                    self._push()
                i += 1
        except Exception:  # never let one datagram stop the relay
            count_internal_error(group.stats)
        finally:
            if self._direct:  # this receive batch's copies for the other nodes, published
                self._lib.rn_relay_tap_flush(self._g)  # first: theirs is the longer path
            if collect:
                self._collect = False
                try:
                    self._flush()
                except Exception:
                    count_internal_error(group.stats)
            self._pull()  # the counters into the group's Stats

    def _fast_path(self, start: int, n: int, now: float) -> int:
        """Forward datagrams start.. in C (``rn_relay_transfers``) while they are good
        TRANSFERs; returns the index of the first one the relay logic must handle."""
        g, tables = self._g, self._tables
        if tables is None or not tables.count:
            return start
        g.collect = self._collect
        if self._collect:
            self._collect_for(tables)
            g.items = self._items
        end = self._lib.rn_relay_transfers(self.fd, g, self._buf, self._slot, self._lens,
                                           self._ips, self._ports, start, n, now)  # fmt: skip
        if self._collect:
            self._items = g.items
        return end

    # -- the C tables (under the mutex) -----------------------------------------------------

    def _pull(self) -> None:
        """C -> group: the fast path's counters, the last-seen and rate-limit times it wrote,
        its latest activity time."""
        group, g, tables = self.group, self._g, self._tables
        if group is None:
            return
        if g.datagrams_in or g.datagrams_out or g.send_failed:  # (deliveries from NATS too)
            stats = group.stats
            stats.datagrams_in += g.datagrams_in
            stats.bytes_in += g.bytes_in
            stats.datagrams_out += g.datagrams_out
            stats.bytes_out += g.bytes_out
            if g.send_failed:
                stats.drops["send_failed"] += g.send_failed
            g.datagrams_in = g.bytes_in = g.datagrams_out = g.bytes_out = g.send_failed = 0
        if g.out_dropped:
            group.stats.drops["cluster_outbox_full"] += g.out_dropped
            g.out_dropped = 0
        if g.members and tables is not None and tables.version == group.dests.version:
            np.copyto(group.last_seen, tables.last_seen)
            np.copyto(group.due, tables.due)
        group.last_activity = max(group.last_activity, g.last_activity)

    def _push(self) -> None:
        """Group -> C: its membership (new tables when it changed), rates and times."""
        group, g = self.group, self._g
        if group is None:
            return
        dests = group.dests
        tables = self._tables_for(dests)
        if dests.count == 0 or len(group.key) != KEY_LENGTH or group.ident != group.name:
            g.members = 0  # every datagram goes to the relay logic (authenticated groups too)
        else:
            np.copyto(tables.period, group.period)
            np.copyto(tables.last_seen, group.last_seen)
            np.copyto(tables.due, group.due)
            if self._g_tables is not tables:  # g points into these arrays from now on
                self._g_tables = tables
                g.ip_be, g.port_be = tables.ip_c, tables.port_c
                g.uuid_field, g.uuid_key, g.period, g.last_seen, g.due = tables.keep[:5]
                g.picks, g.item_picks = tables.keep[5:]
            g.members = tables.count
            g.tap = tables.tap if self._outbox is not None else -1
        g.throttled = group.throttled
        g.last_activity = group.last_activity

    def _tables_for(self, dests: Destinations) -> Tables:
        tables = self._tables
        if tables is None or tables.version != dests.version:
            tables = self._tables = Tables(self._ffi, dests, self._batch)
        return tables

    # -- split fan-out -----------------------------------------------------------------

    def _collect_for(self, tables: Tables) -> None:
        """Collected sends all go to one destination table: send those decided for an older
        table (membership changed) or filling the arrays first."""
        if self._items and (tables is not self._pending or self._items >= self._batch):
            self._flush()
        self._pending = tables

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
        pending = self._pending
        assert pending is not None
        ip_c, port_c, nd = pending.ip_c, pending.port_c, pending.count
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


__all__ = ["WAIT_MS", "NativeDataPort"]
