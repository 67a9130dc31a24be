"""Solve tables: which joint is aimed at which, with which twist source, level by level.

``build_plan`` reads a joint set once and answers everything that does not depend on the
frame, so the per-frame work (``geometry.solve_world`` in numpy, ``rn_solve_poses`` in C)
is only arithmetic over the same tables.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rinions.errors import ConfigError
from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion import quat
from rinions.motion.jointsets import JointSet
from rinions.motion.skeleton import SL_SKELETON

#: The child that continues each limb or the spine (the bone a joint's rotation aims).
PRIMARY_CHILD: dict[str, str] = {
    "mPelvis": "mTorso", "mTorso": "mChest", "mChest": "mNeck", "mNeck": "mHead",
    "mHead": "mSkull",
    "mCollarLeft": "mShoulderLeft", "mShoulderLeft": "mElbowLeft",
    "mElbowLeft": "mWristLeft", "mWristLeft": "mFingertipLeft",
    "mCollarRight": "mShoulderRight", "mShoulderRight": "mElbowRight",
    "mElbowRight": "mWristRight", "mWristRight": "mFingertipRight",
    "mHipLeft": "mKneeLeft", "mKneeLeft": "mAnkleLeft", "mAnkleLeft": "mFootLeft",
    "mFootLeft": "mToeLeft",
    "mHipRight": "mKneeRight", "mKneeRight": "mAnkleRight", "mAnkleRight": "mFootRight",
    "mFootRight": "mToeRight",
}  # fmt: skip

#: Hinge axes (in the hinge joint's frame) of the joints modelled as hinges, positive bend.
HINGES: dict[str, tuple[float, float, float]] = {
    "mKneeLeft": (0.0, 1.0, 0.0), "mKneeRight": (0.0, 1.0, 0.0),
    "mElbowLeft": (0.0, 0.0, -1.0), "mElbowRight": (0.0, 0.0, 1.0),
}  # fmt: skip

#: Left/right joint pairs whose line gives the twist of the joint nearest above both.
LATERAL_PAIRS: tuple[tuple[str, str], ...] = (
    ("mCollarLeft", "mCollarRight"), ("mShoulderLeft", "mShoulderRight"),
    ("mEyeLeft", "mEyeRight"), ("mBustLeft", "mBustRight"),
)  # fmt: skip

#: Unmeasured joints still aimed when the pelvis is solved (their origin follows by FK).
VIRTUAL_JOINTS = frozenset({"mTorso"})


#: Twist source of a plan row (``Level.kind``); csrc/motion/solver_core.c uses the same numbers.
_NONE, _LATERAL, _HINGE, _HINGE_CHILD = 0, 1, 2, 3
_IDENTITY_ROW = JOINT_COUNT  #: index of an always-identity row appended to world rotations
_L = JOINT


@dataclass
class Level:
    """Joints solved together: their parents' world rotations are already known."""

    joints: np.ndarray  # (K,) SL joints
    anc: np.ndarray  # (K,) nearest solved ancestor (world rotation of the parent frame)
    origin: np.ndarray  # (K,) start of the aimed bone
    aim: np.ndarray  # (K,) end of the aimed bone
    rest_aim: np.ndarray  # (K, 3) the aimed bone in the joint's rest frame
    kind: np.ndarray  # (K,) _NONE / _LATERAL / _HINGE / _HINGE_CHILD
    share: np.ndarray  # (K,) fraction of the measured twist taken
    sec_a: np.ndarray  # (K,) secondary vector = P[sec_b] - P[sec_a]
    sec_b: np.ndarray
    rest_frame: np.ndarray  # (K, 3, 3) lateral rest frames
    hinge_v: np.ndarray  # (K, 3) rest bone after the hinge, in the hinge joint's frame
    hinge_h: np.ndarray  # (K, 3) hinge axis


