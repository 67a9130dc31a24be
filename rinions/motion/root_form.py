"""The original's root-relative form (spec 3.8-3.10): ``Solver(frame="root")``.

Kept to reproduce the original's output (and its error, spec 9.2.3) side by side with the
parent-relative rotations the viewer composes; it has no C kernel.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion import quat

_L = JOINT


def _newell(points: Sequence[np.ndarray]) -> np.ndarray:
    n = np.zeros(points[0].shape)
    for a, b in zip(points, list(points[1:]) + [points[0]]):
        n[..., 0] += (a[..., 1] - b[..., 1]) * (a[..., 2] + b[..., 2])
        n[..., 1] += (a[..., 2] - b[..., 2]) * (a[..., 0] + b[..., 0])
        n[..., 2] += (a[..., 0] - b[..., 0]) * (a[..., 1] + b[..., 1])
    return n


def original_pelvis(p: np.ndarray, pelvis: np.ndarray, y_correct: float = 0.0) -> np.ndarray:
    """Q_pelvis = Q_a · Q_x · Q_y from the Newell normal and hip roll (spec 3.8, NiTE form)."""
    hl, hr, torso = p[:, _L["mHipLeft"]], p[:, _L["mHipRight"]], p[:, _L["mTorso"]]
    n = _newell([hr, pelvis, hl, torso])
    qa = quat.from_two_vectors(np.array([1.0, 0.0, 0.0]), n)
    h = quat.rotate(quat.conjugate(qa), hl - hr)
    qx = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.arctan2(h[..., 2], h[..., 1]))
    qy = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.full(n.shape[:-1], y_correct))
    return quat.multiply(qa, quat.multiply(qx, qy))


#: Root-relative swings: joint -> (reference from, reference to, bone from, bone to).
#: "PELVIS" stands for the pelvis point; a reference (a, b) means b - a.
_ROOT_SWINGS: dict[str, tuple[str, str, str, str]] = {
    "mTorso": ("mPelvis", "mTorso", "mTorso", "mNeck"),
    "mNeck": ("mTorso", "mNeck", "mNeck", "mHead"),
    "mShoulderLeft": ("mShoulderRight", "mShoulderLeft", "mShoulderLeft", "mElbowLeft"),
    "mShoulderRight": ("mShoulderLeft", "mShoulderRight", "mShoulderRight", "mElbowRight"),
    "mHipLeft": ("mTorso", "mPelvis", "mHipLeft", "mKneeLeft"),
    "mHipRight": ("mTorso", "mPelvis", "mHipRight", "mKneeRight"),
    "mElbowLeft": ("mShoulderLeft", "mElbowLeft", "mElbowLeft", "mWristLeft"),
    "mElbowRight": ("mShoulderRight", "mElbowRight", "mElbowRight", "mWristRight"),
    "mKneeLeft": ("mHipLeft", "mKneeLeft", "mKneeLeft", "mAnkleLeft"),
    "mKneeRight": ("mHipRight", "mKneeRight", "mKneeRight", "mAnkleRight"),
    "mWristLeft": ("mElbowLeft", "mWristLeft", "mWristLeft", "mFingertipLeft"),
    "mWristRight": ("mElbowRight", "mWristRight", "mWristRight", "mFingertipRight"),
}


def root_relative_rotations(
    measured: np.ndarray, positions: np.ndarray, valid: np.ndarray, pelvis_pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The original's output: Q_J = ~Qp·S_J·Qp (F, 34, 4) and the rotated mask (F, 34)."""
    p = positions.copy()
    p[:, _L["mPelvis"]] = pelvis_pos
    qp = original_pelvis(p, pelvis_pos)
    rows = [
        (j, *(JOINT[n] for n in spec))
        for j, spec in ((JOINT[k], v) for k, v in _ROOT_SWINGS.items())
        if all(measured[JOINT[n]] or n == "mPelvis" for n in spec) and measured[j]
    ]
    f = positions.shape[0]
    out = quat.identity((f, JOINT_COUNT))
    ok = np.zeros((f, JOINT_COUNT), dtype=bool)
    out[:, _L["mPelvis"]] = qp
    ok[:, _L["mPelvis"]] = valid[:, _L["mHipLeft"]] & valid[:, _L["mHipRight"]]
    if rows:
        j, ra, rb, ba, bb = (np.array(c, dtype=np.intp) for c in zip(*rows))
        swing = quat.from_two_vectors(p[:, rb] - p[:, ra], p[:, bb] - p[:, ba])
        qpj = qp[:, None]
        out[:, j] = quat.multiply(quat.conjugate(qpj), quat.multiply(swing, qpj))
        ok[:, j] = valid[:, ra] & valid[:, rb] & valid[:, ba] & valid[:, bb]
    return out, ok
