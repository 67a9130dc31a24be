"""The positions file: timestamped joint positions of any tracker, as JSON Lines.

Any tool (a MediaPipe script, another tracker, our own recorder) can feed the solver by
writing this simple text format; ``docs/positions-file.md`` is its reference. Line 1 is a
header object naming the joint set (``rinions.motion.jointsets``: its joint names, coordinates
and units); every further line is one frame::

    {"format": "rinions-positions", "version": 1, "joint_set": "nite2"}
    {"t": 0.0, "positions": [[x, y, z], ..., null], "confidence": [1.0, ..., 0.0]}

Positions are listed in the header's ``joints`` order (default: the joint set's order);
``null`` marks a joint not seen in that frame. Errors name the file and line.

:func:`read_jtext` reads the original's recordings ("Joints Text", spec 6.1) into the same
shape: their common-joint positions (SL frame, metres) in the ``generic`` joint set, so
the solver recomputes the rotations (the original player's "recalculate" mode, 3.14).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from rinions.errors import MotionFileError
from rinions.frame import SensorFrame

FORMAT = "rinions-positions"
VERSION = 1
JTEXT_MAGIC = "NI_JOINTS_TEXT_FILE"
MINUTE_MS = 60_000  #: JText time stamps are a minute clock (0..59999 ms) that wraps


@dataclass(frozen=True)
class PositionsRecording:
    """A whole positions file, in the joint set's own order, coordinates and units."""

    path: str
    joint_set: str
    times: np.ndarray  #: (frames,) seconds, non-decreasing
    positions: np.ndarray  #: (frames, N, 3)
    confidence: np.ndarray  #: (frames, N) 0..1; 0 where the joint is missing

    @property
    def frame_count(self) -> int:
        return int(self.times.shape[0])

    def frame(self, i: int, timestamp: float | None = None) -> SensorFrame:
        return SensorFrame(
            float(self.times[i]) if timestamp is None else timestamp,
            self.joint_set, self.positions[i], self.confidence[i],
        )  # fmt: skip


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _header(path: str, text: str) -> tuple[str, list[int], int]:
    """(joint set name, joint-set row of each listed joint, joint set size)."""
    from rinions.motion.jointsets import get_joint_set

    try:
        head = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MotionFileError(path, 1, f"header is not valid JSON: {exc.msg}") from None
    if not isinstance(head, dict) or head.get("format") != FORMAT:
        raise MotionFileError(path, 1, f'header must be an object with "format": "{FORMAT}"')
    if head.get("version", VERSION) != VERSION:
        raise MotionFileError(path, 1, f"unsupported version {head.get('version')!r}")
    name = head.get("joint_set")
    if not isinstance(name, str):
        raise MotionFileError(path, 1, 'header needs "joint_set" (e.g. "nite2")')
    try:
        joint_set = get_joint_set(name)
    except Exception as exc:
        raise MotionFileError(path, 1, str(exc)) from None
    joints = head.get("joints", list(joint_set.names))
    if not isinstance(joints, list) or not all(isinstance(j, str) for j in joints):
        raise MotionFileError(path, 1, '"joints" must be a list of joint names')
    rows = []
    for j in joints:
        try:
            rows.append(joint_set.index(j))
        except KeyError:
            raise MotionFileError(
                path, 1, f"unknown joint name {j!r} in joint set {joint_set.name} "
                f"(its joints: {', '.join(joint_set.names)})",
            ) from None  # fmt: skip
    if len(set(rows)) != len(rows):
        raise MotionFileError(path, 1, '"joints" lists a joint twice')
    return joint_set.name, rows, len(joint_set)


def _frame(path: str, number: int, text: str, count: int) -> tuple[float, list, list]:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MotionFileError(path, number, f"not valid JSON: {exc.msg}") from None
    if not isinstance(obj, dict):
        raise MotionFileError(path, number, "a frame must be a JSON object")
    t = obj.get("t")
    if not _number(t):
        raise MotionFileError(path, number, f'"t" must be a number of seconds, not {t!r}')
    points = obj.get("positions")
    if not isinstance(points, list) or len(points) != count:
        found = len(points) if isinstance(points, list) else type(points).__name__
        raise MotionFileError(path, number, f'"positions" must list {count} joints, found {found}')
    for k, p in enumerate(points):
        if p is not None and not (
            isinstance(p, list) and len(p) == 3 and all(_number(v) for v in p)
        ):
            raise MotionFileError(path, number, f"position {k} must be [x, y, z] or null: {p!r}")
    conf = obj.get("confidence")
    if conf is None:
        conf = [0.0 if p is None else 1.0 for p in points]
    elif not (isinstance(conf, list) and len(conf) == count and all(_number(c) for c in conf)):
        raise MotionFileError(path, number, f'"confidence" must list {count} numbers')
    return float(t), points, conf


