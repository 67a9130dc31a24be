"""Fidelity harness (issue 12): poses uniform in the limit boxes, scored bone by bone.

Independent of the solver's rules: ground truth on the SL default skeleton, forward
kinematics, the joint set's sensor coordinates, the default chain, forward kinematics as the
viewer composes, and the angle between true and solved directions of the bones between the
19 viewer joints. Used by tests/test_fidelity.py and benchmarks/bench_fidelity.py.
"""

from __future__ import annotations

import numpy as np

from rinions.formats import JOINT, VIEWER_JOINTS
from rinions.motion import ground_truth as gt
from rinions.motion.skeleton import SL_SKELETON

_ELBOWS = (JOINT["mElbowLeft"], JOINT["mElbowRight"])


def viewer_bones(measured: np.ndarray) -> np.ndarray:
    """(K, 2) bones between measured viewer joints (each to its nearest measured ancestor)."""
    mask = np.zeros_like(measured)
    mask[[JOINT[n] for n in VIEWER_JOINTS]] = True
    return gt.compared_bones(measured & mask)


def uniform_poses(
    solver: object, n: int, rng: np.random.Generator, *, elbows: str = "free"
) -> tuple[np.ndarray, np.ndarray]:
    """n poses uniform in the full limit boxes of the joints the solver rotates.

    elbows: "free" (all three elbow angles across the box) or "hinge" (flexion and forearm
    twist only). Turns about bones positions cannot show are kept: they move no bone.
    """
    rotated = {SL_SKELETON.names[j] for j in solver.rotated_joints}  # type: ignore[attr-defined]
    joints = tuple(name for name in gt.RANDOM_JOINTS if name in rotated)
    angles = gt.random_angles(n, rng, joints=joints, scale=1.0, twist=True)
    limits = gt.DEFAULT_LIMITS
    for j in _ELBOWS:
        if elbows == "free" and SL_SKELETON.names[j] in joints:
            lo, hi = np.degrees(limits.low[j, 0]), np.degrees(limits.high[j, 0])
            angles[:, j, 0] = rng.uniform(lo, hi, size=n)
    root = np.tile([0.0, 0.0, gt.REST_HEIGHT], (n, 1))
    return gt.euler_to_local(angles), root


