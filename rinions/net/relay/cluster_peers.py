"""The seam between the relay core and other relay nodes (:mod:`rinions.net.relay.cluster`).

:class:`~rinions.net.relay.state.RelayCore` and its groups call a :class:`Peers` when one is
given; without one they are a single relay, exactly as before.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from rinions.net.relay.state import Group, Registrant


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


__all__ = ["Peers"]