def read_positions(path: str | os.PathLike[str]) -> PositionsRecording:
    """Read a positions file; any defect raises one MotionFileError naming file and line."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8-sig") as f:
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise MotionFileError(str(path), None, f"cannot read: {exc}") from exc
    numbered = [(n, ln) for n, ln in enumerate(lines, start=1) if ln.strip()]
    if not numbered:
        raise MotionFileError(path, 1, "empty file")
    head_line, head = numbered[0]
    if head_line != 1:
        raise MotionFileError(path, 1, "the header must be on line 1")
    name, rows, size = _header(path, head)
    if len(numbered) == 1:
        raise MotionFileError(path, 1, "the file holds no frames")
    frames = [_frame(path, n, text, len(rows)) for n, text in numbered[1:]]
    times = np.array([f[0] for f in frames])
    back = np.flatnonzero(np.diff(times) < 0)
    if back.size:
        raise MotionFileError(path, numbered[1 + back[0] + 1][0], "time goes backwards")
    listed = np.array(
        [[(math.nan,) * 3 if p is None else p for p in f[1]] for f in frames], dtype=float
    )
    positions = np.zeros((len(frames), size, 3))
    confidence = np.zeros((len(frames), size))
    positions[:, rows] = np.nan_to_num(listed)
    confidence[:, rows] = np.where(np.isnan(listed[..., 0]), 0.0, [f[2] for f in frames])
    for array in (times, positions, confidence):
        array.setflags(write=False)  # frames are views: a consumer cannot corrupt a loop
    return PositionsRecording(path, name, times, positions, confidence)


def read_jtext(path: str | os.PathLike[str]) -> PositionsRecording:
    """The positions of an original JText recording, as ``generic`` (SL joint) frames.

    Frame lines start with a digit (minute-clock milliseconds; a decrease is a wrap),
    joint lines with a space (``NAME px py pz ...``, common joint names, spec 4.1);
    unknown joint names and other lines are ignored, as the original does.
    """
    from rinions.files.bvh_names import COMMON_TO_SL
    from rinions.motion.jointsets import get_joint_set

    path = os.fspath(path)
    try:
        with open(path, encoding="ascii", errors="replace") as f:
            lines = f.read().splitlines()
    except OSError as exc:
        raise MotionFileError(str(path), None, f"cannot read: {exc.strerror}") from exc
    if not lines or lines[0].strip() != JTEXT_MAGIC:
        raise MotionFileError(path, 1, f"a JText file starts with {JTEXT_MAGIC}")
    generic = get_joint_set("generic")
    rows = {name: generic.index(sl) for name, sl in COMMON_TO_SL.items() if sl in generic.names}
    stamps: list[int] = []
    frames: list[dict[int, list[float]]] = []
    for number, line in enumerate(lines[1:], start=2):
        if line[:1].isdigit():
            try:
                stamps.append(int(line.split()[0]))
            except ValueError:
                raise MotionFileError(path, number, f"bad time stamp {line.split()[0]!r}") from None
            frames.append({})
        elif line[:1] == " " and line.strip():
            fields = line.split()
            if not frames:
                raise MotionFileError(path, number, "a joint line before the first time stamp")
            if fields[0] not in rows:
                continue
            try:
                point = [float(v) for v in fields[1:4]]
            except ValueError:
                raise MotionFileError(path, number, f"{line.strip()!r}: not numbers") from None
            if len(point) != 3 or not all(math.isfinite(v) for v in point):
                raise MotionFileError(path, number, f"{fields[0]} needs px py pz")
            frames[-1][rows[fields[0]]] = point
    if not frames:
        raise MotionFileError(path, len(lines), "the file holds no frames")
    ms = np.array(stamps, dtype=np.int64)
    wraps = np.concatenate(([0], np.cumsum(np.diff(ms) < 0)))
    times = (ms + MINUTE_MS * wraps - ms[0]) / 1000.0
    positions = np.zeros((len(frames), len(generic), 3))
    confidence = np.zeros((len(frames), len(generic)))
    for i, joints in enumerate(frames):
        if joints:
            index = list(joints)
            positions[i, index] = list(joints.values())
            confidence[i, index] = 1.0
    for array in (times, positions, confidence):
        array.setflags(write=False)
    return PositionsRecording(path, generic.name, times, positions, confidence)


class PositionsWriter:
    """Record SensorFrames (positions only) into a positions file, one flushed line each."""

    def __init__(self, path: str | os.PathLike[str], joint_set: str) -> None:
        from rinions.motion.jointsets import get_joint_set

        self.joint_set = get_joint_set(joint_set)
        self.path = os.fspath(path)
        self._file: IO[str] | None = open(  # noqa: SIM115 (kept open until close)
            self.path, "w", encoding="utf-8", newline="\n"
        )
        header = {"format": FORMAT, "version": VERSION, "joint_set": self.joint_set.name,
                  "joints": list(self.joint_set.names)}  # fmt: skip
        self._write(header)

    def _write(self, obj: dict) -> None:
        if self._file is None:
            raise ValueError("PositionsWriter is closed")
        self._file.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self._file.flush()

    def add(self, frame: SensorFrame) -> None:
        """Append one frame (frames of another joint set or without positions are refused)."""
        if frame.joint_set != self.joint_set.name or frame.positions is None:
            raise ValueError(
                f"frame of joint set {frame.joint_set!r} in a {self.joint_set.name} file"
            )
        conf = np.ones(len(self.joint_set)) if frame.confidence is None else frame.confidence
        seen = conf > 0
        points = np.round(np.asarray(frame.positions, dtype=float), 6).tolist()
        self._write({
            "t": round(float(frame.timestamp), 6),
            "positions": [p if s else None for p, s in zip(points, seen)],
            "confidence": np.round(np.clip(conf, 0.0, 1.0), 4).tolist(),
        })  # fmt: skip

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> PositionsWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
