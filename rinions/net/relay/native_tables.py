"""The C fast path's copy of a group's membership (for :mod:`rinions.net.relay.relay_native`,
the only caller of the relay's C): numpy arrays in the byte order C reads, and the cffi
pointers into them that ``rn_relay_group`` holds."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from rinions.formats import UUID_LENGTH
from rinions.net.relay.members import uuid_key

if TYPE_CHECKING:
    from rinions.net.relay.members import Destinations


class Tables:
    """The C fast path's copy of one membership (``Destinations.version``)."""

    def __init__(self, ffi: Any, dests: Destinations, batch: int) -> None:
        members = dests.members
        n = len(members)
        self.version = dests.version
        self.ip_be = np.array([m.ip for m in members], np.uint32).astype(">u4").view(np.uint32)
        self.port_be = (
            np.array([m.nat_port for m in members], np.uint16).astype(">u2").view(np.uint16)
        )
        fields = b"".join(m.uuid_field.ljust(UUID_LENGTH, b"\0") for m in members)
        keys = b"".join(uuid_key(m.uuid_field).ljust(UUID_LENGTH, b"\0") for m in members)
        self.period, self.last_seen, self.due = np.zeros(n), np.zeros(n), np.zeros(n)
        self.ip_c = ffi.from_buffer("uint32_t[]", self.ip_be)
        self.port_c = ffi.from_buffer("uint16_t[]", self.port_be)
        self.keep = (
            ffi.from_buffer(fields),
            ffi.from_buffer(keys),
            ffi.from_buffer("double[]", self.period),
            ffi.from_buffer("double[]", self.last_seen),
            ffi.from_buffer("double[]", self.due),
            ffi.new("int32_t[]", max(n, 1)),
            ffi.new("int32_t[]", max(n, 1) * batch),
        )
        self.count = n
        #: the pinned member (the cluster's tap), whose copies C puts in the outbox; -1: none
        self.tap = next((i for i, m in enumerate(members) if m.pinned), -1)
        #: every member but the tap (where the tap's copy goes into a direct outbox)
        self.others = np.array([i for i in range(n) if i != self.tap], np.int32)


__all__ = ["Tables"]
