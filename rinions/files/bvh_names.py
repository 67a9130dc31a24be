"""BVH joint-name maps: which Second Life joint a BVH file's joint drives.

Built-in naming schemes (matched case-insensitively, a ``mixamorig:``-style namespace prefix
ignored): Second Life / OpenSim (``mPelvis`` ..., also ``avatar_mPelvis``), QAvimator /
Poser (``hip``, ``abdomen``, ``lShldr`` ...), Rinions' common joint names (``PELVIS``,
``L_SHLDR`` ..., spec 4.1), CMU / Mixamo (``Hips``, ``LeftArm`` ...) and MotionBuilder
(``Hips``, ``LeftShoulder`` as the upper arm ..., the names of the original's
``bvh_joint_name.txt``). For each file the scheme that names most of its joints is used;
a user map file (the original's ``bvh_joint_name.txt`` syntax, spec 8.4: lines
``COMMON_NAME  BVH_NAME``, ``#`` comments) is applied on top.

QAvimator's ``lFoot`` is SL's ankle (``mAnkleLeft``) in the 19-joint skeleton, but the foot
(``mFootLeft``) in files that also carry ``mAnkleLeft`` (like the original's
``FullJoints_APose.bvh``; spec 10.8); :func:`resolve` applies that rule.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from os import PathLike

from rinions.errors import MotionFileError
from rinions.formats import JOINT, SEGMENT_NAMES

#: The SL avatar bones a BVH can drive (SHM joints 0..29, spec 1.1).
SL_BONES: tuple[str, ...] = SEGMENT_NAMES[: JOINT["mToeRight"] + 1]

#: Rinions common joint name -> SHM joint (spec 4.1: rotation target, else position target;
#: WAIST, L_HAND and R_HAND drive nothing).
COMMON_TO_SL: dict[str, str] = {
    "PELVIS": "mPelvis", "TORSO": "mTorso", "CHEST": "mChest", "NECK": "mNeck",
    "HEAD": "mHead", "SKULL": "mSkull", "L_EYE": "mEyeLeft", "R_EYE": "mEyeRight",
    "L_BUST": "mBustLeft", "R_BUST": "mBustRight",
    "L_COLLAR": "mCollarLeft", "L_SHLDR": "mShoulderLeft", "L_ELBOW": "mElbowLeft",
    "L_WRIST": "mWristLeft", "L_FNGRTIP": "mFingertipLeft",
    "R_COLLAR": "mCollarRight", "R_SHLDR": "mShoulderRight", "R_ELBOW": "mElbowRight",
    "R_WRIST": "mWristRight", "R_FNGRTIP": "mFingertipRight",
    "L_HIP": "mHipLeft", "L_KNEE": "mKneeLeft", "L_ANKLE": "mAnkleLeft",
    "L_FOOT": "mFootLeft", "L_TOE": "mToeLeft",
    "R_HIP": "mHipRight", "R_KNEE": "mKneeRight", "R_ANKLE": "mAnkleRight",
    "R_FOOT": "mFootRight", "R_TOE": "mToeRight",
}  # fmt: skip
#: Common names that exist but drive no SL joint.
COMMON_UNMAPPED = frozenset({"WAIST", "L_HAND", "R_HAND"})


def _sides(template: Mapping[str, str]) -> dict[str, str]:
    """Expand ``{L}``/``{Side}`` templates into both sides."""
    out = {}
    for bvh, sl in template.items():
        for short, word, side in (("l", "Left", "Left"), ("r", "Right", "Right")):
            out[bvh.format(l=short, Side=word)] = sl.format(Side=side)
    return out


_SL = {name: name for name in SL_BONES}
_QAVIMATOR = {
    "hip": "mPelvis", "abdomen": "mTorso", "chest": "mChest", "neck": "mNeck", "head": "mHead",
    "figureHair": "mSkull",
    **_sides({
        "{l}Collar": "mCollar{Side}", "{l}Shldr": "mShoulder{Side}",
        "{l}ForeArm": "mElbow{Side}", "{l}Hand": "mWrist{Side}",
        "{l}Thigh": "mHip{Side}", "{l}Shin": "mKnee{Side}", "{l}Foot": "mAnkle{Side}",
        "{l}Toe": "mToe{Side}",
    }),
}  # fmt: skip
_CMU = {
    "Hips": "mPelvis", "Spine": "mTorso", "Spine1": "mChest", "Neck": "mNeck",
    "Head": "mHead", "HeadTop_End": "mSkull",
    **_sides({
        "{Side}Shoulder": "mCollar{Side}", "{Side}Arm": "mShoulder{Side}",
        "{Side}ForeArm": "mElbow{Side}", "{Side}Hand": "mWrist{Side}",
        "{Side}UpLeg": "mHip{Side}", "{Side}Leg": "mKnee{Side}",
        "{Side}Foot": "mAnkle{Side}", "{Side}ToeBase": "mFoot{Side}",
        "{Side}Toe_End": "mToe{Side}", "{Side}Eye": "mEye{Side}",
    }),
}  # fmt: skip
_MOTIONBUILDER = {
    "Hips": "mPelvis", "Chest": "mTorso", "Chest2": "mChest", "Chest4": "mChest",
    "Neck": "mNeck", "Head": "mHead",
    **_sides({
        "{Side}Collar": "mCollar{Side}", "{Side}Shoulder": "mShoulder{Side}",
        "{Side}Elbow": "mElbow{Side}", "{Side}Wrist": "mWrist{Side}",
        "{Side}Hip": "mHip{Side}", "{Side}Knee": "mKnee{Side}",
        "{Side}Ankle": "mAnkle{Side}", "{Side}Foot": "mFoot{Side}", "{Side}Toe": "mToe{Side}",
    }),
}  # fmt: skip

#: Built-in schemes, in tie-break order.
SCHEMES: dict[str, dict[str, str]] = {
    "sl": {**_SL, **{f"avatar_{k}": v for k, v in _SL.items()}},
    "qavimator": _QAVIMATOR,
    "common": dict(COMMON_TO_SL),
    "cmu": _CMU,
    "motionbuilder": _MOTIONBUILDER,
}
#: Schemes of skeletons whose rest pose is not SL's: their OFFSETs are retargeted.
FOREIGN_SCHEMES = frozenset({"cmu", "motionbuilder"})
_FOLDED = {scheme: {k.lower(): v for k, v in table.items()} for scheme, table in SCHEMES.items()}
_NAMESPACE = re.compile(r"^.*[:|]")


def fold(name: str) -> str:
    """Lookup key of a BVH joint name: namespace prefix dropped, lower case."""
    return _NAMESPACE.sub("", name).lower()


def best_scheme(names: Sequence[str]) -> str:
    """The built-in scheme that names most of these joints (ties: SCHEMES order)."""
    keys = [fold(n) for n in names]
    scores = {s: sum(k in table for k in keys) for s, table in _FOLDED.items()}
    return max(scores, key=lambda s: scores[s])  # max keeps the first of equals


def resolve(
    names: Sequence[str],
    scheme: str | None = None,
    user_map: Mapping[str, str] | None = None,
) -> list[str | None]:
    """SL joint name (or None) for each BVH joint name.

    scheme None picks :func:`best_scheme`; names the chosen scheme lacks are still taken
    from the SL scheme (many files mix QAvimator names with ``mSkull``/``mAnkleLeft``).
    ``user_map`` (BVH name -> SL joint, from :func:`read_map_file`) wins over both. An SL
    joint claimed twice keeps its first (outermost) BVH joint.
    """
    if scheme is None:
        scheme = best_scheme(names)
    if scheme not in _FOLDED:
        raise ValueError(f"unknown BVH naming scheme {scheme!r} (known: {', '.join(SCHEMES)})")
    user = {fold(k): v for k, v in (user_map or {}).items()}
    keys = [fold(n) for n in names]
    claimed_ankles = {_FOLDED["sl"].get(k) for k in keys}
    result: list[str | None] = []
    taken: set[str] = set()
    for key in keys:
        sl = user.get(key) or _FOLDED[scheme].get(key) or _FOLDED["sl"].get(key)
        if scheme == "qavimator" and key in ("lfoot", "rfoot") and sl in claimed_ankles:
            sl = sl.replace("Ankle", "Foot")  # FullJoints-style: lFoot below mAnkleLeft
        if sl in taken:
            sl = None
        if sl is not None:
            taken.add(sl)
        result.append(sl)
    return result


def read_map_file(path: str | PathLike[str]) -> dict[str, str]:
    """A user name map in ``bvh_joint_name.txt`` syntax -> {BVH name: SL joint}.

    Each non-comment line is ``TARGET  BVH_NAME`` where TARGET is a common joint name
    (``L_SHLDR``) or an SL joint name (``mShoulderLeft``). Errors name file and line.
    """
    path = str(path)
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as f:
            lines = f.read().splitlines()
    except OSError as exc:
        raise MotionFileError(path, None, f"cannot read the name map: {exc.strerror}") from exc
    sl_names = {n.lower(): n for n in SL_BONES}
    out: dict[str, str] = {}
    for number, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.split()
        if len(fields) == 1:
            continue  # a template line (spec 8.5) with no BVH name yet
        if len(fields) != 2:
            raise MotionFileError(path, number, f"expected 'JOINT BVH_NAME', got {raw.strip()!r}")
        target, bvh_name = fields
        if target.upper() in COMMON_UNMAPPED:
            continue
        sl = COMMON_TO_SL.get(target.upper()) or sl_names.get(target.lower())
        if sl is None:
            raise MotionFileError(path, number, f"unknown joint name {target!r}")
        out[bvh_name] = sl
    return out