@dataclass
class Plan:
    """A joint set's solve tables (``build_plan``), shared by the numpy and C paths."""

    levels: list[Level]
    solved: np.ndarray  # SL joints with an aimed rotation (pelvis first)
    ends: np.ndarray  # measured joints with nothing to aim at
    ends_anc: np.ndarray
    all_joints: np.ndarray  # joints that get a ROTATION flag
    all_anc: np.ndarray
    hip_up: int  # rigid point above the hips (mTorso or mPelvis), -1 in upper-body mode
    upper: bool
    upper_legs: np.ndarray  # hips, knees held in upper-body mode
    virtual: np.ndarray  # unmeasured joints whose position comes from their parent
    virtual_anc: np.ndarray
    pelvis_measured: bool


def _nearest_solved_ancestor(j: int, solved: set[int]) -> int:
    p = int(SL_SKELETON.parents[j])
    while p >= 0 and p not in solved:
        p = int(SL_SKELETON.parents[p])
    return p if p >= 0 else _IDENTITY_ROW


def _chain_aim(j: int, measured: np.ndarray) -> int:
    """First measured joint down the primary chain from j, or -1."""
    name = SL_SKELETON.names[j]
    while name in PRIMARY_CHILD:
        name = PRIMARY_CHILD[name]
        if measured[_L[name]]:
            return _L[name]
    return -1


def build_plan(joint_set: JointSet, upper_body: bool = False) -> Plan:
    """Which joints are aimed at what, with which twist source, level by level."""
    measured = joint_set.measured_mask()
    rest = SL_SKELETON.rest_positions
    hl, hr, sl, sr = _L["mHipLeft"], _L["mHipRight"], _L["mShoulderLeft"], _L["mShoulderRight"]
    pelvis = _L["mPelvis"]
    legs = [_L[n] for n in ("mHipLeft", "mHipRight", "mKneeLeft", "mKneeRight",
                            "mAnkleLeft", "mAnkleRight", "mFootLeft", "mFootRight",
                            "mToeLeft", "mToeRight")]  # fmt: skip
    if upper_body:
        if not (measured[sl] and measured[sr] and measured[_L["mNeck"]]):
            raise ConfigError(f"joint set {joint_set.name}: upper-body needs shoulders and neck")
        pelvis_row = (pelvis, _IDENTITY_ROW, sr, sl, _LATERAL, sr, _L["mNeck"], -1, 1.0)
        hip_up = -1
        measured = measured.copy()
        measured[legs] = False
    else:
        if not (measured[hl] and measured[hr]):
            raise ConfigError(f"joint set {joint_set.name} does not measure both hips")
        hip_up = _L["mTorso"] if measured[_L["mTorso"]] else pelvis
        if not measured[hip_up]:
            raise ConfigError(f"joint set {joint_set.name}: no point above the hips")
        pelvis_row = (pelvis, _IDENTITY_ROW, hr, hl, _LATERAL, hr, hip_up, -1, 1.0)

    rows = [pelvis_row]
    solved = {pelvis}
    ends, ends_anc = [], []
    virtual = []
    for j in SL_SKELETON.order:
        j = int(j)
        if j == pelvis:
            continue
        anc = _nearest_solved_ancestor(j, solved)
        aim = _chain_aim(j, measured)
        if not measured[j]:
            # An unmeasured spine joint below a solved joint that does not aim through it
            # (Kinect v2's mTorso): its position follows from the parent, so aim it too.
            parent = int(SL_SKELETON.parents[j])
            through = any(r[0] == parent and SL_SKELETON.is_ancestor(j, r[3]) for r in rows)
            if not (SL_SKELETON.names[j] in VIRTUAL_JOINTS and parent == anc == pelvis
                    and aim >= 0 and not through):  # fmt: skip
                continue
            virtual.append(j)
        if aim < 0:
            ends.append(j)
            ends_anc.append(anc)
            continue
        solved.add(j)
        rows.append((j, anc, j, aim, _NONE, j, aim, -1, 1.0))
    # Twist sources: a left/right pair (shoulders, eyes...) for the joint nearest above
    # both, the bend plane of a hinge child for thighs and upper arms.
    final = []
    lateral_taken: set[int] = set()
    for row in rows:
        j, anc, origin, aim, kind, sa, sb, hb, share = row
        if j != pelvis:
            pair = next(
                (
                    (_L[a], _L[b])
                    for a, b in LATERAL_PAIRS
                    if measured[_L[a]] and measured[_L[b]] and j not in lateral_taken
                    and all(_nearest_solved_ancestor(_L[x], solved) == j for x in (a, b))
                ),
                None,
            )  # fmt: skip
            if pair is not None:
                kind, sb, sa = _LATERAL, pair[0], pair[1]
                lateral_taken.add(j)
                # A solved spine joint just above shares the twist (spines twist along).
                for n, prev in enumerate(final):
                    if prev[0] == anc and anc != pelvis and prev[4] == _NONE:
                        final[n] = prev[:4] + (_LATERAL, sa, sb, -1, 0.5)
            elif SL_SKELETON.names[aim] in HINGES and aim in solved:
                after = _chain_aim(aim, measured)
                if after >= 0 and int(SL_SKELETON.parents[after]) == aim:
                    kind, sa, sb, hb = _HINGE, aim, after, after
            if any(p[0] == anc and p[4] == _HINGE and p[3] == j for p in final):
                kind = _HINGE_CHILD  # bends about its hinge axis only
        final.append((j, anc, origin, aim, kind, sa, sb, hb, share))

    depth: dict[int, int] = {_IDENTITY_ROW: -1}
    for j, anc, *_ in final:
        depth[j] = depth[anc] + 1
    levels = []
    for d in range(max(depth.values()) + 1):
        chosen = [r for r in final if depth[r[0]] == d]
        levels.append(_make_level(chosen, rest))
    solved_arr = np.array([r[0] for r in final], dtype=np.intp)
    all_joints = np.concatenate((solved_arr, np.array(ends, dtype=np.intp)))
    all_anc = np.concatenate(
        (np.array([r[1] for r in final], dtype=np.intp), np.array(ends_anc, dtype=np.intp))
    )
    return Plan(
        levels,
        solved_arr,
        np.array(ends, dtype=np.intp),
        np.array(ends_anc, dtype=np.intp),
        all_joints,
        all_anc,
        hip_up,
        upper_body,
        np.array([_L[n] for n in ("mHipLeft", "mHipRight", "mKneeLeft", "mKneeRight")]),
        np.array(virtual, dtype=np.intp),
        np.array([int(SL_SKELETON.parents[v]) for v in virtual], dtype=np.intp),
        bool(joint_set.measured_mask()[pelvis]),
    )


