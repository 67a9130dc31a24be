"""The original's "minute clock": milliseconds within the current wall-clock minute.

TRANSFER headers carry it in ``msec`` (spec 5.2, 5.5) and the original estimates the round
trip from its own echoed value (5.8). It wraps every 60 s (``MINUTE_CLOCK_MODULO``), so any
comparison of two readings must be made modulo the minute: :func:`minute_delta` gives the
signed shortest distance, which is what ordering and delay checks need (spec 9.1.13).
The C receive path reads the same clock and distance from ``csrc/net/_wire.h``
(``rn_wire_minute_clock``, ``rn_wire_minute_delta``).
"""

from __future__ import annotations

import time

from rinions.formats import MINUTE_CLOCK_MODULO

_HALF_MINUTE = MINUTE_CLOCK_MODULO // 2


def minute_clock(now: float | None = None) -> int:
    """(second * 1000 + millisecond) of wall-clock time, 0..59999.

    Seconds within a minute are the same in local time and UTC (whole-minute zone
    offsets), so the epoch time is enough.
    """
    t = time.time() if now is None else now
    return int(t * 1000.0) % MINUTE_CLOCK_MODULO


def minute_delta(later: int, earlier: int) -> int:
    """Signed distance ``later - earlier`` on the 60 s circle, in -30000..29999 ms."""
    return (later - earlier + _HALF_MINUTE) % MINUTE_CLOCK_MODULO - _HALF_MINUTE


def minute_elapsed(since: int, now: int | None = None) -> int:
    """Milliseconds from ``since`` to ``now`` modulo the minute (the original's delay)."""
    current = minute_clock() if now is None else now
    return (current - since) % MINUTE_CLOCK_MODULO
