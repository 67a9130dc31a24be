"""The seam between the relay core and other relay nodes (:mod:`rinions.net.relay.cluster`).

:class:`~rinions.net.relay.state.RelayCore` and its groups call a :class:`Peers` when one is
given; without one they are a single relay, exactly as before.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np

from rinions.formats import UUID_LENGTH
from rinions.net.relay import cluster_rules as rules

if TYPE_CHECKING:
    from rinions.net.relay.ports import DataPort
    from rinions.net.relay.state import Destinations, Group, Registrant, Stats


class Peers(Protocol):
    """Other relay nodes serving the same groups."""

    def relay_key(self, name: bytes) -> bytes:
        """The group's 16-character relay key, the same on every node (original clients drop
        datagrams whose key differs from their LOGIN's)."""

    def opened(self, group: Group) -> None:
        """A group opened here (its data port is not served yet)."""

    def closed(self, group: Group) -> None:
        """The group closes here."""

    def claim(self, group: Group, data: bytes, ip: int, sport: int) -> None:
        """Claim the REGIST ``data``'s UUID across the nodes, then answer it: with
        :meth:`Group.admit` when granted, else :meth:`Group.answer` (REGIST_DUPLI). Called
        from the thread serving the group's data port."""

    def released(self, group: Group, member: Registrant) -> None:
        """A member left this node (LOGOUT, expiry): its claim goes."""


#: s a batch is taken to span at most (a node's batches are a few ms apart)
MAX_BATCH_SPAN = 0.25
#: s of a receiver's rate that other nodes' batches may use ahead (see deliver)
DELIVERY_BURST = 0.1


class PinnedMembers:
    """The cluster's half of :class:`~rinions.net.relay.state.Group` (a mixin on the group's
    own state): the pinned member that copies every forward to the other nodes, and the
    delivery of their datagrams to this node's clients."""

    members: list[Registrant]
    dests: Destinations
    transport: DataPort
    due: np.ndarray
    period: np.ndarray
    throttled: bool
    pinned: int
    stats: Stats
    _local: tuple[int, np.ndarray]
    _delivered_at: float = float("-inf")  #: when the last batch was delivered
    unproven: int

    def _rethrottle(self) -> None:
        raise NotImplementedError

    def _add(self, member: Registrant, now: float) -> None:
        raise NotImplementedError

    def _count_out(self, sent: int, size: int) -> None:
        raise NotImplementedError

    def pin(self, ip: int, port: int, label: bytes) -> None:
        """Add a member that is not a client (the cluster's copy of every forward to the
        other nodes): it never expires and counts for no rule."""
        from rinions.net.relay.state import Registrant, int_to_ip  # (state imports us)

        field = label.ljust(UUID_LENGTH, b"\0")
        member = Registrant(ip, port, field, int_to_ip(ip), pinned=True)
        self._add(member, float("inf"))  # never silent
        self.due[member.index] = 0.0  # it receives (no ALIVE to prove it); period 0: always due
        self.unproven -= 1
        self.pinned += 1
        self._rethrottle()

    def deliver_batch(self, payload: bytes, now: float) -> int:
        """A batch from another node (:func:`~.cluster_rules.pack`) to this node's clients:
        its datagram count; ValueError, nothing sent, when it is not a whole batch. Without
        rate limits it is parsed and sent in one call (in C with the C engine)."""
        body = rules.body_of(payload)
        local = self._local_members()
        if not self.throttled and len(local):
            sent, count = self.transport.fanout_packed(body, self.dests, local, self.key)
            self.stats.datagrams_out += sent
            self.stats.bytes_out += sent * (len(body) - 2 * count) // max(count, 1)
            return count
        datagrams = rules.unpack_body(body, self.key)
        self.deliver(datagrams, now)
        return len(datagrams)

    def _local_members(self) -> np.ndarray:
        """Indices of this node's clients (not the pinned member), per membership."""
        if self._local[0] != self.dests.version:
            picks = [i for i, m in enumerate(self.members) if not m.pinned]
            self._local = (self.dests.version, np.array(picks, np.int64))
        return self._local[1]

    def deliver(self, datagrams: Sequence[bytes | memoryview], now: float) -> None:
        """Datagrams members at other nodes sent, in order: to this node's clients (their
        rate requests apply), never back to the other nodes."""
        local = self._local_members()
        if not len(local):
            return
        if not self.throttled:  # one call for the lot (a few sendmmsg in the C engine)
            sent = self.transport.fanout_many(datagrams, self.dests, local)
            self.stats.datagrams_out += sent
            self.stats.bytes_out += sent * sum(map(len, datagrams)) // len(datagrams)
            return
        # A batch holds what the other node's members sent since the last one: spread over
        # that time, its datagrams meet the rate rule as they would have one by one (with
        # one ``now`` for all, a receiver asking for any limit got one datagram per batch).
        # And they may use up to DELIVERY_BURST of the receiver's coming rate: local
        # datagrams arrive one by one and would otherwise take every slot before a batch
        # lands. Each passing datagram still moves ``due`` on by the receiver's period, so
        # over any time T a receiver gets at most (T + DELIVERY_BURST) / period.
        span = min(max(now - self._delivered_at, 0.0), MAX_BATCH_SPAN)
        self._delivered_at = now
        n = len(datagrams)
        for j, data in enumerate(datagrams):
            at = now - span * (n - 1 - j) / n
            due = local[self.due[local] <= at + DELIVERY_BURST]
            self.due[due] = np.maximum(self.due[due] + self.period[due], at)
            if len(due):
                self._count_out(self.transport.fanout(data, self.dests, due), len(data))


__all__ = ["Peers", "PinnedMembers"]
