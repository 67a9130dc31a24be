"""The only caller of csrc/motion/solver_core.c: the solver's steps, filters and limits in C.

Each class here is the C twin of a pure-Python reference and offers its interface:
``NativeSteps`` of ``frame_steps.FrameSteps`` (input, hold-last, ``rn_solve_poses`` on the
``plan`` tables), ``NativeOneEuro`` / ``NativeBoneLengthCheck`` of the ``filters`` of the
same name, ``NativeLimits`` of ``limits.JointLimits``. The ``Solver`` builds them when its
engine is "c"; the tests run both and compare them value by value.

The per-frame path keeps cffi pointers to buffers that live as long as the object (the
frame's positions, mask, rotations and the hold state), so a frame costs no pointer setup.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rinions import _native
from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion import twist_limits as twist
from rinions.motion.filters import BoneLengthCheck, OneEuro
from rinions.motion.frame_steps import FrameSteps
from rinions.motion.jointsets import JointSet
from rinions.motion.limits import JOINT_EULER_ORDERS, KEEP_TOL, JointLimits
from rinions.motion.plan import Plan
from rinions.motion.skeleton import SL_SKELETON

_L = JOINT


def _kernel() -> tuple[Any, Any]:
    """(ffi, lib) with the solver kernels, or ``NativeUnavailable`` saying how to build."""
    return _native.require("solver")


class _Pointer:
    """A cffi pointer to the last array seen, reused while the same array comes back."""

    __slots__ = ("ffi", "kind", "array", "ptr")

    def __init__(self, ffi: Any, kind: str) -> None:
        self.ffi, self.kind, self.array, self.ptr = ffi, kind, None, None

    def __call__(self, array: np.ndarray) -> Any:
        if array is not self.array:
            view = array.view(np.uint8) if self.kind == "uint8_t[]" else array
            self.ptr = self.ffi.from_buffer(self.kind, view)
            self.array = array  # kept alive by this reference: its id cannot be reused
        return self.ptr


def _contiguous(array: np.ndarray) -> bool:
    return array.flags.c_contiguous and array.flags.writeable


class NativePlan:
    """A plan's tables as C arrays for ``rn_solve_poses`` (built once per plan)."""

    def __init__(self, plan: Plan, ffi: Any, lib: Any) -> None:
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

    def solve(
        self,
        positions: np.ndarray,
        valid: np.ndarray,
        orientations: np.ndarray | None,
        orientation_ok: np.ndarray | None,
        rotations: np.ndarray,
        ok: np.ndarray,
        pelvis: np.ndarray,
    ) -> None:
        """``rn_solve_poses`` on contiguous arrays (masks as uint8 views)."""
        ffi = self.ffi
        self.call(
            positions.shape[0], ffi.from_buffer("double[]", positions),
            ffi.from_buffer("uint8_t[]", valid),
            ffi.NULL if orientations is None else ffi.from_buffer("double[]", orientations),
            ffi.NULL if orientation_ok is None else ffi.from_buffer("uint8_t[]", orientation_ok),
            ffi.from_buffer("double[]", rotations), ffi.from_buffer("uint8_t[]", ok),
            ffi.from_buffer("double[]", pelvis),
        )  # fmt: skip

    def call(self, frames: int, *pointers: Any) -> None:
        """``rn_solve_poses`` on C pointers (the per-frame path keeps its pointers)."""
        positions, valid, orientations, orientation_ok, rotations, ok, pelvis = pointers
        rows, row_data, ends, virtual, offsets, pairs, config, mid = self._args
        n_rows, n_ends, n_virtual, n_all = self.counts
        self.lib.rn_solve_poses(
            frames, positions, valid, orientations, orientation_ok,
            n_rows, rows, row_data, n_ends, ends, n_virtual, virtual, offsets, n_all, pairs,
            config, mid, rotations, ok, pelvis,
        )  # fmt: skip


