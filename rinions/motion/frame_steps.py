"""The solver's plumbing around the geometry, in numpy: SDK input, hold-last, one solve.

``FrameSteps`` owns the state a live solver keeps between frames (held positions and
rotations) and the buffers of the current frame. It is the pure-Python reference of these
steps; ``solver_native.NativeSteps`` offers the same methods on the C kernels, and the
``Solver`` picks one of the two once, at construction.
"""

from __future__ import annotations

import numpy as np

from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion import quat
from rinions.motion.geometry import local_rotations, pelvis_position, solve_world
from rinions.motion.jointsets import JointSet
from rinions.motion.plan import Plan

_PELVIS = JOINT["mPelvis"]


class FrameSteps:
    """Input, hold-last and the parent-relative solve of one joint set (numpy reference).

    Per frame: ``frame_input`` -> (filters on ``positions``) -> ``solve_frame`` ->
    ``hold_rotations``. Per recording: ``frames_input`` -> ``solve_poses`` ->
    ``frames_hold_rotations`` (fresh hold state, the live state is not touched).
    """

    engine = "python"

    def __init__(
        self, joint_set: JointSet, mirror: bool, threshold: float, hold_time: float
    ) -> None:
        self.joint_set, self.mirror = joint_set, bool(mirror)
        self.threshold, self.hold_time = float(threshold), float(hold_time)
        self.measured = joint_set.measured_mask()
        self.to_sl = joint_set.to_sl(np.eye(3), self.mirror)
        self.src, self.dst = joint_set.scatter_indices(self.mirror)
        self.frame_buffer = np.zeros((1, JOINT_COUNT, 3))  #: this frame's SL positions
        self.positions = self.frame_buffer[0]  #: (34, 3) view the position filters work on
        self._conf = np.zeros(JOINT_COUNT)
        self.held_pos = np.zeros((JOINT_COUNT, 3))
        self.held_pos_time = np.empty(JOINT_COUNT)
        self.held_rot = np.empty((JOINT_COUNT, 4))
        self.held_rot_time = np.empty(JOINT_COUNT)
        self.reset()

    def reset(self) -> None:
        """Forget held joints (in place: the C path keeps pointers to these buffers)."""
        self.held_pos[...] = 0.0
        self.held_pos_time[...] = -np.inf
        self.held_rot[...] = quat.identity(JOINT_COUNT)
        self.held_rot_time[...] = -np.inf

    # ------------------------------------------------------------------ one frame
    def frame_input(self, sdk: np.ndarray, confidence: np.ndarray | None, t: float) -> np.ndarray:
        """SDK positions -> ``positions`` (SL joints, 0 where invalid); returns the valid mask.

        Threshold on the confidence (a NaN position is never seen), then hold-last: a joint
        not seen keeps its last position for ``hold_time`` seconds.
        """
        sl = np.asarray(sdk, dtype=float) @ self.to_sl
        pos, conf = self.positions, self._conf
        pos[self.dst] = sl[self.src]
        conf.fill(-1.0)
        if confidence is None:
            conf[self.dst] = 1.0
        else:
            conf[self.dst] = np.asarray(confidence, dtype=float)[self.src]
        seen = (conf >= self.threshold) & self.measured
        if not np.isfinite(sl).all():
            seen &= np.isfinite(pos).all(axis=1)
        np.copyto(self.held_pos, pos, where=seen[:, None])
        np.copyto(self.held_pos_time, t, where=seen)
        valid = seen
        if not np.array_equal(seen, self.measured):  # the usual case: every joint seen
            held = (t - self.held_pos_time <= self.hold_time) & ~seen
            np.copyto(pos, self.held_pos, where=held[:, None])
            valid = seen | held
        np.copyto(pos, 0.0, where=~valid[:, None])
        return valid

    def solve_frame(
        self,
        plan: Plan,
        valid: np.ndarray,
        orientations: np.ndarray | None = None,
        orientation_ok: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``solve_poses`` of this frame's ``positions``: rotations (34, 4), ok (34,), pelvis."""
        rot, ok, pelvis = self.solve_poses(
            plan, self.frame_buffer, valid[None], orientations, orientation_ok
        )
        return rot[0], ok[0], pelvis[0]

    def hold_rotations(self, rotations: np.ndarray, ok: np.ndarray, t: float) -> np.ndarray:
        """Joints solved now (ok) are remembered; the others keep theirs for ``hold_time``."""
        np.copyto(self.held_rot, rotations, where=ok[:, None])
        np.copyto(self.held_rot_time, t, where=ok)
        held = (t - self.held_rot_time <= self.hold_time) & ~ok
        np.copyto(rotations, self.held_rot, where=held[:, None])
        return rotations

    # ------------------------------------------------------------------ many frames
    def solve_poses(
        self,
        plan: Plan,
        positions: np.ndarray,
        valid: np.ndarray,
        orientations: np.ndarray | None = None,
        orientation_ok: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(F, 34, 3) SL positions -> local rotations (F, 34, 4), ok (F, 34), pelvis (F, 3)."""
        world, ok = solve_world(plan, positions, valid, orientations, orientation_ok)
        if plan.upper:
            pelvis = np.zeros((positions.shape[0], 3))
        else:
            pelvis = pelvis_position(plan, positions, world)
            if plan.pelvis_measured:
                pelvis = np.where(valid[:, _PELVIS, None], positions[:, _PELVIS], pelvis)
        return local_rotations(plan, world), ok, pelvis

    def frames_input(
        self, sdk: np.ndarray, confidence: np.ndarray | None, times: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``frame_input`` over (F, N, 3) SDK positions: SL positions (F, 34, 3), valid (F, 34)."""
        js = self.joint_set
        pos, conf = js.scatter(js.to_sl(sdk, self.mirror), confidence, self.mirror)
        seen = (conf >= self.threshold) & np.isfinite(pos).all(axis=-1) & self.measured
        idx = np.where(seen, np.arange(len(times))[:, None], -1)
        last = np.maximum.accumulate(idx, axis=0)
        held = (~seen) & (last >= 0)
        held &= times[:, None] - times[np.maximum(last, 0)] <= self.hold_time
        cols = np.broadcast_to(np.arange(JOINT_COUNT), last.shape)
        pos[held] = pos[last[held], cols[held]]
        valid = seen | held
        pos[~valid] = 0.0
        return pos, valid

    def frames_hold_rotations(
        self, rotations: np.ndarray, ok: np.ndarray, times: np.ndarray
    ) -> np.ndarray:
        """``hold_rotations`` over (F, 34, 4) rotations, in place, from a fresh hold state."""
        idx = np.where(ok, np.arange(len(times))[:, None], -1)
        last = np.maximum.accumulate(idx, axis=0)
        held = (~ok) & (last >= 0) & (times[:, None] - times[np.maximum(last, 0)] <= self.hold_time)
        cols = np.broadcast_to(np.arange(JOINT_COUNT), last.shape)
        rotations[held] = rotations[last[held], cols[held]]
        return rotations
