"""Quaternion primitives on numpy stacks.

Every quaternion is an array shaped ``(..., 4)`` in **(x, y, z, w)** order (the order of
shared memory and the wire); vectors are ``(..., 3)``. All functions broadcast over the
leading axes, so one call serves one joint, a skeleton or a whole recording.
Composition is the Hamilton product: ``multiply(a, b)`` means "apply b, then a", and a
vector is rotated as ``q v q*`` (spec 3.3). Rotations are active, right-handed.
Euler orders are lower-case axis strings such as ``"zxy"``, listed in application order.
"""

from __future__ import annotations

import numpy as np

#: Below this vector length a direction is treated as undefined (spec 3.3: 1e-8).
EPS = 1e-8

_AXES = {"x": 0, "y": 1, "z": 2}


def identity(shape: tuple[int, ...] | int = ()) -> np.ndarray:
    """Identity quaternions of the given leading shape."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    q = np.zeros(shape + (4,))
    q[..., 3] = 1.0
    return q


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a·b (apply b first, then a)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        (
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ),
        axis=-1,
    )


def conjugate(q: np.ndarray) -> np.ndarray:
    """~q: the inverse rotation of a unit quaternion."""
    out = np.array(q, dtype=float, copy=True)
    out[..., :3] *= -1.0
    return out


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions; a (near) zero quaternion becomes identity rather than NaN."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    ok = n > EPS
    return np.where(ok, q / np.where(ok, n, 1.0), identity(q.shape[:-1]))


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v by unit quaternions q (q v q*)."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def from_axis_angle(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation by ``angle`` radians about ``axis`` (need not be unit; zero axis -> identity)."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle, dtype=float)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    unit = axis / np.where(n > EPS, n, 1.0)
    half = 0.5 * angle[..., None]
    q = np.concatenate((unit * np.sin(half), np.cos(half)), axis=-1)
    return np.where(n > EPS, q, identity(q.shape[:-1]))


def from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle in radians) -> quaternion."""
    rotvec = np.asarray(rotvec, dtype=float)
    return from_axis_angle(rotvec, np.linalg.norm(rotvec, axis=-1))


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Quaternion -> rotation vector, angle in [0, pi] (the shorter way round)."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., 3:4] < 0, -q, q)
    s = np.linalg.norm(q[..., :3], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    # angle / sin(angle/2) -> 2 as angle -> 0 (series: 2 + angle^2/12).
    small = s < 1e-6
    scale = np.where(small, 2.0 + angle**2 / 12.0, angle / np.where(small, 1.0, s))
    return q[..., :3] * scale[..., None]


def _perpendicular(v: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each v (crossing with the least aligned basis axis)."""
    a = np.abs(v)
    basis = np.zeros_like(v)
    pick = np.argmin(a, axis=-1)
    np.put_along_axis(basis, pick[..., None], 1.0, axis=-1)
    p = np.cross(v, basis)
    return p / np.linalg.norm(p, axis=-1, keepdims=True).clip(EPS)


#: |a x b| below which unit vectors with a . b near -1 count as exactly opposite (the C twin,
#: csrc/motion/solver_core.c two_vectors, uses the same number)
OPPOSITE_CROSS = 1e-9


def from_two_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking the direction of a to the direction of b (spec 3.3 V2V).

    Degenerate cases: if either vector is shorter than 1e-8 the result is identity (as in
    the spec). For exactly opposite vectors the spec marks the result invalid; here it is a
    half turn about an axis perpendicular to a, which does take a to b. Use
    ``two_vectors_degenerate`` to find those cases when a caller must treat them as invalid.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a, b = np.broadcast_arrays(a, b)
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    zero = (na <= EPS) | (nb <= EPS)
    au = a / np.where(zero, 1.0, na)
    bu = b / np.where(zero, 1.0, nb)
    cos = np.sum(au * bu, axis=-1, keepdims=True)
    axis = np.cross(au, bu)
    # w = 1 + cos, which cancels to rounding when the vectors are nearly opposite: there it
    # is sin^2 / (1 - cos) instead, from the cross product (exact to its last bits)
    sin2 = np.sum(axis * axis, axis=-1, keepdims=True)
    w = np.where(cos >= 0.0, 1.0 + cos, sin2 / (1.0 - np.minimum(cos, 0.0)))
    q = np.concatenate((axis, w), axis=-1)
    # Only truly opposite vectors take the half turn: nearly opposite ones (w tiny, but the
    # cross product still well above rounding) keep the exact shortest arc.
    opposite = (w <= 1e-10) & (np.linalg.norm(axis, axis=-1, keepdims=True) <= OPPOSITE_CROSS)
    half_turn = np.concatenate((_perpendicular(au), np.zeros_like(w)), axis=-1)
    q = np.where(opposite, half_turn, q)
    # |q| >= |a x b| > OPPOSITE_CROSS here (a floor of EPS left nearly opposite vectors with
    # a cross product under it a rotation of norm below 1)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True).clip(1e-300)
    return np.where(zero, identity(q.shape[:-1]), q)


def two_vectors_degenerate(a: np.ndarray, b: np.ndarray, tol: float = 1e-8) -> np.ndarray:
    """True where V2V(a, b) is not unique: a zero-length input or exactly opposite vectors."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    zero = (na <= EPS) | (nb <= EPS)
    cos = np.sum(a * b, axis=-1) / np.where(zero, 1.0, na * nb)
    return zero | (cos <= -1.0 + tol)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices (column vectors: R @ v)."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        (
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ),
        axis=-1,
    )  # fmt: skip
    return m.reshape(q.shape[:-1] + (3, 3))


