"""Ground-truth motions on the SL skeleton: procedural clips and random poses within limits.

Used by the accuracy harness, the benchmarks and the synthetic/demo drivers. A motion is
``(local_rotations (F, 34, 4), root_positions (F, 3))``: parent-relative joint rotations
(x, y, z, w) and the world pelvis position in metres (SL frame), ready for
``skeleton.forward_kinematics``. Angles are written as the X, Y, Z Euler angles of each
joint's limit order (``limits.JOINT_EULER_ORDERS``), so every pose can be checked against
the limit boxes. Clips are sums of sinusoids: smooth, and looping over their period.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion.limits import DEFAULT_LIMITS, ORDER_GROUPS, JointLimits
from rinions.motion.quat import from_euler
from rinions.motion.skeleton import SL_SKELETON

#: Seconds after which each clip repeats exactly.
PERIODS: dict[str, float] = {
    "idle": 4.0, "waving": 2.0, "walking": 2.0, "crouching": 4.0, "turning": 8.0,
}  # fmt: skip

REST_HEIGHT = float(SL_SKELETON.offsets[JOINT["mPelvis"]][2])


def euler_to_local(angles_deg: np.ndarray) -> np.ndarray:
    """(..., 34, 3) X Y Z degrees in each joint's Euler order -> (..., 34, 4) rotations."""
    angles = np.radians(np.asarray(angles_deg, dtype=float))
    out = np.empty(angles.shape[:-1] + (4,))
    for order, joints in ORDER_GROUPS:
        xyz = angles[..., joints, :]
        out[..., joints, :] = from_euler(xyz[..., ["xyz".index(c) for c in order]], order)
    return out


def _arms_down(a: np.ndarray, lift: float = 75.0) -> None:
    """Lower both arms from the T-pose into a relaxed A-pose (X about the SL x axis)."""
    a[:, JOINT["mShoulderLeft"], 0] = -lift
    a[:, JOINT["mShoulderRight"], 0] = lift
    a[:, JOINT["mElbowLeft"], 2] = -10.0
    a[:, JOINT["mElbowRight"], 2] = 10.0


def _idle(t: np.ndarray, a: np.ndarray, root: np.ndarray) -> None:
    w = 2 * np.pi * t / PERIODS["idle"]
    _arms_down(a)
    a[:, JOINT["mChest"], 1] = -3.0 * np.sin(w)  # breathing: chest rises
    a[:, JOINT["mTorso"], 1] = 1.5 * np.sin(w)
    a[:, JOINT["mNeck"], 1] = 2.0 * np.sin(w + 0.5)
    a[:, JOINT["mShoulderLeft"], 0] += 2.0 * np.sin(w)
    a[:, JOINT["mShoulderRight"], 0] -= 2.0 * np.sin(w)
    root[:, 2] += 0.004 * np.sin(w)


def _waving(t: np.ndarray, a: np.ndarray, root: np.ndarray) -> None:
    w = 2 * np.pi * t / PERIODS["waving"] * 2.0  # 1 Hz wave
    _arms_down(a)
    a[:, JOINT["mShoulderLeft"], 0] = 60.0  # upper arm raised to the side ...
    a[:, JOINT["mShoulderLeft"], 1] = -90.0  # ... and turned so the elbow bends upward
    a[:, JOINT["mElbowLeft"], 2] = -70.0 - 25.0 * np.sin(w)  # forearm up, swinging
    a[:, JOINT["mWristLeft"], 0] = 10.0 * np.sin(w - 0.6)
    a[:, JOINT["mHead"], 2] = 8.0 * np.sin(w / 2)
    a[:, JOINT["mTorso"], 0] = -4.0 * np.sin(w / 2)


