"""Authenticated groups: keys from the group secret, proofs as trailers after the original bytes.

Members who share a secret derive (scrypt, then BLAKE2b per purpose) an Ed25519 signing key
and a frame key. The LOGIN carries the verify key, so the relay (``rinions relay``, without any
configuration) puts a group's members in a group of their own, checks the signature of every
REGIST / ALIVE / DELETE / LOGOUT, and never sees anything that lets it forge: the secret, the
signing key and the frame key stay with the members. Frames carry a BLAKE2b MAC under the frame
key, which only members check, end to end, also through the original ``anm_server``.

Every proof is a trailer at the end of the datagram, after the ``num`` records an original peer
reads (bytes: :mod:`rinions.formats`, ``AUTH_*``; docs/compatibility.md). A counter in each
trailer (the sender's ``max(last + 1, unix time in microseconds)``) gives replay protection:
the relay takes a member's control messages only with a counter above its last one, and a
receiver takes a frame only once, inside a window below the highest counter it has seen.
PyNaCl (libsodium) is needed for the signatures; the frame MAC is the standard library's.
"""

from __future__ import annotations

import hashlib
import hmac
import threading
import time
from collections import OrderedDict
from typing import Any

from rinions.errors import ConfigError
from rinions.formats import (
    AUTH_CONTROL_TRAILER,
    AUTH_COUNTER_STRUCT,
    AUTH_FRAME_TRAILER,
    AUTH_KIND_CONTROL,
    AUTH_KIND_FRAME,
    AUTH_KIND_LOGIN,
    AUTH_LOGIN_TRAILER,
    AUTH_MAC_SIZE,
    AUTH_MAGIC,
    AUTH_SIGNATURE_SIZE,
    AUTH_VERIFY_KEY_SIZE,
    HDR_OFF_UUID,
    HEADER_SIZE,
    RELAY_DATAGRAM_MAX,
    UUID_LENGTH,
)

MIN_SECRET_LENGTH = 8
#: scrypt cost (about 16 MiB and a few tens of ms): the verify key and the MACs are on the
#: wire, so a guessed secret can be checked offline; this makes each guess expensive.
SCRYPT_N, SCRYPT_R, SCRYPT_P = 1 << 14, 8, 1
REPLAY_WINDOW = 256  #: frames a receiver may see out of order per sender
MAX_SENDERS = 256  #: senders a receiver keeps a replay window for (least recent forgotten)
INSTALL_HINT = "authenticated groups need PyNaCl: pip install 'pynacl>=1.5'"

_MAGIC_LEN = len(AUTH_MAGIC)
_CTL_DOMAIN = b"rinions control v1\0"
_COUNTER = AUTH_COUNTER_STRUCT
_UUID_END = HDR_OFF_UUID + UUID_LENGTH


def _nacl_signing() -> Any:
    try:
        import nacl.signing
    except ImportError as exc:
        raise ConfigError(f"group_secret: {INSTALL_HINT}") from exc
    return nacl.signing


def check_secret(secret: str) -> str:
    """The setting as given, or a one-line ConfigError."""
    if not isinstance(secret, str) or len(secret) < MIN_SECRET_LENGTH:
        raise ConfigError(
            f"group_secret must be at least {MIN_SECRET_LENGTH} characters "
            "(a long random phrase shared by the group's members)"
        )
    return secret


def _kdf(secret: str, group: bytes) -> tuple[bytes, bytes]:
    """(Ed25519 seed, frame key) from the secret; the group name salts it."""
    master = hashlib.scrypt(
        secret.encode("utf-8"), salt=b"rinions group v1\0" + group,
        n=SCRYPT_N, r=SCRYPT_R, p=SCRYPT_P, dklen=64, maxmem=64 << 20,
    )  # fmt: skip
    seed = hashlib.blake2b(master, digest_size=32, person=b"rinions-sign").digest()
    frame_key = hashlib.blake2b(master, digest_size=32, person=b"rinions-frame").digest()
    return seed, frame_key


def fingerprint(verify_key: bytes) -> bytes:
    """8 bytes naming a group's verify key (logs, the relay's group identity)."""
    return hashlib.blake2b(verify_key, digest_size=8, person=b"rinions-fp").digest()


