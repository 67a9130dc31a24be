"""The impairment models of ``rinions netem``, pure and seeded (no sockets, no clock).

A :class:`Link` is one direction of one path. It is fed ``(time, datagram)`` and returns
``(send_time, datagram)`` events; :meth:`Link.due` releases a datagram held back for
reordering when nobody came to overtake it. Times are seconds on any monotonic clock.
Every random draw comes from the link's own ``random.Random``, so a seed replays a run.

Stages, in the order a datagram meets them:

1. **Loss.** ``loss`` is the long-run fraction lost. Without ``loss_burst`` each datagram
   is lost independently. With ``loss_burst = b`` the simple Gilbert model (Gilbert-Elliott
   with loss 0 in Good and 1 in Bad) runs once per datagram: Good -> Bad with probability
   ``p``, Bad -> Good with ``r = 1/b``; a datagram is lost while Bad. Bursts of loss are
   then geometric with mean ``b`` and the loss rate is ``p / (p + r)``, so
   ``p = loss * r / (1 - loss)``. Independent loss already has mean burst ``1/(1-loss)``;
   a shorter ``b`` is refused.
2. **Duplication.** With probability ``duplicate`` a copy follows the datagram through
   the rest of the path (its own queue slot and delay draw).
3. **Rate cap.** A token bucket of ``rate_kbps`` kbit/s holding ``rate_burst`` bytes
   (at least the datagram) feeds a FIFO queue; a datagram that would wait longer than
   ``queue_ms`` is dropped on arrival (tail drop, counted as ``overflow``).
4. **Delay and jitter.** ``delay_ms`` plus ``jitter_ms`` times a draw of zero mean and
   unit variance: ``jitter_ms`` is the **standard deviation** for every distribution.
   ``normal``; ``uniform`` (half-width sqrt(3) x jitter); ``pareto`` (shape 5, shifted to
   zero mean: as low as -0.77 x jitter, a long tail of late datagrams, like Wi-Fi
   retries). A delay below 0 is cut to 0. By default delays **keep order**: a datagram
   never leaves before the one ahead of it (a queue), which raises the mean and narrows
   the spread a little when the jitter is comparable to the datagram spacing;
   ``jitter_reorders`` draws each delay alone (as Linux netem does), so datagrams may
   overtake each other and the delays have exactly the configured distribution.
5. **Reordering.** A fraction ``reorder`` (at most 0.5) of the datagrams is held back and
   sent just after the next datagram of the link, so each one arrives after a datagram
   sent later; if none comes within ``reorder_hold_ms`` it leaves then, in order.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field, fields
from typing import Any

from rinions.errors import ConfigError

__all__ = ["JITTER_DISTS", "InvalidSetting", "Link", "LinkConfig", "LinkStats", "LossModel"]

JITTER_DISTS: tuple[str, ...] = ("normal", "uniform", "pareto")
_SQRT3 = math.sqrt(3.0)
_PARETO_SHAPE = 5.0  #: a long tail whose sample spread still settles (4th moment finite)
_PARETO_MEAN = _PARETO_SHAPE / (_PARETO_SHAPE - 1.0)  # for x_m = 1
_PARETO_STD = math.sqrt(_PARETO_SHAPE / ((_PARETO_SHAPE - 1.0) ** 2 * (_PARETO_SHAPE - 2.0)))
PARETO_FLOOR = -(_PARETO_MEAN - 1.0) / _PARETO_STD  #: lowest unit draw of the pareto jitter
REORDER_GAP_S = 1e-5  #: a held datagram leaves this long after the one that overtook it
MAX_REORDER = 0.5  #: swap-with-next cannot hold back more than every other datagram


class InvalidSetting(ConfigError):
    """A model setting is out of range; ``setting`` is the LinkConfig field name."""

    def __init__(self, setting: str, message: str) -> None:
        super().__init__(message)
        self.setting = setting


@dataclass(frozen=True)
class LinkConfig:
    """One direction's impairments (module docstring: the models). 0 / None = off."""

    delay_ms: float = 0.0  #: mean one-way delay added
    jitter_ms: float = 0.0  #: standard deviation of the delay
    jitter_dist: str = "normal"  #: normal | uniform | pareto
    jitter_reorders: bool = False  #: False: a datagram never overtakes the one ahead
    loss: float = 0.0  #: long-run fraction lost, 0..1
    loss_burst: float | None = None  #: mean loss burst length (Gilbert); None: independent
    duplicate: float = 0.0  #: fraction duplicated, 0..1
    reorder: float = 0.0  #: fraction sent after the next datagram, 0..0.5
    reorder_hold_ms: float = 100.0  #: longest wait for a datagram to overtake a held one
    rate_kbps: float = 0.0  #: rate cap in kbit/s (1000 bit), 0 = none
    rate_burst: int = 3000  #: token bucket size in bytes
    queue_ms: float = 200.0  #: longest wait in the rate queue before tail drop

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "rate_kbps", "queue_ms", "reorder_hold_ms"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InvalidSetting(name, f"must be a number >= 0, not {value!r}")
        for name in ("loss", "duplicate"):
            _fraction(name, getattr(self, name), 1.0)
        _fraction("reorder", self.reorder, MAX_REORDER)
        if self.jitter_dist not in JITTER_DISTS:
            raise InvalidSetting(
                "jitter_dist", f"must be one of {', '.join(JITTER_DISTS)}, not {self.jitter_dist!r}"
            )
        if self.rate_burst < 1:
            raise InvalidSetting("rate_burst", f"must be at least 1 byte, not {self.rate_burst}")
        if self.loss_burst is not None and self.loss < 1:  # at loss 1 every burst is endless
            shortest = 1.0 / (1.0 - self.loss)
            if not (math.isfinite(self.loss_burst) and self.loss_burst >= shortest - 1e-12):
                raise InvalidSetting(
                    "loss_burst",
                    f"must be at least 1/(1-loss) = {shortest:.3g} (independent loss already has "
                    f"bursts that long), not {self.loss_burst!r}",
                )

    def describe(self) -> str:
        """One line for the start-up message."""
        parts = [f"delay {self.delay_ms:g} ms"]
        if self.jitter_ms:
            order = "may reorder" if self.jitter_reorders else "order kept"
            parts.append(f"jitter sd {self.jitter_ms:g} ms {self.jitter_dist} ({order})")
        if self.loss:
            kind = f"bursts of {self.loss_burst:g}" if self.loss_burst else "independent"
            parts.append(f"loss {self.loss:g} ({kind})")
        if self.reorder:
            parts.append(f"reorder {self.reorder:g}")
        if self.duplicate:
            parts.append(f"duplicate {self.duplicate:g}")
        if self.rate_kbps:
            parts.append(f"rate {self.rate_kbps:g} kbit/s, queue {self.queue_ms:g} ms")
        return ", ".join(parts)


