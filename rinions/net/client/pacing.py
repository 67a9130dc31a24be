"""Timing policies of the network client: the outgoing frame-rate cap and retry backoff.

Both are pure (they take ``now`` and keep no clock of their own) so they are tested
without sleeping.
"""

from __future__ import annotations

import random


class FrameRateCap:
    """Decide per frame whether it may go out now, so that at most ``fps`` leave per second.

    Frames over the cap are dropped, never queued: a late frame is worth less than the next
    one. Frames arrive on a grid of ``1/fps`` slots; a frame up to half a slot early still
    takes its slot, so a source running at exactly the cap rate with jitter is never thinned.
    """

    def __init__(self, fps: float) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.period = 1.0 / fps
        self._next_due: float | None = None

    def allow(self, now: float) -> bool:
        """True if a frame arriving at ``now`` (seconds, monotonic) may be sent."""
        due = self._next_due
        if due is not None and now < due - 0.5 * self.period:
            return False
        if due is None or now - due > self.period:
            due = now  # first frame, or the source paused: restart the grid here
        self._next_due = due + self.period
        return True


class Backoff:
    """Exponential retry delays with jitter: ``initial``, doubling, at most ``maximum``."""

    def __init__(
        self,
        initial: float = 0.5,
        maximum: float = 30.0,
        jitter: float = 0.1,
        seed: int | None = None,
    ) -> None:
        self.initial = initial
        self.maximum = maximum
        self.jitter = jitter
        self._attempt = 0
        self._random = random.Random(seed)

    def next_delay(self) -> float:
        """The delay before the next attempt; each call lengthens the following one."""
        base = min(self.maximum, self.initial * (2.0**self._attempt))
        self._attempt += 1
        return base * (1.0 + self.jitter * self._random.random())

    def reset(self) -> None:
        """Start again from ``initial`` (after a success)."""
        self._attempt = 0
