"""Relay nodes joined through NATS (``rinions relay --cluster nats://HOST:4222``).

Every node serves any group; a group's members may log in at different nodes. The rules are
in :mod:`rinions.net.relay.cluster_rules`; this is the I/O, on the relay's event loop:

* **Out**: each group here has one *pinned* member (:meth:`Group.pin`), the cluster's tap, a
  loopback UDP socket of this module. Whatever the group forwards (TRANSFER, DELETE, the
  server's expiry DELETE) reaches it like any member, by the C fast path or the Python one
  unchanged, and goes into the group's NATS subject once, batched.
* **In**: batches from the other nodes go to this node's members only
  (:meth:`Group.deliver`, their rate requests applied).
* **Claims** (:mod:`.cluster_claims`): a REGIST is answered once its UUID is claimed in the
  JetStream key-value bucket; LOGOUT and expiry delete the claim. Heartbeats tell which
  nodes are alive: a dead node's claims may be taken over
  :data:`~rinions.net.relay.cluster_rules.DEAD_AFTER` seconds after its last heartbeat.
* **Data in C** (``engine="c"``, :mod:`.cluster_link_native`): with the C engine and the NATS
  C client, a group's copies are published by its data-port thread and other nodes' batches
  sent to its members by the link's own loop thread, which reads the client's socket;
  nothing of it runs here but the batches the relay logic must decide (rate limits, members
  not yet proven, authenticated groups), which C hands to the tap as one datagram each.
  nats-py keeps the claims and the heartbeats. While NATS is away the C client drops (and
  counts) the copies, reconnects by itself and subscribes again.
* **NATS lost**: local members keep being served (nothing local waits for NATS); datagrams
  for other nodes are dropped and counted, a REGIST is decided locally, and when NATS is
  back the node re-creates the bucket if it is gone and claims its members again (a UUID
  that a live node took meanwhile is logged and counted as a conflict: both keep serving).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import secrets
import socket
import time
from collections.abc import Coroutine
from typing import TYPE_CHECKING, Any

from rinions.errors import NativeUnavailable, RelayError
from rinions.net.relay import cluster_rules as rules
from rinions.net.relay.cluster_claims import ClusterClaims
from rinions.net.relay.cluster_link import (
    admitted,
    bucket,
    check_url,
    default_node_name,
    nats_client,
    python_drain,
    reachable,
    redacted,
    salt_of,
)
from rinions.net.relay.cluster_link_native import NativeLink, data_engine
from rinions.net.relay.cluster_rules import Claim

if TYPE_CHECKING:
    from rinions.net.relay.state import Group, Registrant

log = logging.getLogger("rinions.relay")

TAP_LABEL = b"rinions-cluster"  #: the uuid field of the pinned member
_LOOPBACK = 0x7F000001
_DRAIN_MAX = 4096  #: datagrams read from the tap per wake-up
_TAP_BUFFER = 8 * 1024 * 1024
_COUNTERS = (
    "datagrams_out", "messages_out", "bytes_out", "datagrams_in", "messages_in", "bytes_in",
    "bad_batches", "dropped_offline", "claims", "refused", "taken_over", "unconfirmed",
    "conflicts", "reconnects", "swept", "handed_over",
)  # fmt: skip


class Cluster(ClusterClaims):
    """This node's link to the others; the relay core's :class:`~.cluster_peers.Peers`.
    Create it with :meth:`connect` on the relay's event loop."""

    def __init__(
        self, nc: Any, kv: Any, salt: bytes, node: str, dead_after: float, link: Any = None,
        batch_window: float = 0.0,
    ) -> None:
        self.nc = nc
        #: the NATS C client's connection carrying the data (None: nats-py does)
        self.link = link
        #: s a group's copies may wait for more before they are published (C link only)
        self.batch_window = batch_window
        self._routes: dict[int, Any] = {}  #: by data port: NativeRoute
        self.kv = kv
        self.node = node
        self.instance = secrets.token_hex(8)
        self.loop = asyncio.get_running_loop()
        self.counts = dict.fromkeys(_COUNTERS, 0)
        self._salt = salt
        self.liveness = rules.Liveness(self.instance, time.monotonic(), dead_after)
        self._groups: dict[int, Group] = {}  #: by data port
        self._by_subject: dict[str, Group] = {}
        self._subs: dict[str, Any] = {}
        self._claims: dict[str, tuple[Claim, int]] = {}  #: key -> (claim, revision); 0 = local
        self._outbox: dict[int, list[bytes]] = {}  #: datagrams the tap got, by data port
        #: batches the C fast path packed (NativeDataPort.tap_outbox), by data port
        self._packed: dict[int, list[tuple[bytes, int]]] = {}
        self._wake = asyncio.Event()
        self._tasks: set[asyncio.Task[Any]] = set()
        self._closing = False
        self._closed = asyncio.Event()
        tap = self._tap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tap.bind(("127.0.0.1", 0))
        tap.setblocking(False)
        with contextlib.suppress(OSError):
            tap.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _TAP_BUFFER)
        self.tap_port = tap.getsockname()[1]
        self._read = lambda limit: python_drain(tap, limit)  # bells, and what Python sent
        self.loop.add_reader(tap.fileno(), self._drain)
        self._spawn(self._publisher())
        self._spawn(self._heartbeats())

    @classmethod
    async def connect(
        cls, url: str, node: str | None = None, *, dead_after: float = rules.DEAD_AFTER,
        engine: str = "python", batch_window: float = 0.0,
    ) -> Cluster:
        """Connect to NATS at ``url`` (RelayError, one line, when it cannot be reached or
        lacks JetStream), fetch the cluster salt and start serving; ``engine`` "c" (from
        :func:`data_engine`) carries the datagrams by the NATS C client, which then lets a
        group's copies wait up to ``batch_window`` s for more (fewer, bigger messages)."""
        nats = nats_client()
        node = node or default_node_name()
        holder: list[Cluster] = []

        async def on_disconnect() -> None:
            if not (holder and holder[0]._closing):
                log.warning("cluster: NATS connection lost; serving local members only")

        async def on_reconnect() -> None:
            if holder:
                holder[0]._reconnected()

        async def on_error(exc: Exception) -> None:
            log.debug("cluster: NATS: %s", exc)

        shown = redacted(url)
        try:
            await reachable(url)  # nats-py would retry a first connect for ever
            await admitted(url)  # ... and one its credentials are refused for (no message)
        except PermissionError as exc:
            raise RelayError(f"--cluster {shown}: NATS refused this node ({exc}): give its user"
                             " and password as nats://USER:PASSWORD@HOST:4222") from None
        except Exception as exc:
            raise RelayError(f"--cluster {shown}: cannot reach NATS ({exc or type(exc).__name__}):"
                             " start nats-server -js there or fix the address") from None
        try:
            nc = await nats.connect(
                url, name=f"rinions relay {node}", no_echo=True, allow_reconnect=True,
                max_reconnect_attempts=-1, reconnect_time_wait=0.5, connect_timeout=3,
                ping_interval=5, disconnected_cb=on_disconnect, reconnected_cb=on_reconnect,
                error_cb=on_error,
            )  # fmt: skip
        except Exception as exc:
            raise RelayError(f"--cluster {shown}: cannot reach NATS ({exc or type(exc).__name__}):"
                             " start nats-server -js there or fix the address") from None
        try:
            kv = await bucket(nc)
            salt = await salt_of(kv, secrets.token_hex(16).encode())
        except Exception as exc:
            await nc.close()
            raise RelayError(f"--cluster {shown}: no JetStream key-value store ({exc}): start "
                             "nats-server with -js") from None
        link = None
        if engine == "c":
            name = f"rinions relay {node} data"
            try:
                link = await asyncio.get_running_loop().run_in_executor(None, NativeLink, url,
                                                                        name)  # fmt: skip
            except (OSError, NativeUnavailable) as exc:
                await nc.close()
                raise RelayError(f"--cluster {shown}: the NATS C client cannot connect ({exc}):"
                                 " give --cluster-engine python to use nats-py") from None
        cluster = cls(nc, kv, salt, node, dead_after, link, batch_window)
        holder.append(cluster)
        await nc.subscribe(rules.HEARTBEAT_SUBJECT, cb=cluster._on_heartbeat)
        log.info("cluster: node %s (%s) joined through %s", node, cluster.instance, shown)
        return cluster

    # -- the Peers interface (called by the relay core) ----------------------------------

    def relay_key(self, name: bytes) -> bytes:
        return rules.relay_key(self._salt, name)

    def opened(self, group: Group) -> None:
        group.pin(_LOOPBACK, self.tap_port, TAP_LABEL)
        subject = rules.group_subject(group.ident)
        self._groups[group.port] = group
        self._by_subject[subject] = group
        transport = group.transport
        magic, limit = rules.BATCH_MAGIC, rules.MAX_BATCH_BYTES
        if self.link is not None and transport.tap_direct(magic, limit, self.batch_window):
            try:  # both directions in C
                self._routes[group.port] = self.link.route(transport, subject, magic,
                                                           self.tap_port)  # fmt: skip
            except OSError as exc:  # the group still serves its members here
                log.warning("cluster: group %s not linked: %s", subject, exc)
            return
        transport.tap_outbox()  # C engine: copies in memory, a 1-byte bell to the tap
        self._spawn(self._subscribe(subject))

    def closed(self, group: Group) -> None:
        if self._groups.get(group.port) is group:
            del self._groups[group.port]
            route = self._routes.pop(group.port, None)
            if route is not None:  # before the group's socket and tables go
                route.close(self.counts)
        subject = rules.group_subject(group.ident)
        if self._by_subject.get(subject) is group:
            del self._by_subject[subject]
            sub = self._subs.pop(subject, None)
            if sub is not None:
                self._spawn(sub.unsubscribe())

    def claim(self, group: Group, data: bytes, ip: int, sport: int) -> None:
        self._threadsafe(self._claim(group, data, ip, sport))

    def released(self, group: Group, member: Registrant) -> None:
        self._threadsafe(self._release(rules.claim_key(group.name, member.uuid_field)))

    # -- life -------------------------------------------------------------------------

    def close(self) -> None:
        """Stop (the relay server calls it); :meth:`wait_closed` until NATS is let go."""
        if self._closing:
            return
        self._closing = True
        self.loop.remove_reader(self._tap.fileno())
        self._tap.close()
        for task in list(self._tasks):
            task.cancel()
        routes, self._routes = self._routes, {}
        for route in routes.values():
            route.close(self.counts)
        task = self.loop.create_task(self._close_nats())
        task.add_done_callback(lambda _: self._closed.set())

    async def _close_nats(self) -> None:
        """Release our claims (a node that stops cleanly frees its members' UUIDs at once;
        a killed one after DEAD_AFTER), then let go of NATS."""
        claims, self._claims = self._claims, {}
        if self.nc.is_connected and claims:
            deletes = [self._delete(key, rev) for key, (_, rev) in claims.items() if rev]
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.gather(*deletes), rules.CLAIM_TIMEOUT)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.nc.close(), 2.0)
        if self.link is not None:
            await self.loop.run_in_executor(None, self.link.close)

    async def wait_closed(self) -> None:
        await self._closed.wait()

    def snapshot(self) -> dict[str, object]:
        now = time.monotonic()
        self._take_routes()
        return {
            "node": self.node, "instance": self.instance, "connected": self.nc.is_connected,
            "nodes": self.liveness.nodes(now), "claims": len(self._claims),
            "groups": len(self._groups), "data": "c" if self.link is not None else "python",
            "data_connected": self.link.connected if self.link is not None else None,
            "data_reconnects": self.link.reconnects if self.link is not None else None,
            **self.counts,
        }  # fmt: skip

    def _take_routes(self) -> None:
        """The C routes' counts into :attr:`counts`."""
        for route in list(self._routes.values()):
            route.take(self.counts)

    def _spawn(self, coro: Coroutine[Any, Any, Any]) -> None:
        task = self.loop.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _threadsafe(self, coro: Coroutine[Any, Any, Any]) -> None:
        """Start ``coro`` on the loop, from any thread (C data ports have their own)."""
        try:
            self.loop.call_soon_threadsafe(self._spawn, coro)
        except RuntimeError:  # the loop is closed: shutting down
            coro.close()

    # -- datagrams out: tap -> NATS ------------------------------------------------------

    def _drain(self) -> None:
        """Read what the groups forwarded to the tap (by data port) and wake the publisher.
        A 1-byte datagram is a bell: that group's fast path has packed copies waiting."""
        outbox = self._outbox
        try:
            arrived = self._read(_DRAIN_MAX)
        except OSError as exc:
            log.debug("cluster: tap: %s", exc)
            return
        rung = set()
        for port, data in arrived:
            if port in self._routes:  # a batch C handed to the relay logic
                self._deliver(self._groups.get(port), data)
                continue
            if len(data) == 1:
                rung.add(port)
                continue
            queue = outbox.get(port)
            if queue is None:
                queue = outbox[port] = []
            queue.append(data)
        for port in rung:
            self._collect(port)
        if outbox or self._packed:
            self._wake.set()

    def _collect(self, port: int) -> None:
        group = self._groups.get(port)
        if group is not None:
            batches = group.transport.take_tapped(rules.MAX_BATCH_BYTES, rules.BATCH_MAGIC)
            if batches:
                self._packed.setdefault(port, []).extend(batches)

    def _collect_all(self) -> None:
        """Collect every group's packed copies (in case a bell was lost)."""
        for port in list(self._groups):
            self._collect(port)
        if self._packed:
            self._wake.set()

    async def _publisher(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            outbox, self._outbox = self._outbox, {}
            packed, self._packed = self._packed, {}
            for port in packed.keys() | outbox.keys():
                group = self._groups.get(port)
                if group is None:
                    continue
                # the fast path's, then the relay logic's
                batches = packed.get(port, []) + list(rules.pack_counted(outbox.get(port, ())))
                await self._publish(rules.group_subject(group.ident), batches)

    async def _publish(self, subject: str, batches: list[tuple[bytes, int]]) -> None:
        """Batches (payload, datagrams in it) into the group's subject, counted."""
        counts = self.counts
        for i, (payload, datagrams) in enumerate(batches):
            if not self.nc.is_connected:
                counts["dropped_offline"] += sum(n for _, n in batches[i:])
                return
            try:
                await self.nc.publish(subject, payload)
            except Exception as exc:  # disconnected meanwhile
                log.debug("cluster: publish failed: %s", exc)
                counts["dropped_offline"] += sum(n for _, n in batches[i:])
                return
            counts["messages_out"] += 1
            counts["bytes_out"] += len(payload)
            counts["datagrams_out"] += datagrams

    # -- datagrams in: NATS -> this node's members --------------------------------------

    async def _subscribe(self, subject: str) -> None:
        sub = await self.nc.subscribe(subject, cb=self._on_batch, pending_msgs_limit=65536)
        if self._by_subject.get(subject) is None or subject in self._subs:
            await sub.unsubscribe()  # closed (or subscribed) again meanwhile
        else:
            self._subs[subject] = sub

    async def _on_batch(self, msg: Any) -> None:
        group = self._by_subject.get(msg.subject)
        if group is None:
            return
        counts = self.counts
        counts["messages_in"] += 1
        counts["bytes_in"] += len(msg.data)
        self._deliver(group, msg.data)

    def _deliver(self, group: Group | None, payload: bytes) -> None:
        """A batch from another node to this node's members, by the relay logic."""
        if group is None:
            return
        try:
            with group.transport.hold():
                self.counts["datagrams_in"] += group.deliver_batch(payload, time.monotonic())
        except ValueError as exc:
            self.counts["bad_batches"] += 1
            log.debug("cluster: dropped a batch for %s: %s", group.ident, exc)

    # -- liveness ---------------------------------------------------------------------

    async def _heartbeats(self) -> None:
        beat = json.dumps({"node": self.node, "instance": self.instance}).encode()
        next_sweep = time.monotonic() + rules.SWEEP_INTERVAL
        while True:
            self._collect_all()
            if self.nc.is_connected:
                with contextlib.suppress(Exception):
                    await self.nc.publish(rules.HEARTBEAT_SUBJECT, beat)
                if time.monotonic() >= next_sweep:
                    next_sweep = time.monotonic() + rules.SWEEP_INTERVAL
                    try:
                        await asyncio.wait_for(self._sweep(), rules.SWEEP_INTERVAL)
                    except Exception as exc:
                        log.debug("cluster: sweep: %s", exc)
            await asyncio.sleep(rules.HEARTBEAT_INTERVAL)

    async def _sweep(self) -> None:
        """Delete the claims of dead nodes that nobody took over (garbage otherwise): done
        by the live instance with the lowest id only."""
        now = time.monotonic()
        if min([self.instance, *self.liveness.nodes(now)]) != self.instance:
            return
        watcher = await self.kv.watchall(ignore_deletes=True)
        dead = []
        try:
            async for entry in watcher:
                if entry is None:  # every key seen
                    break
                claim = Claim.decode(entry.value or b"")
                if entry.key.startswith("claim.") and claim is not None and \
                        not self.liveness.alive(claim.instance, now):  # fmt: skip
                    dead.append((entry.key, entry.revision))
        finally:
            await watcher.stop()
        for key, revision in dead:
            await self._delete(key, revision)
        self.counts["swept"] += len(dead)

    async def _on_heartbeat(self, msg: Any) -> None:
        with contextlib.suppress(ValueError, KeyError, TypeError):
            self.liveness.heard(str(json.loads(msg.data)["instance"]), time.monotonic())

__all__ = ["TAP_LABEL", "Cluster", "check_url", "data_engine", "default_node_name", "python_drain"]
