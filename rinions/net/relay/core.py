"""The relay's login side and its registry of groups (sans-I/O, as
:mod:`rinions.net.relay.state`, whose :class:`~rinions.net.relay.state.Group` it opens).

Facts: ``RINIONS_SPEC.md`` 5.5 and 5.7. LOGIN opens or joins a group and answers with its
data port and key; budgets per source keep one address from opening every port.
"""

from __future__ import annotations

import logging
import random
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from rinions.formats import HDR_OFF_KEY, HEADER_SIZE, KEY_LENGTH, Command, Reply
from rinions.net import codec as protocol
from rinions.net.group_auth import login_verify_key
from rinions.net.relay.config import RelayConfig
from rinions.net.relay.members import DataLogSink, Transport, new_relay_key, printable
from rinions.net.relay.state import Group
from rinions.net.relay.stats import DropLog, Stats, TokenBucket, int_to_ip

if TYPE_CHECKING:
    from rinions.net.relay.cluster_peers import Peers

log = logging.getLogger("rinions.relay")

_KEY_END = HDR_OFF_KEY + KEY_LENGTH

def _auth() -> Any:
    from rinions.net.relay import auth_group  # it builds on this module

    return auth_group


#: Opens a data port for a new group: the I/O layer binds it and returns its Transport,
#: or None when the port is taken.
PortOpener = Callable[[int], "Transport | None"]


