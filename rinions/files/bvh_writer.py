"""Write uploadable SL animations as BVH: whole motions and live recordings.

What the SL/OpenSim uploader accepts: the 26 classic SL joints, a reference frame 0 (the importer
drops it and keeps only joints that move relative to it), at most :data:`MAX_ANIM_DURATION`
seconds including that frame, at most :data:`MAX_JOINTS` joints, pelvis translation within
:data:`MAX_PELVIS_OFFSET`. Axes and units as :mod:`rinions.files.bvh` reads them (spec 6.2).
"""

from __future__ import annotations

import logging
import os
import weakref
from typing import IO

import numpy as np

from rinions.errors import MotionFileError
from rinions.files.bvh import _BVH_FROM_SL, INCH, MAX_ANIM_DURATION, MAX_JOINTS, MAX_PELVIS_OFFSET
from rinions.formats import JOINT, JOINT_COUNT
from rinions.frame import PoseFrame
from rinions.motion import quat
from rinions.motion.skeleton import SL_SKELETON

log = logging.getLogger(__name__)

#: The classic SL skeleton written to BVH: SHM joints in depth-first order.
_WRITE_JOINTS: tuple[int, ...] = tuple(
    JOINT[n]
    for n in (
        "mPelvis", "mTorso", "mChest", "mNeck", "mHead", "mSkull", "mEyeLeft", "mEyeRight",
        "mCollarLeft", "mShoulderLeft", "mElbowLeft", "mWristLeft",
        "mCollarRight", "mShoulderRight", "mElbowRight", "mWristRight",
        "mHipLeft", "mKneeLeft", "mAnkleLeft", "mFootLeft", "mToeLeft",
        "mHipRight", "mKneeRight", "mAnkleRight", "mFootRight", "mToeRight",
    )
)  # fmt: skip
WRITE_JOINTS: tuple[str, ...] = tuple(SL_SKELETON.names[j] for j in _WRITE_JOINTS)
#: QAvimator names for ``names="qavimator"`` (other joints keep their SL names).
_QAVIMATOR_NAMES = {
    "mPelvis": "hip", "mTorso": "abdomen", "mChest": "chest", "mNeck": "neck", "mHead": "head",
    "mCollarLeft": "lCollar", "mShoulderLeft": "lShldr", "mElbowLeft": "lForeArm",
    "mWristLeft": "lHand", "mCollarRight": "rCollar", "mShoulderRight": "rShldr",
    "mElbowRight": "rForeArm", "mWristRight": "rHand", "mHipLeft": "lThigh",
    "mKneeLeft": "lShin", "mAnkleLeft": "lFoot", "mHipRight": "rThigh", "mKneeRight": "rShin",
    "mAnkleRight": "rFoot",
}  # fmt: skip
# QAvimator's "lFoot" is the ankle (importers map it onto mAnkleLeft); the foot joint below it
# keeps its SL name, which current importers know and old ones skip.
_END_SITES = {
    "mSkull": (0.0, 0.0, 0.05), "mEyeLeft": (0.05, 0.0, 0.0), "mEyeRight": (0.05, 0.0, 0.0),
    "mWristLeft": tuple(SL_SKELETON.offsets[JOINT["mFingertipLeft"]]),
    "mWristRight": tuple(SL_SKELETON.offsets[JOINT["mFingertipRight"]]),
    "mToeLeft": (0.03, 0.0, 0.0), "mToeRight": (0.03, 0.0, 0.0),
}  # fmt: skip
#: Channel order written (the original's, spec 6.2): extrinsic X, Y, Z about SL axes.
_ROT_CHANNELS = "Yrotation Xrotation Zrotation"
_ROOT_CHANNELS = "Xposition Yposition Zposition " + _ROT_CHANNELS
_SL_EULER = "xyz"
FRAME_TIME_DECIMALS = 8  #: how precisely the files state their frame time
assert len(_WRITE_JOINTS) <= MAX_JOINTS


def frame_time(fps: float) -> float:
    """The ``Frame Time`` as the file states it (8 decimals): importers compute the length
    from this rounded value, not from the exact 1/fps."""
    return round(1.0 / fps, FRAME_TIME_DECIMALS)


def fits_upload(rows: int, fps: float) -> bool:
    """Whether ``rows`` MOTION lines (frame 0 included) stay within SL's upload limit, both as
    importers that take frames x frame time and as those that take (frames - 1) x frame time
    compute it (the first is the stricter)."""
    return rows * frame_time(fps) <= MAX_ANIM_DURATION


