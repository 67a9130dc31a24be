"""The sockets of ``rinions netem``: one thread, a select loop and a timer heap.

The models (:mod:`rinions.net.netem.models`) decide when each datagram leaves; this module
only receives, stamps, asks the right :class:`~rinions.net.netem.models.Link`, and sends
when the heap says so. ``select`` takes microsecond timeouts (epoll rounds up to whole
milliseconds); the last ``spin_s`` before a send is busy-waited so sends land within tens
of microseconds of their time.

Like a full-cone NAT, each client source address gets one upstream socket of its own,
whatever it talks to, and with it its own pair of links (up: client -> target, down:
back). Answers from the target go back out of the listening socket the client used, so a
client sees replies from exactly the address it sent to. A relay's LOGIN reply (spec 5.5:
``port`` = the group's data port) is rewritten to a data port of the proxy's own, opened
on first sight and forwarded to the relay's data port the same way, so REGIST, TRANSFER,
ALIVE and the relay's forwarded frames all pass through the impairments.
"""

from __future__ import annotations

import contextlib
import heapq
import random
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from rinions.errors import RinionsError
from rinions.formats import HDR_OFF_PORT, HEADER_SIZE, Command, Reply
from rinions.net.netem.models import Link, LinkConfig, LinkStats

__all__ = ["NetemError", "NetemProxy"]

Addr = tuple[str, int]
SPIN_S = 0.0003  #: busy-wait this last bit before a send is due
FLOW_IDLE_S = 600.0  #: an upstream socket with no traffic either way this long is closed
BATCH = 64  #: datagrams read from one socket before looking at the timers again
MAX_DATAGRAM = 65535
_PORT = struct.Struct("!H")
_LOGIN = int(Command.LOGIN)
_OK = int(Reply.OK)


class NetemError(RinionsError):
    """The proxy cannot start (address in use, name does not resolve); says what to do."""


@dataclass
class _Flow:
    client: Addr
    upstream: socket.socket
    up: Link
    down: Link
    last: float


@dataclass
class _Counters:
    rewritten: int = 0  #: LOGIN replies whose data port was replaced
    unsolicited: int = 0  #: datagrams to an upstream socket from a remote we never sent to
    send_errors: int = 0
    flows: int = 0
    late_us_max: float = 0.0  #: worst lateness of a send against its scheduled time


def link_seed(seed: int, flow: int, direction: str) -> str:
    """Seed of the ``direction`` link of the ``flow``-th client (0 = the first one seen), so
    a run can be replayed offline with :func:`rinions.net.netem.models.replay`."""
    return f"{seed}:{flow}:{direction}"


def resolve(host: str, port: int, what: str) -> Addr:
    """IPv4 address of ``host`` as a (dotted quad, port) pair, or a NetemError."""
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise NetemError(f"{what}: host {host!r} does not resolve ({exc}); check the name") from exc
    ip, resolved_port = infos[0][4][:2]
    return ip, resolved_port


def _bind(addr: Addr, what: str) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise NetemError(
            f"{what} {addr[0]}:{addr[1]}: cannot bind ({exc.strerror or exc}); "
            "pick another port or stop what is using it"
        ) from exc
    sock.setblocking(False)
    return sock


