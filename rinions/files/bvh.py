"""BVH motion files: read any skeleton onto the SL avatar, write uploadable SL animations.

Axes and units (spec 6.2): BVH X = SL y (left), BVH Y = SL z (up), BVH Z = SL x (forward);
positions are inches for SL. A joint's channels compose in the listed order (moving axes),
so ``Zrotation Xrotation Yrotation`` means R = Rz·Rx·Ry.

Reading retargets to the SL rest pose: each mapped joint's world rotation is the file's
world rotation times the swing that takes the SL rest bone onto the file's rest bone
(from the OFFSETs), and SL local rotations follow from those world rotations, so unmapped
in-between joints (``LowerBack``, ``Neck1`` ...) fold into the next mapped one. Files whose
OFFSETs are all zero (SL's importer ignores them) are read as in the SL rest pose.

Writing produces what the SL/OpenSim uploader accepts: the 26 classic SL joints, a
reference frame 0 (the importer drops it and keeps only joints that move relative to it),
at most :data:`MAX_ANIM_DURATION` seconds including that frame, at most
:data:`MAX_JOINTS` joints, pelvis translation within :data:`MAX_PELVIS_OFFSET`.
"""

from __future__ import annotations

import logging
import os
import re
import weakref
from collections.abc import Mapping
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from rinions.errors import MotionFileError
from rinions.files import bvh_names
from rinions.formats import JOINT, JOINT_COUNT, Flag
from rinions.frame import PoseFrame
from rinions.motion import quat
from rinions.motion.skeleton import SL_SKELETON, Skeleton

log = logging.getLogger(__name__)

#: SL viewer upload limits (llkeyframemotion.h MAX_ANIM_DURATION, counted with the
#: reference frame, SL wiki "Animation Length Limit"; lljoint.h LL_CHARACTER_MAX_JOINTS of
#: the pre-Bento viewers the patch targets; lljoint.h LL_MAX_PELVIS_OFFSET, metres).
MAX_ANIM_DURATION = 60.0
MAX_JOINTS = 32
MAX_PELVIS_OFFSET = 5.0
INCH = 0.0254  #: metres per BVH unit for SL files (the SL importer reads inches)

#: BVH axis letter -> SL axis letter, and the SL axis each BVH position channel holds.
_AXIS_TO_SL = {"X": "y", "Y": "z", "Z": "x"}
_BVH_FROM_SL = np.array([1, 2, 0])  #: BVH (X, Y, Z) = SL (y, z, x)
_SL_FROM_BVH = np.array([2, 0, 1])  #: SL (x, y, z) = BVH (Z, X, Y)
_ROTATIONS = ("Xrotation", "Yrotation", "Zrotation")
_POSITIONS = ("Xposition", "Yposition", "Zposition")
_CHANNEL_NAMES = frozenset(_ROTATIONS + _POSITIONS)

#: Joints that schemes know but that drive no SL joint (fingers, spine extras, ends).
_IGNORABLE = re.compile(
    r"thumb|index|middle|ring|pinky|finger|hand\w*\d|_end$|end$|nub$|lowerback|hipjoint|"
    r"neck\d|spine\d|chest\d|toe|eye|jaw|tongue|hair|^root$|^reference$|collar|clavicle",
    re.IGNORECASE,
)


@dataclass(frozen=True)
class BvhData:
    """A parsed BVH file, in the file's own axes and units."""

    path: str
    names: tuple[str, ...]
    parents: np.ndarray  #: (n,) parent index, -1 for the root
    offsets: np.ndarray  #: (n, 3) OFFSET in file units, BVH axes
    end_sites: np.ndarray  #: (n, 3) End Site OFFSET, zeros where none
    channels: tuple[tuple[str, ...], ...]
    joint_lines: tuple[int, ...]  #: line of each ROOT/JOINT keyword (for error messages)
    frame_time: float
    motion: np.ndarray  #: (frames, total channels) as in the file (degrees, file units)

    @property
    def frame_count(self) -> int:
        return int(self.motion.shape[0])

    def column(self, joint: int) -> int:
        """First MOTION column of a joint's channels."""
        return sum(len(c) for c in self.channels[:joint])


# --------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------


