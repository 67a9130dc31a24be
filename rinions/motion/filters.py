"""Optional, composable filters on joint positions and rotations (spec 3.5, 3.6).

Every filter works on one frame of the 34 SL joints in place, vectorised over joints:
``apply(values, valid, t)`` with positions (34, 3) metres or rotations (34, 4) x y z w, a
(34,) bool mask it may clear (a filter can declare a joint implausible) and the time in
seconds. ``kind`` says which of the two it takes; ``reset()`` forgets the user.

* ``MovingAverage``: the original's simple / weighted / exponential averages (window 1..15,
  recursive over its own outputs, as the original's ring buffer).
* ``OneEuro``: the One Euro filter (Casiez, Roussel, Vogel, CHI 2012), our default: a low
  pass whose cutoff rises with speed, so still joints are steady and fast ones do not lag.
* ``VibrationCanceller``: the original's intent (9.2.1), working: a small step that reverses
  the previous small step is dropped.
* ``BoneLengthCheck``: thigh and shin must be 0.20-1.20 m; after learning the user's bone
  lengths over the first seconds, a limb whose length is far off is invalidated.
* ``RotationSmoother``: exponential / moving-average smoothing of quaternions with sign
  alignment and renormalisation (the original's rotation average did neither, 9.2.8).

``build_filters`` turns option strings into a chain.

This module is the pure-Python reference and never calls C: ``solver_native`` holds the C
twins of ``OneEuro`` and ``BoneLengthCheck`` (same interface, same results), which the
``Solver`` puts in place of these when its engine is "c".
"""

from __future__ import annotations

import math

import numpy as np

from rinions.errors import ConfigError
from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion import quat

MAX_WINDOW = 15  #: the original clamps windows to 1..15 (its ring holds 20)

#: One Euro defaults (the least-squares form, settling), tuned on 1.5 cm of sensor noise:
#: benchmarks/bench_fidelity.py prints what they give (held poses, jitter cut, lag).
DEFAULT_MIN_CUTOFF = 0.5  #: Hz, the cutoff at rest
DEFAULT_BETA = 90.0  #: Hz per m/s of speed above the dead band
DEFAULT_DEADBAND = 0.2  #: m/s of speed that counts as rest
DEFAULT_SETTLE = 6  #: raw samples averaged when a joint stops (0: no settling)
DEFAULT_ONSET = 2  #: frames in a row above the dead band before a resting joint moves


def average_weights(kind: str, window: int) -> np.ndarray:
    """Weights w_0 (current frame) .. w_{N-1} of the original's moving averages (spec 3.5)."""
    n = int(window)
    if not 1 <= n <= MAX_WINDOW:
        raise ConfigError(f"moving-average window must be 1..{MAX_WINDOW}, got {window}")
    i = np.arange(n, dtype=float)
    if kind == "none" or n < 2:
        w = (i == 0).astype(float)
    elif kind == "sma":
        w = np.full(n, 1.0 / n)
    elif kind == "wma":
        w = (n - i) / (n * (n + 1) / 2)
    elif kind == "ema":
        w = np.exp(-(2.0 * math.log(10.0) / n) * i)
        w /= w.sum()
    else:
        raise ConfigError(f"unknown moving average {kind!r}; use none, sma, wma or ema")
    return w


class MovingAverage:
    """The original's position moving average over its own previous outputs."""

    kind = "position"

    def __init__(self, average: str = "ema", window: int = 3) -> None:
        self.weights = average_weights(average, window)
        self.reset()

    def reset(self) -> None:
        n = len(self.weights) - 1
        self._hist = np.zeros((n, JOINT_COUNT, 3))
        self._hist_ok = np.zeros((n, JOINT_COUNT), dtype=bool)

    def apply(self, positions: np.ndarray, valid: np.ndarray, t: float) -> None:
        if not len(self._hist):
            return
        w = self.weights
        hist_w = w[1:, None] * self._hist_ok
        total = w[0] + hist_w.sum(axis=0)
        smoothed = (w[0] * positions + np.einsum("hj,hjc->jc", hist_w, self._hist)) / total[:, None]
        positions[valid] = smoothed[valid]
        self._hist = np.roll(self._hist, 1, axis=0)
        self._hist_ok = np.roll(self._hist_ok, 1, axis=0)
        self._hist[0] = positions
        self._hist_ok[0] = valid


