"""The relay's rules for an authenticated group (its LOGIN carried a verify key).

Facts: :mod:`rinions.net.group_auth` and docs/guide.md, "Authenticated groups". The relay holds
only the group's Ed25519 verify key, so it can check proofs but never make one. Compared with a
plain group (:class:`~rinions.net.relay.state.Group`):

* REGIST, ALIVE, DELETE and LOGOUT count only with a valid signature whose counter is above the
  last one taken for that UUID (a captured message cannot be replayed; the relay key, new for
  every group the relay opens, is signed too, so neither can one from an earlier run).
* A member is the exact address and port it registered from: its TRANSFER, ALIVE, DELETE and
  LOGOUT count only from there. A fresh signed REGIST of a UUID from elsewhere moves it (NAT
  rebinding); no one without the secret can evict, throttle, clear or take it.
* The frames' MAC is not checked here (the relay has no frame key); members check it.

Both relay engines run these rules in Python: the C fast path hands every datagram of such a
group over (``relay_native``), and the fan-out itself is still one ``sendmmsg``.
"""

from __future__ import annotations

from typing import Any

from rinions.formats import HDR_OFF_UUID, UUID_LENGTH, Reply
from rinions.net import codec as protocol
from rinions.net.group_auth import ControlVerifier, fingerprint
from rinions.net.relay.state import Group, Registrant, int_to_ip, uuid_key

_UUID_END = HDR_OFF_UUID + UUID_LENGTH
MAX_COUNTERS = 4096  #: UUIDs whose last counter a group remembers (only signed ones count)


class AuthGroup(Group):
    """A group whose control messages need the signature of its verify key."""

    def __init__(self, *args: Any, verify_key: bytes, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.verify_key = verify_key
        self._verifier = ControlVerifier(verify_key)
        self._counters: dict[bytes, int] = {}  #: UUID key -> last counter taken

    @property
    def ident(self) -> bytes:
        return group_ident(self.name, self.verify_key)

    def _sender(
        self, data: bytes | memoryview, ip: int, sport: int, now: float
    ) -> Registrant | None:
        """The member registered from exactly (ip, sport) whose UUID matches, else drop."""
        return self._member_at(data, (ip, sport), now)

    def _controller(
        self, data: bytes | memoryview, ip: int, sport: int, now: float
    ) -> Registrant | None:
        member = self._sender(data, ip, sport, now)
        if member is None or not self._fresh(data, member.uuid_field, ip, now):
            return None
        return member

    def _fresh(self, data: bytes | memoryview, uuid_field: bytes, ip: int, now: float) -> bool:
        """A valid signature with a counter above the UUID's last one (which it becomes)."""
        counter = self._verifier.counter(data)
        if counter is None:
            self.drop("bad_proof", ip, now)
            return False
        key = uuid_key(uuid_field)
        if counter <= self._counters.get(key, 0):
            self.drop("replayed", ip, now)
            return False
        if key not in self._counters and len(self._counters) >= MAX_COUNTERS:
            self._counters.pop(next(iter(self._counters)))
        self._counters[key] = counter
        return True

    def _regist(self, data: bytes | memoryview, ip: int, sport: int, now: float) -> None:
        allow = self.config.allow
        if allow is not None and not allow.allows(ip):
            return self.drop("forbidden", ip, now)
        uuid_field = bytes(data[HDR_OFF_UUID:_UUID_END])
        if not self._fresh(data, uuid_field, ip, now):
            return None  # silently: no reply to what anyone could have sent
        self.last_activity = now
        existing = self.by_uuid.get(uuid_key(uuid_field))
        if existing is not None and (existing.ip, existing.nat_port) != (ip, sport):
            self._remove(existing, "moved")  # a fresh signed REGIST wins: NAT rebinding
            existing = None
        here = self.by_ident.get((ip, sport))
        if here is not None and here is not existing:
            self._remove(here, "replaced")  # another UUID of ours on the same socket
        if existing is not None:
            code = Reply.REGIST_ALRDY
        elif len(self.members) - self.pinned >= self.config.max_registrants:
            self.drop("group_full", ip, now)
            code = Reply.NG
        else:
            self._add(Registrant(ip, sport, uuid_field, int_to_ip(ip)), now)
            code = Reply.OK
            self.pending = False
            self.stats.registrations += 1
        out = protocol.patch_reply(data, code, port=sport)
        self.transport.sendto(out, ip, sport)
        self._count_out(1, len(out))


def group_ident(name: bytes, verify_key: bytes | None) -> bytes:
    """The relay's name for a group: its name, and for an authenticated one the verify key's
    fingerprint too (a NUL cannot be part of a name), so another secret is another group."""
    return name if verify_key is None else name + b"\0" + fingerprint(verify_key)


__all__ = ["AuthGroup", "group_ident"]