class _Tokens:
    """Whitespace tokens of the HIERARCHY part with their line numbers."""

    def __init__(self, path: str, lines: list[str]) -> None:
        self.path = path
        self.items = [
            (tok, n)
            for n, line in enumerate(lines, start=1)
            for tok in line.replace("{", " { ").replace("}", " } ").split()
        ]
        self.pos = 0
        self.last_line = max(len(lines), 1)

    def error(self, message: str, line: int | None = None) -> MotionFileError:
        return MotionFileError(self.path, line or self.line, message)

    @property
    def line(self) -> int:
        if self.pos < len(self.items):
            return self.items[self.pos][1]
        return self.last_line

    def next(self, what: str) -> str:
        if self.pos >= len(self.items):
            raise self.error(f"file ends where {what} was expected (truncated?)")
        tok = self.items[self.pos][0]
        self.pos += 1
        return tok

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def expect(self, word: str) -> None:
        line = self.line
        tok = self.next(repr(word))
        if tok.upper() != word.upper():
            raise self.error(f"expected {word!r}, found {tok!r}", line)

    def number(self, what: str) -> float:
        line = self.line
        tok = self.next(what)
        try:
            return float(tok)
        except ValueError:
            raise self.error(f"{what}: {tok!r} is not a number", line) from None


def parse_bvh(text: str, path: str = "<bvh>") -> BvhData:
    """Parse BVH text; every defect raises one MotionFileError naming file and line."""
    lines = text.splitlines()
    if not text.strip():
        raise MotionFileError(path, 1, "empty file")
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    tokens = _Tokens(path, lines if motion_at is None else lines[:motion_at])
    tokens.expect("HIERARCHY")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    ends: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    joint_lines: list[int] = []

    def joint(parent: int) -> None:
        line = tokens.line
        name = tokens.next("a joint name")
        if name in ("{", "}"):
            raise tokens.error("a joint needs a name", line)
        index = len(names)
        names.append(name)
        parents.append(parent)
        joint_lines.append(line)
        ends.append([0.0, 0.0, 0.0])
        tokens.expect("{")
        tokens.expect("OFFSET")
        offsets.append([tokens.number(f"OFFSET of {name}") for _ in range(3)])
        tokens.expect("CHANNELS")
        count_line = tokens.line
        count = tokens.number(f"channel count of {name}")
        if count not in (0, 3, 6):
            raise tokens.error(f"{name}: CHANNELS must be 0, 3 or 6, not {count:g}", count_line)
        chans = tuple(tokens.next(f"a channel name of {name}") for _ in range(int(count)))
        bad = [c for c in chans if c not in _CHANNEL_NAMES]
        if bad:
            raise tokens.error(
                f"{name}: CHANNELS {count:g} lists {bad[0]!r}, not a channel name "
                "(wrong channel count?)",
                count_line,
            )
        if len(set(chans)) != len(chans):
            raise tokens.error(f"{name}: CHANNELS lists a channel twice", count_line)
        channels.append(chans)
        while True:
            line = tokens.line
            word = tokens.next("'JOINT', 'End Site' or '}'")
            if word == "}":
                return
            if word.upper() == "JOINT":
                joint(index)
            elif word.upper() == "END":
                tokens.expect("Site")
                tokens.expect("{")
                tokens.expect("OFFSET")
                ends[index] = [tokens.number(f"End Site OFFSET of {name}") for _ in range(3)]
                tokens.expect("}")
            else:
                raise tokens.error(f"expected 'JOINT', 'End Site' or '}}', found {word!r}", line)

    tokens.expect("ROOT")
    joint(-1)
    if tokens.peek() is not None:
        raise tokens.error(f"unexpected {tokens.peek()!r} after the root joint")
    if motion_at is None:
        raise MotionFileError(path, len(lines), "no MOTION section (truncated?)")
    total = sum(len(c) for c in channels)
    frame_count, frame_time, first = _motion_header(path, lines, motion_at)
    motion = _motion_values(path, lines, first, frame_count, total)
    return BvhData(
        path, tuple(names), np.array(parents, dtype=np.intp), np.array(offsets, dtype=float),
        np.array(ends, dtype=float), tuple(channels), tuple(joint_lines), frame_time, motion,
    )  # fmt: skip


def _motion_header(path: str, lines: list[str], motion_at: int) -> tuple[int, float, int]:
    values = {}
    i = motion_at + 1
    for key, convert in (("frames", int), ("frame time", float)):
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines):
            raise MotionFileError(path, len(lines), f"file ends before '{key}:' (truncated?)")
        label, _, value = lines[i].partition(":")
        if label.strip().lower() != key:
            raise MotionFileError(path, i + 1, f"expected '{key.title()}: ...', found {lines[i]!r}")
        try:
            values[key] = convert(value.strip())
        except ValueError:
            raise MotionFileError(path, i + 1, f"{value.strip()!r} is not a valid {key}") from None
        i += 1
    if values["frames"] < 1:
        raise MotionFileError(path, i - 1, "the file holds no frames")
    if not values["frame time"] > 0:
        raise MotionFileError(path, i, "Frame Time must be positive")
    return values["frames"], values["frame time"], i


