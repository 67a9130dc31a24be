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

Where the rules live: ``plan`` (``build_plan``: which joint aims at which, with which twist
source, level by level), ``geometry`` (``solve_world``: the tables executed in numpy),
``root_form`` (the original's form), ``frame_steps`` (input, hold-last), ``filters`` and
``limits``. Each is the pure-Python reference. ``solver_native`` is the only caller of
csrc/motion/solver_core.c and runs the same steps in C with the same interface; the engine
(``"auto" | "c" | "python"``) is chosen once, here, and passed down to the steps, filters
and limits, so ``engine="python"`` runs no C at all. The tests compare both, frame by frame.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Sequence

import numpy as np

from rinions import _native
from rinions.errors import ConfigError
from rinions.formats import JOINT, JOINT_COUNT, Flag
from rinions.frame import PoseFrame, SensorFrame
from rinions.motion import quat
from rinions.motion.frame_steps import FrameSteps
from rinions.motion.geometry import local_rotations, pelvis_position, solve_world
from rinions.motion.jointsets import JointSet, get_joint_set
from rinions.motion.limits import DEFAULT_LIMITS, JointLimits
from rinions.motion.plan import (
    HINGES,
    LATERAL_PAIRS,
    PRIMARY_CHILD,
    VIRTUAL_JOINTS,
    Level,
    Plan,
    build_plan,
    twist_locked,
)
from rinions.motion.root_form import original_pelvis, root_relative_rotations

__all__ = [
    "DEFAULT_CONFIDENCE", "DEFAULT_HOLD_TIME", "HINGES", "LATERAL_PAIRS", "PRIMARY_CHILD",
    "VIRTUAL_JOINTS", "Level", "Plan", "Solver", "build_plan", "choose_solver_engine",
    "local_rotations", "original_pelvis", "pelvis_position", "root_relative_rotations",
    "solve_world",
]  # fmt: skip

#: Default confidence thresholds (spec 3.1): NiTE user setting 0.70, Kinect fixed 0.5.
DEFAULT_CONFIDENCE: dict[str, float] = {"nite2": 0.7, "openni1": 0.7}
DEFAULT_HOLD_TIME = 0.5  #: seconds a lost joint keeps its last value (the original: forever)

_TRACKING, _UPPER = int(Flag.TRACKING), int(Flag.PROFILE_UPPER)
_L = JOINT


def choose_solver_engine(engine: str) -> str:
    """``"auto" | "c" | "python"`` -> "c" or "python"; the old "numpy" still means "python"."""
    if engine == "numpy":
        warnings.warn(
            "Solver(engine='numpy') is now spelled engine='python'; 'numpy' goes in the next "
            "release",
            DeprecationWarning,
            stacklevel=3,
        )
        engine = "python"
    return _native.choose_engine(engine, "solver")


class Solver:
    """Turns ``SensorFrame``s of one joint set into ``PoseFrame``s.

    joint_set: a name or ``JointSet``. frame: "parent" (default, what the viewer composes)
    or "root" (the original's ~Qp·S·Qp). mirror: spec 3.2 (default on). filters: position
    and rotation filters (``rinions.motion.filters``), None for the default chain, () for none.
    limits: ``JointLimits``, None for the built-in table, False for no limits.
    confidence: threshold (default per SDK); hold_time: seconds a lost joint is held.
    engine: "auto" (C when built, else Python), "c" (raises ``NativeUnavailable`` when not
    built) or "python" (no C at all: steps, filters, limits); the results agree.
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
        self.engine = choose_solver_engine(engine)
        if filters is None:
            from rinions.motion.filters import build_filters

            filters = build_filters()
        if limits is None or limits is True:
            limits = DEFAULT_LIMITS
        self.confidence = (
            DEFAULT_CONFIDENCE.get(self.joint_set.name, 0.5) if confidence is None else confidence
        )
        self.hold_time = float(hold_time)
        self.y_axis_correct = float(y_axis_correct)
        steps_args = (self.joint_set, self.mirror, self.confidence, self.hold_time)
        if self.engine == "c":
            from rinions.motion import solver_native

            self._steps: FrameSteps = solver_native.NativeSteps(*steps_args)
            filters = solver_native.native_filters(filters)
            limits = solver_native.native_limits(limits) if limits else limits
        else:
            self._steps = FrameSteps(*steps_args)
        self.position_filters = [f for f in filters if getattr(f, "kind", "") == "position"]
        self.rotation_filters = [f for f in filters if getattr(f, "kind", "") == "rotation"]
        self.limits: JointLimits | None = limits or None
        self._measured = self.joint_set.measured_mask()
        self._measured_idx = np.flatnonzero(self._measured)
        self._flags_cache: dict[tuple[bool, int], np.ndarray] = {}
        self._plans = {False: build_plan(self.joint_set, False)}
        with contextlib.suppress(ConfigError):  # sets without shoulders/neck: no upper body
            self._plans[True] = build_plan(self.joint_set, True)
        self._locked = {k: twist_locked(p) for k, p in self._plans.items()}
        self._limit_memory = np.full((JOINT_COUNT, 4), np.nan)  # the limits' last turns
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
        self._steps.reset()
        self._limit_memory.fill(np.nan)
        self.fresh = np.zeros(JOINT_COUNT, dtype=bool)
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
        steps = self._steps
        valid = steps.frame_input(sensor.positions, sensor.confidence, t)
        pos = steps.positions
        plan = self._plans[upper]
        orient, orient_ok = self._orientations(sensor)
        for f in self.position_filters:
            f.apply(pos, valid, t)
        if self.frame == "root":
            rot, ok, pelvis = self._root_rotations(plan, pos[None], valid[None], orient, orient_ok)
            rot, ok, pelvis = rot[0], ok[0], pelvis[0]
        else:
            rot, ok, pelvis = steps.solve_frame(plan, valid, orient, orient_ok)
        self.fresh = ok.copy()
        rot = steps.hold_rotations(rot, ok, t)
        for f in self.rotation_filters:
            f.apply(rot, ok, t)
        if self.limits is not None:
            self._limit(rot, upper, self._limit_memory)
        out.rotations[...] = rot
        self._write_positions(out, pos, pelvis, valid, upper, ok[_L["mPelvis"]])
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
        pos, valid = self._steps.frames_input(positions, confidence, t)
        plan = self._plans[upper_body and True in self._plans]
        orient = orient_ok = None
        if orientations is not None and self.joint_set.orientations:
            orient, orient_ok = self._orientations_batch(orientations, orientation_confidence)
        self.reset()
        for flt in self.position_filters:
            if hasattr(flt, "apply_batch"):
                flt.apply_batch(pos, valid, t)
            else:
                for i in range(f):
                    flt.apply(pos[i], valid[i], t[i])
        if self.frame == "root":
            rot, ok, pelvis = self._root_rotations(plan, pos, valid, orient, orient_ok)
        else:
            rot, ok, pelvis = self._steps.solve_poses(plan, pos, valid, orient, orient_ok)
        rot = self._steps.frames_hold_rotations(rot, ok, t)
        if self.rotation_filters:
            for i in range(f):
                for flt in self.rotation_filters:
                    flt.apply(rot[i], ok[i], t[i])
        if self.limits is not None:
            self._limit(rot, plan.upper, None)  # frame after frame, from a fresh start
        root = np.zeros((f, 3)) if plan.upper else self._batch_root(pelvis, ok[:, _L["mPelvis"]])
        state = int(Flag.TRACKING) | (int(Flag.PROFILE_UPPER) if plan.upper else 0)
        flags = np.tile(self._flag_template(plan, state), (f, 1))
        self.reset()
        return rot, root, flags

    # ---------------------------------------------------------------- helpers
    def _limit(self, rot: np.ndarray, upper: bool, memory: np.ndarray | None) -> None:
        """The joint limits in place, with the previous turns and the measured twists."""
        if isinstance(self.limits, JointLimits):
            self.limits.apply(rot, out=rot, memory=memory, locked=self._locked[upper])
        else:  # a caller's own limits object
            self.limits.apply(rot, out=rot)  # type: ignore[union-attr]

    def _root_rotations(self, plan: Plan, pos, valid, orient=None, orient_ok=None):
        """The original's root-relative form (numpy in both engines: it has no C kernel)."""
        world, _ = solve_world(plan, pos, valid, orient, orient_ok)
        if plan.upper:
            pelvis = np.zeros((pos.shape[0], 3))
        else:
            pelvis = pelvis_position(plan, pos, world)
            if self._measured[_L["mPelvis"]]:
                pelvis = np.where(valid[:, _L["mPelvis"], None], pos[:, _L["mPelvis"]], pelvis)
        rot, ok = root_relative_rotations(self._measured, pos, valid, pelvis)
        if self.y_axis_correct:
            rot[:, 0] = original_pelvis(
                np.where(np.arange(JOINT_COUNT)[:, None] == 0, pelvis[:, None], pos),
                pelvis, self.y_axis_correct,
            )  # fmt: skip
        return rot, ok, pelvis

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
