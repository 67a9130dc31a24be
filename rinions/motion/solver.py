"""The motion solver: sensor joint positions -> SL joint rotations the viewer composes.

Pipeline per frame (spec 3.15, with the fixes of 9.2): SDK coordinates -> SL frame and
mirror (``jointsets``) -> confidence threshold with hold-last that expires -> origin at first
detection -> position filters (smoothing, vibration canceller, bone lengths) -> rotations
-> rotation filters -> joint limits -> ``PoseFrame``.

What is estimated from positions, and what is not:

* **Bone directions** of every bone whose two ends the joint set measures are reproduced
  exactly (noise-free input); unmeasured joints between two measured ones (mChest for NiTE,
  the collars always) keep their rest rotation and the bone spanning them is aimed as one.
* **Pelvis**: full rotation from the hips plus a point above them (mTorso or mPelvis), fitted
  to the SL rest geometry; its position follows from that fit when the SDK has no pelvis.
  Upper-body profile: from the shoulders and neck, legs held vertical, no translation.
* **Twist about a bone** is not visible in positions. It is recovered where geometry allows:
  the upper spine from the shoulder line; thigh and upper arm from the knee/elbow bend plane
  (knee and elbow modelled as hinges, faded out when the limb is nearly straight, where
  the twist stays that of the parent). Elsewhere (neck, forearm, shin) there is no twist
  relative to the parent.
* **End joints** (head, hands, feet for most sets) have nothing to aim at: identity
  relative to the parent, unless the SDK delivers joint orientations with a confidence
  (NiTE 2, Kinect v2), which then give the full rotation of end joints and the twist of
  aimed ones.
* ``frame="root"`` reproduces the original's root-relative form ~Qp·S·Qp (3.10), with its
  Newell-normal pelvis (3.8) and world swings (3.9); it is only exact for simple poses.

``build_plan`` turns a joint set into tables (which joint aims at which, with which twist
source, level by level); ``solve_world`` executes them with numpy, vectorised over frames
and joints. The C kernels of csrc/solver_core.c (``rn_solve_poses`` on the same tables,
``rn_frame_input`` / ``rn_hold_rotations`` for the per-frame plumbing) run the identical
steps for speed (``engine="auto"``); numpy stays the reference (``engine="numpy"``), and
the tests check that both agree.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rinions.errors import ConfigError
from rinions.formats import JOINT, JOINT_COUNT, Flag
from rinions.frame import PoseFrame, SensorFrame
from rinions.motion import quat
from rinions.motion.jointsets import JointSet, get_joint_set
from rinions.motion.limits import DEFAULT_LIMITS, JointLimits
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

#: Default confidence thresholds (spec 3.1): NiTE user setting 0.70, Kinect fixed 0.5.
DEFAULT_CONFIDENCE: dict[str, float] = {"nite2": 0.7, "openni1": 0.7}
DEFAULT_HOLD_TIME = 0.5  #: seconds a lost joint keeps its last value (the original: forever)

_NONE, _LATERAL, _HINGE, _HINGE_CHILD = 0, 1, 2, 3
_TRACKING, _UPPER = int(Flag.TRACKING), int(Flag.PROFILE_UPPER)
_IDENTITY_ROW = JOINT_COUNT  # index of an always-identity row appended to world rotations
_L = JOINT


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    s = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True).clip(quat.EPS)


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


def _hinge_rest_frames(
    level: Level, d1: np.ndarray, d2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rest frames (u, R_h(theta) v) whose bend angle matches the measured one."""
    u, v, h = _unit(level.rest_aim), _unit(level.hinge_v + 1e-300), level.hinge_h
    hu = np.sum(u * h, axis=-1)
    hv = np.sum(v * h, axis=-1)
    a = np.sum(u * v, axis=-1) - hu * hv
    b = np.sum(u * np.cross(h, v), axis=-1)
    c = hu * hv
    k = np.sum(_unit(d1) * _unit(d2), axis=-1)
    r = np.hypot(a, b).clip(quat.EPS)
    theta = np.arctan2(b, a) + np.arccos(np.clip((k - c) / r, -1.0, 1.0))
    theta = np.clip(quat.wrap_angle(theta), 0.0, np.pi)
    bent = quat.rotate(quat.from_axis_angle(h, theta), v)
    return quat.frame_from_vectors(np.broadcast_to(u, bent.shape), bent), theta


