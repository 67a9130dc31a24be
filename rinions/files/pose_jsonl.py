"""Solved motion as JSON Lines: one object per frame, the viewer's 19 joints by name.

Each line is ``{"t": seconds, "joints": {"mPelvis": [x, y, z, w], ...}, "root_position":
[x, y, z]}``: the rotations exactly as the solver hands them to the viewer (parent-relative,
or the original's root-relative form with ``frame="root"``) and the pelvis position in metres,
SL frame. For researchers and tools that want the numbers rather than an animation.
"""

from __future__ import annotations

import json
import os
from typing import IO

import numpy as np

from rinions.formats import JOINT, VIEWER_JOINT_NUMBERS, VIEWER_JOINTS
from rinions.frame import PoseFrame

_PELVIS = JOINT["mPelvis"]
DIGITS = 9  #: decimals written: far below what any sensor measures, short lines


def frame_record(frame: PoseFrame, t0: float = 0.0) -> dict:
    """The JSON object of one frame (time relative to t0)."""
    rot = np.round(frame.rotations[list(VIEWER_JOINT_NUMBERS)], DIGITS) + 0.0
    root = np.round(frame.positions[_PELVIS], DIGITS) + 0.0
    return {
        "t": round(float(frame.timestamp) - t0, DIGITS),
        "joints": {name: q for name, q in zip(VIEWER_JOINTS, rot.tolist())},
        "root_position": root.tolist(),
    }


class PoseJsonlWriter:
    """Writes frames as they come (``add``, ``close``), the first frame's time as t = 0."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.paths = [os.fspath(path)]
        self.frames_written = 0
        self._t0: float | None = None
        self._file: IO[str] | None = open(path, "w", encoding="utf-8", newline="\n")  # noqa: SIM115

    def add(self, frame: PoseFrame) -> None:
        if self._file is None:
            raise ValueError("PoseJsonlWriter is closed")
        if self._t0 is None:
            self._t0 = float(frame.timestamp)
        self._file.write(json.dumps(frame_record(frame, self._t0), separators=(",", ":")) + "\n")
        self.frames_written += 1

    def close(self) -> None:
        """Finish the file; safe to call twice."""
        if self._file is not None:
            self._file.close()
            self._file = None


def read_pose_jsonl(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a file written by ``PoseJsonlWriter``: times (F,), rotations (F, 19, 4) in
    ``VIEWER_JOINTS`` order, root positions (F, 3)."""
    times, rots, roots = [], [], []
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.strip():
                continue
            obj = json.loads(line)
            times.append(obj["t"])
            rots.append([obj["joints"][n] for n in VIEWER_JOINTS])
            roots.append(obj["root_position"])
    return (
        np.array(times, float),
        np.array(rots, float).reshape(-1, 19, 4),
        np.array(roots, float).reshape(-1, 3),
    )