def from_matrix(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> unit quaternions with w >= 0 (Shepperd's method)."""
    m = np.asarray(m, dtype=float)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate formulas; pick the one with the largest pivot for each matrix.
    cands = np.stack(
        (
            np.stack((1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0],
                      m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]), -1),
            np.stack((m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22,
                      m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]), -1),
            np.stack((m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                      1 - m00 - m11 + m22, m[..., 1, 0] - m[..., 0, 1]), -1),
            np.stack((m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                      m[..., 1, 0] - m[..., 0, 1], 1 + trace), -1),
        ),
        axis=-2,
    )  # fmt: skip
    pivots = np.stack((m00, m11, m22, trace), axis=-1)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def _parse_order(order: str) -> tuple[int, int, int]:
    axes = tuple(_AXES.get(c, -1) for c in order.lower())
    if len(axes) != 3 or sorted(axes) != [0, 1, 2]:
        raise ValueError(f"Euler order must be a permutation of 'xyz', got {order!r}")
    return axes  # type: ignore[return-value]


def from_euler(angles: np.ndarray, order: str, extrinsic: bool = True) -> np.ndarray:
    """Euler angles (..., 3) in radians, listed in ``order`` -> quaternions.

    extrinsic=True: fixed axes, the first-named axis applied first (spec 3.12), i.e.
    q = q3·q2·q1. extrinsic=False: moving axes, q = q1·q2·q3.
    """
    angles = np.asarray(angles, dtype=float)
    axes = _parse_order(order)
    parts = []
    for k, axis in enumerate(axes):
        half = 0.5 * angles[..., k]
        q = np.zeros(angles.shape[:-1] + (4,))
        q[..., axis] = np.sin(half)
        q[..., 3] = np.cos(half)
        parts.append(q)
    if extrinsic:
        return multiply(parts[2], multiply(parts[1], parts[0]))
    return multiply(parts[0], multiply(parts[1], parts[2]))