def _motion_values(path: str, lines: list[str], first: int, frames: int, total: int) -> np.ndarray:
    rows = [(n, ln.split()) for n, ln in enumerate(lines[first:], start=first + 1) if ln.strip()]
    if len(rows) < frames:
        last = rows[-1][0] if rows else first
        raise MotionFileError(
            path, last, f"file ends after {len(rows)} of {frames} frames (truncated?)"
        )
    rows = rows[:frames]
    for n, vals in rows:
        if len(vals) != total:
            raise MotionFileError(
                path, n, f"expected {total} values (the CHANNELS total), found {len(vals)}"
            )
    try:
        return np.array([vals for _, vals in rows], dtype=float)
    except ValueError:
        for n, vals in rows:
            for v in vals:
                try:
                    float(v)
                except ValueError:
                    raise MotionFileError(path, n, f"{v!r} is not a number") from None
        raise


def read_bvh(path: str | os.PathLike[str]) -> BvhData:
    """Parse a BVH file (any line ends, UTF-8 or Latin-1 names)."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as exc:
        raise MotionFileError(str(path), None, f"cannot read: {exc.strerror}") from exc
    return parse_bvh(raw.decode("utf-8", errors="replace"), str(path))


# --------------------------------------------------------------------------------------
# From file skeleton to SL joint rotations
# --------------------------------------------------------------------------------------


def _sl_vectors(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=float)[..., _SL_FROM_BVH]


def local_rotations(data: BvhData) -> np.ndarray:
    """(frames, n, 4) rotation of every file joint relative to its parent, SL axes."""
    n = len(data.names)
    out = quat.identity((data.frame_count, n))
    groups: dict[str, tuple[list[int], list[int]]] = {}
    col = 0
    for j, chans in enumerate(data.channels):
        rot_cols = [col + k for k, c in enumerate(chans) if c in _ROTATIONS]
        if len(rot_cols) == 3:
            order = "".join(_AXIS_TO_SL[chans[k - col][0]] for k in rot_cols)
            joints, cols = groups.setdefault(order, ([], []))
            joints.append(j)
            cols.extend(rot_cols)
        col += len(chans)
    for order, (joints, cols) in groups.items():
        angles = np.radians(data.motion[:, cols]).reshape(data.frame_count, len(joints), 3)
        out[:, joints] = quat.from_euler(angles, order, extrinsic=False)
    return out


def root_translation(data: BvhData) -> np.ndarray:
    """(frames, 3) root position channels in SL axes, file units (zeros if none)."""
    chans = data.channels[0]
    bvh = np.zeros((data.frame_count, 3))
    for k, c in enumerate(chans):
        if c in _POSITIONS:
            bvh[:, _POSITIONS.index(c)] = data.motion[:, k]
    return _sl_vectors(bvh)


@dataclass(frozen=True)
class SlMotion:
    """A motion on the SL avatar: what the file player and the round-trip tests use."""

    path: str
    frame_time: float
    rotations: np.ndarray  #: (frames, 34, 4) parent-relative, SL frame
    root_positions: np.ndarray  #: (frames, 3) pelvis displacement in metres
    driven: np.ndarray  #: (34,) bool: joints the file drives
    has_translation: bool

    @property
    def frame_count(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def duration(self) -> float:
        return self.frame_count * self.frame_time

    def flags(self) -> np.ndarray:
        """The PoseFrame flags word of every joint (same for all frames)."""
        flags = np.zeros(JOINT_COUNT, np.uint16)
        flags[self.driven] = Flag.ROTATION | Flag.TRACKING
        if self.has_translation:
            flags[JOINT["mPelvis"]] |= Flag.POSITION
        return flags

    def pose(
        self, i: int, timestamp: float | None = None, flags: np.ndarray | None = None
    ) -> PoseFrame:
        """Frame i as a PoseFrame."""
        positions = np.zeros((JOINT_COUNT, 3))
        positions[JOINT["mPelvis"]] = self.root_positions[i]
        return PoseFrame(
            self.rotations[i].copy(), positions,
            self.flags() if flags is None else flags.copy(),
            i * self.frame_time if timestamp is None else timestamp,
        )  # fmt: skip


def _file_skeleton(data: BvhData) -> Skeleton:
    return Skeleton(data.names, data.parents.copy(), _sl_vectors(data.offsets), root=0)


def map_joints(
    data: BvhData,
    scheme: str | None = None,
    user_map: Mapping[str, str] | None = None,
    ignore_unknown: bool = False,
) -> np.ndarray:
    """(34,) file joint index driving each SHM joint, -1 where none.

    An unknown name (mapped by no scheme, the user map, nor known as a finger/extra bone)
    is a MotionFileError at its JOINT line unless ``ignore_unknown``.
    """
    targets = bvh_names.resolve(data.names, scheme, user_map)
    source = np.full(JOINT_COUNT, -1, dtype=np.intp)
    for j, (name, sl) in enumerate(zip(data.names, targets)):
        if sl is not None:
            source[JOINT[sl]] = j
        elif not ignore_unknown and not _IGNORABLE.search(bvh_names.fold(name)):
            raise MotionFileError(
                data.path, data.joint_lines[j],
                f"unknown joint name {name!r}: add it to a name map file "
                "(bvh_joint_name.txt syntax) or ignore unknown joints",
            )  # fmt: skip
    if source[JOINT["mPelvis"]] < 0:
        source[JOINT["mPelvis"]] = 0  # the root drives the pelvis whatever its name
    return source


def _rest_alignment(data: BvhData, source: np.ndarray) -> np.ndarray:
    """(34, 4) world swing taking each SL rest bone onto the file's rest bone."""
    file_rest = _file_skeleton(data).rest_positions
    sl_rest = SL_SKELETON.rest_positions
    align = quat.identity(JOINT_COUNT)
    for j in np.flatnonzero(source >= 0):
        child = next((c for c in SL_SKELETON.children(int(j)) if source[c] >= 0), None)
        if child is None:
            continue
        d_file = file_rest[source[child]] - file_rest[source[j]]
        d_sl = sl_rest[child] - sl_rest[j]
        if np.linalg.norm(d_file) > quat.EPS:
            align[j] = quat.from_two_vectors(d_sl, d_file)
    return align