def _make_level(rows: list[tuple], rest: np.ndarray) -> Level:
    cols = list(zip(*rows))
    joints, anc, origin, aim, kind, sa, sb, hb = (np.array(c, dtype=np.intp) for c in cols[:8])
    share = np.array(cols[8], dtype=float)
    rest_aim = rest[aim] - rest[origin]
    rest_sec = rest[sb] - rest[sa]
    rest_frame = quat.frame_from_vectors(rest_aim, rest_sec)
    hinge_v = np.where((hb >= 0)[:, None], rest[np.maximum(hb, 0)] - rest[aim], 0.0)
    hinge_of = np.where(kind == _HINGE_CHILD, joints, aim)
    hinge_h = np.array(
        [HINGES.get(SL_SKELETON.names[a], (0.0, 0.0, 1.0)) for a in hinge_of], dtype=float
    )
    return Level(
        joints, anc, origin, aim, rest_aim, kind, share, sa, sb, rest_frame, hinge_v, hinge_h
    )


def twist_locked(plan: Plan) -> np.ndarray:
    """(34,) bool: joints the limits must not turn about their bones, because the turn would
    move a measured bone. A turn counter-turns the children, which keeps every bone below
    that starts on the turned bone's axis, but a child off the axis (the collars beside the
    chest, the hips beside the pelvis) is carried round it, and with it the measured joints
    of its branch (the collars, or the shoulders below them)."""
    rotated = set(np.concatenate((plan.solved, plan.ends)).tolist())
    locked = np.zeros(JOINT_COUNT, dtype=bool)
    parents = SL_SKELETON.parents
    for j in range(JOINT_COUNT):
        primary = PRIMARY_CHILD.get(SL_SKELETON.names[j])
        for k in np.flatnonzero(parents == j):
            if SL_SKELETON.names[k] == primary:
                continue
            if any(SL_SKELETON.is_ancestor(int(k), r) for r in rotated):
                locked[j] = True
    return locked