def _walking(t: np.ndarray, a: np.ndarray, root: np.ndarray) -> None:
    w = 2 * np.pi * t / PERIODS["walking"]
    _arms_down(a, 80.0)
    swing = np.sin(w)
    a[:, JOINT["mHipLeft"], 1] = -25.0 * swing
    a[:, JOINT["mHipRight"], 1] = 25.0 * swing
    a[:, JOINT["mKneeLeft"], 1] = 5.0 + 30.0 * np.clip(np.sin(w + 0.8), 0.0, None) ** 2
    a[:, JOINT["mKneeRight"], 1] = 5.0 + 30.0 * np.clip(-np.sin(w + 0.8), 0.0, None) ** 2
    a[:, JOINT["mAnkleLeft"], 1] = 10.0 * np.sin(w + 1.2)
    a[:, JOINT["mAnkleRight"], 1] = -10.0 * np.sin(w + 1.2)
    a[:, JOINT["mShoulderLeft"], 2] = -20.0 * swing  # arms swing against the legs
    a[:, JOINT["mShoulderRight"], 2] = -20.0 * swing
    a[:, JOINT["mElbowLeft"], 2] = -15.0 - 10.0 * np.clip(swing, 0.0, None)
    a[:, JOINT["mElbowRight"], 2] = 15.0 + 10.0 * np.clip(-swing, 0.0, None)
    a[:, JOINT["mTorso"], 2] = 6.0 * swing
    a[:, JOINT["mPelvis"], 2] = -4.0 * swing
    root[:, 2] += 0.02 * np.cos(2 * w)


def _crouching(t: np.ndarray, a: np.ndarray, root: np.ndarray) -> None:
    depth = 0.5 - 0.5 * np.cos(2 * np.pi * t / PERIODS["crouching"])  # 0 standing .. 1 down
    _arms_down(a, 75.0 * (1 - depth) + 10.0 * depth)
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        a[:, JOINT[f"mHip{side}"], 1] = -85.0 * depth
        a[:, JOINT[f"mHip{side}"], 0] = sign * 8.0 * depth
        a[:, JOINT[f"mKnee{side}"], 1] = 3.0 + 117.0 * depth
        a[:, JOINT[f"mAnkle{side}"], 1] = -30.0 * depth
        a[:, JOINT[f"mShoulder{side}"], 2] = -sign * 70.0 * depth  # arms reach forward
    a[:, JOINT["mTorso"], 1] = 25.0 * depth
    a[:, JOINT["mNeck"], 1] = -15.0 * depth
    root[:, 2] -= 0.45 * depth
    root[:, 0] -= 0.12 * depth


def _turning(t: np.ndarray, a: np.ndarray, root: np.ndarray) -> None:
    phase = t / PERIODS["turning"]
    _arms_down(a)
    a[:, JOINT["mPelvis"], 2] = np.degrees(np.angle(np.exp(2j * np.pi * phase)))  # full turn
    a[:, JOINT["mTorso"], 2] = 15.0 * np.sin(4 * np.pi * phase)
    a[:, JOINT["mHead"], 2] = 20.0 * np.sin(4 * np.pi * phase + 0.7)
    step = np.sin(8 * np.pi * phase)
    a[:, JOINT["mHipLeft"], 1] = -12.0 * np.clip(step, 0.0, None)
    a[:, JOINT["mKneeLeft"], 1] = 3.0 + 20.0 * np.clip(step, 0.0, None)
    a[:, JOINT["mHipRight"], 1] = -12.0 * np.clip(-step, 0.0, None)
    a[:, JOINT["mKneeRight"], 1] = 3.0 + 20.0 * np.clip(-step, 0.0, None)
    root[:, 0] += 0.05 * np.sin(2 * np.pi * phase)
    root[:, 1] += 0.05 * np.cos(2 * np.pi * phase) - 0.05


_CLIPS: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], None]] = {
    "idle": _idle, "waving": _waving, "walking": _walking,
    "crouching": _crouching, "turning": _turning,
}  # fmt: skip

MOTION_KINDS: tuple[str, ...] = tuple(_CLIPS)