class NetemProxy:
    """The impairment proxy; ``start()`` runs it in a thread, ``serve()`` in this one."""

    def __init__(
        self,
        listen: Addr,
        target: Addr,
        up: LinkConfig,
        down: LinkConfig,
        *,
        seed: int | None = None,
        rewrite_login: bool = True,
        spin_s: float = SPIN_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._target = resolve(target[0], target[1], "--to")
        self._up_config, self._down_config = up, down
        self.seed = random.SystemRandom().randrange(2**31) if seed is None else seed
        self._rewrite = rewrite_login
        self._spin = spin_s
        self._clock = clock
        self._sel = selectors.SelectSelector()  # microsecond timeouts (epoll: ms, rounded up)
        self._listeners: dict[socket.socket, Addr] = {}
        self._listener_for: dict[Addr, socket.socket] = {}
        self._flows: dict[Addr, _Flow] = {}
        self._flow_of: dict[socket.socket, _Flow] = {}
        self._heap: list[tuple[float, int, socket.socket, bytes, Addr]] = []
        self._seq = 0
        self._counters = _Counters()
        self._lock = threading.Lock()  # stats() from another thread
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._buf = bytearray(MAX_DATAGRAM)
        try:
            listen_ip = resolve(listen[0], listen[1], "--listen")
            self._host = listen_ip[0]
            self._add_listener(listen_ip, self._target, "--listen")
        except NetemError:
            self._close_all()
            raise

    # -- public ---------------------------------------------------------------------------

    @property
    def address(self) -> Addr:
        """The (host, port) clients send to (the real port when 0 was asked for)."""
        return self._listener_for[self._target].getsockname()[:2]

    @property
    def target(self) -> Addr:
        return self._target

    def data_ports(self) -> dict[int, int]:
        """Relay data port -> the proxy's port standing in for it."""
        with self._lock:
            return {
                remote[1]: sock.getsockname()[1]
                for remote, sock in self._listener_for.items()
                if remote != self._target
            }

    def stats(self) -> dict[str, object]:
        """Counters per direction (summed over clients) and of the proxy itself."""
        with self._lock:
            up, down = LinkStats(), LinkStats()
            for flow in self._flows.values():
                for total, link in ((up, flow.up), (down, flow.down)):
                    for key, value in link.stats.as_dict().items():
                        setattr(total, key, getattr(total, key) + value)
            c = self._counters
            return {
                "up": up.as_dict(), "down": down.as_dict(), "flows": c.flows,
                "clients": len(self._flows), "rewritten_logins": c.rewritten,
                "unsolicited": c.unsolicited, "send_errors": c.send_errors,
                "late_us_max": round(c.late_us_max, 1), "seed": self.seed,
            }  # fmt: skip

    def start(self) -> NetemProxy:
        """Serve in a daemon thread until :meth:`close`."""
        self._thread = threading.Thread(target=self.serve, name="rinions-netem", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving (from any thread) and close every socket."""
        self._stop.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
            self._thread = None

    def __enter__(self) -> NetemProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve(self) -> None:
        """The loop: wait for a datagram or the next due send, whichever comes first."""
        last_sweep = self._clock()
        try:
            while not self._stop.is_set():
                timeout = self._timeout()
                for key, _ in self._sel.select(timeout):
                    if key.data is None:
                        self._drain_wake()
                    else:
                        self._receive(key.fileobj, key.data)  # type: ignore[arg-type]
                now = self._clock()
                self._release_held(now)
                self._send_due()
                if now - last_sweep > 1.0:
                    self._sweep(now)
                    last_sweep = now
        finally:
            self._close_all()

    # -- loop parts -----------------------------------------------------------------------

    def _timeout(self) -> float | None:
        due = self._heap[0][0] if self._heap else None
        for flow in self._flows.values():
            for link in (flow.up, flow.down):
                wake = link.wakeup()
                if wake is not None and (due is None or wake < due):
                    due = wake
        if due is None:
            return 1.0
        wait = due - self._clock()
        if wait <= self._spin:
            return 0.0
        return min(1.0, wait - self._spin)

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(64):
                pass
        except OSError:
            pass

    def _receive(self, sock: socket.socket, role: str) -> None:
        buf = self._buf
        for _ in range(BATCH):
            try:
                n, source = sock.recvfrom_into(buf)
            except BlockingIOError:
                return
            except OSError:  # ICMP port unreachable of an earlier send, and the like
                continue
            now = self._clock()
            data = bytes(buf[:n])
            if role == "listen":
                self._from_client(sock, source[:2], now, data)
            else:
                self._from_remote(sock, source[:2], now, data)

    def _from_client(self, listener: socket.socket, client: Addr, now: float, data: bytes) -> None:
        flow = self._flows.get(client) or self._new_flow(client, now)
        flow.last = now
        remote = self._listeners[listener]
        with self._lock:
            events = flow.up.push(now, (flow.upstream, data, remote), len(data))
        self._schedule(events)

    def _from_remote(self, upstream: socket.socket, remote: Addr, now: float, data: bytes) -> None:
        flow = self._flow_of.get(upstream)
        listener = self._listener_for.get(remote)
        if flow is None or listener is None:
            self._counters.unsolicited += 1
            return
        flow.last = now
        if (
            self._rewrite and remote == self._target and len(data) >= HEADER_SIZE
            and data[0] == _LOGIN and data[1] == _OK
        ):  # fmt: skip
            data = self._rewrite_login(data)
        with self._lock:
            events = flow.down.push(now, (listener, data, flow.client), len(data))
        self._schedule(events)

    def _rewrite_login(self, data: bytes) -> bytes:
        (relay_port,) = _PORT.unpack_from(data, HDR_OFF_PORT)
        remote = (self._target[0], relay_port)
        sock = self._listener_for.get(remote)
        if sock is None:
            try:
                sock = self._add_listener((self._host, 0), remote, "data port")
            except NetemError:
                return data  # out of ports: the client then talks to the relay directly
        buf = bytearray(data)
        _PORT.pack_into(buf, HDR_OFF_PORT, sock.getsockname()[1])
        self._counters.rewritten += 1
        return bytes(buf)

    def _release_held(self, now: float) -> None:
        for flow in self._flows.values():
            for link in (flow.up, flow.down):
                wake = link.wakeup()
                if wake is not None and wake <= now:
                    with self._lock:
                        events = link.due(now)
                    self._schedule(events)

    def _schedule(self, events: list[tuple[float, tuple[socket.socket, bytes, Addr]]]) -> None:
        for when, (sock, data, dest) in events:
            self._seq += 1
            heapq.heappush(self._heap, (when, self._seq, sock, data, dest))

    def _send_due(self) -> None:
        heap = self._heap
        clock = self._clock
        while heap:
            when = heap[0][0]
            now = clock()
            if when > now:
                if when - now > self._spin:
                    return
                while clock() < when:  # the last fraction of a millisecond
                    pass
                now = clock()
            _, _, sock, data, dest = heapq.heappop(heap)
            late = (now - when) * 1e6
            if late > self._counters.late_us_max:
                self._counters.late_us_max = late
            try:
                sock.sendto(data, dest)
            except OSError:
                self._counters.send_errors += 1

    def _sweep(self, now: float) -> None:
        with self._lock:
            for client, flow in list(self._flows.items()):
                if now - flow.last > FLOW_IDLE_S and flow.up.wakeup() is None \
                        and flow.down.wakeup() is None:  # fmt: skip
                    del self._flows[client]
                    del self._flow_of[flow.upstream]
                    self._sel.unregister(flow.upstream)
                    flow.upstream.close()

    # -- sockets --------------------------------------------------------------------------

    def _add_listener(self, addr: Addr, remote: Addr, what: str) -> socket.socket:
        sock = _bind(addr, what)
        with self._lock:
            self._listeners[sock] = remote
            self._listener_for[remote] = sock
        self._sel.register(sock, selectors.EVENT_READ, "listen")
        return sock

    def _new_flow(self, client: Addr, now: float) -> _Flow:
        upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        upstream.bind(("0.0.0.0", 0))
        upstream.setblocking(False)
        index = self._counters.flows
        self._counters.flows += 1
        flow = _Flow(
            client, upstream,
            Link(self._up_config, random.Random(link_seed(self.seed, index, "up"))),
            Link(self._down_config, random.Random(link_seed(self.seed, index, "down"))),
            now,
        )  # fmt: skip
        with self._lock:
            self._flows[client] = flow
            self._flow_of[upstream] = flow
        self._sel.register(upstream, selectors.EVENT_READ, "upstream")
        return flow

    def _close_all(self) -> None:
        with self._lock:
            socks = [*self._listeners, *self._flow_of, self._wake_r, self._wake_w]
            self._listeners.clear()
            self._flow_of.clear()  # the flows stay, for stats()
        for sock in socks:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(sock)
            sock.close()
        self._sel.close()