def max_frames(fps: float) -> int:
    """Most motion frames one uploadable file holds at this rate (besides frame 0)."""
    rows = int(np.floor(MAX_ANIM_DURATION / frame_time(fps) + 1e-9))
    while not fits_upload(rows, fps):
        rows -= 1
    return rows - 1


def _bvh_units(v_sl_metres: np.ndarray) -> np.ndarray:
    return np.asarray(v_sl_metres, dtype=float)[..., _BVH_FROM_SL] / INCH


def hierarchy_text(names: str = "sl") -> str:
    """The HIERARCHY section of the files this module writes."""
    if names not in ("sl", "qavimator"):
        raise ValueError(f"names must be 'sl' or 'qavimator', not {names!r}")
    out = ["HIERARCHY"]
    written = set(_WRITE_JOINTS)

    def emit(j: int, depth: int) -> None:
        sl = SL_SKELETON.names[j]
        name = _QAVIMATOR_NAMES.get(sl, sl) if names == "qavimator" else sl
        pad = "\t" * depth
        offset = np.zeros(3) if j == JOINT["mPelvis"] else _bvh_units(SL_SKELETON.offsets[j])
        out.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {offset[0]:.6f} {offset[1]:.6f} {offset[2]:.6f}")
        chans = _ROOT_CHANNELS if depth == 0 else _ROT_CHANNELS
        out.append(f"{pad}\tCHANNELS {len(chans.split())} {chans}")
        kids = [c for c in SL_SKELETON.children(j) if c in written]
        for c in sorted(kids, key=_WRITE_JOINTS.index):
            emit(c, depth + 1)
        if not kids:
            end = _bvh_units(_END_SITES.get(sl, (0.0, 0.0, 0.0)))
            out.extend((f"{pad}\tEnd Site", f"{pad}\t{{"))
            out.append(f"{pad}\t\tOFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}")
            out.append(f"{pad}\t}}")
        out.append(f"{pad}}}")

    emit(JOINT["mPelvis"], 0)
    return "\n".join(out) + "\n"


def motion_rows(rotations: np.ndarray, root_positions: np.ndarray) -> np.ndarray:
    """(frames, 3 + 3*26) MOTION values: hip position (inches) then Y X Z degrees per joint.

    rotations: (frames, 34, 4) parent-relative; root_positions: (frames, 3) pelvis
    displacement in metres (added to the SL rest pelvis height).
    """
    rotations = np.asarray(rotations, dtype=float)
    root = np.asarray(root_positions, dtype=float)
    norm = np.linalg.norm(root, axis=-1, keepdims=True)
    if np.any(norm > MAX_PELVIS_OFFSET):
        log.warning("pelvis moves beyond SL's %.0f m limit; clamped", MAX_PELVIS_OFFSET)
        root = root * np.minimum(1.0, MAX_PELVIS_OFFSET / np.maximum(norm, quat.EPS))
    hip = _bvh_units(root + SL_SKELETON.offsets[JOINT["mPelvis"]])
    euler = np.degrees(quat.to_euler(rotations[:, list(_WRITE_JOINTS)], _SL_EULER))
    # extrinsic x, y, z about SL axes == BVH channels Y, X, Z (moving) in BVH naming.
    channels = euler[..., ::-1].reshape(len(rotations), -1)
    return np.concatenate((hip, channels), axis=1)


def _format_rows(rows: np.ndarray) -> str:
    """MOTION lines, one printf-style formatting call per frame."""
    rows = np.asarray(rows, dtype=float) + 0.0  # no "-0.000000"
    line = " ".join(["%.6f"] * rows.shape[1]) + "\n"
    return "".join(line % tuple(row) for row in rows.tolist())


def _reference_row() -> np.ndarray:
    return motion_rows(quat.identity((1, JOINT_COUNT)), np.zeros((1, 3)))


def write_bvh(
    path: str | os.PathLike[str],
    rotations: np.ndarray,
    root_positions: np.ndarray,
    fps: float = 30.0,
    *,
    names: str = "sl",
    reference_frame: bool = True,
) -> None:
    """Write a whole motion as one uploadable BVH (MotionFileError if over the limits)."""
    rows = motion_rows(rotations, root_positions)
    if reference_frame:
        rows = np.concatenate((_reference_row(), rows))
    _check_fps(fps)
    if not fits_upload(len(rows), fps):
        raise MotionFileError(
            os.fspath(path), None,
            f"{len(rows)} frames at {fps:g} fps exceed SL's {MAX_ANIM_DURATION:g} s upload "
            f"limit (the reference frame counts): at most {max_frames(fps) + 1} frames; "
            "'rinions run --record' splits longer motion into uploadable parts",
        )  # fmt: skip
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write(hierarchy_text(names))
        f.write(f"MOTION\nFrames: {len(rows)}\nFrame Time: {frame_time(fps):.8f}\n")
        f.write(_format_rows(rows))


