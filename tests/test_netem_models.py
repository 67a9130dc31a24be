"""The impairment models of ``rinions netem`` against their definitions (no sockets).

Statistical checks use tolerances of about four standard errors of the estimate, so a
correct model fails one of them far less than once in a thousand runs; every draw is
seeded, so a failure replays exactly.
"""

from __future__ import annotations

import math
import random
import statistics

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rinions.errors import ConfigError
from rinions.net.netem.models import (
    JITTER_DISTS,
    PARETO_FLOOR,
    REORDER_GAP_S,
    InvalidSetting,
    Link,
    LinkConfig,
    LossModel,
    replay,
)

SPACING = 1 / 30  #: a 30 fps sender


def stream(n: int, spacing: float = SPACING, size: int = 100) -> list[tuple[float, bytes]]:
    """``n`` datagrams ``spacing`` apart, each naming its index."""
    return [(i * spacing, i.to_bytes(4, "big").ljust(size, b"\0")) for i in range(n)]


def index(data: bytes) -> int:
    return int.from_bytes(data[:4], "big")


def delays(config: LinkConfig, n: int, seed: int = 1, spacing: float = SPACING) -> list[float]:
    """One-way delay of every delivered datagram, in seconds."""
    events, _ = replay(config, stream(n, spacing), seed)
    return [t - index(d) * spacing for t, d in events]


def loss_pattern(loss: float, burst: float | None, n: int, seed: int) -> list[bool]:
    model = LossModel(loss, burst, random.Random(seed))
    return [model.lost() for _ in range(n)]


def bursts(pattern: list[bool]) -> list[int]:
    out, run = [], 0
    for lost in pattern:
        if lost:
            run += 1
        elif run:
            out.append(run)
            run = 0
    if run:
        out.append(run)
    return out


# -- loss ----------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(loss=st.floats(0.005, 0.4), seed=st.integers(0, 2**32))
def test_independent_loss_has_the_configured_rate(loss, seed):
    n = 20000
    lost = sum(loss_pattern(loss, None, n, seed))
    sigma = math.sqrt(n * loss * (1 - loss))
    assert abs(lost - n * loss) < 4.5 * sigma + 1


@settings(max_examples=15, deadline=None)
@given(loss=st.floats(0.01, 0.2), extra=st.floats(0.0, 6.0), seed=st.integers(0, 2**32))
def test_gilbert_loss_has_the_configured_rate_and_mean_burst(loss, extra, seed):
    burst = 1 / (1 - loss) + extra
    n = int(max(20000, 500 * burst / loss))  # about 500 bursts
    pattern = loss_pattern(loss, burst, n, seed)
    runs = bursts(pattern)
    assert len(runs) > 250
    # burst lengths are geometric with mean b: standard error of the mean ~ sqrt(b(b-1)/k)
    se_burst = math.sqrt(burst * max(burst - 1, 0.05) / len(runs))
    assert abs(statistics.fmean(runs) - burst) < 4.5 * se_burst
    # the loss count is a sum over bursts: its spread grows with the burst length
    rate = sum(pattern) / n
    se_rate = math.sqrt(loss * (1 - loss) * (2 * burst - 1) / n)
    assert abs(rate - loss) < 4.5 * se_rate


def test_gilbert_transition_probabilities_follow_the_definition():
    p, r = LossModel(0.03, 4.0, random.Random(0)).transition_probabilities
    assert r == pytest.approx(0.25)
    assert p / (p + r) == pytest.approx(0.03)  # stationary share of Bad = loss rate


def test_independent_loss_bursts_are_as_short_as_they_can_be():
    runs = bursts(loss_pattern(0.2, None, 50000, 3))
    assert statistics.fmean(runs) == pytest.approx(1 / (1 - 0.2), rel=0.05)


def test_loss_bursts_shorter_than_independent_loss_are_refused():
    with pytest.raises(InvalidSetting) as err:
        LinkConfig(loss=0.5, loss_burst=1.5)
    assert err.value.setting == "loss_burst"
    LinkConfig(loss=0.5, loss_burst=2.0)  # exactly independent: allowed


def test_all_or_nothing_loss():
    events, stats = replay(LinkConfig(loss=1.0), stream(100))
    assert events == [] and stats.lost == 100
    events, stats = replay(LinkConfig(loss=1.0, loss_burst=3.0), stream(10))
    assert events == [] and stats.lost == 10


# -- delay and jitter ----------------------------------------------------------------------


