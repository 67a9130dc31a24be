"""What a relay group is made of: its members, their fan-out table, and the I/O it needs.

Split from :mod:`rinions.net.relay.state` (which re-exports these names): the registrant
records, the destination table the engines send from, the transport and data-log protocols,
and the original's rules for UUIDs and relay keys.
"""

from __future__ import annotations

import base64
import secrets
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from rinions.formats import KEY_LENGTH


class Transport(Protocol):
    """What the I/O layer provides for one data port."""

    def fanout(self, data: bytes | memoryview, dests: Destinations, idx: np.ndarray | None) -> int:
        """Send ``data`` to every destination (``idx`` None) or to ``dests[idx]``;
        returns the number of datagrams sent."""

    def sendto(self, data: bytes, ip: int, port: int) -> None:
        """Send one datagram (replies, server DELETE)."""

    def hold(self) -> AbstractContextManager[object]:
        """A context in which nothing else touches the group: the I/O layer may run its
        datagrams on another thread (entered for housekeeping, snapshots and close)."""

    def close(self) -> None: ...


class DataLogSink(Protocol):
    def handle(self, group: bytes, data: bytes, ip: str) -> None: ...


class Destinations:
    """The fan-out table of a group, rebuilt on every membership change: ``version`` tells a
    cache (the C engine's tables) that it is stale."""

    def __init__(self) -> None:
        self.members: tuple[Registrant, ...] = ()
        self.addresses: list[tuple[str, int]] = []  #: (dotted quad, NAT port) per member
        self.count = 0
        self.version = 0

    def rebuild(self, members: list[Registrant]) -> None:
        self.members = tuple(members)
        self.addresses = [(m.ip_text, m.nat_port) for m in members]
        self.count = len(members)
        self.version += 1


@dataclass(eq=False)
class Registrant:
    ip: int  #: host-order IPv4 of the REGIST source
    nat_port: int  #: source port of the REGIST: where data go, and the header port later
    uuid_field: bytes  #: the 36 uuid bytes as registered
    ip_text: str
    index: int = 0
    pinned: bool = False  #: not a client: the cluster's copy to other nodes (Group.pin)

    @property
    def uuid(self) -> bytes:
        nul = self.uuid_field.find(b"\0")
        return self.uuid_field if nul < 0 else self.uuid_field[:nul]


def uuid_key(field: bytes | memoryview) -> bytes:
    """A UUID field compared as the original does: up to the NUL, case-insensitive
    (ASCII letters only, as the C engine folds them)."""
    raw = bytes(field)
    nul = raw.find(b"\0")
    return (raw if nul < 0 else raw[:nul]).lower()


def printable(raw: bytes) -> str:
    """Network bytes for a log line: printable ASCII only (no control characters)."""
    return "".join(chr(b) if 32 <= b < 127 else "?" for b in raw)


def new_relay_key() -> str:
    """16 random characters from ``secrets``, in the original's alphabet (base64 with
    ``/`` -> ``x`` and ``+`` -> ``X``)."""
    raw = base64.b64encode(secrets.token_bytes(KEY_LENGTH * 3 // 4)).decode("ascii")
    return raw.replace("/", "x").replace("+", "X")


__all__ = [
    "DataLogSink", "Destinations", "Registrant", "Transport", "new_relay_key", "printable",
    "uuid_key",
]  # fmt: skip
