"""Humanoid bones of the VMC protocol <-> SL joints, and Unity's frame <-> the SL frame.

VMC senders name bones as Unity's ``HumanBodyBones`` (``Hips``, ``LeftUpperArm`` ...) and
give each its local rotation relative to its humanoid parent, in Unity's left-handed frame
(+x right, +y up, +z forward). The SL frame here is right-handed: +x forward, +y left, +z
up. A vector maps as ``sl = (u.z, -u.x, u.y)``; this map is a reflection (determinant -1),
so a rotation keeps its angle but its axis maps and its sense flips: a Unity quaternion
``(x, y, z, w)`` is the SL quaternion ``(-z, x, -y, w)``. Example: +90° about Unity's +y
(the avatar turns to its right) is -90° about SL's +z.

Rest pose: for a normalised humanoid (VRM 0.x, VRM 1.0's normalised control rig) all local
rotations identity is a T-pose facing +z, with every bone frame aligned to the world. The
SL skeleton (:mod:`rinions.motion.skeleton`) is also a T-pose facing +x at identity, its
frames world-aligned, so identity maps to identity and each bone needs only the change of
frame. Other rigs need :class:`Calibration` (the sender's T-pose taken as the rest).
"""

from __future__ import annotations

import numpy as np

from rinions.formats import JOINT, JOINT_COUNT, Flag
from rinions.motion import quat
from rinions.motion.skeleton import SL_SKELETON

#: (HumanBodyBones name, SL joint, humanoid parent) of every bone we map, parents first.
#: Chest and UpperChest both land on mChest (composed). Fingers, Jaw: no SL joint here.
BONES: tuple[tuple[str, str, str | None], ...] = (
    ("Hips", "mPelvis", None),
    ("Spine", "mTorso", "Hips"),
    ("Chest", "mChest", "Spine"),
    ("UpperChest", "mChest", "Chest"),
    ("Neck", "mNeck", "UpperChest"),
    ("Head", "mHead", "Neck"),
    ("LeftEye", "mEyeLeft", "Head"),
    ("RightEye", "mEyeRight", "Head"),
    ("LeftShoulder", "mCollarLeft", "UpperChest"),
    ("LeftUpperArm", "mShoulderLeft", "LeftShoulder"),
    ("LeftLowerArm", "mElbowLeft", "LeftUpperArm"),
    ("LeftHand", "mWristLeft", "LeftLowerArm"),
    ("RightShoulder", "mCollarRight", "UpperChest"),
    ("RightUpperArm", "mShoulderRight", "RightShoulder"),
    ("RightLowerArm", "mElbowRight", "RightUpperArm"),
    ("RightHand", "mWristRight", "RightLowerArm"),
    ("LeftUpperLeg", "mHipLeft", "Hips"),
    ("LeftLowerLeg", "mKneeLeft", "LeftUpperLeg"),
    ("LeftFoot", "mAnkleLeft", "LeftLowerLeg"),
    ("LeftToes", "mFootLeft", "LeftFoot"),
    ("RightUpperLeg", "mHipRight", "Hips"),
    ("RightLowerLeg", "mKneeRight", "RightUpperLeg"),
    ("RightFoot", "mAnkleRight", "RightLowerLeg"),
    ("RightToes", "mFootRight", "RightFoot"),
)
BONE_NAMES: tuple[str, ...] = tuple(b[0] for b in BONES)
BONE_INDEX: dict[str, int] = {name: i for i, name in enumerate(BONE_NAMES)}
BONE_COUNT = len(BONES)
HIPS = BONE_INDEX["Hips"]
CHEST = BONE_INDEX["Chest"]
UPPER_CHEST = BONE_INDEX["UpperChest"]
PARENTS = np.array([-1 if p is None else BONE_INDEX[p] for _, _, p in BONES], dtype=np.intp)

#: Bones that map one to one (everything but Hips, Chest, UpperChest), and their SL rows.
_DIRECT = np.array([i for i, (n, _, _) in enumerate(BONES)
                    if n not in ("Hips", "Chest", "UpperChest")], dtype=np.intp)  # fmt: skip
_DIRECT_SL = np.array([JOINT[BONES[i][1]] for i in _DIRECT], dtype=np.intp)
_PELVIS = JOINT["mPelvis"]
_CHEST_SL = JOINT["mChest"]

#: SL joints a VMC frame gives a rotation: the mapped ones, plus the end joints under them
#: that VMC has no bone for (held at identity, so the viewer never plays the dummy
#: animation's keys there).
COVERED_JOINTS: tuple[str, ...] = tuple(dict.fromkeys(
    [sl for _, sl, _ in BONES] + ["mSkull", "mToeLeft", "mToeRight"]))  # fmt: skip
COVERED = np.array([JOINT[n] for n in COVERED_JOINTS], dtype=np.intp)
FRAME_FLAGS = np.zeros(JOINT_COUNT, dtype=np.uint16)
FRAME_FLAGS[COVERED] = int(Flag.ROTATION | Flag.TRACKING)
FRAME_FLAGS[_PELVIS] |= int(Flag.POSITION)

#: Unity -> SL for vectors: sl = U2S @ u.
U2S = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