def retarget(
    data: BvhData,
    *,
    scheme: str | None = None,
    user_map: Mapping[str, str] | None = None,
    scale: float = INCH,
    ignore_unknown: bool = False,
    align_rest: bool | None = None,
) -> SlMotion:
    """The file's motion on the SL avatar (all frames, vectorised over frames and joints).

    scale: metres per file unit for the root translation (inches by default, as SL).
    Root translation is made relative to frame 0 (the reference frame).
    align_rest: retarget from the file's rest pose (its OFFSETs); None = only for schemes
    made for other skeletons (CMU, MotionBuilder). SL-made files (SL, QAvimator, common
    names) are read as SL's importer reads them: rotations relative to the SL rest pose.
    """
    scheme = scheme or bvh_names.best_scheme(data.names)
    if align_rest is None:
        align_rest = scheme in bvh_names.FOREIGN_SCHEMES
    source = map_joints(data, scheme, user_map, ignore_unknown)
    _, file_world = _file_skeleton(data).forward_kinematics(local_rotations(data))
    driven = source >= 0
    sl_world = quat.identity((data.frame_count, JOINT_COUNT))
    sl_world[:, driven] = file_world[:, source[driven]]
    if align_rest:
        sl_world[:, driven] = quat.multiply(
            sl_world[:, driven], _rest_alignment(data, source)[driven]
        )
    for j in SL_SKELETON.order:  # undriven joints follow their parent (local identity)
        p = SL_SKELETON.parents[j]
        if not driven[j] and p >= 0:
            sl_world[:, j] = sl_world[:, p]
    rotations = quat.align_signs(SL_SKELETON.local_from_world(sl_world))
    root = root_translation(data)
    has_translation = any(c in _POSITIONS for c in data.channels[0])
    return SlMotion(
        data.path, data.frame_time, rotations, (root - root[0]) * scale, driven, has_translation
    )


def read_sl_motion(path: str | os.PathLike[str], **options: Any) -> SlMotion:
    """``retarget(read_bvh(path), **options)``."""
    return retarget(read_bvh(path), **options)


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------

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
    "mKneeLeft": "lShin", "mFootLeft": "lFoot", "mHipRight": "rThigh", "mKneeRight": "rShin",
    "mFootRight": "rFoot",
}  # fmt: skip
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
assert len(_WRITE_JOINTS) <= MAX_JOINTS


def max_frames(fps: float) -> int:
    """Most motion frames one uploadable file holds at this rate (besides frame 0)."""
    return int(np.floor(MAX_ANIM_DURATION * fps + 1e-9)) - 1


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
    if len(rows) / fps > MAX_ANIM_DURATION + 1e-9:
        raise MotionFileError(
            os.fspath(path), None,
            f"{len(rows)} frames at {fps:g} fps exceed SL's {MAX_ANIM_DURATION:g} s upload "
            "limit (the reference frame counts); use BvhRecorder, which splits",
        )  # fmt: skip
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write(hierarchy_text(names))
        f.write(f"MOTION\nFrames: {len(rows)}\nFrame Time: {1.0 / fps:.8f}\n")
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
        f.write(" " * self._COUNT_WIDTH + f"\nFrame Time: {1.0 / self.fps:.8f}\n")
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

