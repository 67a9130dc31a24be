"""Position and rotation filters: weights of the original, One Euro, canceller, bone lengths."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rinions.errors import ConfigError
from rinions.formats import JOINT
from rinions.motion import quat
from rinions.motion.filters import (
    BoneLengthCheck,
    MovingAverage,
    OneEuro,
    RotationSmoother,
    VibrationCanceller,
    average_weights,
    build_filters,
    original_filters,
)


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


def test_one_euro_classic_form_and_restart_after_loss() -> None:
    f = OneEuro(speed_window=0)
    pos = np.zeros((34, 3))
    valid = np.ones(34, dtype=bool)
    f.apply(pos, valid, 0.0)
    jump = np.full((34, 3), 1.0)
    f.apply(jump, valid, 1 / 30)
    assert np.all(jump < 1.0) and np.all(jump > 0.0)  # smoothed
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


def test_one_euro_c_kernel_matches_numpy_including_losses_and_repeats() -> None:
    rng = np.random.default_rng(0)
    frames = np.cumsum(rng.normal(0, 0.01, (200, 34, 3)), axis=0)
    valid = rng.uniform(size=(200, 34)) > 0.05
    times = np.arange(200) / 30
    times[50] = times[49]  # a repeated time stamp
    outputs = []
    for engine, batch in (("numpy", False), ("auto", False), ("auto", True)):
        f = OneEuro(engine=engine)
        data, ok = frames.copy(), valid.copy()
        if batch:
            f.apply_batch(data, ok, times)
        else:
            for i in range(200):
                f.apply(data[i], ok[i], times[i])
        outputs.append(data)
    np.testing.assert_allclose(outputs[1], outputs[0], atol=1e-12)
    np.testing.assert_allclose(outputs[2], outputs[0], atol=1e-12)


def test_bone_length_batch_matches_frame_by_frame() -> None:
    rng = np.random.default_rng(1)
    frames = np.zeros((120, 34, 3))
    frames[:, JOINT["mHipLeft"]] = [0, 0.1, 1.0]
    frames[:, JOINT["mKneeLeft"]] = [0, 0.1, 0.55]
    frames[:, JOINT["mKneeLeft"], 2] += rng.normal(0, 0.02, 120)
    frames[90:100, JOINT["mKneeLeft"], 2] = 0.2  # 0.8 m thigh: off for this user
    times = np.arange(120) / 30
    one, many = np.ones((120, 34), bool), np.ones((120, 34), bool)
    a, b = BoneLengthCheck(), BoneLengthCheck()
    for i in range(120):
        a.apply(frames[i], one[i], times[i])
    b.apply_batch(frames, many, times)
    np.testing.assert_array_equal(one, many)
    assert not one[95, JOINT["mKneeLeft"]] and one[80, JOINT["mKneeLeft"]]


def test_bone_length_c_kernel_matches_numpy() -> None:
    rng = np.random.default_rng(2)
    frames = np.zeros((150, 34, 3))
    frames[:, JOINT["mHipLeft"]] = [0, 0.1, 1.0]
    frames[:, JOINT["mKneeLeft"]] = [0, 0.1, 0.55]
    frames[:, JOINT["mKneeLeft"], 2] += rng.normal(0, 0.02, 150)
    frames[10, JOINT["mKneeLeft"], 2] = -1.0  # impossible thigh during learning
    frames[90:100, JOINT["mKneeLeft"], 2] = 0.2
    frames[:, JOINT["mAnkleLeft"]] = frames[:, JOINT["mKneeLeft"]] - [0, 0, 0.45]
    valid = rng.uniform(size=(150, 34)) > 0.03
    times = np.arange(150) / 30
    results = []
    for engine in ("numpy", "auto"):
        check, ok = BoneLengthCheck(engine=engine), valid.copy()
        for i in range(150):
            check.apply(frames[i], ok[i], times[i])
        results.append((ok, check.learned))
    np.testing.assert_array_equal(results[0][0], results[1][0])
    np.testing.assert_allclose(results[0][1], results[1][1], equal_nan=True)