def solve_world(
    plan: Plan,
    positions: np.ndarray,
    valid: np.ndarray,
    orientations: np.ndarray | None = None,
    orientation_ok: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """World rotations (F, 35, 4) (row 34: identity) and a solved mask (F, 34).

    positions (F, 34, 3) SL frame; valid (F, 34); orientations (F, 34, 4) world rotations
    of the SL joints from the SDK with orientation_ok (F, 34).
    """
    f = positions.shape[0]
    world = quat.identity((f, JOINT_COUNT + 1))
    ok = np.zeros((f, JOINT_COUNT + 1), dtype=bool)
    ok[:, _IDENTITY_ROW] = True
    bend_angle = np.zeros((f, JOINT_COUNT + 1))  # hinge angle found for a hinge's parent
    bend_weight = np.zeros((f, JOINT_COUNT + 1))
    for n, lv in enumerate(plan.levels):
        if n == 1:
            positions, valid = _complete_positions(plan, positions, valid, world, ok)
        parent = world[:, lv.anc]
        d = positions[:, lv.aim] - positions[:, lv.origin]
        swing = quat.multiply(quat.from_two_vectors(quat.rotate(parent, lv.rest_aim), d), parent)
        sec = positions[:, lv.sec_b] - positions[:, lv.sec_a]
        rest_frame = np.broadcast_to(lv.rest_frame, (f,) + lv.rest_frame.shape)
        lateral, hinge, child = (lv.kind == k for k in (_LATERAL, _HINGE, _HINGE_CHILD))
        weight = np.zeros(d.shape[:-1])
        if np.any(lateral):
            sin = np.linalg.norm(np.cross(_unit(d), _unit(sec)), axis=-1)
            weight = np.where(lateral, _smoothstep(sin, 0.1, 0.3) * lv.share, weight)
        if np.any(hinge):
            hinge_frames, theta = _hinge_rest_frames(lv, d, sec)
            rest_frame = np.where(hinge[:, None, None], hinge_frames, rest_frame)
            bend = np.arccos(np.clip(np.sum(_unit(d) * _unit(sec), axis=-1), -1.0, 1.0))
            weight = np.where(hinge, _smoothstep(bend, np.radians(5), np.radians(12)), weight)
        sec_ok = valid[:, lv.sec_a] & valid[:, lv.sec_b]
        weight = np.where(sec_ok, weight, 0.0)
        measured = quat.from_matrix(
            quat.frame_from_vectors(d, sec) @ np.swapaxes(rest_frame, -1, -2)
        )
        if np.any(hinge):
            bend_angle[:, lv.joints] = np.where(hinge, theta, 0.0)
            bend_weight[:, lv.joints] = np.where(hinge, weight, 0.0)
        if np.any(child):
            # The knee/elbow turns about its hinge axis by the angle its parent found.
            hinged = quat.multiply(parent, quat.from_axis_angle(lv.hinge_h, bend_angle[:, lv.anc]))
            measured = np.where(child[:, None], hinged, measured)
            weight = np.where(child, bend_weight[:, lv.anc], weight)
        if orientations is not None:
            have = orientation_ok[:, lv.joints]
            measured = np.where(have[..., None], orientations[:, lv.joints], measured)
            weight = np.where(have, 1.0, weight)
        axis = _unit(lv.rest_aim)
        delta = quat.multiply(quat.conjugate(swing), measured)
        twist = 2.0 * np.arctan2(np.sum(delta[..., :3] * axis, axis=-1), delta[..., 3])
        q = quat.multiply(swing, quat.from_axis_angle(axis, quat.wrap_angle(twist) * weight))
        good = valid[:, lv.origin] & valid[:, lv.aim] & ok[:, lv.anc]
        world[:, lv.joints] = np.where(good[..., None], q, parent)
        ok[:, lv.joints] = good
    if plan.ends.size:
        parent = world[:, plan.ends_anc]
        q = parent
        good = valid[:, plan.ends] & ok[:, plan.ends_anc]
        if orientations is not None:
            have = orientation_ok[:, plan.ends] & good
            q = np.where(have[..., None], orientations[:, plan.ends], parent)
            good = have
        world[:, plan.ends] = q
        ok[:, plan.ends] = good
    return world, ok[:, :JOINT_COUNT]


def _complete_positions(plan, positions, valid, world, ok):
    """Add the pelvis (if unmeasured) and virtual joints, once the pelvis is solved."""
    if not plan.virtual.size:
        return positions, valid
    positions, valid = positions.copy(), valid.copy()
    pelvis = _L["mPelvis"]
    if not plan.upper and plan.hip_up != pelvis:
        positions[:, pelvis] = pelvis_position(plan, positions, world)
        valid[:, pelvis] = ok[:, pelvis]
    rest = SL_SKELETON.rest_positions
    anc = plan.virtual_anc
    offset = rest[plan.virtual] - rest[anc]
    positions[:, plan.virtual] = positions[:, anc] + quat.rotate(world[:, anc], offset)
    valid[:, plan.virtual] = valid[:, anc] & ok[:, anc]
    return positions, valid


def pelvis_position(plan: Plan, positions: np.ndarray, world: np.ndarray) -> np.ndarray:
    """(F, 3) mPelvis position from the fitted pelvis rotation and the measured hips."""
    rest = SL_SKELETON.rest_positions
    hl, hr = _L["mHipLeft"], _L["mHipRight"]
    mid_rest = 0.5 * (rest[hl] + rest[hr]) - rest[_L["mPelvis"]]
    mid = 0.5 * (positions[:, hl] + positions[:, hr])
    return mid - quat.rotate(world[:, _L["mPelvis"]], mid_rest)


def local_rotations(plan: Plan, world: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(F, 34, 4) parent-relative rotations; joints the plan does not rotate: identity."""
    f = world.shape[0]
    if out is None:
        out = quat.identity((f, JOINT_COUNT))
    else:
        out[...] = quat.identity(JOINT_COUNT)
    out[:, plan.all_joints] = quat.multiply(
        quat.conjugate(world[:, plan.all_anc]), world[:, plan.all_joints]
    )
    if plan.upper:
        pelvis = world[:, _L["mPelvis"]]
        _, heading = quat.swing_twist(pelvis, np.array([0.0, 0.0, 1.0]))
        hips = quat.multiply(quat.conjugate(pelvis), heading)
        out[:, plan.upper_legs[:2]] = hips[:, None]
    return out


# --------------------------------------------------------------------------------------
# The C kernel (csrc/solver_core.c): the same steps as solve_world + local_rotations
# --------------------------------------------------------------------------------------


class _NativePlan:
    """A plan's tables as C arrays for ``rn_solve_poses`` (built once per plan)."""

    def __init__(self, plan: Plan, ffi, lib) -> None:
        self.ffi, self.lib = ffi, lib
        ints, doubles = [], []
        for level_no, lv in enumerate(plan.levels):
            for k in range(len(lv.joints)):
                ints.append((lv.joints[k], lv.anc[k], lv.origin[k], lv.aim[k], lv.kind[k],
                             lv.sec_a[k], lv.sec_b[k], level_no))  # fmt: skip
                doubles.append(np.concatenate((
                    [lv.share[k]], lv.rest_aim[k], lv.rest_frame[k].ravel(),
                    lv.hinge_v[k] + 1e-300, lv.hinge_h[k],
                )))  # fmt: skip
        rest = SL_SKELETON.rest_positions
        hl, hr = _L["mHipLeft"], _L["mHipRight"]
        self._keep = [
            np.ascontiguousarray(ints, dtype=np.int32),
            np.ascontiguousarray(doubles, dtype=float),
            np.ascontiguousarray(np.stack((plan.ends, plan.ends_anc), -1), dtype=np.int32),
            np.ascontiguousarray(np.stack((plan.virtual, plan.virtual_anc), -1), dtype=np.int32),
            np.ascontiguousarray(rest[plan.virtual] - rest[plan.virtual_anc], dtype=float),
            np.ascontiguousarray(np.stack((plan.all_joints, plan.all_anc), -1), dtype=np.int32),
            np.array(
                [plan.hip_up, plan.upper, plan.pelvis_measured, *plan.upper_legs[:2]],
                dtype=np.int32,
            ),  # fmt: skip
            0.5 * (rest[hl] + rest[hr]) - rest[_L["mPelvis"]],
        ]
        kinds = ("int32_t[]", "double[]", "int32_t[]", "int32_t[]", "double[]", "int32_t[]",
                 "int32_t[]", "double[]")  # fmt: skip
        self._args = [ffi.from_buffer(k, a) for k, a in zip(kinds, self._keep)]
        self.counts = (len(ints), len(plan.ends), len(plan.virtual), len(plan.all_joints))

    def solve(self, positions, valid, orientations, orientation_ok, rotations, ok, pelvis):
        ffi = self.ffi
        self.call(
            positions.shape[0], ffi.from_buffer("double[]", positions),
            ffi.from_buffer("uint8_t[]", valid),
            ffi.NULL if orientations is None else ffi.from_buffer("double[]", orientations),
            ffi.NULL if orientation_ok is None else ffi.from_buffer("uint8_t[]", orientation_ok),
            ffi.from_buffer("double[]", rotations), ffi.from_buffer("uint8_t[]", ok),
            ffi.from_buffer("double[]", pelvis),
        )  # fmt: skip

    def call(self, frames, positions, valid, orientations, orientation_ok, rotations, ok, pelvis):
        """``rn_solve_poses`` on C pointers (the per-frame path keeps its pointers)."""
        rows, row_data, ends, virtual, offsets, pairs, config, mid = self._args
        n_rows, n_ends, n_virtual, n_all = self.counts
        self.lib.rn_solve_poses(
            frames, positions, valid, orientations, orientation_ok,
            n_rows, rows, row_data, n_ends, ends, n_virtual, virtual, offsets, n_all, pairs,
            config, mid, rotations, ok, pelvis,
        )  # fmt: skip


def _native_kernel():
    """(ffi, lib) when the C core has the solver kernel, else None (numpy path)."""
    from rinions import _native

    lib = _native.lib
    if lib is None or not all(hasattr(lib, name) for name in _KERNELS):
        return None
    return _native.ffi, lib


_KERNELS = ("rn_solve_poses", "rn_frame_input", "rn_frames_input", "rn_hold_rotations",
            "rn_frames_hold_rotations", "rn_limit_rotations")  # fmt: skip


# --------------------------------------------------------------------------------------
# The original's root-relative form (spec 3.8-3.10)
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# The stateful solver
# --------------------------------------------------------------------------------------


class Solver:
    """Turns ``SensorFrame``s of one joint set into ``PoseFrame``s.

    joint_set: a name or ``JointSet``. frame: "parent" (default, what the viewer composes)
    or "root" (the original's ~Qp·S·Qp). mirror: spec 3.2 (default on). filters: position
    and rotation filters (``rinions.motion.filters``), None for the default chain, () for none.
    limits: ``JointLimits``, None for the built-in table, False for no limits.
    confidence: threshold (default per SDK); hold_time: seconds a lost joint is held.
    engine: "auto" (the C kernel when built, else numpy), "numpy" or "c"; same results.
    """

    def __init__(
        self,
        joint_set: str | JointSet,
        *,
        frame: str = "parent",
        mirror: bool = True,
        filters: Sequence[object] | None = None,
        limits: JointLimits | None | bool = None,
        confidence: float | None = None,
        hold_time: float = DEFAULT_HOLD_TIME,
        y_axis_correct: float = 0.0,
        engine: str = "auto",
    ) -> None:
        self.joint_set = get_joint_set(joint_set) if isinstance(joint_set, str) else joint_set
        if frame not in ("parent", "root"):
            raise ConfigError(f"frame must be 'parent' or 'root', got {frame!r}")
        self.frame = frame
        self.mirror = bool(mirror)
        if filters is None:
            from rinions.motion.filters import build_filters

            filters = build_filters()
        self.position_filters = [f for f in filters if getattr(f, "kind", "") == "position"]
        self.rotation_filters = [f for f in filters if getattr(f, "kind", "") == "rotation"]
        if limits is None or limits is True:
            limits = DEFAULT_LIMITS
        self.limits: JointLimits | None = limits or None
        self.confidence = (
            DEFAULT_CONFIDENCE.get(self.joint_set.name, 0.5) if confidence is None else confidence
        )
        self.hold_time = float(hold_time)
        self.y_axis_correct = float(y_axis_correct)
        self._measured = self.joint_set.measured_mask()
        self._measured_idx = np.flatnonzero(self._measured)
        self._flags_cache: dict[tuple[bool, int], np.ndarray] = {}
        self._plans = {False: build_plan(self.joint_set, False)}
        with contextlib.suppress(ConfigError):  # sets without shoulders/neck: no upper body
            self._plans[True] = build_plan(self.joint_set, True)
        self._positions = np.zeros((1, JOINT_COUNT, 3))
        self._conf = np.zeros((1, JOINT_COUNT))
        if engine not in ("auto", "numpy", "c"):
            raise ConfigError(f"engine must be 'auto', 'numpy' or 'c', got {engine!r}")
        self._kernel = None if engine == "numpy" else _native_kernel()
        if engine == "c" and self._kernel is None:
            raise ConfigError("engine='c' needs the C core built with the solver kernel")
        self._native: dict[bool, _NativePlan] = {}
        self._rot_buf = np.empty((1, JOINT_COUNT, 4))
        self._ok_buf = np.empty((1, JOINT_COUNT), dtype=bool)
        self._pelvis_buf = np.empty((1, 3))
        self._valid_buf = np.zeros((1, JOINT_COUNT), dtype=bool)
        self._limit_args = None
        if self._kernel is not None:
            ffi = self._kernel[0]
            self._frame_ptrs = (
                ffi.from_buffer("double[]", self._positions),
                ffi.from_buffer("uint8_t[]", self._valid_buf.view(np.uint8)), ffi.NULL, ffi.NULL,
                ffi.from_buffer("double[]", self._rot_buf),
                ffi.from_buffer("uint8_t[]", self._ok_buf.view(np.uint8)),
                ffi.from_buffer("double[]", self._pelvis_buf),
            )  # fmt: skip
            if self.limits is not None:
                self._limit_args = self.limits.native_args()
        js = self.joint_set
        self._to_sl_t = {m: js.to_sl(np.eye(3), m) for m in (False, True)}
        self._src, self._dst = js.scatter_indices(self.mirror)
        self._src32 = self._src.astype(np.int32)
        self._dst32 = self._dst.astype(np.int32)
        self._state_ptrs: list | None = None
        self.reset()

    @property
    def rotated_joints(self) -> np.ndarray:
        """SL joints this solver gives a rotation (full-body profile)."""
        return self._plans[False].all_joints

    # ---------------------------------------------------------------- state
    def reset(self) -> None:
        """Forget the user: origin, held joints, filter state (user lost / new user)."""
        self.origin: np.ndarray | None = None
        self._last_pelvis: np.ndarray | None = None
        if not hasattr(self, "_held_pos"):  # allocated once: the C path keeps pointers
            self._held_pos = np.zeros((JOINT_COUNT, 3))
            self._held_pos_time = np.empty(JOINT_COUNT)
            self._held_rot = np.empty((JOINT_COUNT, 4))
            self._held_rot_time = np.empty(JOINT_COUNT)
        self._held_pos[...] = 0.0
        self._held_pos_time[...] = -np.inf
        self._held_rot[...] = quat.identity(JOINT_COUNT)
        self._held_rot_time[...] = -np.inf
        self.fresh = np.zeros(JOINT_COUNT, dtype=bool)
        self._orientations_used = False
        for f in self.position_filters + self.rotation_filters:
            f.reset()

    # ---------------------------------------------------------------- frames
    def solve(self, sensor: SensorFrame, out: PoseFrame | None = None) -> PoseFrame:
        """One frame. Writes into ``out`` when given (no new PoseFrame)."""
        out = out if out is not None else PoseFrame()
        t = float(sensor.timestamp)
        state = _TRACKING if sensor.tracking else 0
        upper = bool(sensor.upper_body) and True in self._plans
        if upper:
            state |= _UPPER
        if sensor.pose is not None:
            return self._pass_through(sensor.pose, t, state, out)
        if sensor.positions is None or not sensor.tracking:
            out.rotations[...] = quat.identity(JOINT_COUNT)
            out.positions[...] = 0.0
            out.flags[...] = 0
            out.timestamp = t
            return out
        pos = self._positions
        valid = self._frame_input(sensor, t)
        plan = self._plans[upper]
        orient, orient_ok = self._orientations(sensor)
        for f in self.position_filters:
            f.apply(pos[0], valid, t)
        rot, ok, pelvis = self._rotations(plan, pos, valid[None], orient, orient_ok)
        rot, ok = rot[0], ok[0]
        self._ok_count = len(plan.solved)
        self.fresh = ok.copy()
        if self._kernel is not None and rot.base is self._rot_buf:
            self._kernel[1].rn_hold_rotations(self._frame_ptrs[4], self._frame_ptrs[5], t,
                                              self.hold_time, *self._state_ptrs[2:])  # fmt: skip
        else:
            rot = self._hold_rotations(rot, ok, t)
        for f in self.rotation_filters:
            f.apply(rot, ok, t)
        if self._limit_args is not None and rot.base is self._rot_buf:
            lib, *args = self._limit_args
            lib.rn_limit_rotations(1, self._frame_ptrs[4], *args)
        elif self.limits is not None:
            self.limits.apply(rot, out=rot)
        out.rotations[...] = rot
        self._write_positions(out, pos[0], pelvis[0], valid, upper, ok[_L["mPelvis"]])
        out.flags[...] = self._flag_template(plan, state)
        out.timestamp = t
        return out

    def _flag_template(self, plan: Plan, state: int) -> np.ndarray:
        """The flags word of every joint for this plan and state (cached)."""
        key = (plan.upper, state)
        flags = self._flags_cache.get(key)
        if flags is None:
            flags = np.zeros(JOINT_COUNT, dtype=np.uint16)
            flags[plan.all_joints] = state | int(Flag.ROTATION)
            flags[_L["mPelvis"]] = state | int(Flag.ROTATION | Flag.POSITION)
            if plan.upper:
                flags[plan.upper_legs] = state | int(Flag.ROTATION)
            self._flags_cache[key] = flags
        return flags

    def solve_batch(
        self,
        positions: np.ndarray,
        confidence: np.ndarray | None = None,
        *,
        timestamps: np.ndarray | None = None,
        orientations: np.ndarray | None = None,
        orientation_confidence: np.ndarray | None = None,
        upper_body: bool = False,
        fps: float = 30.0,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Whole recordings: (F, N, 3) SDK positions -> rotations (F, 34, 4), root (F, 3), flags.

        Vectorised over frames. Hold-last, origin and filters follow the per-frame rules;
        recursive filters run frame by frame (vectorised over joints). The solver's state
        is reset before and after.
        """
        positions = np.asarray(positions, dtype=float)
        f = positions.shape[0]
        t = np.arange(f) / fps if timestamps is None else np.asarray(timestamps, dtype=float)
        t = np.ascontiguousarray(t, dtype=float)
        js = self.joint_set
        if self._kernel is not None:
            pos, valid = self._batch_input_native(positions, confidence, t)
        else:
            pos, conf = js.scatter(js.to_sl(positions, self.mirror), confidence, self.mirror)
            seen = (conf >= self.confidence) & np.isfinite(pos).all(axis=-1)
            valid = self._hold_batch(pos, seen, t)
            pos[~valid] = 0.0
        plan = self._plans[upper_body and True in self._plans]
        orient = orient_ok = None
        if orientations is not None and js.orientations:
            orient, orient_ok = self._orientations_batch(orientations, orientation_confidence)
        self.reset()
        for flt in self.position_filters:
            if hasattr(flt, "apply_batch"):
                flt.apply_batch(pos, valid, t)
            else:
                for i in range(f):
                    flt.apply(pos[i], valid[i], t[i])
        rot, ok, pelvis = self._rotations(plan, pos, valid, orient, orient_ok)
        if self._kernel is not None and rot.flags.c_contiguous:
            ffi, lib = self._kernel
            held, held_t = quat.identity(JOINT_COUNT), np.full(JOINT_COUNT, -np.inf)
            lib.rn_frames_hold_rotations(
                f, ffi.from_buffer("double[]", rot),
                ffi.from_buffer("uint8_t[]", np.ascontiguousarray(ok).view(np.uint8)),
                ffi.from_buffer("double[]", t), self.hold_time,
                ffi.from_buffer("double[]", held), ffi.from_buffer("double[]", held_t),
            )  # fmt: skip
        else:
            rot = _hold_rotations_batch(rot, ok, t, self.hold_time)
        if self.rotation_filters:
            for i in range(f):
                for flt in self.rotation_filters:
                    flt.apply(rot[i], ok[i], t[i])
        if self.limits is not None:
            self.limits.apply(rot, out=rot)
        root = np.zeros((f, 3)) if plan.upper else self._batch_root(pelvis, ok[:, _L["mPelvis"]])
        state = int(Flag.TRACKING) | (int(Flag.PROFILE_UPPER) if plan.upper else 0)
        flags = np.tile(self._flag_template(plan, state), (f, 1))
        self.reset()
        return rot, root, flags

    # ---------------------------------------------------------------- helpers
    def _rotations(self, plan, pos, valid, orient, orient_ok):
        if self._kernel is not None and self.frame == "parent":
            return self._native_rotations(plan, pos, valid, orient, orient_ok)
        world, ok = solve_world(plan, pos, valid, orient, orient_ok)
        if plan.upper:
            pelvis = np.zeros((pos.shape[0], 3))
        else:
            pelvis = pelvis_position(plan, pos, world)
            if self._measured[_L["mPelvis"]]:
                pelvis = np.where(valid[:, _L["mPelvis"], None], pos[:, _L["mPelvis"]], pelvis)
        if self.frame == "root":
            rot, ok = root_relative_rotations(self._measured, pos, valid, pelvis)
            if self.y_axis_correct:
                rot[:, 0] = original_pelvis(
                    np.where(np.arange(JOINT_COUNT)[:, None] == 0, pelvis[:, None], pos),
                    pelvis, self.y_axis_correct,
                )  # fmt: skip
        else:
            rot = local_rotations(plan, world)
        return rot, ok, pelvis

    def _native_rotations(self, plan, pos, valid, orient, orient_ok):
        native = self._native.get(plan.upper)
        if native is None:
            native = self._native[plan.upper] = _NativePlan(plan, *self._kernel)
        f = pos.shape[0]
        if f == 1 and orient is None and pos is self._positions:  # per-frame: kept pointers
            np.copyto(self._valid_buf[0], valid[0])
            native.call(1, *self._frame_ptrs)
            return self._rot_buf, self._ok_buf, self._pelvis_buf
        if f == 1:
            rot, ok, pelvis = self._rot_buf, self._ok_buf, self._pelvis_buf
        else:
            rot = np.empty((f, JOINT_COUNT, 4))
            ok = np.empty((f, JOINT_COUNT), dtype=bool)
            pelvis = np.empty((f, 3))
        native.solve(
            np.ascontiguousarray(pos, dtype=float),
            np.ascontiguousarray(valid, dtype=bool).view(np.uint8),
            None if orient is None else np.ascontiguousarray(orient, dtype=float),
            None if orient_ok is None else np.ascontiguousarray(orient_ok).view(np.uint8),
            rot, ok.view(np.uint8), pelvis,
        )  # fmt: skip
        return rot, ok, pelvis

    def _frame_input(self, sensor: SensorFrame, t: float) -> np.ndarray:
        """SDK positions -> SL joints, threshold, hold-last; returns the valid mask."""
        if self._kernel is not None:
            ffi, lib = self._kernel
            if self._state_ptrs is None:
                arrays = (self._held_pos, self._held_pos_time, self._held_rot, self._held_rot_time)
                self._state_ptrs = [ffi.from_buffer("double[]", a) for a in arrays]
                self._input_ptrs = (
                    ffi.from_buffer("double[]", self._to_sl_t[self.mirror]),
                    len(self._src),
                    ffi.from_buffer("int32_t[]", self._src32),
                    ffi.from_buffer("int32_t[]", self._dst32),
                    ffi.from_buffer("uint8_t[]", self._measured.view(np.uint8)),
                )  # fmt: skip
            sdk = np.ascontiguousarray(sensor.positions, dtype=float)
            conf = sensor.confidence
            conf_ptr = (
                ffi.NULL if conf is None
                else ffi.from_buffer("double[]", np.ascontiguousarray(conf, dtype=float))
            )  # fmt: skip
            lib.rn_frame_input(
                ffi.from_buffer("double[]", sdk), conf_ptr, *self._input_ptrs,
                self.confidence, t, self.hold_time, self._state_ptrs[0], self._state_ptrs[1],
                self._frame_ptrs[0], self._frame_ptrs[1],
            )  # fmt: skip
            return self._valid_buf[0]
        sl = np.asarray(sensor.positions, dtype=float) @ self._to_sl_t[self.mirror]
        pos, conf = self._positions, self._conf[0]
        pos[0, self._dst] = sl[self._src]
        conf.fill(-1.0)
        if sensor.confidence is None:
            conf[self._dst] = 1.0
        else:
            conf[self._dst] = np.asarray(sensor.confidence, dtype=float)[self._src]
        seen = conf >= self.confidence
        if not np.isfinite(sl).all():
            seen &= np.isfinite(pos[0]).all(axis=1)  # a NaN position is not seen
        valid = self._hold_positions(pos[0], seen, t)
        np.copyto(pos[0], 0.0, where=~valid[:, None])
        return valid

    def _batch_input_native(self, positions: np.ndarray, confidence, t: np.ndarray):
        """``_frame_input`` for a whole recording in one C call (fresh hold state)."""
        ffi, lib = self._kernel
        f, n = positions.shape[:2]
        pos = np.empty((f, JOINT_COUNT, 3))
        valid = np.empty((f, JOINT_COUNT), dtype=bool)
        held, held_t = np.zeros((JOINT_COUNT, 3)), np.full(JOINT_COUNT, -np.inf)
        conf = None if confidence is None else np.ascontiguousarray(confidence, dtype=float)
        lib.rn_frames_input(
            f, n, ffi.from_buffer("double[]", np.ascontiguousarray(positions, dtype=float)),
            ffi.NULL if conf is None else ffi.from_buffer("double[]", conf),
            ffi.from_buffer("double[]", self._to_sl_t[self.mirror]), len(self._src),
            ffi.from_buffer("int32_t[]", self._src32), ffi.from_buffer("int32_t[]", self._dst32),
            ffi.from_buffer("uint8_t[]", self._measured.view(np.uint8)), self.confidence,
            ffi.from_buffer("double[]", t), self.hold_time, ffi.from_buffer("double[]", held),
            ffi.from_buffer("double[]", held_t), ffi.from_buffer("double[]", pos),
            ffi.from_buffer("uint8_t[]", valid.view(np.uint8)),
        )  # fmt: skip
        return pos, valid

    def _hold_positions(self, pos: np.ndarray, valid: np.ndarray, t: float) -> np.ndarray:
        fresh = valid & self._measured
        np.copyto(self._held_pos, pos, where=fresh[:, None])
        np.copyto(self._held_pos_time, t, where=fresh)
        if np.array_equal(fresh, self._measured):  # the usual case: every joint seen
            return fresh
        held = (t - self._held_pos_time <= self.hold_time) & ~fresh
        np.copyto(pos, self._held_pos, where=held[:, None])
        return fresh | held

    def _hold_rotations(self, rot: np.ndarray, ok: np.ndarray, t: float) -> np.ndarray:
        np.copyto(self._held_rot, rot, where=ok[:, None])
        np.copyto(self._held_rot_time, t, where=ok)
        if self.frame == "parent" and ok.sum() == self._ok_count and not self._orientations_used:
            return rot  # every aimed joint solved; end joints have nothing to hold
        held = (t - self._held_rot_time <= self.hold_time) & ~ok
        np.copyto(rot, self._held_rot, where=held[:, None])
        return rot

    def _hold_batch(self, pos: np.ndarray, valid: np.ndarray, t: np.ndarray) -> np.ndarray:
        valid = valid & self._measured
        idx = np.where(valid, np.arange(len(t))[:, None], -1)
        last = np.maximum.accumulate(idx, axis=0)
        held = (~valid) & (last >= 0)
        held &= t[:, None] - t[np.maximum(last, 0)] <= self.hold_time
        cols = np.broadcast_to(np.arange(JOINT_COUNT), last.shape)
        pos[held] = pos[last[held], cols[held]]
        return valid | held

    @staticmethod
    def _batch_root(pelvis: np.ndarray, pelvis_ok: np.ndarray) -> np.ndarray:
        """Start-relative root: the last solved pelvis carried over frames without one."""
        if not pelvis_ok.any():
            return np.zeros_like(pelvis)
        last = np.maximum.accumulate(np.where(pelvis_ok, np.arange(len(pelvis)), -1))
        root = pelvis[np.maximum(last, 0)] - pelvis[int(np.argmax(pelvis_ok))]
        root[last < 0] = 0.0
        return root

    def _orientations(self, sensor: SensorFrame):
        if sensor.orientations is None or not self.joint_set.orientations:
            return None, None
        self._orientations_used = True
        return self._orientations_batch(
            np.asarray(sensor.orientations)[None],
            None if sensor.orientation_confidence is None
            else np.asarray(sensor.orientation_confidence)[None],
        )  # fmt: skip

    def _orientations_batch(self, orientations, confidence):
        js = self.joint_set
        world = js.orientations_to_sl(np.asarray(orientations, dtype=float), self.mirror)
        f = world.shape[0]
        src, dst = js.scatter_indices(self.mirror)
        orient = quat.identity((f, JOINT_COUNT))
        ok = np.zeros((f, JOINT_COUNT), dtype=bool)
        orient[:, dst] = world[:, src]
        conf = np.ones((f, len(js))) if confidence is None else np.asarray(confidence)
        ok[:, dst] = conf[:, src] >= self.confidence
        return orient, ok

    def _write_positions(self, out, pos, pelvis, valid, upper, pelvis_ok) -> None:
        if pelvis_ok:
            self._last_pelvis = pelvis.copy()
        elif self._last_pelvis is not None:
            pelvis = self._last_pelvis  # hips lost: the body stays where it was
        else:
            pelvis = np.zeros(3)
        if self.origin is None and not upper and pelvis_ok:
            self.origin = pelvis.copy()
        origin = self.origin if self.origin is not None else pelvis
        out.positions[...] = 0.0
        out.positions[self._measured_idx] = pos[self._measured_idx] - origin
        out.positions[_L["mPelvis"]] = 0.0 if upper else pelvis - origin
        out.positions[_L["Avatar"]] = pelvis

    def _pass_through(self, pose: PoseFrame, t: float, state: int, out: PoseFrame) -> PoseFrame:
        rot = np.array(pose.rotations, dtype=float)
        ok = pose.valid.copy()
        for f in self.rotation_filters:
            f.apply(rot, ok, t)
        if self.limits is not None:
            self.limits.apply(rot, out=rot)
        out.rotations[...] = rot
        out.positions[...] = pose.positions
        out.flags[...] = pose.flags
        out.timestamp = t
        return out


def _hold_rotations_batch(rot: np.ndarray, ok: np.ndarray, t: np.ndarray, hold: float):
    idx = np.where(ok, np.arange(len(t))[:, None], -1)
    last = np.maximum.accumulate(idx, axis=0)
    held = (~ok) & (last >= 0) & (t[:, None] - t[np.maximum(last, 0)] <= hold)
    cols = np.broadcast_to(np.arange(JOINT_COUNT), last.shape)
    rot[held] = rot[last[held], cols[held]]
    return rot
