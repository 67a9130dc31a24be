"""Which relay the client joins: the first of ``--relay a,b,c``, then the next when it fails.

Relay nodes joined through NATS (:mod:`rinions.net.relay.cluster`) serve every group, so a
client whose relay goes silent logs in at the next one and is back in its group. Pure: no
clock, no socket.
"""

from __future__ import annotations

from collections.abc import Sequence

Address = tuple[str, int]

#: s of silence after which a client with more than one relay moves on (with one relay the
#: default stays three keep-alive periods): its members are back within 10 s of a node loss
FAILOVER_SILENCE = 3.0


class RelayRotation:
    """The relays in order, the current one, and whether a whole round failed."""

    def __init__(self, relays: Sequence[Address]) -> None:
        if not relays:
            raise ValueError("at least one relay is needed")
        self.relays = tuple(relays)
        self.index = 0
        self._failed = 0  #: relays failed in a row since the last join

    @property
    def current(self) -> Address:
        return self.relays[self.index]

    def failed(self) -> bool:
        """The current relay is silent or unreachable: move to the next one. True when every
        relay failed since the last join (then wait before the next round)."""
        self._failed += 1
        self.index = (self.index + 1) % len(self.relays)
        return self._failed >= len(self.relays)

    def joined(self) -> None:
        self._failed = 0


__all__ = ["FAILOVER_SILENCE", "Address", "RelayRotation"]
