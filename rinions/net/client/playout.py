"""The playout buffer of remote channels: what to show of a remote sender at time ``t``.

Why: a remote frame written into shared memory the moment it arrives shows every bit of
network jitter, loss and reordering as stutter and jumps. Here each remote channel keeps
its last few frames on the sender's own time line (the minute clock in ``msec``) and shows,
at a steady clock, the sender's motion a little in the past: interpolated between received
frames (quaternion slerp, positions lerp), extrapolated for at most ``max_extrapolate``
frame periods over a lost frame, then held.

Sans-I/O: :class:`ChannelPlayout` is fed ``(arrival, msec, frame)`` and asked "what to show
at ``t``"; sockets and shared memory are the receive engine's
(:mod:`rinions.net.client.channels`, which keeps one per remote channel). This module is the
reference; ``csrc/net/playout.c`` is the C engine's copy of the rule
(:mod:`rinions.net.client.playout_native`), checked against it value by value.

The delay rule. ``transit = arrival - msec`` mixes the one-way delay with the offset of the
two clocks; differences of transits are pure jitter, in which the offset cancels. Over the
last ``window`` frames, ``base`` is the smallest transit and the jitter of a frame is its
transit above ``base``. Shown sender time is ``t - (base + delay)``:

* ``mode="off"``: no buffer (the caller publishes on arrival);
* ``mode="auto"``: ``delay`` is 0 while the jitter p95 stays below one frame period (LAN:
  frames go straight through, nothing added), else jitter p95 + half a frame period;
* a number of milliseconds: that fixed ``delay`` above ``base``.

``base + delay`` moves towards its target at most ``slew`` seconds per second (a 10 %
time stretch), so a change of delay never makes the motion jump. During a hold (frames
late past the extrapolation bound) the show clock waits too, for up to ``HOLD_ABSORB``
beyond the target, so the motion resumes from the held pose instead of snapping ahead;
the extra delay is then slewed off.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from rinions.frame import PoseFrame
from rinions.motion.quat import slerp
from rinions.net.minute_clock import minute_delta

WINDOW = 128  #: frames the jitter and loss figures are measured over
BUFFER = 64  #: frames kept for interpolation
MAX_EXTRAPOLATE = 1.5  #: frame periods shown past the newest frame before holding
SLEW = 0.1  #: s of delay change per s of wall time
HOLD_ABSORB = 0.25  #: s a hold may add to the delay (then slewed off) before the motion snaps
ENTER = 1.0  #: auto buffers once jitter p95 exceeds this many frame periods ...
LEAVE = 0.6  #: ... and goes straight through again below this many
RESET_MS = 5000  #: a sender-time step back (or forward) this large restarts the channel
DEFAULT_PERIOD_MS = 1000.0 / 30
TICK = 0.008  #: s between writes of a buffered channel (125 Hz, over any sender's rate)
#: upper edges (ms) of the latency histogram's bins; the last bin is everything above
HISTOGRAM_EDGES_MS = (1, 2, 5, 10, 20, 50, 100, 150, 200, 300, 500, 1000)


def parse_playout(value: str | float | int) -> str | float:
    """``"auto" | "off" | MS`` as given on the command line; a ConfigError names it."""
    from rinions.errors import ConfigError

    if isinstance(value, str) and value.strip().lower() in ("auto", "off"):
        return value.strip().lower()
    try:
        ms = float(value)
    except (TypeError, ValueError):
        ms = -1.0
    if not 0 <= ms <= 5000:
        raise ConfigError(
            f"--playout must be 'auto', 'off' or a delay in ms 0..5000, got {value!r}"
        )
    return ms


@dataclass(frozen=True)
class ChannelFigures:
    """What the status channel shows of one remote channel (milliseconds)."""

    delay_ms: float | None  #: minute-clock difference: one-way only with synchronised clocks
    jitter_ms: float  #: p95 of transit above its minimum over the window
    loss: float  #: fraction of the sender's frames missing over the window
    playout_ms: float  #: delay the buffer adds above the fastest transit (0: straight through)
    period_ms: float  #: the sender's frame period as measured
    frames: int
    histogram: tuple[int, ...]  #: counts of delay_ms + playout_ms in HISTOGRAM_EDGES_MS bins


class ChannelPlayout:
    """One remote channel's frames on the sender's time line, and what to show when."""

    def __init__(self, mode: str | float = "auto", *, window: int = WINDOW) -> None:
        self.mode = mode
        self._window = window
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new sender, or its clock jumped)."""
        self._times: deque[float] = deque(maxlen=BUFFER)  # sender time, s (unwrapped)
        self._frames: deque[PoseFrame] = deque(maxlen=BUFFER)
        self._transits: deque[float] = deque(maxlen=self._window)
        self._steps: deque[float] = deque(maxlen=self._window)
        self._last_msec: int | None = None
        self._sender_s = 0.0
        self._latency: float | None = None  # effective base + delay, s
        self._last_t: float | None = None
        self._buffering = False
        self._state = PoseFrame()  # the merged pose: slots absent from a datagram kept
        self._delay_ms: float | None = None
        self._histogram = [0] * (len(HISTOGRAM_EDGES_MS) + 1)
        self._frames_total = 0
        self._period, self._jitter, self._base = DEFAULT_PERIOD_MS / 1000.0, 0.0, 0.0

    # -- input -------------------------------------------------------------------------
    def push(
        self, arrival: float, msec: int, frame: PoseFrame, delay_ms: float | None = None
    ) -> None:
        """A frame accepted by the channel rules (newer than the last), at ``arrival`` s.

        ``frame`` holds only this datagram's joints (flags 0 elsewhere): merged into the
        channel's pose. ``delay_ms`` is the minute-clock delay for the figures.
        """
        if self._last_msec is not None:
            step = minute_delta(msec, self._last_msec)
            if step <= 0 or step > RESET_MS:
                self.reset()
            else:
                self._sender_s += step / 1000.0
                self._steps.append(step / 1000.0)
        self._last_msec = msec
        present = frame.flags != 0
        state = self._state
        state.flags[present] = frame.flags[present]
        state.positions[present] = frame.positions[present]
        state.rotations[present] = frame.rotations[present]
        self._times.append(self._sender_s)
        self._frames.append(state.copy())
        self._transits.append(arrival - self._sender_s)
        self._frames_total += 1
        self._delay_ms = delay_ms
        self._refresh()
        if delay_ms is not None:
            shown = delay_ms + self.playout_ms
            self._histogram[int(np.searchsorted(HISTOGRAM_EDGES_MS, shown, side="right"))] += 1

    # -- the delay rule ----------------------------------------------------------------
    def _refresh(self) -> None:
        """The window's figures, once per frame (not per tick)."""
        self._period = (
            float(np.percentile(self._steps, 10)) if self._steps else DEFAULT_PERIOD_MS / 1e3
        )
        if len(self._transits) < 2:
            self._jitter, self._base = 0.0, self._transits[-1]
            return
        transits = np.fromiter(self._transits, float)
        self._base = float(transits.min())
        self._jitter = float(np.percentile(transits - self._base, 95))

    @property
    def period(self) -> float:
        """The sender's frame period in s: the 10th percentile of its steps (a loss only
        lengthens a step), 1/30 s before two frames."""
        return self._period

    def jitter_p95(self) -> float:
        """p95 of transit above the window's smallest transit, in s."""
        return self._jitter

    def target_delay(self) -> float:
        """The playout delay above the fastest transit the rule asks for now, in s."""
        if self.mode == "off":
            return 0.0
        if self.mode != "auto":
            return float(self.mode) / 1000.0
        jitter, period = self.jitter_p95(), self.period
        if jitter > ENTER * period or (self._buffering and jitter > LEAVE * period):
            return jitter + 0.5 * period
        return 0.0

    @property
    def buffering(self) -> bool:
        """Whether frames are shown from the buffer (False: straight through on arrival)."""
        return self._buffering

    @property
    def playout_ms(self) -> float:
        if not self._buffering or self._latency is None or not self._transits:
            return 0.0
        return max(0.0, (self._latency - self._base) * 1000.0)

    def update(self, t: float) -> bool:
        """Move the delay towards its target at ``t``; returns whether to buffer now."""
        if not self._transits:
            return False
        base = self._base
        target = self.target_delay()
        if target <= 0 and (self.mode == "auto" or self.mode == "off"):
            if self._buffering and self._latency is not None:
                # leave only once the slewed delay is (almost) down to the fastest transit
                self._slew(t, base)
                if self._latency - base > 0.002:
                    return True
            self._buffering = False
            self._latency = None
            self._last_t = t
            return False
        if not self._buffering:
            self._buffering = True
            self._latency = self._transits[-1]  # continue from what is shown now
            self._last_t = t
        self._slew(t, base + target)
        return True

    def _slew(self, t: float, target: float) -> None:
        assert self._latency is not None
        dt = max(0.0, t - (self._last_t if self._last_t is not None else t))
        self._last_t = t
        step = SLEW * dt
        self._latency += float(np.clip(target - self._latency, -step, step))

    # -- output ------------------------------------------------------------------------
    def frame_at(self, t: float, out: PoseFrame) -> bool:
        """Write into ``out`` what to show at ``t`` (call :meth:`update` first); False when
        there is nothing yet."""
        if not self._frames:
            return False
        latency = self._latency if self._latency is not None else self._transits[-1]
        show = t - latency
        limit = self._times[-1] + MAX_EXTRAPOLATE * self.period
        if show > limit and self._latency is not None:
            # a hold (late frames): the show clock waits with it, up to HOLD_ABSORB more
            # than the target, so the motion resumes from the held pose instead of snapping
            room = self._base + self.target_delay() + HOLD_ABSORB - self._latency
            extra = min(show - limit, max(0.0, room))
            self._latency += extra
            show -= extra
        times, frames = self._times, self._frames
        newest = frames[-1]
        out.flags[:] = newest.flags
        if show <= times[0] or len(frames) == 1:
            _copy_pose(frames[0] if show <= times[0] else newest, out)
            return True
        if show >= times[-1]:
            # bounded extrapolation from the last two frames, then a hold
            a, b = len(frames) - 2, len(frames) - 1
            span = times[b] - times[a]
            ahead = min(show - times[b], MAX_EXTRAPOLATE * self.period)
            _blend(frames[a], frames[b], 1.0 + ahead / span if span > 0 else 1.0, out)
            return True
        i = len(times) - 1
        while i > 1 and times[i - 1] > show:  # from the newest: show is near the end
            i -= 1
        span = times[i] - times[i - 1]
        _blend(frames[i - 1], frames[i], (show - times[i - 1]) / span if span > 0 else 1.0, out)
        return True

    def figures(self) -> ChannelFigures:
        return ChannelFigures(
            delay_ms=self._delay_ms, jitter_ms=self.jitter_p95() * 1000.0, loss=self.loss(),
            playout_ms=self.playout_ms, period_ms=self.period * 1000.0,
            frames=self._frames_total, histogram=tuple(self._histogram),
        )  # fmt: skip

    def loss(self) -> float:
        """Missing frames over the window, from the sender-time span and the frame period."""
        if len(self._steps) < 2:
            return 0.0
        period = self.period
        if period <= 0:
            return 0.0
        steps = np.fromiter(self._steps, float)
        missing = float(np.sum(np.maximum(np.round(steps / period) - 1, 0)))
        return missing / (len(steps) + missing)


def _copy_pose(src: PoseFrame, out: PoseFrame) -> None:
    out.positions[:] = src.positions
    out.rotations[:] = src.rotations


def _blend(a: PoseFrame, b: PoseFrame, u: float, out: PoseFrame) -> None:
    """Positions lerp, rotations slerp at ``u`` (past 1: extrapolated along a -> b)."""
    both = (a.flags != 0) & (b.flags != 0)
    out.positions[:] = b.positions
    out.rotations[:] = b.rotations
    if both.any():
        out.positions[both] = a.positions[both] + (b.positions[both] - a.positions[both]) * u
        out.rotations[both] = slerp(a.rotations[both], b.rotations[both], u)


def mode_code(mode: str | float) -> tuple[str, float]:
    """``(kind, fixed_ms)`` of a parsed mode: kind "off" | "auto" | "fixed"."""
    if mode in ("off", "auto"):
        return str(mode), 0.0
    return "fixed", float(mode)


__all__ = [
    "HISTOGRAM_EDGES_MS", "TICK", "ChannelFigures", "ChannelPlayout", "mode_code", "parse_playout",
]  # fmt: skip
