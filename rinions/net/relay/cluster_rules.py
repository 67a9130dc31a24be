"""The rules relay nodes share through NATS, without I/O: names, batches, claims, liveness.

:mod:`rinions.net.relay.cluster` does the talking; everything it decides is here, with time
passed in, so it is tested without a NATS server.

* Each group has one NATS subject (:func:`group_subject`). A node sends every datagram its
  group forwards once into it, several datagrams to one NATS message (:func:`pack`); every
  other node serving the group fans them out to its own members.
* The relay key of a group is the same on every node: an HMAC of the group name under a
  cluster salt the first node stored in the key-value bucket (:func:`relay_key`), so a
  LOGIN is answered at once, without asking NATS.
* A UUID is claimed in the bucket (JetStream key-value ``create``, atomic across nodes).
  An existing claim is ours, free to take over (its node stopped sending heartbeats), or
  someone else's: REGIST_DUPLI (:func:`decide`).
"""

from __future__ import annotations

import base64
import enum
import hashlib
import hmac
import json
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from rinions.formats import HDR_OFF_KEY, HEADER_SIZE, KEY_LENGTH, RELAY_DATAGRAM_MAX

BUCKET = "rinions"  #: the JetStream key-value bucket of claims and the salt
SALT_KEY = "salt"
SUBJECT_PREFIX = "rinions.group."
HEARTBEAT_SUBJECT = "rinions.nodes"
HEARTBEAT_INTERVAL = 0.5  #: s between a node's heartbeats
#: s without a heartbeat after which a node counts as dead and its claims may be taken over
#: (its members need a few seconds more to notice the silence and log in elsewhere)
DEAD_AFTER = 2.0
SWEEP_INTERVAL = 3.0  #: s between looks for dead nodes' claims nobody took over
CLAIM_TIMEOUT = 1.0  #: s a REGIST waits for the bucket before it is decided locally
MAX_BATCH_BYTES = 60_000  #: payload of one NATS message (the server's default limit: 1 MB)

BATCH_MAGIC = b"RN1"  #: leads every batch: format version 1
_LEN = struct.Struct(">H")


def group_token(name: bytes) -> str:
    """The group name as NATS subject and key text (any bytes: hex)."""
    return name.hex() or "-"


def group_subject(name: bytes) -> str:
    return SUBJECT_PREFIX + group_token(name)


def claim_key(name: bytes, uuid_field: bytes) -> str:
    """The bucket key of a UUID in a group; the UUID compared as the relay does (up to the
    NUL, ASCII case folded)."""
    uuid = uuid_field.split(b"\0", 1)[0].lower()
    return f"claim.{group_token(name)}.{uuid.hex() or '-'}"


def relay_key(salt: bytes, name: bytes) -> bytes:
    """16 characters in the original's alphabet (base64 with ``/`` -> ``x``, ``+`` -> ``X``),
    the same on every node for one salt and group name."""
    digest = hmac.new(salt, b"rinions relay key\0" + name, hashlib.sha256).digest()
    text = base64.b64encode(digest[:12]).decode("ascii")
    return text.replace("/", "x").replace("+", "X").encode("ascii")[:KEY_LENGTH]


# -- batches ------------------------------------------------------------------------------


def pack(datagrams: Iterable[bytes | memoryview], limit: int = MAX_BATCH_BYTES) -> Iterator[bytes]:
    """NATS payloads carrying ``datagrams`` in order: ``RN1`` then (u16 length, bytes) each,
    every payload at most ``limit`` bytes (one datagram over it travels alone; ValueError
    for one that no batch of MAX_BATCH_BYTES holds)."""
    return (payload for payload, _ in pack_counted(datagrams, limit))


def pack_counted(
    datagrams: Iterable[bytes | memoryview], limit: int = MAX_BATCH_BYTES
) -> Iterator[tuple[bytes, int]]:
    """:func:`pack`'s payloads with the number of datagrams each carries."""
    parts: list[bytes | memoryview] = [BATCH_MAGIC]
    size = len(BATCH_MAGIC)
    for datagram in datagrams:
        n = len(datagram)
        if len(BATCH_MAGIC) + 2 + n > MAX_BATCH_BYTES:
            raise ValueError(f"a datagram of {n} bytes does not fit a batch")
        if size + 2 + n > limit and len(parts) > 1:
            yield b"".join(parts), (len(parts) - 1) // 2
            parts, size = [BATCH_MAGIC], len(BATCH_MAGIC)
        parts += (_LEN.pack(n), datagram)
        size += 2 + n
    if len(parts) > 1:
        yield b"".join(parts), (len(parts) - 1) // 2


