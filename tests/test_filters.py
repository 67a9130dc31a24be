"""Position and rotation filters: weights of the original, One Euro, canceller, bone lengths."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rinions import _native
from rinions.errors import ConfigError
from rinions.formats import JOINT
from rinions.motion import quat
from rinions.motion.filters import (
    CHECKED_BONES,
    BoneLengthCheck,
    MovingAverage,
    OneEuro,
    RotationSmoother,
    VibrationCanceller,
    average_weights,
    build_filters,
    original_filters,
)
from rinions.motion.solver import Solver

if _native.available("solver"):
    from rinions.motion.solver_native import NativeBoneLengthCheck, NativeOneEuro


def test_weights_of_the_original() -> None:
    np.testing.assert_allclose(average_weights("wma", 3), [0.5, 1 / 3, 1 / 6])
    np.testing.assert_allclose(average_weights("ema", 3), [0.7925, 0.1707, 0.0368], atol=1e-4)
    np.testing.assert_allclose(average_weights("sma", 4), [0.25] * 4)
    np.testing.assert_allclose(average_weights("ema", 1), [1.0])
    with pytest.raises(ConfigError):
        average_weights("ema", 16)
    with pytest.raises(ConfigError):
        average_weights("median", 3)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["sma", "wma", "ema"]), st.integers(1, 15))
def test_weights_sum_to_one_and_decrease(kind: str, n: int) -> None:
    w = average_weights(kind, n)
    assert w.shape == (n,) and abs(w.sum() - 1.0) < 1e-12
    assert np.all(np.diff(w) <= 1e-15)


def _run(filt, frames: np.ndarray, fps: float = 30.0) -> np.ndarray:
    out = frames.copy()
    valid = np.ones(34, dtype=bool)
    for i in range(len(out)):
        filt.apply(out[i], valid, i / fps)
    return out


def test_moving_average_is_recursive_over_its_outputs() -> None:
    frames = np.zeros((3, 34, 3))
    frames[:, :, 0] = [[0.0], [1.0], [1.0]]
    out = _run(MovingAverage("sma", 2), frames)
    # y0 = 0; y1 = (1 + 0) / 2; y2 = (1 + 0.5) / 2
    np.testing.assert_allclose(out[:, 0, 0], [0.0, 0.5, 0.75])


def test_one_euro_steadies_a_still_joint_and_follows_a_moving_one() -> None:
    rng = np.random.default_rng(0)
    still = np.zeros((300, 34, 3)) + rng.normal(0, 0.015, (300, 34, 3))
    out = _run(OneEuro(), still)
    raw_jitter = np.std(np.diff(still[50:], axis=0))
    assert np.std(np.diff(out[50:], axis=0)) < raw_jitter / 5
    t = np.arange(300) / 30
    ramp = np.zeros((300, 34, 3))
    ramp[:, :, 0] = 1.0 * t[:, None]  # 1 m/s
    followed = _run(OneEuro(), ramp)
    assert np.max(np.abs(followed[60:, :, 0] - ramp[60:, :, 0])) < 1.0 / 30  # < 1 frame


def _alpha(cutoff: float, dt: float) -> float:
    """The One Euro smoothing factor of a cutoff (Hz) over dt seconds (Casiez et al. 2012)."""
    tau = 1.0 / (2.0 * np.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


def _first_step(f) -> np.ndarray:
    """A joint at 0 m, then at (1, 1, 1) m one frame (1/30 s) later: the filtered output."""
    valid = np.ones(34, dtype=bool)
    f.apply(np.zeros((34, 3)), valid, 0.0)
    jump = np.full((34, 3), 1.0)
    f.apply(jump, valid, 1 / 30)
    return jump


def test_one_euro_first_step_is_the_factor_worked_out_by_hand() -> None:
    dt = 1 / 30
    # No speed term: a fixed low pass, alpha = 2 pi / (2 pi + 30) = 0.1731707...
    fixed = _first_step(OneEuro(min_cutoff=1.0, beta=0.0, speed_window=0))
    np.testing.assert_allclose(fixed, 0.17317072, atol=1e-8)
    # Classic form: speed from the derivative (30 m/s per axis) low-passed at d_cutoff = 1 Hz:
    # |dx| = sqrt(3) * 30 * 0.17317 = 8.998 m/s -> cutoff 0.5 + 45 * (8.998 - 0.15) = 398.7 Hz.
    speed = np.sqrt(3) * _alpha(1.0, dt) * (1.0 / dt)
    classic = _first_step(OneEuro(0.5, 45.0, speed_window=0, deadband=0.15))
    np.testing.assert_allclose(classic, _alpha(0.5 + 45.0 * (speed - 0.15), dt), atol=1e-12)
    np.testing.assert_allclose(classic, 0.98816529, atol=1e-8)
    # Default form: least-squares slope of two samples, sqrt(3) / dt = 51.96 m/s, so the
    # cutoff is 0.5 + 2 * (51.96 - 0.15) = 104.1 Hz.
    default = _first_step(OneEuro(min_cutoff=0.5, beta=2.0, deadband=0.15, settle=0, onset=1))
    np.testing.assert_allclose(default, _alpha(0.5 + 2.0 * (np.sqrt(3) / dt - 0.15), dt))
    np.testing.assert_allclose(default, 0.95615474, atol=1e-8)


def test_one_euro_classic_form_and_restart_after_loss() -> None:
    f = OneEuro(speed_window=0)
    valid = np.ones(34, dtype=bool)
    _first_step(f)
    lost = valid.copy()
    lost[3] = False
    f.apply(np.zeros((34, 3)), lost, 2 / 30)
    back = np.full((34, 3), 5.0)
    f.apply(back, valid, 3 / 30)
    np.testing.assert_allclose(back[3], 5.0)  # restarts from the new value
    with pytest.raises(ConfigError):
        OneEuro(min_cutoff=0)


def test_vibration_canceller_drops_small_reversals_but_not_motion() -> None:
    frames = np.zeros((6, 34, 3))
    frames[:, :, 0] = np.array([0.0, 0.01, 0.0, 0.01, 0.0, 0.01])[:, None]  # 1 cm back and forth
    out = _run(VibrationCanceller(), frames)
    assert np.all(out[2:, 0, 0] == 0.01)  # the reversals are cancelled
    moving = np.zeros((6, 34, 3))
    moving[:, :, 0] = np.arange(6)[:, None] * 0.01
    np.testing.assert_array_equal(_run(VibrationCanceller(), moving), moving)
    big = frames * 5  # 5 cm steps are motion, not vibration
    np.testing.assert_array_equal(_run(VibrationCanceller(), big), big)


def _legs(thigh: float) -> np.ndarray:
    pos = np.zeros((34, 3))
    pos[JOINT["mHipLeft"]] = [0, 0.1, 1.0]
    pos[JOINT["mKneeLeft"]] = [0, 0.1, 1.0 - thigh]
    pos[JOINT["mAnkleLeft"]] = [0, 0.1, 1.0 - thigh - 0.45]
    return pos


def test_bone_length_check_absolute_range_and_learned_lengths() -> None:
    check = BoneLengthCheck(learn_time=1.0, tolerance=0.3)
    valid = np.ones(34, dtype=bool)
    check.apply(_legs(1.5), valid, 0.0)
    assert not valid[JOINT["mKneeLeft"]] and not valid[JOINT["mAnkleLeft"]]
    assert valid[JOINT["mHipLeft"]] and valid[JOINT["mElbowLeft"]]
    assert not valid[JOINT["mKneeRight"]]  # the right leg is all at one point: 0 m thigh
    for i in range(40):  # learn 0.45 m thighs
        v = np.ones(34, dtype=bool)
        check.apply(_legs(0.45), v, 0.1 + i / 30)
    assert check.learned is not None
    assert abs(check.learned[0] - 0.45) < 1e-9
    v = np.ones(34, dtype=bool)
    check.apply(_legs(0.80), v, 3.0)  # plausible in general, not for this user
    assert not v[JOINT["mKneeLeft"]]
    v = np.ones(34, dtype=bool)
    check.apply(_legs(0.47), v, 3.1)
    assert v[JOINT["mKneeLeft"]] and v[JOINT["mAnkleLeft"]]


def test_rotation_smoother_aligns_signs_and_normalises() -> None:
    q = quat.from_axis_angle([0, 0, 1], np.radians(30))
    rot = np.tile(q, (34, 1))
    flipped = -rot
    smoother = RotationSmoother("sma", 2)
    valid = np.ones(34, dtype=bool)
    smoother.apply(rot.copy(), valid, 0.0)
    out = flipped.copy()
    smoother.apply(out, valid, 1 / 30)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0)
    assert np.max(quat.angle_between(out, rot)) < 1e-9  # not averaged towards zero


def test_build_filters_from_option_strings() -> None:
    kinds = [type(f).__name__ for f in build_filters()]
    assert kinds == ["BoneLengthCheck", "OneEuro"]
    chain = build_filters("wma", 5, vibration=True, bone_lengths=False, rotation_smoothing="ema")
    assert [type(f).__name__ for f in chain] == [
        "MovingAverage", "VibrationCanceller", "RotationSmoother",
    ]  # fmt: skip
    assert build_filters("none", bone_lengths=False) == []
    assert [type(f).__name__ for f in original_filters()] == ["MovingAverage", "VibrationCanceller"]
    with pytest.raises(ConfigError, match="unknown smoothing"):
        build_filters("kalman")


def test_bone_length_batch_matches_frame_by_frame() -> None:
    rng = np.random.default_rng(1)
    frames = np.zeros((120, 34, 3))
    frames[:, JOINT["mHipLeft"]] = [0, 0.1, 1.0]
    frames[:, JOINT["mKneeLeft"]] = [0, 0.1, 0.55]
    frames[:, JOINT["mKneeLeft"], 2] += rng.normal(0, 0.02, 120)
    frames[90:110, JOINT["mKneeLeft"], 2] = 0.2  # 0.8 m thigh: off for this user
    times = np.arange(120) / 30
    one, many = np.ones((120, 34), bool), np.ones((120, 34), bool)
    a, b = BoneLengthCheck(), BoneLengthCheck()
    by_frame, batch = frames.copy(), frames.copy()
    for i in range(120):
        a.apply(by_frame[i], one[i], times[i])
    b.apply_batch(batch, many, times)
    np.testing.assert_array_equal(one, many)
    np.testing.assert_array_equal(by_frame, batch)
    knee = JOINT["mKneeLeft"]
    # held at its last plausible position for 0.5 s, then dropped
    assert one[95, knee] and by_frame[95, knee, 2] == frames[89, knee, 2]
    assert not one[108, knee] and one[80, knee] and one[115, knee]


needs_c = pytest.mark.skipif(
    not _native.available("solver") and os.environ.get("CI") != "true",
    reason="C core not built (in CI this is a failure)",
)


def _random_track(seed: int, frames: int, step: float, drop: float, repeat: bool):
    """Random-walk positions (F, 34, 3), a valid mask with losses, times with a repeat."""
    rng = np.random.default_rng(seed)
    data = np.cumsum(rng.normal(0, step, (frames, 34, 3)), axis=0)
    valid = rng.uniform(size=(frames, 34)) > drop
    times = np.cumsum(rng.uniform(0.01, 0.06, frames))
    if repeat and frames > 2:
        times[frames // 2] = times[frames // 2 - 1]  # a repeated time stamp
    return data, valid, times


@needs_c
@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    frames=st.integers(1, 60),
    window=st.integers(2, 12),
    min_cutoff=st.floats(0.05, 5.0),
    beta=st.floats(0.0, 60.0),
    deadband=st.floats(0.0, 0.5),
    drop=st.floats(0.0, 0.3),
    repeat=st.booleans(),
    settle=st.integers(0, 12),
    onset=st.integers(1, 4),
)
def test_one_euro_c_twin_matches_python(
    seed, frames, window, min_cutoff, beta, deadband, drop, repeat, settle, onset
) -> None:
    data, valid, times = _random_track(seed, frames, 0.01, drop, repeat)
    kw = dict(min_cutoff=min_cutoff, beta=beta, speed_window=window, deadband=deadband,
              settle=settle, onset=onset)  # fmt: skip
    python = OneEuro(**kw)
    twin, batch = NativeOneEuro.like(python), NativeOneEuro.like(python)
    a, b, c = data.copy(), data.copy(), data.copy()
    for i in range(frames):
        python.apply(a[i], valid[i].copy(), times[i])
        twin.apply(b[i], valid[i].copy(), times[i])
    batch.apply_batch(c, valid.copy(), times)
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)
    np.testing.assert_allclose(c, a, rtol=0, atol=1e-9)


@needs_c
@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    frames=st.integers(1, 120),
    learn_time=st.floats(0.1, 2.0),
    tolerance=st.floats(0.05, 0.5),
    drop=st.floats(0.0, 0.2),
)
def test_bone_length_c_twin_matches_python(seed, frames, learn_time, tolerance, drop) -> None:
    rng = np.random.default_rng(seed)
    pos = np.zeros((frames, 34, 3))
    for a, b, _ in CHECKED_BONES:  # bones of about 0.45 m, some far off (too long or short)
        length = rng.choice([0.45, 0.1, 0.8, 1.5], size=frames, p=[0.85, 0.05, 0.05, 0.05])
        direction = quat.normalize(rng.normal(size=(frames, 4)))[:, :3]
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        noise = rng.normal(0, 0.02, frames)
        pos[:, JOINT[b]] = pos[:, JOINT[a]] + direction * (length + noise)[:, None]
    valid = rng.uniform(size=(frames, 34)) > drop
    times = np.arange(frames) / 30
    python = BoneLengthCheck(learn_time, tolerance)
    twin = NativeBoneLengthCheck.like(python)
    ok_p, ok_c = valid.copy(), valid.copy()
    pos_p, pos_c = pos.copy(), pos.copy()  # dropped joints are held: positions change too
    for i in range(frames):
        python.apply(pos_p[i], ok_p[i], times[i])
        twin.apply(pos_c[i], ok_c[i], times[i])
    np.testing.assert_array_equal(ok_c, ok_p)
    np.testing.assert_array_equal(pos_c, pos_p)
    assert (twin.learned is None) == (python.learned is None)
    if python.learned is not None:
        np.testing.assert_allclose(twin.learned, python.learned, atol=1e-12, equal_nan=True)


def test_the_solver_passes_its_engine_down_to_the_filters() -> None:
    chain = build_filters(vibration=True)
    python = Solver("nite2", engine="python", filters=chain)
    assert [type(f) for f in python.position_filters] == [type(f) for f in chain]
    if _native.available("solver"):
        c = Solver("nite2", engine="c", filters=chain)
        names = [type(f).__name__ for f in c.position_filters]
        assert names == ["NativeBoneLengthCheck", "NativeOneEuro", "VibrationCanceller"]


def test_one_euro_settles_on_the_running_mean_once_a_joint_stops() -> None:
    """After a jump, the output at rest is the plain mean of the raw samples since the stop
    (not the noisy sample the filter followed while moving): the residue of the motion is
    gone as soon as the mean is, and it only gets smoother while the joint rests."""
    rng = np.random.default_rng(3)
    raw = np.zeros((60, 34, 3))
    raw[20:, :, 0] = 0.4  # a 40 cm jump, then held
    raw += rng.normal(0.0, 0.015, raw.shape)
    out = _run(OneEuro(), raw)
    k0 = 29  # the jump has (almost) left the 9-sample speed window
    for j in range(34):  # each joint stops when its own speed estimate says so
        means = {m: raw[m : k0 + 1, j].mean(axis=0) for m in range(20, k0 + 1)}
        starts = [m for m, mean in means.items() if np.allclose(out[k0, j], mean, atol=1e-12)]
        assert starts, f"joint {j}: not a mean of samples since the jump"
        m = starts[0]
        assert k0 - m < 9
        for k in range(k0, m + 10):  # while the rest is shorter than min_cutoff's 0.32 s
            np.testing.assert_allclose(out[k, j], raw[m : k + 1, j].mean(axis=0), atol=1e-12)
    plain = _run(OneEuro(settle=0), raw)

    def error(x: np.ndarray) -> float:  # metres from the held position, frames 30-44
        return float(np.linalg.norm(x[30:45] - [0.4, 0.0, 0.0], axis=-1).mean())

    assert error(out) < 0.7 * error(plain)


def test_one_euro_a_resting_joint_needs_onset_frames_to_move() -> None:
    """One fast frame (what noise fakes) leaves a resting joint at rest; two move it."""
    raw = np.zeros((30, 34, 3))
    raw[20, :, 0] = 0.15  # one sample 15 cm off: a speed of 0.3 m/s for one frame
    out = _run(OneEuro(settle=0), raw.copy())
    eager = _run(OneEuro(settle=0, onset=1), raw.copy())
    rest = _run(OneEuro(settle=0, min_cutoff=0.5, beta=0.0), raw.copy())
    np.testing.assert_allclose(out[20], rest[20], atol=1e-12)  # the cutoff stayed at rest
    assert eager[20, 0, 0] > 2 * out[20, 0, 0]
    ramp = np.zeros((30, 34, 3))
    ramp[:, :, 0] = (np.arange(30) / 30)[:, None]  # 1 m/s from the start
    moved = _run(OneEuro(settle=0), ramp)
    assert abs(moved[-1, 0, 0] - ramp[-1, 0, 0]) < 1 / 30


def test_the_command_line_defaults_are_the_library_defaults() -> None:
    """``rinions run`` and ``rinions convert`` build the chain the fidelity figures measure."""
    from rinions import config
    from rinions.motion import filters

    cfg = config.RunConfig()
    assert (cfg.min_cutoff, cfg.beta) == (filters.DEFAULT_MIN_CUTOFF, filters.DEFAULT_BETA)
