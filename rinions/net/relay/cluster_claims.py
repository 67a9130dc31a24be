"""A relay node's claims in NATS: who is registered where, across nodes (the claim side of
:class:`~rinions.net.relay.cluster.Cluster`, a mixin on its state).

A REGIST is answered once its UUID is claimed in the JetStream key-value bucket, atomically
(a create, or an update at the revision read): a UUID registered at one node is REGIST_DUPLI
at every other, a dead node's claim (no heartbeat for DEAD_AFTER) may be taken over, LOGOUT
and expiry delete it, and after a NATS restart every node claims its members again. The
rules are in :mod:`rinions.net.relay.cluster_rules`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Coroutine
from typing import TYPE_CHECKING, Any

from rinions.formats import HDR_OFF_UUID, UUID_LENGTH, Reply
from rinions.net.relay import cluster_rules as rules
from rinions.net.relay.cluster_link import bucket, nats_client, salt_of
from rinions.net.relay.cluster_rules import Claim, Decision

if TYPE_CHECKING:
    from rinions.net.relay.state import Group

log = logging.getLogger("rinions.relay")


class ClusterClaims:
    """The claims half of a cluster node (needs its NATS connection, bucket, counters,
    liveness and groups)."""

    nc: Any
    kv: Any
    node: str
    instance: str
    counts: dict[str, int]
    liveness: rules.Liveness
    _salt: bytes
    _groups: dict[int, Group]
    _claims: dict[str, tuple[Claim, int]]

    def _spawn(self, coro: Coroutine[Any, Any, Any]) -> None:
        raise NotImplementedError

    async def _claim(self, group: Group, data: bytes, ip: int, sport: int) -> None:
        uuid_field = data[HDR_OFF_UUID : HDR_OFF_UUID + UUID_LENGTH]
        key = rules.claim_key(group.name, uuid_field)
        mine = Claim(self.node, self.instance, ip, sport)
        revision: int | None = 0  # 0: decided locally (NATS unreachable)
        if self.nc.is_connected:
            try:
                revision = await asyncio.wait_for(self._take(key, mine), rules.CLAIM_TIMEOUT)
            except Exception as exc:
                log.warning("cluster: claim of %s undecided (%s): granted locally", key, exc)
                revision = 0
        if revision == 0:
            self.counts["unconfirmed"] += 1
        if self._groups.get(group.port) is not group:  # closed meanwhile
            if revision:
                await self._delete(key, revision)
            return
        with group.transport.hold():
            if revision is None:
                group.answer(data, ip, sport, Reply.REGIST_DUPLI)
                code = Reply.REGIST_DUPLI
            else:
                code = group.admit(data, ip, sport, time.monotonic())
        if revision is None:
            self.counts["refused"] += 1
        elif code == Reply.OK:
            self.counts["claims"] += 1
            self._claims[key] = (mine, revision)
        elif code == Reply.NG and revision:  # the group filled up meanwhile
            await self._delete(key, revision)

    async def _take(self, key: str, mine: Claim) -> int | None:
        """Claim ``key`` in the bucket: its revision, or None when a live node holds it."""
        errors = nats_client().js.errors
        value = mine.encode()
        try:
            return int(await self.kv.create(key, value))
        except errors.KeyWrongLastSequenceError:
            pass
        try:
            entry = await self.kv.get(key)
        except errors.KeyNotFoundError:  # released meanwhile
            return int(await self.kv.create(key, value))
        existing = Claim.decode(entry.value or b"")
        now = time.monotonic()
        alive = existing is not None and self.liveness.alive(existing.instance, now)
        decision = rules.decide(existing, mine, alive)
        if decision is Decision.TAKEN:
            return None
        try:
            revision = int(await self.kv.update(key, value, last=entry.revision))
        except errors.KeyWrongLastSequenceError:
            return None  # another node was quicker
        if decision is Decision.TAKE:
            self.counts["taken_over"] += 1
            log.info("cluster: took over %s from dead node %s", key,
                     existing.node if existing else "?")  # fmt: skip
        return revision

    async def _release(self, key: str) -> None:
        held = self._claims.pop(key, None)
        if held is not None and held[1]:
            await self._delete(key, held[1])

    async def _delete(self, key: str, revision: int) -> None:
        """Delete our claim unless someone took it over since (then it is theirs)."""
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.kv.delete(key, last=revision), rules.CLAIM_TIMEOUT)

    # -- NATS back --------------------------------------------------------------------

    def _reconnected(self) -> None:
        self.counts["reconnects"] += 1
        self.liveness.restart(time.monotonic())
        log.info("cluster: NATS connection back; claiming %d members again", len(self._claims))
        self._spawn(self._reassert())

    async def _reassert(self) -> None:
        """After a NATS restart the bucket may be gone (memory storage): create it and the
        salt again, then claim every member of ours once more."""
        while True:  # JetStream may need a moment after the server came back
            try:
                self.kv = await bucket(self.nc)
                salt = await salt_of(self.kv, self._salt)
                break
            except Exception as exc:
                log.debug("cluster: bucket not back yet (%s)", exc)
                await asyncio.sleep(rules.HEARTBEAT_INTERVAL)
        if salt != self._salt:
            log.error("cluster: the bucket holds another salt: relay keys differ between nodes"
                      " until the groups close")  # fmt: skip
        for key, (mine, _) in list(self._claims.items()):
            try:
                revision = await self._take(key, mine)
            except Exception as exc:
                log.warning("cluster: claiming %s again failed: %s", key, exc)
                continue
            if revision is None:
                self.counts["conflicts"] += 1
                log.warning("cluster: %s was claimed by another node while NATS was away", key)
            elif key in self._claims:
                self._claims[key] = (mine, revision)


__all__ = ["ClusterClaims"]