# Each map is a permutation of components with signs: one indexing and one product.
_V_U2S, _V_U2S_SIGN = [2, 0, 1], np.array([1.0, -1.0, 1.0])
_V_S2U, _V_S2U_SIGN = [1, 2, 0], np.array([-1.0, 1.0, 1.0])
_Q_U2S, _Q_U2S_SIGN = [2, 0, 1, 3], np.array([-1.0, 1.0, -1.0, 1.0])
_Q_S2U, _Q_S2U_SIGN = [1, 2, 0, 3], np.array([1.0, -1.0, -1.0, 1.0])


def unity_to_sl_vector(u: np.ndarray) -> np.ndarray:
    """(..., 3) Unity metres -> SL metres: (z, -x, y)."""
    return np.asarray(u, dtype=float)[..., _V_U2S] * _V_U2S_SIGN


def sl_to_unity_vector(s: np.ndarray) -> np.ndarray:
    """(..., 3) SL metres -> Unity metres: (-y, z, x)."""
    return np.asarray(s, dtype=float)[..., _V_S2U] * _V_S2U_SIGN


def unity_to_sl_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) x y z w Unity -> SL: (-z, x, -y, w) (reflection: axis mapped, sense flipped)."""
    return np.asarray(q, dtype=float)[..., _Q_U2S] * _Q_U2S_SIGN


def sl_to_unity_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) x y z w SL -> Unity: (y, -z, -x, w); the inverse of :func:`unity_to_sl_quat`."""
    return np.asarray(q, dtype=float)[..., _Q_S2U] * _Q_S2U_SIGN


def _multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """One Hamilton product a·b on plain floats (numpy's per-call cost dominates here)."""
    ax, ay, az, aw = (float(c) for c in a)
    bx, by, bz, bw = (float(c) for c in b)
    return np.array((
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ))  # fmt: skip


def humanoid_to_sl(
    local: np.ndarray, root_rotation: np.ndarray | None = None, out: np.ndarray | None = None
) -> np.ndarray:
    """(BONE_COUNT, 4) Unity local rotations (+ root) -> (34, 4) SL local rotations.

    mPelvis = Root · Hips; mChest = Chest · UpperChest; joints no bone maps stay identity.
    The frame change is a conjugation, so composing before or after it is the same.
    """
    sl = unity_to_sl_quat(local)
    rotations = quat.identity(JOINT_COUNT) if out is None else out
    if out is not None:
        rotations[...] = 0.0
        rotations[:, 3] = 1.0
    rotations[_DIRECT_SL] = sl[_DIRECT]
    rotations[_CHEST_SL] = _multiply(sl[CHEST], sl[UPPER_CHEST])
    hips = sl[HIPS]
    if root_rotation is not None:
        hips = _multiply(unity_to_sl_quat(root_rotation), hips)
    rotations[_PELVIS] = hips
    return rotations


def sl_to_humanoid(rotations: np.ndarray) -> np.ndarray:
    """(34, 4) SL local rotations -> (BONE_COUNT, 4) Unity local rotations.

    mChest goes to Chest and UpperChest gets identity; the root is left to the caller.
    """
    local = quat.identity(BONE_COUNT)
    local[_DIRECT] = rotations[_DIRECT_SL]
    local[CHEST] = rotations[_CHEST_SL]
    local[HIPS] = rotations[_PELVIS]
    return sl_to_unity_quat(local)


def rest_offsets_unity() -> np.ndarray:
    """(BONE_COUNT, 3) each bone's local position in Unity metres, from the SL skeleton.

    What a performer sends as Bone/Pos positions (our avatar's proportions); Hips gets the
    pelvis rest position above the root and UpperChest sits on Chest.
    """
    offsets = np.zeros((BONE_COUNT, 3))
    for i, (name, sl, _) in enumerate(BONES):
        if name != "UpperChest":
            offsets[i] = SL_SKELETON.offsets[JOINT[sl]]
    return sl_to_unity_vector(offsets)


def world_rotations(local: np.ndarray) -> np.ndarray:
    """(BONE_COUNT, 4) humanoid world rotations (root excluded) from local ones."""
    world = np.array(local, dtype=float)
    for i in range(1, BONE_COUNT):  # BONES lists parents first
        world[i] = quat.multiply(world[PARENTS[i]], world[i])
    return world


class Calibration:
    """A sender's T-pose taken as the rest pose, for rigs that are not normalised.

    With the T-pose world rotations ``W0`` and the current ones ``W``, a bone's rotation
    from the T-pose in the world is ``N = W · ~W0``, and the normalised local rotation is
    ``~N_parent · N``: what a normalised rig would send for the same pose.
    """

    def __init__(self, tpose_local: np.ndarray) -> None:
        self._rest_inverse = quat.conjugate(world_rotations(tpose_local))

    def normalise(self, local: np.ndarray) -> np.ndarray:
        """(BONE_COUNT, 4) raw local rotations -> normalised local rotations."""
        delta = quat.multiply(world_rotations(local), self._rest_inverse)
        parent = np.where(PARENTS[:, None] >= 0, delta[np.maximum(PARENTS, 0)], quat.identity(1))
        return quat.multiply(quat.conjugate(parent), delta)
