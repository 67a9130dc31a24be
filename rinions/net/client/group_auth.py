"""The network client's side of an authenticated group (``--group-secret``).

Keys and trailers: :mod:`rinions.net.group_auth`. This wraps them for the client: LOGIN and
control messages get their trailers on the way out, frames are sealed, and every frame that
comes in is checked here, in Python, before the receive path writes it. The C receive path
(``csrc/net/net_rx.c``) links no crypto library, so Windows/mingw builds need nothing more:
for an authenticated session it hands TRANSFERs over (``rn_rx_hand_over``) instead of writing
them, and :meth:`ClientAuth.admit` decides, then the channels' ``write`` publishes.

A member sends everything from its registered socket (the relay binds it to that address
and port), so the client's separate send socket is not used in such a session.
"""

from __future__ import annotations

from collections import Counter

from rinions.formats import HEADER_SIZE
from rinions.net.group_auth import GroupKeys


class ClientAuth:
    """Proofs for one member: ``secret`` shared by the group, ``group`` its name."""

    def __init__(self, secret: str, group: str) -> None:
        self._keys = GroupKeys(secret, group)

    @property
    def fingerprint(self) -> str:
        """The group key's fingerprint (hex), for logs: members with one secret agree."""
        return self._keys.fingerprint.hex()

    def login(self, message: bytes) -> bytes:
        """A LOGIN with the verify key: the relay opens a group of this key's own."""
        return bytes(message[:HEADER_SIZE]) + self._keys.login_trailer()

    def control(self, message: bytes) -> bytes:
        """A REGIST, ALIVE, DELETE or LOGOUT signed (fresh counter each call)."""
        return self._keys.sign(message)

    def seal(self, frame: bytes | bytearray | memoryview) -> bytes:
        return self._keys.seal(frame)

    def admit(self, data: bytes | memoryview, drops: Counter) -> bool:
        """Whether a received frame proves the secret and is new; else counted in ``drops``
        (``auth_missing``, ``auth_bad_mac``, ``auth_replay``)."""
        reason = self._keys.open(data)
        if reason is None:
            return True
        drops[reason] += 1
        return False

    def proves(self, data: bytes | memoryview) -> bool:
        """A control message (a forwarded DELETE) signed by a member of this group."""
        return self._keys.proves(data)


__all__ = ["ClientAuth"]