def to_euler_pair(q: np.ndarray, order: str) -> tuple[np.ndarray, np.ndarray]:
    """Both extrinsic Euler triples (..., 3) that rebuild q, angles in (-pi, pi].

    The second triple is the alternative (a1 + pi, pi - a2, a3 + pi) solution that the joint
    limits (spec 3.12) also try. At gimbal lock the first angle is set to 0.
    """
    i, j, k = _parse_order(order)
    m = to_matrix(normalize(q))
    # Parity of the axis permutation: +1 for cyclic orders (xyz, yzx, zxy).
    e = 1.0 if (j - i) % 3 == 1 else -1.0
    sin_b = np.clip(-e * m[..., k, i], -1.0, 1.0)
    b = np.arcsin(sin_b)
    cos_b = np.sqrt(np.clip(1.0 - sin_b**2, 0.0, None))
    lock = cos_b < 1e-7
    a = np.where(lock, 0.0, np.arctan2(e * m[..., k, j], m[..., k, k]))
    c_free = np.arctan2(e * m[..., j, i], m[..., i, i])
    c_lock = np.arctan2(-e * m[..., i, j], m[..., j, j])
    c = np.where(lock, c_lock, c_free)
    first = np.stack((a, b, c), axis=-1)
    second = np.stack((a + np.pi, np.pi - b, c + np.pi), axis=-1)
    second = np.where(lock[..., None], first, wrap_angle(second))
    return first, second


def to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Extrinsic Euler angles (..., 3) in radians, listed in ``order`` (middle in [-pi/2, pi/2])."""
    return to_euler_pair(q, order)[0]


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles in radians wrapped into (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def align_signs(q: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Flip signs so quaternions lie in the reference's hemisphere (same rotation, no jumps).

    With a reference: each q is compared with it (broadcast). Without: q is a sequence along
    axis 0 and every element is made continuous with the one before it.
    """
    q = np.asarray(q, dtype=float)
    if reference is not None:
        dot = np.sum(q * np.asarray(reference, dtype=float), axis=-1, keepdims=True)
        return np.where(dot < 0, -q, q)
    if q.shape[0] < 2:
        return q.copy()
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.concatenate((np.ones((1,) + dots.shape[1:]), np.where(dots < 0, -1.0, 1.0)))
    return q * np.cumprod(flips, axis=0)[..., None]


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation from a (t=0) to b (t=1) the short way round."""
    a = np.asarray(a, dtype=float)
    b = align_signs(np.asarray(b, dtype=float), a)
    t = np.asarray(t, dtype=float)[..., None]
    dot = np.clip(np.sum(a * b, axis=-1, keepdims=True), -1.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    near = s < 1e-6
    safe = np.where(near, 1.0, s)
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(near, t, np.sin(t * theta) / safe)
    return normalize(wa * a + wb * b)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in radians [0, pi] of the rotation taking a to b (sign-independent)."""
    d = multiply(np.asarray(b, dtype=float), conjugate(a))
    return 2.0 * np.arctan2(np.linalg.norm(d[..., :3], axis=-1), np.abs(d[..., 3]))


def angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in radians [0, pi] of each quaternion."""
    q = np.asarray(q, dtype=float)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


def swing_twist(q: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split q = swing·twist, twist about the unit ``axis`` (in q's input frame)."""
    q = np.asarray(q, dtype=float)
    axis = np.asarray(axis, dtype=float)
    proj = np.sum(q[..., :3] * axis, axis=-1, keepdims=True) * axis
    proj = np.broadcast_to(proj, q.shape[:-1] + (3,))
    twist = normalize(np.concatenate((proj, q[..., 3:4]), axis=-1))
    swing = multiply(q, conjugate(twist))
    return swing, twist


def frame_from_vectors(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """Orthonormal frames (..., 3, 3): column 0 along primary, column 1 toward secondary.

    Used to align two measured directions with two rest directions at once (rotation =
    F_measured @ F_rest.T). Degenerate inputs give a frame from an arbitrary perpendicular.
    """
    primary = np.asarray(primary, dtype=float)
    secondary = np.asarray(secondary, dtype=float)
    e1 = primary / np.linalg.norm(primary, axis=-1, keepdims=True).clip(EPS)
    s = secondary - np.sum(secondary * e1, axis=-1, keepdims=True) * e1
    ns = np.linalg.norm(s, axis=-1, keepdims=True)
    e2 = np.where(ns > EPS, s / ns.clip(EPS), _perpendicular(e1))
    e3 = np.cross(e1, e2)
    return np.stack((e1, e2, e3), axis=-1)
