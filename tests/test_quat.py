"""Quaternion primitives against scipy's Rotation (an independent implementation)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from rinions.motion import quat

ORDERS = ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"]

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
vectors = arrays(np.float64, (3,), elements=finite)
quats = arrays(np.float64, (4,), elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-3)


def _rand(n: int, seed: int) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_quat()


def _same_rotation(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> None:
    assert np.max(quat.angle_between(a, b)) < tol


def test_multiply_matches_scipy_composition() -> None:
    a, b = _rand(200, 1), _rand(200, 2)
    expected = (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat()
    _same_rotation(quat.multiply(a, b), expected)


def test_rotate_and_conjugate_match_scipy() -> None:
    q = _rand(200, 3)
    v = np.random.default_rng(0).normal(size=(200, 3))
    np.testing.assert_allclose(quat.rotate(q, v), Rotation.from_quat(q).apply(v), atol=1e-12)
    back = quat.rotate(quat.conjugate(q), quat.rotate(q, v))
    np.testing.assert_allclose(back, v, atol=1e-12)


def test_matrix_round_trip_matches_scipy() -> None:
    q = _rand(200, 4)
    m = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(quat.to_matrix(q), m, atol=1e-12)
    _same_rotation(quat.from_matrix(m), q)
    assert np.all(quat.from_matrix(m)[..., 3] >= 0)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_matches_scipy_extrinsic_and_intrinsic(order: str) -> None:
    rng = np.random.default_rng(5)
    angles = rng.uniform(-np.pi, np.pi, (200, 3))
    angles[:, 1] /= 2.0
    _same_rotation(quat.from_euler(angles, order), Rotation.from_euler(order, angles).as_quat())
    intrinsic = Rotation.from_euler(order.upper(), angles).as_quat()
    _same_rotation(quat.from_euler(angles, order, extrinsic=False), intrinsic)
    q = quat.from_euler(angles, order)
    np.testing.assert_allclose(
        quat.to_euler(q, order), Rotation.from_quat(q).as_euler(order), atol=1e-9
    )


@pytest.mark.parametrize("order", ORDERS)
def test_both_euler_solutions_rebuild_the_rotation(order: str) -> None:
    q = _rand(100, 6)
    first, second = quat.to_euler_pair(q, order)
    _same_rotation(quat.from_euler(first, order), q, 1e-8)
    _same_rotation(quat.from_euler(second, order), q, 1e-8)
    assert np.all(np.abs(second) <= np.pi + 1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_gimbal_lock_still_rebuilds(order: str) -> None:
    angles = np.array([[0.3, np.pi / 2, -0.4], [0.2, -np.pi / 2, 0.9]])
    q = quat.from_euler(angles, order)
    first, second = quat.to_euler_pair(q, order)
    _same_rotation(quat.from_euler(first, order), q, 1e-6)
    _same_rotation(quat.from_euler(second, order), q, 1e-6)


def test_axis_angle_and_rotvec_match_scipy() -> None:
    rv = np.random.default_rng(7).normal(size=(100, 3))
    expected = Rotation.from_rotvec(rv).as_quat()
    _same_rotation(quat.from_rotvec(rv), expected)
    angle = np.linalg.norm(rv, axis=-1)
    _same_rotation(quat.from_axis_angle(rv, angle), expected)
    np.testing.assert_allclose(
        quat.to_rotvec(expected), Rotation.from_quat(expected).as_rotvec(), atol=1e-9
    )
    np.testing.assert_allclose(quat.from_axis_angle([0.0, 0.0, 0.0], 1.0), [0, 0, 0, 1])


def test_from_two_vectors_takes_a_to_b_with_shortest_arc() -> None:
    rng = np.random.default_rng(8)
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(300, 3))
    q = quat.from_two_vectors(a, b)
    au, bu = a / np.linalg.norm(a, axis=1)[:, None], b / np.linalg.norm(b, axis=1)[:, None]
    np.testing.assert_allclose(quat.rotate(q, au), bu, atol=1e-12)
    expected_angle = np.arccos(np.clip(np.sum(au * bu, axis=1), -1, 1))
    np.testing.assert_allclose(quat.angle(q), expected_angle, atol=1e-7)
    # scipy's align_vectors gives the same unique shortest arc for one pair.
    r, _ = Rotation.align_vectors(bu[:1], au[:1])
    _same_rotation(q[0], r.as_quat(), 1e-7)


def test_from_two_vectors_degenerate_cases() -> None:
    zero = np.zeros(3)
    x = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(quat.from_two_vectors(zero, x), [0, 0, 0, 1])
    np.testing.assert_allclose(quat.from_two_vectors(x, 1e-9 * x), [0, 0, 0, 1])
    for v in (x, np.array([0.0, 1.0, 0.0]), np.array([0.3, -0.4, 0.5])):
        q = quat.from_two_vectors(v, -v)
        np.testing.assert_allclose(quat.rotate(q, v), -v, atol=1e-12)
        assert abs(quat.angle(q) - np.pi) < 1e-9
        assert quat.two_vectors_degenerate(v, -v)
    assert quat.two_vectors_degenerate(zero, x)
    assert not quat.two_vectors_degenerate(x, np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(quat.from_two_vectors(x, 2 * x), [0, 0, 0, 1], atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(vectors, vectors)
@example(np.array([1e-5, -1.0, 0.0]), np.array([0.0, 1.0, 0.0]))  # nearly opposite
# nearly opposite, their cross product between OPPOSITE_CROSS and 1e-8: once a rotation of
# norm 0.82 (the norm was floored at EPS), and 6e-9 off (1 + cos cancelled); found by CI
@example(np.array([0.0, 0.0, 1.0]), np.array([0.0, 3.29176434e-08, -4.0]))
@example(np.array([0.0, 0.0, 1.0]), np.array([0.0, 3.29176434e-08, -1.0]))
@example(np.array([0.0, 0.0, 1.0]), np.array([0.0, 2e-9, -1.0]))
def test_from_two_vectors_property(a: np.ndarray, b: np.ndarray) -> None:
    q = quat.from_two_vectors(a, b)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na > 1e-6 and nb > 1e-6:
        np.testing.assert_allclose(quat.rotate(q, a / na), b / nb, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(quats, quats, st.floats(0.0, 1.0))
def test_slerp_and_angle_between_property(a: np.ndarray, b: np.ndarray, t: float) -> None:
    a, b = quat.normalize(a), quat.normalize(b)
    total = quat.angle_between(a, b)
    mid = quat.slerp(a, b, t)
    assert abs(np.linalg.norm(mid) - 1.0) < 1e-12
    assert abs(quat.angle_between(a, mid) - t * total) < 1e-6
    expected = (Rotation.from_quat(b) * Rotation.from_quat(a).inv()).magnitude()
    assert abs(total - expected) < 1e-7


def test_slerp_matches_scipy_slerp() -> None:
    from scipy.spatial.transform import Slerp

    a, b = _rand(1, 9)[0], _rand(1, 10)[0]
    ts = np.linspace(0, 1, 11)
    expected = Slerp([0, 1], Rotation.from_quat([a, b]))(ts).as_quat()
    _same_rotation(quat.slerp(a, b, ts), expected, 1e-9)


def test_align_signs_against_reference_and_along_a_sequence() -> None:
    q = _rand(50, 11)
    flipped = q * np.where(np.arange(50) % 3 == 0, -1.0, 1.0)[:, None]
    aligned = quat.align_signs(flipped, q)
    np.testing.assert_allclose(aligned, q)
    path = quat.slerp(q[0], q[1], np.linspace(0, 1, 20))
    noisy = path * np.where(np.arange(20) % 2 == 0, 1.0, -1.0)[:, None]
    seq = quat.align_signs(noisy)
    assert np.all(np.sum(seq[1:] * seq[:-1], axis=-1) > 0)
    _same_rotation(seq, path)


def test_normalize_zero_is_identity_and_swing_twist_recomposes() -> None:
    np.testing.assert_allclose(quat.normalize(np.zeros((2, 4))), quat.identity(2))
    q = _rand(100, 12)
    axis = np.array([0.0, 1.0, 0.0])
    swing, twist = quat.swing_twist(q, axis)
    _same_rotation(quat.multiply(swing, twist), q)
    np.testing.assert_allclose(twist[:, [0, 2]], 0.0, atol=1e-12)
    # The swing moves the axis like q does and has no component about it.
    np.testing.assert_allclose(quat.rotate(swing, axis), quat.rotate(q, axis), atol=1e-12)


def test_frame_from_vectors_aligns_two_directions() -> None:
    rng = np.random.default_rng(13)
    q = _rand(50, 14)
    p, s = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    rest = quat.frame_from_vectors(p, s)
    moved = quat.frame_from_vectors(quat.rotate(q, p), quat.rotate(q, s))
    _same_rotation(quat.from_matrix(moved @ np.swapaxes(rest, -1, -2)), q, 1e-9)


def test_bad_euler_order_raises() -> None:
    with pytest.raises(ValueError, match="permutation"):
        quat.from_euler([0, 0, 0], "xxy")
