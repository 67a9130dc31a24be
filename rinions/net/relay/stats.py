"""The relay's counters and its bounds on error traffic: :class:`Stats`, :class:`DropLog`,
:class:`TokenBucket`. Pure: every time is passed in as ``now`` (seconds, monotonic)."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

log = logging.getLogger("rinions.relay")

#: Drop reasons the relay counts (plus every ``protocol.REASONS`` name).
DROP_REASONS: tuple[str, ...] = (
    "runt",
    "bad_key",
    "not_registered",
    "uuid_mismatch",
    "bad_tsz",
    "unknown_command",
    "no_data_log",
    "forbidden",
    "bad_prefix",
    "not_login",
    "no_free_port",
    "source_budget",
    "group_full",
    "oversize",
    "send_failed",
    "internal_error",
    "bad_proof",  # authenticated group: no valid signature
    "replayed",  # authenticated group: a counter not above the member's last
)

_SUMS = (
    "datagrams_in", "bytes_in", "datagrams_out", "bytes_out", "logins",
    "groups_opened", "groups_closed", "registrations", "expired", "replies_suppressed",
    "pending_reclaimed", "truncated",
)  # fmt: skip


def int_to_ip(ip: int) -> str:
    """Host-order IPv4 integer -> dotted quad."""
    return f"{(ip >> 24) & 255}.{(ip >> 16) & 255}.{(ip >> 8) & 255}.{ip & 255}"


@dataclass
class Stats:
    """Relay counters; ``snapshot()`` for printing."""

    datagrams_in: int = 0
    bytes_in: int = 0
    datagrams_out: int = 0
    bytes_out: int = 0
    logins: int = 0
    groups_opened: int = 0
    groups_closed: int = 0
    registrations: int = 0
    expired: int = 0
    replies_suppressed: int = 0
    pending_reclaimed: int = 0  #: groups closed unREGISTered (timeout or fair-share eviction)
    truncated: int = 0  #: datagrams over 2048 bytes, handled cut to 2048 as the original
    drops: Counter = field(default_factory=Counter)

    def add(self, other: Stats) -> None:
        """Accumulate ``other`` into these counters (a closed group's totals)."""
        for name in _SUMS:
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.drops.update(dict(other.drops))  # one C-level copy: safe against a writer thread

    def snapshot(self, groups: int = 0, registrants: int = 0) -> dict[str, object]:
        return {
            "datagrams_in": self.datagrams_in,
            "bytes_in": self.bytes_in,
            "datagrams_out": self.datagrams_out,
            "bytes_out": self.bytes_out,
            "logins": self.logins,
            "groups": groups,
            "groups_opened": self.groups_opened,
            "groups_closed": self.groups_closed,
            "registrants": registrants,
            "registrations": self.registrations,
            "expired": self.expired,
            "replies_suppressed": self.replies_suppressed,
            "pending_reclaimed": self.pending_reclaimed,
            "truncated": self.truncated,
            "drops": dict(self.drops),
            "dropped": sum(self.drops.values()),
        }


class DropLog:
    """Counts drops and logs them rate-limited: the first of each reason, then a summary
    at most every ``interval`` seconds (garbage floods never flood the log)."""

    def __init__(self, stats: Stats, interval: float = 10.0) -> None:
        self._stats = stats
        self._interval = interval
        self._next = float("-inf")
        self._since: Counter = Counter()

    def __call__(self, reason: str, ip: int, now: float) -> None:
        self._stats.drops[reason] += 1
        self._since[reason] += 1
        if now >= self._next:
            summary = ", ".join(f"{k}={v}" for k, v in self._since.items())
            log.warning("dropped datagrams (last from %s): %s", int_to_ip(ip), summary)
            self._since.clear()
            self._next = now + self._interval


class TokenBucket:
    """Bounds error replies to spoofable sources (reflection, 9.3.7)."""

    def __init__(self, rate: float, burst: float | None = None) -> None:
        self.rate = rate
        self.burst = burst if burst is not None else max(rate, 1.0)
        self.tokens = self.burst
        self.stamp = 0.0

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


__all__ = ["DROP_REASONS", "DropLog", "Stats", "TokenBucket", "int_to_ip"]