@pytest.mark.parametrize("dist", JITTER_DISTS)
def test_jitter_is_a_standard_deviation_around_the_delay(dist):
    n = 20000
    config = LinkConfig(delay_ms=100, jitter_ms=10, jitter_dist=dist, jitter_reorders=True)
    values = delays(config, n, seed=7)
    assert len(values) == n
    mean, sd = statistics.fmean(values), statistics.pstdev(values)
    assert abs(mean - 0.100) < 4.5 * 0.010 / math.sqrt(n)
    # sd of a sample sd: normal ~ sd/sqrt(2n); the heavy-tailed Pareto needs more room
    assert sd == pytest.approx(0.010, rel=0.03 if dist != "pareto" else 0.08)


def test_distribution_shapes():
    n = 20000
    uniform = delays(LinkConfig(delay_ms=50, jitter_ms=10, jitter_dist="uniform",
                                jitter_reorders=True), n)  # fmt: skip
    half_width = math.sqrt(3) * 0.010
    assert min(uniform) >= 0.050 - half_width - 1e-12
    assert max(uniform) <= 0.050 + half_width + 1e-12
    assert min(uniform) < 0.050 - 0.95 * half_width  # it fills its support
    pareto = delays(LinkConfig(delay_ms=50, jitter_ms=10, jitter_dist="pareto",
                               jitter_reorders=True), n)  # fmt: skip
    floor = 0.050 + 0.010 * PARETO_FLOOR
    assert abs(PARETO_FLOOR + 0.7746) < 1e-4  # -(mean - 1) / sd of a shape-5 Pareto
    assert min(pareto) >= floor - 1e-12
    assert statistics.median(pareto) < 0.050  # skewed: most early, a long late tail
    assert max(pareto) > 0.050 + 4 * 0.010


def test_delay_is_never_negative():
    values = delays(LinkConfig(delay_ms=1, jitter_ms=20, jitter_reorders=True), 5000)
    assert min(values) == 0.0


def test_no_impairment_is_a_straight_wire():
    arrivals = stream(50)
    events, stats = replay(LinkConfig(), arrivals)
    assert events == arrivals
    assert stats.sent == stats.received == 50


@settings(max_examples=20, deadline=None)
@given(jitter=st.floats(1, 60), spacing_ms=st.floats(2, 40), seed=st.integers(0, 2**32))
def test_jitter_keeps_order_by_default(jitter, spacing_ms, seed):
    config = LinkConfig(delay_ms=50, jitter_ms=jitter)
    events, _ = replay(config, stream(400, spacing_ms / 1000), seed)
    order = [index(d) for _, d in events]
    assert order == sorted(order)
    assert all(t >= index(d) * spacing_ms / 1000 - 1e-9 for t, d in events)


def test_jitter_reorders_when_asked():
    events, _ = replay(LinkConfig(delay_ms=150, jitter_ms=30, jitter_reorders=True), stream(2000))
    order = [index(d) for _, d in events]
    assert order != sorted(order)


# -- reorder and duplicate -----------------------------------------------------------------


def late_fraction(events: list[tuple[float, bytes]]) -> float:
    """Share of datagrams that arrive after one sent later (RFC 4737 'reordered')."""
    highest, late = -1, 0
    for _, data in events:
        i = index(data)
        if i < highest:
            late += 1
        highest = max(highest, i)
    return late / len(events)


@settings(max_examples=20, deadline=None)
@given(reorder=st.floats(0.005, 0.5), seed=st.integers(0, 2**32))
def test_reorder_fraction(reorder, seed):
    n = 20000
    events, stats = replay(LinkConfig(delay_ms=20, reorder=reorder), stream(n), seed)
    assert len(events) == n
    measured = late_fraction(events)
    sigma = math.sqrt(reorder * (1 - reorder) / n) * 2  # held datagrams are not independent
    assert abs(measured - reorder) < 4.5 * sigma + 1e-3
    assert stats.reordered == round(measured * n)


def test_a_held_datagram_leaves_just_after_the_next_one():
    link = Link(LinkConfig(reorder=0.5), random.Random(0))
    held_at = None
    for i in range(100):
        events = link.push(i * 0.01, bytes([i]))
        if not events:
            held_at = i
            continue
        if held_at is not None:
            assert [d[0] for _, d in events] == [i, held_at]
            assert events[1][0] - events[0][0] == pytest.approx(REORDER_GAP_S)
            return
    pytest.fail("nothing was held with reorder 0.5")


def test_a_held_datagram_leaves_after_the_hold_when_nothing_follows():
    link = Link(LinkConfig(delay_ms=5, reorder=0.5, reorder_hold_ms=40), random.Random(0))
    t = 0.0
    while link.push(t, b"x"):
        t += 1.0  # far apart: each one is alone
    assert link.wakeup() == pytest.approx(t + 0.045)
    assert link.due(t + 0.044) == []
    assert link.due(t + 0.050) == [(pytest.approx(t + 0.045), b"x")]
    assert link.wakeup() is None and link.stats.reordered == 0