class SendCounter:
    """Strictly increasing counters: ``max(last + 1, unix time in us)``, so a restarted
    sender starts above everything it sent before (unless the clock went back)."""

    def __init__(self) -> None:
        self._last = 0
        self._lock = threading.Lock()

    def next(self) -> int:
        with self._lock:
            self._last = max(self._last + 1, time.time_ns() // 1000)
            return self._last


class GroupKeys:
    """What a member derives from the group secret: it signs control messages, seals and
    opens frames. The signing key and the frame key never leave this object."""

    def __init__(self, secret: str, group: str | bytes) -> None:
        signing = _nacl_signing()
        name = group.encode("ascii") if isinstance(group, str) else bytes(group)
        seed, self._frame_key = _kdf(check_secret(secret), name)
        self._signer = signing.SigningKey(seed)
        self.verify_key = bytes(self._signer.verify_key)
        self._verifier = ControlVerifier(self.verify_key)
        self._counter = SendCounter()
        self.frames = FrameWindow()

    @property
    def fingerprint(self) -> bytes:
        return fingerprint(self.verify_key)

    def login_trailer(self) -> bytes:
        return AUTH_MAGIC + bytes((AUTH_KIND_LOGIN,)) + self.verify_key

    def sign(self, message: bytes | bytearray | memoryview, *, counter: int | None = None) -> bytes:
        """``message`` (a 64-byte REGIST / ALIVE / DELETE / LOGOUT) with its control trailer;
        ``counter`` None takes the next one (a given one makes an old, replayed proof)."""
        head = bytes(message) + AUTH_MAGIC + bytes((AUTH_KIND_CONTROL,))
        head += _COUNTER.pack(self._counter.next() if counter is None else counter)
        return head + self._signer.sign(_CTL_DOMAIN + head).signature

    def seal(self, frame: bytes | bytearray | memoryview, *, counter: int | None = None) -> bytes:
        """A TRANSFER with its frame trailer (counter + MAC over everything before it)."""
        head = bytes(frame) + AUTH_MAGIC + bytes((AUTH_KIND_FRAME,))
        head += _COUNTER.pack(self._counter.next() if counter is None else counter)
        if len(head) + AUTH_MAC_SIZE > RELAY_DATAGRAM_MAX:
            raise ValueError("a sealed frame must fit the relay's 2048 bytes")
        return head + self._mac(head)

    def open(self, data: bytes | memoryview) -> str | None:
        """None when ``data`` is a frame of this group seen for the first time, else the
        drop reason (``auth_missing``, ``auth_bad_mac``, ``auth_replay``)."""
        counter = frame_counter(data)
        if counter is None:
            return "auth_missing"
        body = data[: len(data) - AUTH_MAC_SIZE]
        if not hmac.compare_digest(self._mac(body), bytes(data[len(data) - AUTH_MAC_SIZE :])):
            return "auth_bad_mac"
        uuid = bytes(data[HDR_OFF_UUID:_UUID_END]).split(b"\0", 1)[0].lower()
        return None if self.frames.accept(uuid, counter) else "auth_replay"

    def proves(self, message: bytes | memoryview) -> bool:
        """Whether a control message carries a valid signature of this group."""
        return self._verifier.counter(message) is not None

    def _mac(self, body: bytes | memoryview) -> bytes:
        return hashlib.blake2b(
            body, key=self._frame_key, digest_size=AUTH_MAC_SIZE, person=b"rinions-mac"
        ).digest()


def frame_counter(data: bytes | memoryview) -> int | None:
    """The counter of a frame trailer at the end of ``data``, or None if it has none."""
    n = len(data)
    start = n - AUTH_FRAME_TRAILER
    if start < HEADER_SIZE or data[start : start + _MAGIC_LEN] != AUTH_MAGIC:
        return None
    if data[start + _MAGIC_LEN] != AUTH_KIND_FRAME:
        return None
    return _COUNTER.unpack_from(data, start + _MAGIC_LEN + 1)[0]


def login_verify_key(data: bytes | memoryview) -> bytes | None:
    """The verify key of a LOGIN's trailer (64-byte header + trailer exactly), else None."""
    if len(data) != HEADER_SIZE + AUTH_LOGIN_TRAILER:
        return None
    if data[HEADER_SIZE : HEADER_SIZE + _MAGIC_LEN] != AUTH_MAGIC:
        return None
    if data[HEADER_SIZE + _MAGIC_LEN] != AUTH_KIND_LOGIN:
        return None
    return bytes(data[HEADER_SIZE + _MAGIC_LEN + 1 :])


class ControlVerifier:
    """The relay's side: checks control signatures with the group's verify key only."""

    def __init__(self, verify_key: bytes) -> None:
        if len(verify_key) != AUTH_VERIFY_KEY_SIZE:
            raise ValueError("an Ed25519 verify key has 32 bytes")
        signing = _nacl_signing()
        import nacl.exceptions

        self._key = signing.VerifyKey(verify_key)
        self._bad = nacl.exceptions.BadSignatureError

    def counter(self, data: bytes | memoryview) -> int | None:
        """The signed counter of a control message with a valid trailer, else None."""
        n = len(data)
        start = n - AUTH_CONTROL_TRAILER
        if start < HEADER_SIZE or data[start : start + _MAGIC_LEN] != AUTH_MAGIC:
            return None
        if data[start + _MAGIC_LEN] != AUTH_KIND_CONTROL:
            return None
        cut = n - AUTH_SIGNATURE_SIZE
        try:
            self._key.verify(_CTL_DOMAIN + bytes(data[:cut]), bytes(data[cut:]))
        except self._bad:
            return None
        return _COUNTER.unpack_from(data, start + _MAGIC_LEN + 1)[0]


class FrameWindow:
    """Per sender: the highest counter seen and which of the ``REPLAY_WINDOW`` below it came,
    so a frame is taken once, reordering within the window is fine, and a replay is not."""

    def __init__(self, max_senders: int = MAX_SENDERS) -> None:
        self._state: OrderedDict[bytes, tuple[int, int]] = OrderedDict()
        self._max = max_senders

    def accept(self, sender: bytes, counter: int) -> bool:
        state = self._state.get(sender)
        if state is None:
            self._state[sender] = (counter, 1)
            if len(self._state) > self._max:
                self._state.popitem(last=False)
            return True
        high, seen = state
        if counter > high:
            shift = counter - high
            seen = ((seen << shift) | 1) if shift < REPLAY_WINDOW else 1
            self._state[sender] = (counter, seen & ((1 << REPLAY_WINDOW) - 1))
        else:
            back = high - counter
            if back >= REPLAY_WINDOW or seen >> back & 1:
                return False
            self._state[sender] = (high, seen | 1 << back)
        self._state.move_to_end(sender)
        return True

    def forget(self, sender: bytes) -> None:
        self._state.pop(sender, None)


__all__ = [
    "INSTALL_HINT", "ControlVerifier", "FrameWindow", "GroupKeys", "SendCounter", "check_secret",
    "fingerprint", "frame_counter", "login_verify_key",
]  # fmt: skip
