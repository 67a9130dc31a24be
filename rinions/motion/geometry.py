"""The numpy geometry of one solve: positions -> world rotations -> parent-relative ones.

``solve_world`` executes a ``plan.Plan`` level by level, vectorised over frames and joints;
it is the reference that ``solver_native`` (csrc/motion/solver_core.c) reproduces.
"""

from __future__ import annotations

import numpy as np

from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion import quat
from rinions.motion.plan import _HINGE, _HINGE_CHILD, _IDENTITY_ROW, _LATERAL, Level, Plan
from rinions.motion.skeleton import SL_SKELETON

_L = JOINT


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    s = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True).clip(quat.EPS)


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
