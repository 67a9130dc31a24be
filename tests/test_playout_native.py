"""The C copy of the playout rule (csrc/net/playout.c) against the Python reference.

Same inputs, random across what a channel meets (jitter, loss, reordering already removed by
the channel rules, duplicated time stamps, clock jumps, every mode): every figure and every
frame shown must agree value by value. Its constants are checked through the library.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import require_c
from hypothesis import example, given, settings
from hypothesis import strategies as st

from rinions.formats import Flag
from rinions.frame import PoseFrame
from rinions.motion.quat import normalize
from rinions.net.client.playout import ChannelPlayout

require_c("playout")

from rinions.net.client.playout_native import (  # noqa: E402
    SHARED_CONSTANTS,
    NativeChannelPlayout,
    constants,
)

MODES = st.sampled_from(["auto", "off", 0.0, 40.0, 120.0])


def test_constants_are_the_same_in_both_languages() -> None:
    c = constants()
    for name, value in SHARED_CONSTANTS.items():
        assert c[name] == pytest.approx(value), name
    assert c["BINS"] == len(SHARED_CONSTANTS["HISTOGRAM_EDGES_MS"]) + 1


def _frames(rng: np.random.Generator, n: int) -> list[PoseFrame]:
    frames = []
    for _ in range(n):
        f = PoseFrame()
        joints = rng.choice(34, size=int(rng.integers(1, 20)), replace=False)
        f.flags[joints] = Flag.ROTATION | Flag.POSITION
        f.rotations[joints] = normalize(rng.normal(size=(len(joints), 4)))
        f.positions[joints] = rng.normal(size=(len(joints), 3))
        frames.append(f)
    return frames


def _figures(p) -> tuple:
    f = p.figures()
    return (
        f.delay_ms, f.jitter_ms, f.loss, f.playout_ms, f.period_ms, f.frames, *f.histogram,
        p.buffering,
    )  # fmt: skip


def _compare(mode, seed: int, n: int, jitter: float, loss: float, jumps: bool) -> int:
    rng = np.random.default_rng(seed)
    python, c = ChannelPlayout(mode), NativeChannelPlayout(mode)
    frames = _frames(rng, n)
    period = 1 / float(rng.choice([15, 30, 60, 90]))
    msec, t, shown = int(rng.integers(0, 60000)), 50.0, 0
    out_p, out_c = PoseFrame(), PoseFrame()
    for k in range(n):
        step = period * (1 + int(rng.random() < loss))
        msec = (msec + int(round(step * 1000))) % 60000
        if jumps and rng.random() < 0.02:
            msec = (msec + int(rng.choice([-8000, 0, 7000]))) % 60000
        arrival = t + k * period + abs(rng.normal(0, jitter))
        delay = None if rng.random() < 0.05 else float(rng.integers(0, 400))
        python.push(arrival, msec, frames[k], delay)
        c.push(arrival, msec, frames[k], delay)
        assert _figures(python) == pytest.approx(_figures(c), abs=1e-9)
        for tick in arrival + np.sort(rng.uniform(0, 2.5 * period, 3)):
            assert python.update(tick) == c.update(tick)
            got_p, got_c = python.frame_at(tick, out_p), c.frame_at(tick, out_c)
            assert got_p == got_c
            if got_p:
                shown += 1
                np.testing.assert_array_equal(out_p.flags, out_c.flags)
                np.testing.assert_allclose(out_p.positions, out_c.positions, atol=1e-9)
                np.testing.assert_allclose(out_p.rotations, out_c.rotations, atol=1e-9)
        assert _figures(python) == pytest.approx(_figures(c), abs=1e-9)
    return shown


@settings(max_examples=40, deadline=None)
@given(
    mode=MODES,
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 220),
    jitter=st.sampled_from([0.0, 0.0005, 0.005, 0.03, 0.1]),
    loss=st.sampled_from([0.0, 0.01, 0.2]),
    jumps=st.booleans(),
)
@example(mode="auto", seed=1, n=200, jitter=0.03, loss=0.01, jumps=False)
@example(mode=80.0, seed=2, n=200, jitter=0.1, loss=0.2, jumps=True)
def test_c_rule_shows_what_the_reference_shows(mode, seed, n, jitter, loss, jumps) -> None:
    _compare(mode, seed, n, jitter, loss, jumps)


def test_a_long_buffered_run_agrees_and_holds_after_the_sender_stops() -> None:
    assert _compare("auto", 7, 400, 0.06, 0.03, False) > 1000
    python, c = ChannelPlayout(50.0), NativeChannelPlayout(50.0)
    frames = _frames(np.random.default_rng(8), 10)
    for k, f in enumerate(frames):
        python.push(k / 30, k * 33, f, 5.0)
        c.push(k / 30, k * 33, f, 5.0)
    out_p, out_c = PoseFrame(), PoseFrame()
    for t in np.arange(0.3, 3.0, 0.008):  # the sender stopped: extrapolate, then hold
        assert python.update(t) == c.update(t)
        assert python.frame_at(t, out_p) == c.frame_at(t, out_c)
        np.testing.assert_allclose(out_p.rotations, out_c.rotations, atol=1e-9)