def _fraction(name: str, value: float, top: float) -> None:
    if not (math.isfinite(value) and 0.0 <= value <= top):
        raise InvalidSetting(name, f"must be a fraction between 0 and {top:g}, not {value!r}")


CONFIG_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(LinkConfig))


def unit_jitter(rng: random.Random, dist: str) -> float:
    """One draw of zero mean and unit standard deviation from ``dist``."""
    if dist == "normal":
        return rng.gauss(0.0, 1.0)
    if dist == "uniform":
        return rng.uniform(-_SQRT3, _SQRT3)
    return (rng.paretovariate(_PARETO_SHAPE) - _PARETO_MEAN) / _PARETO_STD


class LossModel:
    """Independent (Bernoulli) or simple-Gilbert bursty loss, one decision per datagram."""

    def __init__(self, loss: float, burst: float | None, rng: random.Random) -> None:
        self._rng = rng
        self._loss = loss
        self._bad = False
        if burst is None or loss in (0.0, 1.0):
            self._gilbert = False
            self._p = self._r = 0.0
        else:
            self._gilbert = True
            self._r = 1.0 / burst  # Bad -> Good
            self._p = min(1.0, loss * self._r / (1.0 - loss))  # Good -> Bad

    @property
    def transition_probabilities(self) -> tuple[float, float]:
        """(p Good->Bad, r Bad->Good) of the Gilbert chain; (0, 0) when independent."""
        return self._p, self._r

    def lost(self) -> bool:
        if not self._gilbert:
            return self._loss > 0.0 and self._rng.random() < self._loss
        if self._bad:
            self._bad = self._rng.random() >= self._r
        else:
            self._bad = self._rng.random() < self._p
        return self._bad


@dataclass
class LinkStats:
    """Counters of one link (datagrams)."""

    received: int = 0
    lost: int = 0
    overflow: int = 0  #: dropped by the rate queue limit
    duplicated: int = 0
    reordered: int = 0  #: held back and overtaken
    sent: int = 0  #: events handed out (duplicates included)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class _Held:
    data: Any
    send_time: float  #: its own send time before holding
    deadline: float


