"""Sans-I/O core of the animation relay: groups, registrants, throttles, expiry.

Facts: ``RINIONS_SPEC.md`` 5.5 and 5.7; none of the bugs of 9.3. Nothing here touches a
socket, a clock or a thread: datagrams come in with the sender's address and a ``now``
(seconds, monotonic), and every send goes through a :class:`Transport` the I/O layer
provides, so the whole protocol is tested without the network. The I/O layer (the Python
ports or the C engine, ``relay_native``) decides how datagrams reach :meth:`Group.handle`;
where it runs a group on a thread of its own, :meth:`Transport.hold` keeps everything else
out while the core changes the group from outside (housekeeping, snapshots, close).

Hot path (TRANSFER): one key compare, one dict lookup, one numpy scalar store, then one
``Transport.fanout`` call with a prebuilt destination table (vectorised per-receiver
throttle only when some receiver asked for a lower rate).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

import numpy as np

from rinions.formats import (
    HDR_OFF_KEY,
    HDR_OFF_PORT,
    HDR_OFF_TSZ,
    HDR_OFF_UUID,
    HEADER_SIZE,
    KEY_LENGTH,
    RELAY_DATAGRAM_MAX,
    UUID_LENGTH,
    Command,
    Reply,
)
from rinions.net import codec as protocol
from rinions.net.relay.cluster_peers import PinnedMembers
from rinions.net.relay.config import RelayConfig
from rinions.net.relay.members import (
    DataLogSink,
    Destinations,
    Registrant,
    Transport,
    new_relay_key,
    printable,
    uuid_key,
)
from rinions.net.relay.stats import DROP_REASONS, DropLog, Stats, int_to_ip

if TYPE_CHECKING:
    from rinions.net.relay.cluster_peers import Peers

log = logging.getLogger("rinions.relay")

_KEY_END = HDR_OFF_KEY + KEY_LENGTH
_UUID_END = HDR_OFF_UUID + UUID_LENGTH
_PORT_HI, _PORT_LO = HDR_OFF_PORT, HDR_OFF_PORT + 1
_TSZ_HI, _TSZ_LO = HDR_OFF_TSZ, HDR_OFF_TSZ + 1
_TRANSFER = int(Command.TRANSFER)
_TRANSFER_LOG = int(Command.TRANSFER_LOG)
_UNPROVEN = np.inf  #: ``due`` of a member that has not proven it receives
_LOG_FAMILY = frozenset({int(Command.LOG), int(Command.LOG_START), int(Command.LOG_STOP)})


class Group(PinnedMembers):
    """One relay group: a data port, a relay key and its registrants."""

    def __init__(
        self,
        name: bytes,
        key: bytes,
        port: int,
        transport: Transport,
        config: RelayConfig,
        now: float,
        datalog: DataLogSink | None = None,
        opener: int = 0,
        peers: Peers | None = None,
    ) -> None:
        self.name = name
        self.peers = peers
        self.pinned = 0  #: members that are not clients (counted by no rule)
        self._local: tuple[int, np.ndarray] = (-1, np.zeros(0, np.int64))
        self.opener = opener  #: host-order IPv4 of the LOGIN that opened it (budgets)
        self.pending = True  #: nobody has REGISTered yet (closed after pending_timeout)
        self.key = key
        self.port = port
        self.transport = transport
        self.config = config
        self.stats = Stats()  #: this group's counters (one writer: the group's I/O)
        self.drop = DropLog(self.stats)
        self.datalog = datalog
        self.created = now
        self.last_activity = now
        self.members: list[Registrant] = []
        self.by_ident: dict[tuple[int, int], Registrant] = {}
        self.by_uuid: dict[bytes, Registrant] = {}
        self.last_seen = np.zeros(0)
        self.period = np.zeros(0)  #: seconds between forwards per receiver (0 = all)
        self.due = np.zeros(0)  #: next time a forward to the receiver is allowed
        self.throttled = False
        self.unproven = 0  #: members that have not yet sent an ALIVE from their address
        self.dests = Destinations()

    # -- datagrams ---------------------------------------------------------------------

    def handle(self, data: bytes | memoryview, ip: int, sport: int, now: float) -> None:
        """One datagram from (``ip``, ``sport``) arrived at the data port."""
        stats = self.stats
        stats.datagrams_in += 1
        n = len(data)
        if n > RELAY_DATAGRAM_MAX:  # as the original: what fits its buffer goes on
            data, n = data[:RELAY_DATAGRAM_MAX], RELAY_DATAGRAM_MAX
            stats.truncated += 1
        stats.bytes_in += n
        if n < HEADER_SIZE:
            return self.drop("runt", ip, now)
        if data[HDR_OFF_KEY:_KEY_END] != self.key:
            return self.drop("bad_key", ip, now)
        command = data[0]
        if command in (_TRANSFER, _TRANSFER_LOG):
            member = self._sender(data, ip, sport, now)
            if member is None:
                return None
            self.last_seen[member.index] = now
            self.last_activity = now
            if command == _TRANSFER_LOG:
                tsz = (data[_TSZ_HI] << 8) | data[_TSZ_LO]
                if not HEADER_SIZE <= tsz <= n:
                    return self.drop("bad_tsz", ip, now)
                if self.datalog is not None:
                    self._to_datalog(data, member)
                data = data[:tsz]
            return self._forward(data, now)
        if command == Command.ALIVE:
            return self._alive(data, ip, sport, now)
        if command == Command.REGIST:
            return self._regist(data, ip, sport, now)
        if command == Command.DELETE:
            member = self._controller(data, ip, sport, now)
            if member is not None:
                self.last_activity = now
                self._announce(data)
            return None
        if command == Command.LOGOUT:
            member = self._controller(data, ip, sport, now)
            if member is not None:
                self.last_activity = now
                self._remove(member, "logout")
            return None
        if command in _LOG_FAMILY:
            if self.datalog is None:
                return self.drop("no_data_log", ip, now)
            member = self._sender(data, ip, sport, now)
            if member is not None:
                self._to_datalog(data, member)
            return None
        return self.drop("unknown_command", ip, now)

    def _sender(
        self, data: bytes | memoryview, ip: int, sport: int, now: float
    ) -> Registrant | None:
        """The registrant (source IP, header port) whose UUID matches, else drop (the
        original rule: its clients send TRANSFER, DELETE and LOGOUT from other sockets)."""
        return self._member_at(data, (ip, (data[_PORT_HI] << 8) | data[_PORT_LO]), now)

    def _member_at(
        self, data: bytes | memoryview, ident: tuple[int, int], now: float
    ) -> Registrant | None:
        """The registrant known as ``ident`` (IP, port) if the datagram's UUID is its own,
        else None with the drop counted."""
        ip = ident[0]
        member = self.by_ident.get(ident)
        if member is None:
            self.drop("not_registered", ip, now)
            return None
        uuid = data[HDR_OFF_UUID:_UUID_END]
        if uuid != member.uuid_field and uuid_key(uuid) != uuid_key(member.uuid_field):
            self.drop("uuid_mismatch", ip, now)
            return None
        return member

    #: ALIVE, DELETE, LOGOUT: the sender as for data (authenticated groups check a proof too)
    _controller = _sender

    def _announce(self, data: bytes | memoryview) -> None:
        """A DELETE to every member that has proven it receives (see :meth:`_add`)."""
        idx = None if not self.unproven else np.flatnonzero(np.isfinite(self.due))
        sent = self.transport.fanout(data, self.dests, idx) if idx is None or len(idx) else 0
        self._count_out(sent, len(data))

    @property
    def ident(self) -> bytes:
        """The key of the relay's group registry (an authenticated group adds its key's)."""
        return self.name

    def _count_out(self, sent: int, size: int) -> None:
        self.stats.datagrams_out += sent
        self.stats.bytes_out += sent * size

    def _forward(self, data: bytes | memoryview, now: float) -> None:
        if not self.throttled:
            sent = self.transport.fanout(data, self.dests, None)
        else:
            due = self.due
            idx = np.flatnonzero(due <= now)
            if not len(idx):
                return
            due[idx] = np.maximum(due[idx] + self.period[idx], now)
            sent = self.transport.fanout(data, self.dests, idx)
        self._count_out(sent, len(data))

    def _alive(self, data: bytes | memoryview, ip: int, sport: int, now: float) -> None:
        member = self._controller(data, ip, sport, now)
        if member is None:
            return
        i = member.index
        self.last_seen[i] = now
        self.last_activity = now
        if sport == member.nat_port and self.due[i] == _UNPROVEN:  # from where data go
            self.due[i] = now
            self.unproven -= 1
        fps = data[_TSZ_HI] | (data[_TSZ_LO] << 8)  # host (little-endian) order, 5.2
        if fps:
            self.period[i] = (1000 // fps) / 1000.0
        self._rethrottle()

    def _rethrottle(self) -> None:
        self.throttled = bool(self.unproven or np.any(self.period > 0))

    def _regist(self, data: bytes | memoryview, ip: int, sport: int, now: float) -> None:
        allow = self.config.allow
        if allow is not None and not allow.allows(ip):
            # silently, as the original; later packets need a registrant, so checking the
            # allow list here covers every data-port command
            return self.drop("forbidden", ip, now)
        self.last_activity = now
        code = self._register(data, ip, sport, now, claimed=self.peers is None)
        if code is None:  # other nodes first: the claim's answer comes through admit()
            assert self.peers is not None
            self.peers.claim(self, bytes(data), ip, sport)
        else:
            self.answer(data, ip, sport, code)

    def admit(self, data: bytes, ip: int, sport: int, now: float) -> int:
        """The cluster granted the REGIST's UUID: register (checked again, the group may
        have changed meanwhile) and answer; returns the reply code."""
        code = self._register(data, ip, sport, now, claimed=True)
        assert code is not None
        self.answer(data, ip, sport, code)
        return code

    def answer(self, data: bytes | memoryview, ip: int, sport: int, code: int) -> None:
        out = protocol.patch_reply(data, code, port=sport)
        self.transport.sendto(out, ip, sport)
        self._count_out(1, len(out))

    def _register(
        self, data: bytes | memoryview, ip: int, sport: int, now: float, claimed: bool
    ) -> int | None:
        uuid_field = bytes(data[HDR_OFF_UUID:_UUID_END])
        existing = self.by_uuid.get(uuid_key(uuid_field))
        same_sender = self.by_ident.get((ip, sport))
        if same_sender is not None and same_sender is not existing:
            self._remove(same_sender, "replaced")  # this socket now registers another UUID
            same_sender = None
        blind = existing is not None and self.due[existing.index] == _UNPROVEN
        if blind and existing is not same_sender:  # never proved it receives: a squatter
            self._remove(existing, "replaced")  # that is blind, or its first ALIVE was lost
            existing = None
        if same_sender is not None:
            code = Reply.REGIST_ALRDY  # a repeated REGIST from the same socket
        elif existing is not None:
            code = Reply.REGIST_DUPLI
        elif len(self.members) - self.pinned >= self.config.max_registrants:
            self.drop("group_full", ip, now)
            code = Reply.NG
        elif sum(m.ip == ip for m in self.members) >= self.config.max_members_per_source:
            self.drop("source_budget", ip, now)
            code = Reply.NG
        elif not claimed:
            return None
        else:
            member = Registrant(ip, sport, uuid_field, int_to_ip(ip))
            self._add(member, now)
            code = Reply.OK
            self.pending = False
            self.stats.registrations += 1
            log.info(
                "regist group=%s uuid=%s from=%s:%d members=%d",
                printable(self.name), printable(member.uuid), member.ip_text, sport,
                len(self.members),
            )  # fmt: skip
        return code

    def _to_datalog(self, data: bytes | memoryview, member: Registrant) -> None:
        assert self.datalog is not None
        self.datalog.handle(self.name, bytes(data), member.ip_text)

    # -- membership --------------------------------------------------------------------

    def _add(self, member: Registrant, now: float) -> None:
        """A new member receives nothing until an ALIVE comes from the address it
        registered from (original clients send one from there at once): a forged REGIST
        alone never turns the group's traffic on a victim (issue 13, finding 4). Until then
        its ``due`` is infinite, which both engines' throttle read as "not yet"."""
        member.index = len(self.members)
        self.members.append(member)
        self.by_ident[(member.ip, member.nat_port)] = member
        self.by_uuid[uuid_key(member.uuid_field)] = member
        self.last_seen = np.append(self.last_seen, now)
        self.period = np.append(self.period, 0.0)
        self.due = np.append(self.due, _UNPROVEN)
        self.unproven += 1
        self.throttled = True
        self.dests.rebuild(self.members)

    def _remove(self, member: Registrant, why: str) -> None:
        keep = np.array([m is not member for m in self.members], bool)
        self.unproven -= int(self.due[member.index] == _UNPROVEN)
        self.members = [m for m in self.members if m is not member]
        for i, m in enumerate(self.members):
            m.index = i
        self.by_ident.pop((member.ip, member.nat_port), None)
        self.by_uuid.pop(uuid_key(member.uuid_field), None)
        self.last_seen = self.last_seen[keep]
        self.period = self.period[keep]
        self.due = self.due[keep]
        self._rethrottle()
        self.dests.rebuild(self.members)
        log.info(
            "%s group=%s uuid=%s from=%s:%d members=%d",
            why, printable(self.name), printable(member.uuid), member.ip_text, member.nat_port,
            len(self.members),
        )  # fmt: skip
        if self.peers is not None:
            self.peers.released(self, member)

    def expire(self, now: float) -> int:
        """Remove registrants silent for ``registrant_timeout``; each is announced to the
        group (itself included) with a server DELETE, as the original does."""
        stale = np.flatnonzero(self.last_seen < now - self.config.registrant_timeout)
        for member in [self.members[i] for i in stale]:
            self._announce(protocol.server_delete(self.key, member.uuid))
            self._remove(member, "expired")
            self.stats.expired += 1
        return len(stale)

    def idle(self, now: float) -> bool:
        """Empty and without a handled command for ``max_idle_time``: close it."""
        quiet = now - self.last_activity > self.config.max_idle_time
        return quiet and len(self.members) <= self.pinned


def __getattr__(name: str) -> Any:
    """``RelayCore`` moved to :mod:`rinions.net.relay.core` (it builds on this module)."""
    if name == "RelayCore":
        from rinions.net.relay.core import RelayCore

        return RelayCore
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "DROP_REASONS", "Destinations", "Group", "Registrant", "Stats", "Transport",
    "int_to_ip", "new_relay_key", "uuid_key",
]  # fmt: skip
