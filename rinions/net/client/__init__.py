"""The network client: joins a group at a relay, streams our frames, writes everyone else's into
shared memory channels 1..21.

``config`` (options), ``session`` (LOGIN / REGIST), ``channels`` (remote channels and ordering: the
rules, in Python), ``channels_native`` (the same rules in C, GIL-free), ``pacing`` (fps cap,
backoff), ``stats`` (counters), ``network_client`` (the :class:`NetworkClient` that ties them).
"""

from rinions.net.client.config import ClientConfig
from rinions.net.client.network_client import NetworkClient

__all__ = ["ClientConfig", "NetworkClient"]