def procedural_angles(kind: str, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 34, 3) X Y Z degrees and (F, 3) root positions of a clip at times t (seconds)."""
    try:
        clip = _CLIPS[kind]
    except KeyError:
        raise ValueError(f"unknown motion {kind!r}; choose one of {', '.join(_CLIPS)}") from None
    t = np.atleast_1d(np.asarray(t, dtype=float))
    angles = np.zeros((t.shape[0], JOINT_COUNT, 3))
    root = np.tile([0.0, 0.0, REST_HEIGHT], (t.shape[0], 1))
    clip(t, angles, root)
    return angles, root


def procedural_motion(kind: str, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (F, 34, 4) and root positions (F, 3) of a clip at times t (seconds).

    kinds: "idle" (breathing), "waving" (left hand, 1 Hz), "walking" (in place),
    "crouching", "turning" (a full turn on the spot). All loop with ``PERIODS[kind]``.
    """
    angles, root = procedural_angles(kind, t)
    return euler_to_local(angles), root


#: Joints that random poses move (the viewer's 19 minus none; plus the pelvis).
RANDOM_JOINTS: tuple[str, ...] = (
    "mTorso", "mChest", "mNeck", "mHead", "mCollarLeft", "mCollarRight",
    "mShoulderLeft", "mShoulderRight", "mElbowLeft", "mElbowRight", "mWristLeft",
    "mWristRight", "mHipLeft", "mHipRight", "mKneeLeft", "mKneeRight", "mAnkleLeft",
    "mAnkleRight",
)  # fmt: skip

_HINGES = {"mElbowLeft": 0, "mElbowRight": 0}  # elbow: no sideways (X) bend

#: The Euler angle (0 x, 1 y, 2 z) that turns each joint about its own bone: what joint
#: positions cannot show (forearm and hand roll, foot roll, head turn on the neck).
BONE_TWIST_ANGLE: dict[str, int] = {
    "mNeck": 2, "mElbowLeft": 1, "mElbowRight": 1, "mWristLeft": 1, "mWristRight": 1,
    "mAnkleLeft": 0, "mAnkleRight": 0,
}  # fmt: skip


def random_angles(
    n: int,
    rng: np.random.Generator,
    *,
    joints: tuple[str, ...] = RANDOM_JOINTS,
    limits: JointLimits = DEFAULT_LIMITS,
    scale: float = 0.8,
    twist: bool = True,
) -> np.ndarray:
    """(n, 34, 3) X Y Z degrees, uniform within ``scale`` of each joint's limit box.

    Joints not listed stay at rest. Elbows bend as hinges (their X angle stays 0) and the
    pelvis gets any heading with up to 20 degrees of tilt. twist=False also leaves out the
    turns about the bones themselves (``BONE_TWIST_ANGLE``), which positions cannot show.
    """
    angles = np.zeros((n, JOINT_COUNT, 3))
    for name in joints:
        j = JOINT[name]
        if not limits.enabled[j]:
            continue
        lo, hi = np.degrees(limits.low[j]), np.degrees(limits.high[j])
        mid, half = (lo + hi) / 2, (hi - lo) / 2 * scale
        angles[:, j] = rng.uniform(mid - half, mid + half, size=(n, 3))
        if name in _HINGES:
            angles[:, j, _HINGES[name]] = 0.0
        if not twist and name in BONE_TWIST_ANGLE:
            angles[:, j, BONE_TWIST_ANGLE[name]] = 0.0
    pelvis = JOINT["mPelvis"]
    angles[:, pelvis, :2] = rng.uniform(-20.0, 20.0, size=(n, 2))
    angles[:, pelvis, 2] = rng.uniform(-180.0, 180.0, size=n)
    return angles