@dataclass
class Link:
    """One direction of one path: ``push`` datagrams in, get ``(send_time, datagram)`` out."""

    config: LinkConfig
    rng: random.Random = field(default_factory=random.Random)
    stats: LinkStats = field(default_factory=LinkStats)

    def __post_init__(self) -> None:
        cfg = self.config
        self._loss = LossModel(cfg.loss, cfg.loss_burst, self.rng)
        self._delay = cfg.delay_ms / 1000.0
        self._jitter = cfg.jitter_ms / 1000.0
        self._rate = cfg.rate_kbps * 125.0  # bytes per second
        self._queue = cfg.queue_ms / 1000.0
        self._hold = cfg.reorder_hold_ms / 1000.0
        # hold a datagram with q such that q/(1+q) = reorder: one held at a time, so a
        # datagram arriving while another is held cannot be chosen itself
        self._hold_p = cfg.reorder / (1.0 - cfg.reorder) if cfg.reorder else 0.0
        self._tokens = float(cfg.rate_burst)
        self._tokens_at = -math.inf
        self._queue_free_at = -math.inf  #: when the rate queue's last datagram leaves
        self._last_send = -math.inf
        self._held: _Held | None = None

    # -- stages -------------------------------------------------------------------------

    def _through_queue(self, now: float, size: int) -> float | None:
        """Time the datagram leaves the rate queue, or None when it is tail-dropped."""
        if not self._rate:
            return now
        start = max(now, self._queue_free_at)
        burst = max(float(self.config.rate_burst), float(size))
        tokens = min(burst, self._tokens + (start - self._tokens_at) * self._rate)
        leave = start if tokens >= size else start + (size - tokens) / self._rate
        if leave - now > self._queue:
            return None
        self._tokens = max(0.0, tokens + (leave - start) * self._rate - size)
        self._tokens_at = leave
        self._queue_free_at = leave
        return leave

    def _delayed(self, leave: float) -> float:
        delay = self._delay
        if self._jitter:
            delay += self._jitter * unit_jitter(self.rng, self.config.jitter_dist)
        send = leave + max(0.0, delay)
        if not self.config.jitter_reorders:
            send = max(send, self._last_send)
            self._last_send = send
        return send

    # -- interface ----------------------------------------------------------------------

    def push(self, now: float, data: Any, size: int | None = None) -> list[tuple[float, Any]]:
        """A datagram arrives at ``now``; the events it causes (possibly none, or two).

        ``data`` is handed back unchanged in the events, so it may be any object (the
        proxy passes the datagram with its destination); ``size`` defaults to ``len(data)``.
        """
        self.stats.received += 1
        if size is None:
            size = len(data)
        if self._loss.lost():
            self.stats.lost += 1
            return []
        copies = [data]
        if self.config.duplicate and self.rng.random() < self.config.duplicate:
            copies.append(data)
            self.stats.duplicated += 1
        out: list[tuple[float, Any]] = []
        for copy in copies:
            leave = self._through_queue(now, size)
            if leave is None:
                self.stats.overflow += 1
                continue
            send = self._delayed(leave)
            held = self._held
            if held is not None:
                out.append((send, copy))
                release = max(held.send_time, send + REORDER_GAP_S)
                out.append((release, held.data))
                self._last_send = max(self._last_send, release)
                self._held = None
                self.stats.reordered += 1
            elif self._hold_p and self.rng.random() < self._hold_p:
                self._held = _Held(copy, send, send + self._hold)
            else:
                out.append((send, copy))
        self.stats.sent += len(out)
        return out

    def wakeup(self) -> float | None:
        """When :meth:`due` next has something to release (None: nothing held)."""
        return None if self._held is None else self._held.deadline

    def due(self, now: float) -> list[tuple[float, Any]]:
        """Release a held datagram whose wait for an overtaker has run out."""
        held = self._held
        if held is None or now < held.deadline:
            return []
        self._held = None
        self._last_send = max(self._last_send, held.deadline)
        self.stats.sent += 1
        return [(held.deadline, held.data)]


def replay(
    config: LinkConfig, arrivals: list[tuple[float, Any]], seed: int | str | None = 0
) -> tuple[list[tuple[float, bytes]], LinkStats]:
    """Run ``arrivals`` (time-sorted) through a fresh link and return every event, in send
    order, with the link's counters; the offline twin of what the proxy does."""
    link = Link(config, random.Random(seed))
    events: list[tuple[float, bytes]] = []
    for now, data in arrivals:
        events += link.due(now)
        events += link.push(now, data)
    events += link.due(math.inf)
    events.sort(key=lambda e: e[0])
    return events, link.stats
