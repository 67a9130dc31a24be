"""BVH motion files: read any skeleton onto the SL avatar; :mod:`~rinions.files.bvh_writer` writes.

Axes and units (spec 6.2): BVH X = SL y (left), BVH Y = SL z (up), BVH Z = SL x (forward);
positions are inches for SL. A joint's channels compose in the listed order (moving axes),
so ``Zrotation Xrotation Yrotation`` means R = Rz·Rx·Ry.

Reading retargets to the SL rest pose: each mapped joint's world rotation is the file's
world rotation times the swing that takes the SL rest bone onto the file's rest bone
(from the OFFSETs), and SL local rotations follow from those world rotations, so unmapped
in-between joints (``LowerBack``, ``Neck1`` ...) fold into the next mapped one. Files whose
OFFSETs are all zero (SL's importer ignores them) are read as in the SL rest pose.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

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