def body_of(payload: bytes) -> memoryview:
    """A batch's entries after its magic; ValueError when it is not a batch of ours (no node
    packs more than MAX_BATCH_BYTES: a relay's datagrams are far shorter)."""
    if payload[: len(BATCH_MAGIC)] != BATCH_MAGIC:
        raise ValueError("not a rinions batch (or a newer version)")
    if len(payload) > MAX_BATCH_BYTES:
        raise ValueError(f"a batch of {len(payload)} bytes: more than a node packs")
    return memoryview(payload)[len(BATCH_MAGIC) :]


def unpack(payload: bytes, key: bytes | None = None) -> list[memoryview]:
    """The datagrams of one batch; ValueError when it is not a whole batch of ours."""
    return unpack_body(body_of(payload), key)


def unpack_body(body: bytes | memoryview, key: bytes | None = None) -> list[memoryview]:
    """The datagrams of a batch's entries ((u16 length, bytes) each; the C engine's
    ``rn_fanout_packed`` parses the same); ValueError when one is cut or is not what a
    relay forwards: shorter than a header, longer than the original's 2048-byte buffer, or
    (``key`` given: the group's) with another key. A node packs only what its group
    forwards, so such a batch was never packed by a node: none of it reaches a member."""
    view = memoryview(body)
    out = []
    at, end = 0, len(view)
    while at < end:
        if at + 2 > end:
            raise ValueError("batch cut inside a length")
        (n,) = _LEN.unpack_from(view, at)
        at += 2
        if at + n > end:
            raise ValueError("batch cut inside a datagram")
        if not HEADER_SIZE <= n <= RELAY_DATAGRAM_MAX:
            raise ValueError(f"a datagram of {n} bytes: no relay forwards one")
        if key is not None and view[at + HDR_OFF_KEY : at + HDR_OFF_KEY + KEY_LENGTH] != key:
            raise ValueError("a datagram with another group's key")
        out.append(view[at : at + n])
        at += n
    return out


# -- claims -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Claim:
    """Who holds a UUID: the node (its name for people, its instance for the rules) and the
    member's address there."""

    node: str
    instance: str  #: random per node process: a restarted node is a new instance
    ip: int
    port: int

    def encode(self) -> bytes:
        fields = {"node": self.node, "instance": self.instance, "ip": self.ip, "port": self.port}
        return json.dumps(fields, separators=(",", ":")).encode()

    @classmethod
    def decode(cls, raw: bytes) -> Claim | None:
        """None for a value that is not a claim (written by something else)."""
        try:
            fields = json.loads(raw)
            return cls(str(fields["node"]), str(fields["instance"]), int(fields["ip"]),
                       int(fields["port"]))  # fmt: skip
        except (ValueError, KeyError, TypeError):
            return None


class Decision(enum.Enum):
    OURS = "ours"  #: this node's own claim (a repeated REGIST, a stale entry of ours)
    TAKE = "take"  #: its node is dead or the value is not a claim: overwrite it
    TAKEN = "taken"  #: held by a member at a live node: REGIST_DUPLI


def decide(existing: Claim | None, mine: Claim, owner_alive: bool) -> Decision:
    """What a REGIST meets when the UUID's key exists already. This node's own entries are
    its to overwrite: the relay core checked its local members before asking."""
    if existing is None:
        return Decision.TAKE
    if existing.instance == mine.instance:
        return Decision.OURS
    return Decision.TAKEN if owner_alive else Decision.TAKE


class Liveness:
    """Which node instances sent a heartbeat lately. Right after (re)connecting nothing is
    known yet, so for ``dead_after`` every other instance counts as alive: a node never takes
    over claims before it could have heard their owners."""

    def __init__(self, me: str, now: float, dead_after: float = DEAD_AFTER) -> None:
        self.me = me
        self.dead_after = dead_after
        self._since = now
        self._heard: dict[str, float] = {}

    def restart(self, now: float) -> None:
        """Forget what was heard (NATS came back: the others may have changed)."""
        self._since = now
        self._heard.clear()

    def heard(self, instance: str, now: float) -> None:
        self._heard[instance] = now

    def alive(self, instance: str, now: float) -> bool:
        if instance == self.me:
            return True
        last = self._heard.get(instance, self._since)
        return now - last <= self.dead_after

    def nodes(self, now: float) -> list[str]:
        """The other instances alive now."""
        return sorted(i for i, t in self._heard.items() if now - t <= self.dead_after)


__all__ = [
    "BATCH_MAGIC", "BUCKET", "CLAIM_TIMEOUT", "DEAD_AFTER", "HEARTBEAT_INTERVAL",
    "HEARTBEAT_SUBJECT", "MAX_BATCH_BYTES", "SALT_KEY", "SUBJECT_PREFIX", "SWEEP_INTERVAL",
    "Claim", "Decision",
    "Liveness", "claim_key", "decide", "group_subject", "group_token", "pack", "relay_key",
    "unpack",
]  # fmt: skip
