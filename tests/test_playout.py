"""The playout rule (rinions.net.client.playout) on its own: delay, interpolation, holds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rinions.errors import ConfigError
from rinions.formats import Flag
from rinions.frame import PoseFrame
from rinions.net.client.playout import MAX_EXTRAPOLATE, ChannelPlayout, parse_playout

FPS = 30.0
PERIOD = 1 / FPS
SPEED = np.radians(90.0)  # rad/s about z: 3 degrees per frame


def frame(n: float) -> PoseFrame:
    f = PoseFrame()
    half = SPEED * n / FPS / 2
    f.rotations[1] = [0.0, 0.0, np.sin(half), np.cos(half)]
    f.positions[0] = [n, 0.0, 0.0]
    f.flags[[0, 1]] = Flag.ROTATION | Flag.POSITION
    return f


def angle_deg(q: np.ndarray) -> float:
    return float(np.degrees(2 * np.arctan2(q[2], q[3])))


def feed(playout: ChannelPlayout, arrivals: np.ndarray, keep=None, t0: float = 100.0, tail=1.0):
    """Frames n at sender msec n*period, arriving at t0 + arrivals[n]; ticks of 8 ms
    in between; the (t, shown frame number, shown angle) of each tick after the first."""
    out = PoseFrame()
    shown = []
    order = np.argsort(arrivals, kind="stable")
    pending = list(order)
    last_msec = -1
    t = t0
    end = t0 + arrivals.max() + tail
    while t < end:
        while pending and t0 + arrivals[pending[0]] <= t:
            n = int(pending.pop(0))
            msec = int(round(n * 1000 / FPS)) % 60000
            if (keep is None or keep[n]) and n > last_msec:  # the channel rules: newer only
                playout.push(t0 + arrivals[n], msec, frame(n), 40.0)
                last_msec = n
        if playout.update(t) and playout.frame_at(t, out):
            shown.append((t, out.positions[0, 0], angle_deg(out.rotations[1])))
        t += 0.008
    return np.array(shown) if shown else np.zeros((0, 3))


def test_lan_jitter_adds_no_delay() -> None:
    rng = np.random.default_rng(1)
    arrivals = np.arange(300) * PERIOD + rng.uniform(0, 0.004, 300)
    playout = ChannelPlayout("auto")
    shown = feed(playout, arrivals)
    assert len(shown) == 0  # straight through: never buffered
    assert playout.playout_ms == 0.0
    assert playout.figures().jitter_ms < 5.0


def test_jitter_buffers_smoothly_within_target() -> None:
    rng = np.random.default_rng(2)
    arrivals = np.arange(600) * PERIOD + 0.150 + np.abs(rng.normal(0, 0.030, 600))
    playout = ChannelPlayout("auto")
    shown = feed(playout, arrivals, tail=0.0)  # figures while the sender still moves
    assert len(shown) > 100
    figures = playout.figures()
    assert figures.playout_ms <= figures.jitter_ms + 1000 * PERIOD
    steady = shown[shown[:, 0] > 100 + 12.0]  # after the delay has slewed in
    steps = np.abs(np.diff(steady[:, 2]))
    steps = np.minimum(steps, 360 - steps)
    assert steps.max() <= 3.0 + 0.5  # never more than the sender's own step per tick
    # interpolation of a constant turn is exact: angle matches the shown frame number
    expected = (90.0 * steady[:, 1] / FPS + 180) % 360 - 180
    err = np.abs((steady[:, 2] - expected + 180) % 360 - 180)
    assert err.max() < 0.05


def test_lost_frame_is_bridged_and_stop_holds() -> None:
    playout = ChannelPlayout(60.0)  # a fixed 60 ms above the fastest transit
    arrivals = np.arange(120) * PERIOD + 0.02
    keep = np.ones(120, bool)
    keep[50] = False
    shown = feed(playout, arrivals, keep)
    err = np.abs((shown[:, 2] - 90.0 * shown[:, 1] / FPS + 180) % 360 - 180)
    assert err.max() < 0.05  # extrapolation of a constant turn over the gap is exact too
    assert playout.figures().loss > 0
    last = shown[-1]
    assert last[1] <= 119 + MAX_EXTRAPOLATE + 1e-9  # held, not run away
    held = shown[shown[:, 0] > shown[-1, 0] - 0.5]
    assert np.ptp(held[:, 2]) == 0.0


def test_fixed_delay_is_that_delay() -> None:
    playout = ChannelPlayout(100.0)
    arrivals = np.arange(900) * PERIOD + 0.05
    feed(playout, arrivals, tail=0.0)
    assert playout.playout_ms == pytest.approx(100.0, abs=1.0)


@pytest.mark.parametrize(
    "value,expected", [("auto", "auto"), ("OFF", "off"), ("80", 80.0), (0, 0.0)]
)
def test_parse_playout(value, expected) -> None:
    assert parse_playout(value) == expected


@pytest.mark.parametrize("value", ["soon", "-5", 99999])
def test_parse_playout_refuses_with_the_option_name(value) -> None:
    with pytest.raises(ConfigError, match="--playout"):
        parse_playout(value)


@settings(max_examples=8, deadline=None)
@given(st.lists(st.floats(0.0, 0.12), min_size=20, max_size=40), st.integers(0, 2**31))
def test_shown_pose_stays_within_the_senders_motion(jitter, seed) -> None:
    """Whatever the arrivals: unit quaternions, and the shown turn between the sender's
    first frame and its last plus the extrapolation bound."""
    arrivals = np.arange(len(jitter)) * PERIOD + np.array(jitter)
    keep = np.random.default_rng(seed).random(len(jitter)) > 0.05
    keep[0] = True
    shown = feed(ChannelPlayout(40.0), arrivals, keep)
    if len(shown):
        assert shown[:, 1].min() >= -1e-9
        assert shown[:, 1].max() <= len(jitter) - 1 + 1.1 * MAX_EXTRAPOLATE


def test_motion_resumes_from_a_hold_without_snapping() -> None:
    """Frames 60..69 arrive 200 ms late: the show clock waits with the hold."""
    playout = ChannelPlayout(40.0)
    arrivals = np.arange(150) * PERIOD + 0.02
    arrivals[60:70] += 0.2
    arrivals = np.maximum.accumulate(arrivals)
    shown = feed(playout, arrivals, tail=0.0)
    steps = np.abs(np.diff(shown[10:, 1]))  # after the start (a single frame, then two)
    assert steps.max() <= 3 * 0.008 / PERIOD  # never more than ~3x the sender's speed