class RelayCore:
    """The login side and the registry of groups."""

    def __init__(
        self,
        config: RelayConfig,
        open_port: PortOpener,
        *,
        datalog: DataLogSink | None = None,
        rng: random.Random | None = None,
        peers: Peers | None = None,
    ) -> None:
        self.config = config
        self.peers = peers
        self.open_port = open_port
        self.datalog = datalog
        self.stats = Stats()
        self.drop = DropLog(self.stats)
        self.groups: dict[bytes, Group] = {}
        self.by_port: dict[int, Group] = {}
        self._rng = rng or random.Random()
        self._replies = TokenBucket(config.reply_rate)

    def login(self, data: bytes | memoryview, ip: int, now: float) -> bytes | None:
        """One datagram at the login port; returns the reply to send back, if any."""
        stats = self.stats
        stats.datagrams_in += 1
        stats.bytes_in += len(data)
        if len(data) < HEADER_SIZE:
            self.drop("runt", ip, now)
            return None
        allow = self.config.allow
        if allow is not None and not allow.allows(ip):
            self.drop("forbidden", ip, now)
            return self._refuse(data, Reply.FORBIDDEN, now)
        name_field = bytes(data[HDR_OFF_KEY:_KEY_END])
        if not name_field.startswith(self.config.group_key_prefix):
            self.drop("bad_prefix", ip, now)
            return self._refuse(data, Reply.FORBIDDEN, now)
        if data[0] != Command.LOGIN:
            self.drop("not_login", ip, now)
            return self._refuse(data, Reply.ERROR, now)
        nul = name_field.find(b"\0")
        name = name_field if nul < 0 else name_field[:nul]
        verify_key = login_verify_key(data)  # an authenticated group's LOGIN (group_auth)
        ident = name if verify_key is None else _auth().group_ident(name, verify_key)
        group = self.groups.get(ident)
        if group is None:
            refusal = self._make_room(ip, now)
            if refusal is not None:
                self.drop(refusal, ip, now)
                return self._refuse(data, Reply.NG, now)
            group = self._open_group(name, ip, now, verify_key)
        if group is None:
            self.drop("no_free_port", ip, now)
            return self._refuse(data, Reply.NG, now)
        stats.logins += 1
        log.info("login group=%s from=%s port=%d", printable(name), int_to_ip(ip), group.port)
        return self._count(protocol.patch_reply(data, Reply.OK, key=group.key, port=group.port))

    def _count(self, out: bytes) -> bytes:
        self.stats.datagrams_out += 1
        self.stats.bytes_out += len(out)
        return out

    def _refuse(self, data: bytes | memoryview, code: int, now: float) -> bytes | None:
        if not self._replies.take(now):
            self.stats.replies_suppressed += 1
            return None
        return self._count(protocol.patch_reply(data, code))

    def _make_room(self, ip: int, now: float) -> str | None:
        """Login budgets before a new group opens: a drop reason to refuse with, or None.
        At the pending cap (or with every port taken) the oldest pending group of the /24
        with the most pending groups, if more than the newcomer's, is closed: a flood can
        only push out its own kind, never starve a newcomer."""
        config = self.config
        opened_here = sum(1 for g in self.groups.values() if g.opener == ip)
        if opened_here >= config.max_groups_per_source:
            return "source_budget"
        pending = [g for g in self.groups.values() if g.pending]
        by_prefix: dict[int, list[Group]] = {}
        for g in pending:
            by_prefix.setdefault(g.opener >> 8, []).append(g)
        mine = len(by_prefix.get(ip >> 8, ()))
        if mine >= config.max_pending_per_prefix:
            return "source_budget"
        ports = config.max_data_port - config.min_data_port + 1
        if len(pending) < config.pending_cap and len(self.by_port) < ports:
            return None
        heaviest = max(by_prefix.values(), key=len, default=[])
        if len(heaviest) <= mine:
            return "no_free_port" if len(self.by_port) >= ports else "source_budget"
        victim = min(heaviest, key=lambda g: g.created)
        self.stats.pending_reclaimed += 1
        self.close_group(victim, "evicted")
        return None

    def _open_group(
        self, name: bytes, ip: int, now: float, verify_key: bytes | None = None
    ) -> Group | None:
        low, high = self.config.min_data_port, self.config.max_data_port
        span = high - low + 1
        start = self._rng.randrange(span)
        for step in range(span):
            port = low + (start + step) % span
            if port in self.by_port:
                continue
            transport = self.open_port(port)
            if transport is None:
                continue
            peers = self.peers
            key = new_relay_key().encode("ascii") if peers is None else peers.relay_key(name)
            args = (name, key, port, transport, self.config, now, self.datalog, ip, peers)
            if verify_key is None:
                group = Group(*args)
            else:
                group = _auth().AuthGroup(*args, verify_key=verify_key)
            self.groups[group.ident] = group
            self.by_port[port] = group
            self.stats.groups_opened += 1
            log.info("group open name=%s port=%d", printable(name), port)
            if peers is not None:
                peers.opened(group)
            return group
        return None

    def housekeeping(self, now: float) -> None:
        """Expire silent registrants and close idle groups (call about once a second)."""
        for group in list(self.groups.values()):
            with group.transport.hold():
                group.expire(now)
                idle = group.idle(now)
                unclaimed = group.pending and now - group.created > self.config.pending_timeout
            if unclaimed:
                self.stats.pending_reclaimed += 1
                self.close_group(group, "unclaimed")
            elif idle:
                self.close_group(group, "idle")

    def close_group(self, group: Group, why: str = "closed") -> None:
        self.groups.pop(group.ident, None)
        self.by_port.pop(group.port, None)
        if self.peers is not None:
            self.peers.closed(group)
        group.transport.close()
        with group.transport.hold():  # the I/O layer's last counts are in
            self.stats.add(group.stats)
        self.stats.groups_closed += 1
        log.info("group %s name=%s port=%d", why, printable(group.name), group.port)

    def close(self) -> None:
        for group in list(self.groups.values()):
            self.close_group(group, "shutdown")

    def snapshot(self) -> dict[str, object]:
        total = Stats()
        total.add(self.stats)
        for group in list(self.groups.values()):
            with group.transport.hold():  # the I/O layer may keep counts of its own until then
                total.add(group.stats)
        members = sum(len(g.members) - g.pinned for g in list(self.groups.values()))
        return total.snapshot(len(self.groups), members)


__all__ = ["PortOpener", "RelayCore"]