class OneEuro:
    """One Euro filter on positions; the cutoff follows each joint's speed (m/s).

    Classic form (``speed_window=0``): speed from the low-passed derivative (d_cutoff).
    Default: speed from a least-squares slope over the last ``speed_window`` raw samples,
    which is steadier under sensor noise for less delay, minus a dead band (``deadband``
    m/s, about the most that 1.5 cm of sensor noise fakes), so a still joint keeps the low
    cutoff while a moving one gets ``min_cutoff + beta * speed``. A resting joint only
    starts to move after ``onset`` frames in a row above the dead band: one frame of it is
    what noise fakes most often, and a short bone then steps by a large angle.

    Settling (``settle`` > 0, the least-squares form): when a joint stops, its output starts
    afresh from the mean of its newest ``settle`` raw samples and then is the running mean
    of the samples since (an exponential average whose time constant grows with the time at
    rest, up to the one of ``min_cutoff``). A filter that only lowered its cutoff would hold
    the noisy sample it was following when the motion ended and forget it at 0.5 Hz; on a
    short bone (neck to head, 7.6 cm) that residue is a large angle.
    """

    kind = "position"

    def __init__(
        self,
        min_cutoff: float = DEFAULT_MIN_CUTOFF,
        beta: float = DEFAULT_BETA,
        d_cutoff: float = 1.0,
        *,
        speed_window: int = 9,
        deadband: float = DEFAULT_DEADBAND,
        settle: int = DEFAULT_SETTLE,
        onset: int = DEFAULT_ONSET,
    ) -> None:
        if min_cutoff <= 0 or d_cutoff <= 0 or beta < 0 or deadband < 0:
            raise ConfigError("One Euro cutoffs must be > 0, beta and deadband >= 0")
        if speed_window == 1 or speed_window < 0:
            raise ConfigError("One Euro speed_window must be 0 (classic) or >= 2")
        if settle < 0 or onset < 1:
            raise ConfigError("One Euro settle must be >= 0 samples, onset >= 1 frame")
        self.min_cutoff, self.beta, self.d_cutoff = min_cutoff, beta, d_cutoff
        self.speed_window, self.deadband = int(speed_window), deadband
        #: samples averaged at a stop: at most the speed window; the classic form does not settle
        self.settle = min(int(settle), self.speed_window)
        self.onset = int(onset)  #: frames of speed above the dead band that start a motion
        self.reset()

    def reset(self) -> None:
        self._x = np.zeros((JOINT_COUNT, 3))
        self._dx = np.zeros((JOINT_COUNT, 3))
        self._t = np.full(JOINT_COUNT, np.nan)
        n = max(self.speed_window, 1)
        self._raw = np.zeros((n, JOINT_COUNT, 3))
        self._raw_t = np.full((n, JOINT_COUNT), np.nan)
        self._moving = np.zeros(JOINT_COUNT)  #: 1.0 where the joint moved in its last frame
        self._fast = np.zeros(JOINT_COUNT)  #: frames in a row above the dead band
        self._stop = np.full(JOINT_COUNT, np.nan)  #: start of the running mean (NaN: none)

    def apply_batch(self, positions: np.ndarray, valid: np.ndarray, times: np.ndarray) -> None:
        """Filter (F, 34, 3) positions in place, frame after frame."""
        for i in range(len(times)):
            self.apply(positions[i], valid[i], float(times[i]))

    @staticmethod
    def _alpha(cutoff: np.ndarray, dt: np.ndarray) -> np.ndarray:
        tau = 1.0 / (2.0 * np.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def _slope_speed(self, positions: np.ndarray, valid: np.ndarray, t: float) -> np.ndarray:
        """Least-squares speed over the recent raw samples of each joint."""
        self._raw = np.roll(self._raw, 1, axis=0)
        self._raw_t = np.roll(self._raw_t, 1, axis=0)
        self._raw[0] = positions
        self._raw_t[0] = np.where(valid, t, np.nan)
        have = np.isfinite(self._raw_t)
        n = have.sum(axis=0)
        tt = np.where(have, self._raw_t, 0.0)
        t_mean = tt.sum(axis=0) / np.maximum(n, 1)
        dt = np.where(have, self._raw_t - t_mean, 0.0)
        x_mean = np.einsum("hj,hjc->jc", have, self._raw) / np.maximum(n, 1)[:, None]
        cov = np.einsum("hj,hjc->jc", dt, self._raw - x_mean)
        var = np.sum(dt * dt, axis=0)
        slope = cov / np.where(var > 0, var, 1.0)[:, None]
        return np.where(n >= 2, np.linalg.norm(slope, axis=-1), 0.0)

    def apply(self, positions: np.ndarray, valid: np.ndarray, t: float) -> None:
        dt = t - self._t
        running = valid & (dt > 0)  # NaN (never seen) compares False
        same = valid & (dt == 0)  # a repeated time stamp: keep the last output
        if self.speed_window:
            self._raw_t[:, ~valid] = np.nan  # a lost joint restarts its speed estimate
            speed = self._slope_speed(positions, valid & ~same, t)
        positions[same] = self._x[same]
        start = valid & ~running & ~same
        dt = np.where(running, dt, 1.0)[:, None]
        if not self.speed_window:
            dx = (positions - self._x) / dt
            dx_hat = self._dx + self._alpha(self.d_cutoff, dt) * (dx - self._dx)
            speed = np.linalg.norm(dx_hat, axis=-1)
            self._dx[running] = dx_hat[running]
            self._dx[start] = 0.0
        speed = np.maximum(speed - self.deadband, 0.0)
        if self.speed_window:  # a resting joint starts to move after ``onset`` fast frames
            self._fast[...] = np.where(valid & (speed > 0), self._fast + 1, 0.0)
            speed = np.where((self._fast >= self.onset) | (self._moving > 0), speed, 0.0)
        speed = speed[:, None]
        a = self._alpha(self.min_cutoff + self.beta * speed, dt)
        if self.settle:
            a = self._settle(positions, valid, running, start, speed[:, 0] > 0, a, dt, t)
        if self.speed_window:
            self._moving[...] = valid & (speed[:, 0] > 0)
        x_hat = self._x + a * (positions - self._x)
        positions[running] = x_hat[running]
        self._x[valid] = positions[valid]
        self._t[valid] = t
        self._t[~valid] = np.nan  # a joint that comes back starts afresh

    def _settle(self, positions, valid, running, start, moving, a, dt, t) -> np.ndarray:
        """The gains of settling joints; a joint that just stopped takes its newest mean."""
        stopped = running & ~moving & (self._moving > 0)
        resting = running & ~moving & ~stopped & np.isfinite(self._stop)
        tau = np.minimum(1.0 / (2.0 * np.pi * self.min_cutoff), t - self._stop)
        a = np.where(resting[:, None], dt / (dt + np.where(resting, tau, 1.0)[:, None]), a)
        if stopped.any():
            have = np.isfinite(self._raw_t[: self.settle])
            count = have.sum(axis=0)
            mean = np.einsum("hj,hjc->jc", have, self._raw[: self.settle])
            mean /= np.maximum(count, 1)[:, None]
            positions[stopped] = mean[stopped]
            a = np.where(stopped[:, None], 1.0, a)  # the mean itself
            self._stop[stopped] = t - (count[stopped] - 1) * dt[stopped, 0]
        self._stop[running & moving] = np.nan
        self._stop[start] = t  # a joint seen afresh: the mean starts with this sample
        self._stop[~valid] = np.nan
        return a


class VibrationCanceller:
    """Drops a small step that reverses the previous small step (spec 3.6, fixed)."""

    kind = "position"

    def __init__(self, noise: float = 0.02, cosine: float = -0.71) -> None:
        self.noise, self.cosine = noise, cosine
        self.reset()

    def reset(self) -> None:
        self._v = np.zeros((2, JOINT_COUNT, 3))  # newest, second newest output
        self._n = np.zeros(JOINT_COUNT, dtype=int)  # how many of them exist

    def apply(self, positions: np.ndarray, valid: np.ndarray, t: float) -> None:
        d0 = positions - self._v[0]
        d1 = self._v[0] - self._v[1]
        n0 = np.linalg.norm(d0, axis=-1)
        n1 = np.linalg.norm(d1, axis=-1)
        cos = np.sum(d0 * d1, axis=-1) / np.maximum(n0 * n1, 1e-12)
        reverse = valid & (self._n >= 2) & (cos < self.cosine)
        reverse &= (n0 < self.noise) & (n1 < self.noise) & (n1 > 0)
        positions[reverse] = self._v[0][reverse]
        moved = valid & ~reverse & ((n0 > 1e-12) | (self._n == 0))  # no step: keep history
        self._v[1][moved] = self._v[0][moved]
        self._v[0][moved] = positions[moved]
        self._n[moved] = np.minimum(self._n[moved] + 1, 2)
        self._n[~valid] = 0


#: Bones checked by ``BoneLengthCheck``: (parent joint, child joint, absolute range or None).
CHECKED_BONES: tuple[tuple[str, str, tuple[float, float] | None], ...] = (
    ("mHipLeft", "mKneeLeft", (0.20, 1.20)), ("mKneeLeft", "mAnkleLeft", (0.20, 1.20)),
    ("mHipRight", "mKneeRight", (0.20, 1.20)), ("mKneeRight", "mAnkleRight", (0.20, 1.20)),
    ("mShoulderLeft", "mElbowLeft", None), ("mElbowLeft", "mWristLeft", None),
    ("mShoulderRight", "mElbowRight", None), ("mElbowRight", "mWristRight", None),
)  # fmt: skip

#: Joints invalidated with each checked child (the limb below it).
_BELOW = {
    "mKneeLeft": ("mKneeLeft", "mAnkleLeft", "mFootLeft", "mToeLeft"),
    "mAnkleLeft": ("mAnkleLeft", "mFootLeft", "mToeLeft"),
    "mKneeRight": ("mKneeRight", "mAnkleRight", "mFootRight", "mToeRight"),
    "mAnkleRight": ("mAnkleRight", "mFootRight", "mToeRight"),
    "mElbowLeft": ("mElbowLeft", "mWristLeft", "mFingertipLeft"),
    "mWristLeft": ("mWristLeft", "mFingertipLeft"),
    "mElbowRight": ("mElbowRight", "mWristRight", "mFingertipRight"),
    "mWristRight": ("mWristRight", "mFingertipRight"),
}


class BoneLengthCheck:
    """Holds limbs whose bone length is impossible, or far from the user's own.

    Absolute ranges (thigh and shin 0.20-1.20 m, spec 3.6) apply at once; the user's lengths
    are learned as the median over the first ``learn_time`` seconds of valid frames, after
    which a bone more than ``tolerance`` (fraction) off drops the joints below it. A dropped
    joint takes its last plausible position for ``hold`` seconds (then it is invalid): the
    whole chain is solved from one consistent set of points, so a glitch of one frame moves
    nothing, where a joint left out would have had its rotation held while its parent's
    twist was recomputed without it.
    """

    kind = "position"

    def __init__(self, learn_time: float = 2.0, tolerance: float = 0.3, hold: float = 0.5) -> None:
        self.learn_time, self.tolerance, self.hold = learn_time, tolerance, hold
        self._a = np.array([JOINT[a] for a, _, _ in CHECKED_BONES])
        self._b = np.array([JOINT[b] for _, b, _ in CHECKED_BONES])
        ranges = [r if r else (0.0, np.inf) for _, _, r in CHECKED_BONES]
        self._lo, self._hi = np.array(ranges).T
        self._below = np.zeros((len(CHECKED_BONES), JOINT_COUNT), dtype=bool)
        for k, (_, b, _) in enumerate(CHECKED_BONES):
            self._below[k, [JOINT[n] for n in _BELOW[b]]] = True
        self.reset()

    def reset(self) -> None:
        self._start: float | None = None
        self._samples: list[np.ndarray] = []
        self.learned: np.ndarray | None = None
        self._set_bounds(self._lo, self._hi)
        if not hasattr(self, "_good"):  # in place after: the C twin keeps pointers to these
            self._good = np.zeros((JOINT_COUNT, 3))  #: last plausible position of each joint
            self._good_t = np.empty(JOINT_COUNT)
        self._good[...] = 0.0
        self._good_t[...] = -np.inf

    def _hold_dropped(
        self, positions: np.ndarray, before: np.ndarray, valid: np.ndarray, t: float
    ) -> None:
        """Joints this check dropped take their last plausible position while it is fresh."""
        keep = before & ~valid
        if keep.any():
            keep &= t - self._good_t <= self.hold
            positions[keep] = self._good[keep]
            valid |= keep
        fresh = valid & ~keep
        np.copyto(self._good, positions, where=fresh[:, None])
        np.copyto(self._good_t, t, where=fresh)

    def _set_bounds(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Current plausible range per bone (one buffer, updated in place: the C twin reads it)."""
        if not hasattr(self, "_bounds"):
            self._bounds = np.empty((2, len(self._lo)))
        self._bounds[0], self._bounds[1] = lo, hi
        self._cur_lo, self._cur_hi = self._bounds[0], self._bounds[1]

    def apply_batch(self, positions: np.ndarray, valid: np.ndarray, times: np.ndarray) -> None:
        """All frames at once: learn from the first ``learn_time`` s, then check (vectorised)."""
        if self.learned is not None or len(times) == 0 or np.isfinite(self._good_t).any():
            for i in range(len(times)):
                self.apply(positions[i], valid[i], float(times[i]))
            return
        length = np.linalg.norm(positions[:, self._b] - positions[:, self._a], axis=-1)
        both = valid[:, self._a] & valid[:, self._b]
        bad = both & ((length < self._lo) | (length > self._hi))
        seen = np.flatnonzero(both.any(axis=1))
        if seen.size:
            start = times[seen[0]]
            done = np.flatnonzero((times - start >= self.learn_time) & both.any(axis=1))
            if done.size:
                window = slice(seen[0], done[0] + 1)
                self._learn(np.where((both & ~bad)[window], length[window], np.nan))
                later = np.arange(len(times)) > done[0]
                off = (length < self._cur_lo) | (length > self._cur_hi)
                bad |= later[:, None] & both & off
            else:
                self._start = start
                self._samples = list(np.where(both & ~bad, length, np.nan)[seen[0] :])
        rows = np.flatnonzero(bad.any(axis=1))
        before = valid.copy()
        if rows.size:
            hit = (bad[rows][:, :, None] & self._below[None]).any(axis=1)
            valid[rows] &= ~hit
        self._hold_batch(positions, before, valid, times)

    def _hold_batch(
        self, positions: np.ndarray, before: np.ndarray, valid: np.ndarray, times: np.ndarray
    ) -> None:
        """``_hold_dropped`` over all frames (from a fresh hold state)."""
        keep = before & ~valid
        last = np.maximum.accumulate(np.where(valid, np.arange(len(times))[:, None], -1), axis=0)
        if keep.any():
            prev = np.concatenate((np.full((1, JOINT_COUNT), -1), last[:-1]))
            keep &= prev >= 0
            keep &= times[:, None] - times[np.maximum(prev, 0)] <= self.hold
            frames, joints = np.nonzero(keep)
            positions[frames, joints] = positions[prev[frames, joints], joints]
            valid |= keep
        seen = last[-1] >= 0
        self._good[seen] = positions[last[-1, seen], np.flatnonzero(seen)]
        self._good_t[seen] = times[last[-1, seen]]

    def apply(self, positions: np.ndarray, valid: np.ndarray, t: float) -> None:
        d = positions[self._b] - positions[self._a]
        length = np.sqrt(np.einsum("ij,ij->i", d, d))
        both = valid[self._a] & valid[self._b]
        bad = both & ((length < self._cur_lo) | (length > self._cur_hi))
        if self.learned is None and both.any():
            self._start = t if self._start is None else self._start
            self._samples.append(np.where(both & ~bad, length, np.nan))
            if t - self._start >= self.learn_time:
                self._learn(np.array(self._samples))
        before = valid.copy()
        if bad.any():
            valid &= ~np.any(self._below[bad], axis=0)
        self._hold_dropped(positions, before, valid, t)

    def _learn(self, samples: np.ndarray) -> None:
        """Median per bone of the samples; the user's bounds follow from it."""
        have = np.isfinite(samples).any(axis=0)
        with np.errstate(all="ignore"):
            med = np.nanmedian(np.where(have, samples, 0.0), axis=0)
        self.learned = np.where(have, med, np.nan)
        self._samples = []
        known = np.isfinite(self.learned)
        lo = np.where(known, np.maximum(self._lo, self.learned * (1 - self.tolerance)), self._lo)
        hi = np.where(known, np.minimum(self._hi, self.learned * (1 + self.tolerance)), self._hi)
        self._set_bounds(lo, hi)


class RotationSmoother:
    """Quaternion smoothing: exponential (alpha) or the original's weights, signs aligned."""

    kind = "rotation"

    def __init__(self, average: str = "ema", window: int = 3) -> None:
        self.weights = average_weights(average, window)
        self.reset()

    def reset(self) -> None:
        n = len(self.weights) - 1
        self._hist = np.zeros((n, JOINT_COUNT, 4))
        self._hist_ok = np.zeros((n, JOINT_COUNT), dtype=bool)

    def apply(self, rotations: np.ndarray, valid: np.ndarray, t: float) -> None:
        if not len(self._hist):
            return
        w = self.weights
        aligned = quat.align_signs(self._hist, rotations)
        hist_w = w[1:, None] * self._hist_ok
        mixed = w[0] * rotations + np.einsum("hj,hjc->jc", hist_w, aligned)
        rotations[valid] = quat.normalize(mixed)[valid]
        self._hist = np.roll(self._hist, 1, axis=0)
        self._hist_ok = np.roll(self._hist_ok, 1, axis=0)
        self._hist[0] = rotations
        self._hist_ok[0] = valid


SMOOTHING_CHOICES = ("oneeuro", "ema", "sma", "wma", "none")


def build_filters(
    smoothing: str = "oneeuro",
    window: int = 3,
    *,
    min_cutoff: float = DEFAULT_MIN_CUTOFF,
    beta: float = DEFAULT_BETA,
    vibration: bool = False,
    bone_lengths: bool = True,
    rotation_smoothing: str = "none",
    rotation_window: int = 3,
) -> list[object]:
    """A filter chain from option strings (the CLI's ``--smoothing`` and friends).

    smoothing: "oneeuro" (default), "ema"/"sma"/"wma" (the original's averages over
    ``window`` frames; the original's default was ema, 3) or "none". The chain runs bone
    lengths -> smoothing -> vibration canceller (off by default: after One Euro it only
    adds stickiness) -> rotation smoothing (off by default).
    """
    smoothing = smoothing.lower()
    if smoothing not in SMOOTHING_CHOICES:
        raise ConfigError(
            f"unknown smoothing {smoothing!r}; choose one of {', '.join(SMOOTHING_CHOICES)}"
        )
    chain: list[object] = []
    if bone_lengths:
        chain.append(BoneLengthCheck())
    if smoothing == "oneeuro":
        chain.append(OneEuro(min_cutoff=min_cutoff, beta=beta))
    elif smoothing != "none":
        chain.append(MovingAverage(smoothing, window))
    if vibration:
        chain.append(VibrationCanceller())
    if rotation_smoothing.lower() != "none":
        chain.append(RotationSmoother(rotation_smoothing.lower(), rotation_window))
    return chain


def original_filters() -> list[object]:
    """The original's defaults: exponential average over 3 frames, canceller on (3.5, 3.6)."""
    return [MovingAverage("ema", 3), VibrationCanceller()]