def _check_fps(fps: float) -> None:
    if not 1.0 <= fps <= 120.0:
        raise ValueError(f"fps must be within 1..120, not {fps}")


class BvhRecorder:
    """Record PoseFrames into uploadable BVH files as they arrive.

    Frames are resampled onto a 1/fps grid from their timestamps (SLERP between the two
    frames around each grid time); frames without increasing timestamps are written one
    per :meth:`add`. The file is valid after every :meth:`add`: the ``Frames:`` count is
    kept up to date in place, so an interrupted recording (Ctrl-C, crash) still loads.
    When a file reaches SL's length limit the recording continues in ``<stem>_02.bvh``,
    ``_03`` ... each with its own reference frame; :attr:`paths` lists them.
    """

    _COUNT_WIDTH = 8  #: digits reserved for the frame count, patched in place

    def __init__(self, path: str | os.PathLike[str], fps: float = 30.0, *, names: str = "sl"):
        _check_fps(fps)
        self.fps = float(fps)
        self.names = names
        self.base = os.fspath(path)
        self.paths: list[str] = []
        self.frames_written = 0
        self._file: IO[str] | None = None
        self._count_at = 0
        self._in_file = 0
        self._limit = max_frames(self.fps)
        self._prev: PoseFrame | None = None
        self._next_time: float | None = None
        self._finalizer: weakref.finalize | None = None
        hierarchy_text(names)  # validate names before anything is written
        self._start_file()

    def _part_path(self) -> str:
        if not self.paths:
            return self.base
        stem, ext = os.path.splitext(self.base)
        return f"{stem}_{len(self.paths) + 1:02d}{ext or '.bvh'}"

    def _start_file(self) -> None:
        path = self._part_path()
        f = open(path, "w", encoding="ascii", newline="\n")  # noqa: SIM115 (kept open)
        f.write(hierarchy_text(self.names) + "MOTION\nFrames: ")
        self._count_at = f.tell()
        f.write(" " * self._COUNT_WIDTH + f"\nFrame Time: {frame_time(self.fps):.8f}\n")
        f.write(_format_rows(_reference_row()))
        self._file, self._in_file = f, 0
        self.paths.append(path)
        self._patch_count()
        self._finalizer = weakref.finalize(self, f.close)

    def _patch_count(self) -> None:
        f = self._file
        assert f is not None
        end = f.tell()
        f.seek(self._count_at)
        f.write(f"{self._in_file + 1:<{self._COUNT_WIDTH}d}")
        f.seek(end)
        f.flush()

    def _write(self, rotations: np.ndarray, root: np.ndarray) -> None:
        if self._file is None:
            raise ValueError("BvhRecorder is closed")
        if self._in_file >= self._limit:
            self._close_file()
            self._start_file()
        assert self._file is not None
        self._file.write(_format_rows(motion_rows(rotations[None], root[None])))
        self._in_file += 1
        self.frames_written += 1
        self._patch_count()

    def add(self, frame: PoseFrame) -> None:
        """Append one frame (resampled onto the fps grid when timestamps increase)."""
        prev, self._prev = self._prev, frame
        root = frame.positions[JOINT["mPelvis"]]
        if prev is None or not frame.timestamp > prev.timestamp:
            self._write(frame.rotations, root)
            self._next_time = frame.timestamp + 1.0 / self.fps
            return
        assert self._next_time is not None
        span = frame.timestamp - prev.timestamp
        prev_root = prev.positions[JOINT["mPelvis"]]
        while self._next_time <= frame.timestamp + 0.01 / self.fps:  # clock rounding
            a = (self._next_time - prev.timestamp) / span
            rot = quat.slerp(prev.rotations, quat.align_signs(frame.rotations, prev.rotations), a)
            self._write(rot, prev_root + a * (root - prev_root))
            self._next_time += 1.0 / self.fps

    def _close_file(self) -> None:
        if self._file is not None:
            self._patch_count()
            self._file.close()
            self._file = None
        if self._finalizer is not None:
            self._finalizer.detach()

    def close(self) -> None:
        """Finish the current file; safe to call twice."""
        self._close_file()

    def __enter__(self) -> BvhRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