def random_poses(
    n: int,
    rng: np.random.Generator,
    *,
    joints: tuple[str, ...] = RANDOM_JOINTS,
    limits: JointLimits = DEFAULT_LIMITS,
    scale: float = 0.8,
    twist: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """n random poses within the joint limits: local rotations (n, 34, 4), roots (n, 3)."""
    angles = random_angles(n, rng, joints=joints, limits=limits, scale=scale, twist=twist)
    root = np.tile([0.0, 0.0, REST_HEIGHT], (n, 1))
    root[:, :2] += rng.uniform(-0.5, 0.5, size=(n, 2))
    return euler_to_local(angles), root


# --------------------------------------------------------------------------------------
# Evaluation helpers (accuracy harness, benchmarks): compare solved poses with the truth
# --------------------------------------------------------------------------------------


def compared_bones(measured: np.ndarray) -> np.ndarray:
    """(K, 2) SL joint pairs: each measured joint and its nearest measured ancestor."""
    pairs = []
    for j in np.flatnonzero(measured):
        p = int(SL_SKELETON.parents[j])
        while p >= 0 and not measured[p]:
            p = int(SL_SKELETON.parents[p])
        if p >= 0:
            pairs.append((p, int(j)))
    return np.array(pairs, dtype=np.intp).reshape(-1, 2)


def bone_directions(positions: np.ndarray, bones: np.ndarray) -> np.ndarray:
    """(..., K, 3) unit world directions of the bones."""
    d = positions[..., bones[:, 1], :] - positions[..., bones[:, 0], :]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def direction_errors(truth: np.ndarray, solved: np.ndarray, bones: np.ndarray) -> np.ndarray:
    """(..., K) angle in degrees between truth and solved bone directions."""
    cos = np.sum(bone_directions(truth, bones) * bone_directions(solved, bones), axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def direction_jitter(positions: np.ndarray, bones: np.ndarray) -> float:
    """RMS in degrees of the frame-to-frame change of bone direction (positions (F, 34, 3))."""
    d = bone_directions(positions, bones)
    cos = np.sum(d[1:] * d[:-1], axis=-1)
    return float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) ** 2)))


def delay_frames(reference: np.ndarray, signal: np.ndarray, max_lag: int = 10) -> float:
    """How many frames ``signal`` lags ``reference`` (cross-correlation, sub-frame peak)."""
    a = reference - reference.mean()
    b = signal - signal.mean()
    lags = np.arange(-max_lag, max_lag + 1)
    n = len(a)
    corr = np.array(
        [np.dot(a[max(0, -k) : n - max(0, k)], b[max(0, k) : n - max(0, -k)]) for k in lags]
    )
    i = int(np.argmax(corr))
    if 0 < i < len(lags) - 1:
        y0, y1, y2 = corr[i - 1 : i + 2]
        den = y0 - 2 * y1 + y2
        return float(lags[i] + (0.5 * (y0 - y2) / den if den else 0.0))
    return float(lags[i])


def harness_poses(
    solver: object, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Random poses that the solver's joint set can show: only the joints it rotates
    move, without the turns about the bones that positions cannot see."""
    rotated = {SL_SKELETON.names[j] for j in solver.rotated_joints}  # type: ignore[attr-defined]
    joints = tuple(name for name in RANDOM_JOINTS if name in rotated)
    return random_poses(n, rng, joints=joints, twist=False)


def bone_errors(
    solver: object,
    local: np.ndarray,
    root: np.ndarray,
    *,
    noise: float = 0.0,
    rng: np.random.Generator | None = None,
    fps: float = 30.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the accuracy harness on ground truth (local, root) for a ``Solver``.

    Forward kinematics -> the joint set's sensor coordinates (solver's mirror mode, plus
    Gaussian ``noise`` metres per coordinate) -> ``solve_batch`` -> forward kinematics as
    the viewer composes. Returns (errors (F, K) degrees, truth positions, solved positions).
    """
    js = solver.joint_set  # type: ignore[attr-defined]
    truth, _ = SL_SKELETON.forward_kinematics(local, root)
    sdk = js.from_sl(truth, solver.mirror)  # type: ignore[attr-defined]
    if noise:
        rng = rng or np.random.default_rng(0)
        sdk = sdk + rng.normal(0.0, noise / js.scale, sdk.shape)
    rotations, _, _ = solver.solve_batch(sdk, fps=fps)  # type: ignore[attr-defined]
    solved, _ = SL_SKELETON.forward_kinematics(rotations, root)
    bones = compared_bones(js.measured_mask())
    return direction_errors(truth, solved, bones), truth, solved