@settings(max_examples=20, deadline=None)
@given(duplicate=st.floats(0.0, 1.0), seed=st.integers(0, 2**32))
def test_duplicate_fraction(duplicate, seed):
    n = 10000
    events, stats = replay(LinkConfig(duplicate=duplicate), stream(n), seed)
    copies = len(events) - n
    assert copies == stats.duplicated
    sigma = math.sqrt(n * duplicate * (1 - duplicate))
    assert abs(copies - n * duplicate) < 4.5 * sigma + 1
    order = [index(d) for _, d in events]
    assert order == sorted(order)  # a copy follows its original


# -- rate cap ------------------------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(kbps=st.floats(50, 5000), load=st.floats(1.2, 4.0), size=st.integers(64, 1400))
def test_rate_cap_holds_the_rate_and_drops_beyond_the_queue(kbps, load, size):
    rate = kbps * 125  # bytes per second
    spacing = size / (rate * load)
    queue = max(0.1, 3 * size / rate)  # room for a few datagrams, or the link idles
    fill_time = queue * load / (load - 1)  # the queue is full after this long
    n = min(20000, int(4 * fill_time / spacing) + 500)
    config = LinkConfig(rate_kbps=kbps, queue_ms=queue * 1000, rate_burst=size)
    events, stats = replay(config, stream(n, spacing, size), 0)
    assert stats.overflow > 0 and len(events) == n - stats.overflow
    waits = [t - index(d) * spacing for t, d in events]
    assert max(waits) <= queue + 1e-9  # nobody waits longer than the queue limit
    # once the queue is full the link sends at exactly the cap
    busy = events[len(events) // 2 :]
    measured = (len(busy) - 1) * size / (busy[-1][0] - busy[0][0])
    assert measured == pytest.approx(rate, rel=0.01)


def test_rate_cap_lets_a_burst_through_then_spaces_datagrams():
    config = LinkConfig(rate_kbps=80, rate_burst=3000)  # 10 000 bytes/s
    events, stats = replay(config, [(0.0, bytes(1000))] * 5)
    times = [t for t, _ in events]
    assert times[:3] == [0.0, 0.0, 0.0]  # the bucket holds 3000 bytes
    assert times[3:] == [pytest.approx(0.1), pytest.approx(0.2)]
    assert stats.overflow == 0


def test_under_the_cap_nothing_waits():
    events, stats = replay(LinkConfig(rate_kbps=1000), stream(300, 0.01, 500))  # 400 kbit/s
    assert events == stream(300, 0.01, 500) and stats.overflow == 0


# -- reproducibility and settings ----------------------------------------------------------

EVERYTHING = LinkConfig(delay_ms=20, jitter_ms=15, jitter_dist="pareto", loss=0.03,
                        loss_burst=3, reorder=0.01, duplicate=0.01, rate_kbps=500)  # fmt: skip


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32))
def test_a_seed_replays_exactly(seed):
    first = replay(EVERYTHING, stream(3000), seed)
    again = replay(EVERYTHING, stream(3000), seed)
    other = replay(EVERYTHING, stream(3000), seed + 1)
    assert first == again
    assert first[0] != other[0]


def test_any_object_travels_with_its_size():
    config = LinkConfig(rate_kbps=8, rate_burst=1, queue_ms=1000)  # 1000 bytes/s
    link = Link(config, random.Random(0))
    item = ("socket", b"payload", ("host", 1))
    assert link.push(0.0, item, 500) == [(0.0, item)]  # a full bucket passes one datagram
    assert link.push(0.0, item, 500) == [(pytest.approx(0.5), item)]  # by its size, not len


@pytest.mark.parametrize(
    ("values", "setting"),
    [({"loss": 1.5}, "loss"), ({"loss": -0.1}, "loss"), ({"duplicate": float("nan")}, "duplicate"),
     ({"reorder": 0.6}, "reorder"), ({"delay_ms": -1}, "delay_ms"),
     ({"jitter_ms": float("inf")}, "jitter_ms"), ({"jitter_dist": "cauchy"}, "jitter_dist"),
     ({"rate_burst": 0}, "rate_burst"), ({"queue_ms": -5}, "queue_ms")],
)  # fmt: skip
def test_bad_settings_name_themselves(values, setting):
    with pytest.raises(InvalidSetting) as err:
        LinkConfig(**values)
    assert err.value.setting == setting
    assert isinstance(err.value, ConfigError)
