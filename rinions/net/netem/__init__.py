"""``rinions netem``: a userspace UDP impairment proxy to rehearse distant connections.

:mod:`.models` holds the impairments (pure, seeded, tested without sockets),
:mod:`.proxy` the sockets and timers, :mod:`.command` the command line.
"""

from __future__ import annotations

from rinions.net.netem.models import JITTER_DISTS, Link, LinkConfig, LinkStats, replay
from rinions.net.netem.proxy import NetemError, NetemProxy

__all__ = ["JITTER_DISTS", "Link", "LinkConfig", "LinkStats", "NetemError", "NetemProxy", "replay"]