def pose_errors(
    solver: object,
    local: np.ndarray,
    root: np.ndarray,
    *,
    hold: int = 1,
    noise: float = 0.0,
    rng: np.random.Generator | None = None,
    drop: tuple[int, int] | None = None,
    glitch: tuple[int, int, int] | None = None,
    fps: float = 30.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Each pose held ``hold`` frames through ``solve_batch``: errors (P, hold, K) degrees
    and solved viewer-bone directions (P, hold, K, 3). drop=(frame, sdk index) zeroes the
    confidence of one SDK joint in that frame of every held pose; glitch=(frame, SL joint a,
    SL joint b) doubles the bone a -> b there instead (what the bone-length check drops)."""
    js = solver.joint_set  # type: ignore[attr-defined]
    truth, _ = SL_SKELETON.forward_kinematics(local, root)
    seen = np.repeat(truth, hold, axis=0)
    if glitch is not None:
        frame, start, end = glitch
        at = seen.reshape(len(local), hold, -1, 3)[:, frame]
        at[:, end] = at[:, start] + 2.0 * (at[:, end] - at[:, start])
    sdk = js.from_sl(seen, solver.mirror)  # type: ignore[attr-defined]
    if noise:
        rng = rng or np.random.default_rng(0)
        sdk = sdk + rng.normal(0.0, noise / js.scale, sdk.shape)
    conf = np.ones(sdk.shape[:2])
    if drop is not None:
        conf.reshape(len(local), hold, -1)[:, drop[0], drop[1]] = 0.0
    rotations, _, _ = solver.solve_batch(sdk, conf, fps=fps)  # type: ignore[attr-defined]
    solved, _ = SL_SKELETON.forward_kinematics(rotations, np.repeat(root, hold, axis=0))
    bones = viewer_bones(js.measured_mask())
    truth = np.repeat(truth, hold, axis=0)
    err = gt.direction_errors(truth, solved, bones).reshape(len(local), hold, -1)
    dirs = gt.bone_directions(solved, bones).reshape(len(local), hold, -1, 3)
    return err, dirs


def summary(errors: np.ndarray) -> tuple[float, float, float]:
    """(mean, p95, max) in degrees."""
    e = np.asarray(errors).ravel()
    return float(e.mean()), float(np.percentile(e, 95)), float(e.max())


def dropout_steps(
    solver: object,
    local: np.ndarray,
    root: np.ndarray,
    *,
    hold: int = 6,
    frame: int = 3,
    learned: int = 0,
) -> dict[str, float]:
    """Largest bone change (degrees) in the frame where one joint drops out, per SDK joint:
    by its confidence (every joint), or by an implausible bone length (the ends of the
    checked limbs, their bone doubled). Poses before ``learned`` (while the bone lengths are still
    learned) are left out."""
    from rinions.motion.filters import CHECKED_BONES

    js = solver.joint_set  # type: ignore[attr-defined]
    _, base = pose_errors(solver, local, root, hold=hold)
    checked = {b: a for a, b, _ in CHECKED_BONES}
    out: dict[str, float] = {}
    for k, name in enumerate(js.names):
        cases: list[dict] = [dict(drop=(frame, k))]
        target = js.target(k, solver.mirror)  # type: ignore[attr-defined]
        if target in checked:
            cases.append(dict(glitch=(frame, JOINT[checked[target]], JOINT[target])))
        worst = 0.0
        for case in cases:
            _, dirs = pose_errors(solver, local, root, hold=hold, **case)
            cos = np.sum(dirs[learned:, frame] * base[learned:, frame], axis=-1)
            worst = max(worst, float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max()))
        out[name] = worst
    return out


def clip_dropout_steps(
    solver: object,
    kind: str = "waving",
    *,
    seconds: float = 6.0,
    every: int = 15,
    start: int = 75,
    fps: float = 30.0,
) -> dict[str, float]:
    """``dropout_steps`` on a moving clip: each SDK joint drops out (confidence, and for the
    checked limbs a doubled bone) every ``every`` frames from ``start`` (after the bone
    lengths are learned); the largest change against the clip without dropouts, degrees."""
    from rinions.motion.filters import CHECKED_BONES

    js = solver.joint_set  # type: ignore[attr-defined]
    mirror = solver.mirror  # type: ignore[attr-defined]
    local, root = gt.procedural_motion(kind, np.arange(0.0, seconds, 1.0 / fps))
    truth, _ = SL_SKELETON.forward_kinematics(local, root)
    bones = viewer_bones(js.measured_mask())
    frames = np.arange(start, len(local), every)

    def directions(seen: np.ndarray, conf: np.ndarray) -> np.ndarray:
        rot, _, _ = solver.solve_batch(js.from_sl(seen, mirror), conf, fps=fps)  # type: ignore[attr-defined]
        return gt.bone_directions(SL_SKELETON.forward_kinematics(rot, root)[0], bones)[frames]

    ones = np.ones((len(local), len(js)))
    base = directions(truth, ones)
    checked = {b: a for a, b, _ in CHECKED_BONES}
    out: dict[str, float] = {}
    for k, name in enumerate(js.names):
        conf = ones.copy()
        conf[frames, k] = 0.0
        runs = [directions(truth, conf)]
        target = js.target(k, mirror)
        if target in checked:
            seen = truth.copy()
            a, b = JOINT[checked[target]], JOINT[target]
            seen[frames, b] = seen[frames, a] + 2.0 * (seen[frames, b] - seen[frames, a])
            runs.append(directions(seen, ones))
        cos = np.stack([np.sum(r * base, axis=-1) for r in runs])
        out[name] = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())
    return out