class NativeSteps(FrameSteps):
    """``FrameSteps`` on ``rn_frame_input`` / ``rn_solve_poses`` / ``rn_hold_rotations``."""

    engine = "c"

    def __init__(
        self, joint_set: JointSet, mirror: bool, threshold: float, hold_time: float
    ) -> None:
        super().__init__(joint_set, mirror, threshold, hold_time)
        ffi, lib = _kernel()
        self.ffi, self.lib = ffi, lib
        self._valid_buf = np.zeros((1, JOINT_COUNT), dtype=bool)
        self._rot_buf = np.empty((1, JOINT_COUNT, 4))
        self._ok_buf = np.zeros((1, JOINT_COUNT), dtype=bool)
        self._pelvis_buf = np.zeros((1, 3))
        self._valid, self._rot = self._valid_buf[0], self._rot_buf[0]
        self._ok, self._pelvis = self._ok_buf[0], self._pelvis_buf[0]
        self._frame_ptrs = (
            ffi.from_buffer("double[]", self.frame_buffer),
            ffi.from_buffer("uint8_t[]", self._valid_buf.view(np.uint8)), ffi.NULL, ffi.NULL,
            ffi.from_buffer("double[]", self._rot_buf),
            ffi.from_buffer("uint8_t[]", self._ok_buf.view(np.uint8)),
            ffi.from_buffer("double[]", self._pelvis_buf),
        )  # fmt: skip
        self._tables = (
            np.ascontiguousarray(self.to_sl, dtype=float), self.src.astype(np.int32),
            self.dst.astype(np.int32), np.ascontiguousarray(self.measured).view(np.uint8),
        )  # fmt: skip
        to_sl, src, dst, measured = self._tables
        self._input_ptrs = (
            ffi.from_buffer("double[]", to_sl), len(src), ffi.from_buffer("int32_t[]", src),
            ffi.from_buffer("int32_t[]", dst), ffi.from_buffer("uint8_t[]", measured),
        )  # fmt: skip
        self._state_ptrs = tuple(
            ffi.from_buffer("double[]", a)
            for a in (self.held_pos, self.held_pos_time, self.held_rot, self.held_rot_time)
        )
        self._sdk_ptr = _Pointer(ffi, "double[]")
        self._conf_ptr = _Pointer(ffi, "double[]")
        self._plans: dict[int, tuple[Plan, NativePlan]] = {}

    def _native_plan(self, plan: Plan) -> NativePlan:
        entry = self._plans.get(id(plan))
        if entry is None:
            entry = self._plans[id(plan)] = (plan, NativePlan(plan, self.ffi, self.lib))
        return entry[1]

    def frame_input(self, sdk: np.ndarray, confidence: np.ndarray | None, t: float) -> np.ndarray:
        ffi = self.ffi
        sdk = np.ascontiguousarray(sdk, dtype=float)
        conf = (
            ffi.NULL if confidence is None
            else self._conf_ptr(np.ascontiguousarray(confidence, dtype=float))
        )  # fmt: skip
        self.lib.rn_frame_input(
            self._sdk_ptr(sdk), conf, *self._input_ptrs, self.threshold, t, self.hold_time,
            self._state_ptrs[0], self._state_ptrs[1], self._frame_ptrs[0], self._frame_ptrs[1],
        )  # fmt: skip
        return self._valid

    def solve_frame(
        self,
        plan: Plan,
        valid: np.ndarray,
        orientations: np.ndarray | None = None,
        orientation_ok: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        native = self._native_plan(plan)
        if valid is not self._valid:
            np.copyto(self._valid, valid)
        if orientations is None:
            native.call(1, *self._frame_ptrs)
        else:
            native.solve(
                self.frame_buffer, self._valid_buf.view(np.uint8),
                np.ascontiguousarray(orientations, dtype=float),
                np.ascontiguousarray(orientation_ok, dtype=bool).view(np.uint8),
                self._rot_buf, self._ok_buf.view(np.uint8), self._pelvis_buf,
            )  # fmt: skip
        return self._rot, self._ok, self._pelvis

    def hold_rotations(self, rotations: np.ndarray, ok: np.ndarray, t: float) -> np.ndarray:
        if rotations is self._rot and ok is self._ok:
            rot_ptr, ok_ptr = self._frame_ptrs[4], self._frame_ptrs[5]
        elif _contiguous(rotations):
            rot_ptr = self.ffi.from_buffer("double[]", rotations)
            ok_ptr = self.ffi.from_buffer("uint8_t[]", np.ascontiguousarray(ok).view(np.uint8))
        else:
            rotations[...] = self.hold_rotations(np.ascontiguousarray(rotations), ok, t)
            return rotations
        self.lib.rn_hold_rotations(rot_ptr, ok_ptr, t, self.hold_time, *self._state_ptrs[2:])
        return rotations

    def solve_poses(
        self,
        plan: Plan,
        positions: np.ndarray,
        valid: np.ndarray,
        orientations: np.ndarray | None = None,
        orientation_ok: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f = positions.shape[0]
        rot = np.empty((f, JOINT_COUNT, 4))
        ok = np.empty((f, JOINT_COUNT), dtype=bool)
        pelvis = np.empty((f, 3))
        self._native_plan(plan).solve(
            np.ascontiguousarray(positions, dtype=float),
            np.ascontiguousarray(valid, dtype=bool).view(np.uint8),
            None if orientations is None else np.ascontiguousarray(orientations, dtype=float),
            None if orientation_ok is None
            else np.ascontiguousarray(orientation_ok, dtype=bool).view(np.uint8),
            rot, ok.view(np.uint8), pelvis,
        )  # fmt: skip
        return rot, ok, pelvis

    def frames_input(
        self, sdk: np.ndarray, confidence: np.ndarray | None, times: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        ffi = self.ffi
        f, n = sdk.shape[:2]
        pos = np.empty((f, JOINT_COUNT, 3))
        valid = np.empty((f, JOINT_COUNT), dtype=bool)
        held, held_t = np.zeros((JOINT_COUNT, 3)), np.full(JOINT_COUNT, -np.inf)
        conf = None if confidence is None else np.ascontiguousarray(confidence, dtype=float)
        self.lib.rn_frames_input(
            f, n, ffi.from_buffer("double[]", np.ascontiguousarray(sdk, dtype=float)),
            ffi.NULL if conf is None else ffi.from_buffer("double[]", conf),
            *self._input_ptrs, self.threshold,
            ffi.from_buffer("double[]", np.ascontiguousarray(times, dtype=float)),
            self.hold_time, ffi.from_buffer("double[]", held),
            ffi.from_buffer("double[]", held_t), ffi.from_buffer("double[]", pos),
            ffi.from_buffer("uint8_t[]", valid.view(np.uint8)),
        )  # fmt: skip
        return pos, valid

    def frames_hold_rotations(
        self, rotations: np.ndarray, ok: np.ndarray, times: np.ndarray
    ) -> np.ndarray:
        if not _contiguous(rotations):
            rotations[...] = self.frames_hold_rotations(np.ascontiguousarray(rotations), ok, times)
            return rotations
        ffi = self.ffi
        held, held_t = np.zeros((JOINT_COUNT, 4)), np.full(JOINT_COUNT, -np.inf)
        held[:, 3] = 1.0
        self.lib.rn_frames_hold_rotations(
            len(times), ffi.from_buffer("double[]", rotations),
            ffi.from_buffer("uint8_t[]", np.ascontiguousarray(ok, dtype=bool).view(np.uint8)),
            ffi.from_buffer("double[]", np.ascontiguousarray(times, dtype=float)),
            self.hold_time, ffi.from_buffer("double[]", held), ffi.from_buffer("double[]", held_t),
        )  # fmt: skip
        return rotations


class NativeOneEuro(OneEuro):
    """``OneEuro`` (least-squares speed form) on ``rn_one_euro``; same state, same results."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._ffi, self._lib = _kernel()
        super().__init__(*args, **kwargs)
        if not self.speed_window:
            raise ValueError("the C One Euro filter has no classic form (speed_window=0)")
        self._t1 = np.zeros(1)
        self._t1_c = self._ffi.from_buffer("double[]", self._t1)
        self._pos_ptr = _Pointer(self._ffi, "double[]")
        self._valid_ptr = _Pointer(self._ffi, "uint8_t[]")

    @classmethod
    def like(cls, other: OneEuro) -> NativeOneEuro:
        """The C twin of a Python ``OneEuro`` (its settings, a fresh state)."""
        return cls(other.min_cutoff, other.beta, other.d_cutoff, speed_window=other.speed_window,
                   deadband=other.deadband, settle=other.settle, onset=other.onset)  # fmt: skip

    def reset(self) -> None:
        super().reset()
        self._head = np.zeros(1, dtype=np.int32)  # newest slot of the C ring in _raw
        ffi = self._ffi
        self._c_state = (
            [ffi.from_buffer("double[]", a) for a in (self._x, self._t, self._raw, self._raw_t)]
            + [ffi.from_buffer("int32_t[]", self._head)]
            + [ffi.from_buffer("double[]", a) for a in (self._moving, self._stop, self._fast)]
        )

    def _call(self, frames: int, positions, valid, times) -> None:
        self._lib.rn_one_euro(
            frames, positions, valid, times, *self._c_state,
            self.speed_window, self.min_cutoff, self.beta, self.deadband, self.settle, self.onset,
        )  # fmt: skip

    def apply(self, positions: np.ndarray, valid: np.ndarray, t: float) -> None:
        if not (_contiguous(positions) and valid.flags.c_contiguous):
            data, ok = np.ascontiguousarray(positions), np.ascontiguousarray(valid)
            self.apply(data, ok, t)
            positions[...], valid[...] = data, ok
            return
        self._t1[0] = t
        self._call(1, self._pos_ptr(positions), self._valid_ptr(valid), self._t1_c)

    def apply_batch(self, positions: np.ndarray, valid: np.ndarray, times: np.ndarray) -> None:
        """Filter (F, 34, 3) positions in place in one C call."""
        ffi = self._ffi
        data = positions if _contiguous(positions) else np.ascontiguousarray(positions)
        self._call(
            len(times), ffi.from_buffer("double[]", data),
            ffi.from_buffer("uint8_t[]", np.ascontiguousarray(valid, dtype=bool).view(np.uint8)),
            ffi.from_buffer("double[]", np.ascontiguousarray(times, dtype=float)),
        )  # fmt: skip
        if data is not positions:
            positions[...] = data


class NativeBoneLengthCheck(BoneLengthCheck):
    """``BoneLengthCheck`` whose per-frame check runs in ``rn_bone_check``."""

    def __init__(self, learn_time: float = 2.0, tolerance: float = 0.3, hold: float = 0.5) -> None:
        super().__init__(learn_time, tolerance, hold)
        ffi, self._lib = _kernel()
        self._lengths = np.empty(len(self._lo))
        self._tables = (np.ascontiguousarray(self._a, np.int32),
                        np.ascontiguousarray(self._b, np.int32),
                        np.ascontiguousarray(self._below, np.uint8))  # fmt: skip
        a, b, below = self._tables
        self._args = (
            len(self._lo), ffi.from_buffer("int32_t[]", a), ffi.from_buffer("int32_t[]", b),
            ffi.from_buffer("double[]", self._bounds[0]),
            ffi.from_buffer("double[]", self._bounds[1]),
            ffi.from_buffer("uint8_t[]", below), ffi.from_buffer("double[]", self._lengths),
        )  # fmt: skip
        self._hold_args = (
            self.hold, ffi.from_buffer("double[]", self._good),
            ffi.from_buffer("double[]", self._good_t),
        )  # fmt: skip
        self._pos_ptr = _Pointer(ffi, "double[]")
        self._valid_ptr = _Pointer(ffi, "uint8_t[]")

    @classmethod
    def like(cls, other: BoneLengthCheck) -> NativeBoneLengthCheck:
        """The C twin of a Python ``BoneLengthCheck`` (its settings, a fresh state)."""
        return cls(other.learn_time, other.tolerance, other.hold)

    def apply(self, positions: np.ndarray, valid: np.ndarray, t: float) -> None:
        if not (_contiguous(positions) and _contiguous(valid)):
            data, ok = np.ascontiguousarray(positions), np.ascontiguousarray(valid)
            self.apply(data, ok, t)
            positions[...], valid[...] = data, ok  # held joints take their old positions
            return
        hold, good, good_t = self._hold_args
        self._lib.rn_bone_check(
            self._pos_ptr(positions), self._valid_ptr(valid), *self._args, t, hold, good, good_t
        )
        if self.learned is None:
            self._learn_step(self._lengths, t)

    def _learn_step(self, lengths: np.ndarray, t: float) -> None:
        """One learning sample from the kernel's lengths (-1: an end not valid)."""
        both = lengths >= 0
        if not both.any():
            return
        fine = both & (lengths >= self._cur_lo) & (lengths <= self._cur_hi)
        self._start = t if self._start is None else self._start
        self._samples.append(np.where(fine, lengths, np.nan))
        if t - self._start >= self.learn_time:
            self._learn(np.array(self._samples))


@dataclass(frozen=True, eq=False)
class NativeLimits(JointLimits):
    """``JointLimits`` whose ``apply`` runs ``rn_twist_limits`` then ``rn_limit_rotations``."""

    def __post_init__(self) -> None:
        ffi, lib = _kernel()
        tables = (
            np.ascontiguousarray(self.enabled, dtype=np.uint8),
            np.array([["xyz".index(c) for c in o] for o in JOINT_EULER_ORDERS], np.int32),
            np.ascontiguousarray(self.low, dtype=float),
            np.ascontiguousarray(self.high, dtype=float),
        )
        kinds = ("uint8_t[]", "int32_t[]", "double[]", "double[]")
        args = tuple(ffi.from_buffer(k, a) for k, a in zip(kinds, tables))
        rules = twist.TwistFirst(self.low, self.high, self.enabled, JOINT_EULER_ORDERS)
        twist_tables = (
            np.array(rules.joints, dtype=np.int32),
            np.ascontiguousarray(twist.AXES, dtype=float),
            np.ascontiguousarray(twist.PRIMARY, dtype=np.int32),
            np.ascontiguousarray(twist.HINGE_AXES, dtype=float),
            np.ascontiguousarray(twist.PARENTS, dtype=np.int32),
            np.ascontiguousarray(rules.grid, dtype=float),
        )
        twist_kinds = ("int32_t[]", "double[]", "int32_t[]", "double[]", "int32_t[]", "double[]")
        twist_ptrs = [ffi.from_buffer(k, a) for k, a in zip(twist_kinds, twist_tables)]
        twist_args = (len(rules.joints), *twist_ptrs[:5], len(rules.grid), twist_ptrs[5])
        tables = tables + twist_tables
        for name, value in (("_ffi", ffi), ("_lib", lib), ("_tables", tables), ("_args", args),
                            ("_out_ptr", _Pointer(ffi, "double[]")),
                            ("_memory_ptr", _Pointer(ffi, "double[]")),
                            ("_locked_ptr", _Pointer(ffi, "uint8_t[]")),
                            ("_twist_args", twist_args)):  # fmt: skip
            object.__setattr__(self, name, value)

    @classmethod
    def like(cls, other: JointLimits) -> NativeLimits:
        """The C twin of a Python ``JointLimits`` (the same boxes)."""
        return cls(other.low, other.high, other.enabled, other.twist_first)

    def apply(
        self,
        rotations: np.ndarray,
        out: np.ndarray | None = None,
        *,
        memory: np.ndarray | None = None,
        locked: np.ndarray | None = None,
    ) -> np.ndarray:
        rotations = np.asarray(rotations, dtype=float)
        if out is None:
            out = rotations.copy()
        elif out is not rotations:
            out[...] = rotations
        data = out if _contiguous(out) else np.ascontiguousarray(out)
        frames = data.size // (JOINT_COUNT * 4)
        # One frame (the live path) reuses its pointer; a recording is not kept alive.
        ptr = self._out_ptr(data) if frames == 1 else self._ffi.from_buffer("double[]", data)
        if self.twist_first:
            ffi = self._ffi
            extra = (
                twist.TOL, twist.INSIDE,
                ffi.NULL if memory is None else self._memory_ptr(memory),
                ffi.NULL if locked is None else self._locked_ptr(locked),
            )  # fmt: skip
            self._lib.rn_twist_limits(
                frames, ptr, *self._args, *self._twist_args, *extra, KEEP_TOL
            )  # the clamp included
        else:
            self._lib.rn_limit_rotations(frames, ptr, *self._args, KEEP_TOL)
        if data is not out:
            out[...] = data
        return out


def native_filters(filters: Sequence[object]) -> list[object]:
    """The chain with each filter that has a C kernel replaced by its C twin (fresh state)."""
    out: list[object] = []
    for f in filters:
        if type(f) is OneEuro and f.speed_window:
            f = NativeOneEuro.like(f)
        elif type(f) is BoneLengthCheck:
            f = NativeBoneLengthCheck.like(f)
        out.append(f)
    return out


def native_limits(limits: Any) -> Any:
    """``NativeLimits`` for a ``JointLimits``; anything else (already native, custom) as is."""
    if type(limits) is JointLimits:
        return NativeLimits.like(limits)
    return limits
