"""Motion files as input: BVH of any skeleton, positions files, and the bundled demo.

The type is read from the file itself: ``HIERARCHY`` starts a BVH (rotations: frames carry
a finished :class:`PoseFrame` retargeted onto the SL avatar, :mod:`rinions.files.bvh`), a JSON
header starts a positions file and ``NI_JOINTS_TEXT_FILE`` an original JText recording
(joint positions for the solver, :mod:`rinions.files.positions`). Everything is decoded
once at :meth:`FileDriver.open` (vectorised over all frames); playback then only indexes.
Options follow the original's file player (spec 6.7): loop, speed, start/end, mirror,
plus real-time pacing.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterator
from importlib import resources
from typing import Any

import numpy as np

from rinions.drivers.base import FILE, SYNTHETIC, Driver, require_option
from rinions.drivers.options import (
    Option,
    boolean,
    choice,
    existing_file,
    non_negative_number,
    positive_number,
)
from rinions.errors import DriverError, DriverOptionError, MotionFileError
from rinions.files.bvh_names import SCHEMES as BVH_SCHEMES
from rinions.formats import JOINT, SEGMENT_NAMES
from rinions.frame import PoseFrame, SensorFrame

log = logging.getLogger(__name__)

POSE_JOINT_SET = "generic"  #: joint_set of frames that carry a PoseFrame (SL joints)
DEMO_MOTION = "demo_motion.bvh"
MAX_LAG = 0.5  #: seconds behind schedule after which pacing restarts instead of bursting


def detect_type(path: str) -> str:
    """'bvh', 'positions' or 'jtext' from the first bytes; MotionFileError otherwise."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError as exc:
        raise MotionFileError(path, None, f"cannot read: {exc.strerror}") from exc
    text = head.decode("utf-8", errors="replace").lstrip("\ufeff \t\r\n")
    if not text:
        raise MotionFileError(path, 1, "empty file")
    if text.upper().startswith("HIERARCHY"):
        return "bvh"
    if text.startswith("{"):
        return "positions"
    if text.startswith("NI_JOINTS_TEXT_FILE"):
        return "jtext"
    raise MotionFileError(
        path, 1, "not a BVH (HIERARCHY ...), positions file ({...}) nor JText recording"
    )


def _mirror_permutation() -> np.ndarray:
    from rinions.motion.jointsets import mirror_name

    return np.array([JOINT[mirror_name(n)] for n in SEGMENT_NAMES], dtype=np.intp)


class FileDriver(Driver):
    """Play a BVH or positions file."""

    name = "file"
    kind = FILE
    options = {
        "path": Option("the motion file (BVH, positions file or the original's JText)",
                       parse=existing_file),
        "loop": Option("start again at the end (rinions run loops unless loop=false; played "
                       "once, the file's end is reported)", False, boolean),
        "speed": Option("time scale, 2 = twice as fast", 1.0, positive_number),
        "start": Option("first second of the file to play", 0.0, non_negative_number),
        "end": Option("second of the file where playback stops or loops (default: its end)",
                      parse=positive_number),
        "mirror": Option("play rotation files mirrored: left <-> right", False, boolean),
        "name_map": Option("BVH joint-name map file in bvh_joint_name.txt syntax",
                           parse=existing_file),
        "scheme": Option("BVH naming scheme (default: detected from the names)",
                         parse=choice(*BVH_SCHEMES)),
        "ignore_unknown": Option("skip BVH joints no map knows instead of failing", False,
                                 boolean),
        "scale": Option("metres per BVH unit for the hip translation (0.0254: inches)", 0.0254,
                        positive_number),
        "keep_reference": Option("also play BVH frame 0, which SL treats as reference", False,
                                 boolean),
        "pace": Option("real-time pacing by the frame times", True, boolean),
    }  # fmt: skip

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self.speed = float(self.config["speed"])
        self.loop = bool(self.config["loop"])
        self.pace = bool(self.config["pace"])
        self.start = float(self.config["start"])
        self.end: float | None = self.config.get("end")
        if self.end is not None and self.end <= self.start:
            raise DriverOptionError(
                f"driver 'file': option end={self.end:g} must be after start={self.start:g}"
            )
        self.type = ""
        self._times = np.zeros(0)
        self._period = 0.0
        self._make_frame: Any = None

    @property
    def period(self) -> float:
        """Seconds one pass of the opened file lasts (a looping run repeats at this period)."""
        return self._period

    def _path(self) -> str:
        return os.fspath(require_option(self, "path"))

    def open(self) -> None:
        path = self._path()
        self.type = detect_type(path)
        opener = {"bvh": self._open_bvh, "positions": self._open_positions,
                  "jtext": self._open_positions}[self.type]  # fmt: skip
        times = opener(path)
        keep = (times >= self.start - 1e-9) & (
            times < (np.inf if self.end is None else self.end) - 1e-9
        )
        self._index = np.flatnonzero(keep)
        if self._index.size == 0:
            until = "its end" if self.end is None else f"{self.end:g} s"
            raise DriverError(
                f"{path}: no frames between {self.start:g} s and {until} "
                f"(the file lasts {float(times[-1]) if times.size else 0.0:g} s): "
                "lower the option start (or end)"
            )
        self._times = (times[self._index] - times[self._index[0]]) / self.speed
        step = np.median(np.diff(self._times)) if self._index.size > 1 else 1.0 / 30.0
        self._period = float(self._times[-1] + step)
        self._opened = True

    def _open_bvh(self, path: str) -> np.ndarray:
        from rinions.files import bvh, bvh_names

        name_map = self.config.get("name_map")
        user_map = bvh_names.read_map_file(name_map) if name_map else None
        motion = bvh.read_sl_motion(
            path, scheme=self.config.get("scheme"), user_map=user_map,
            ignore_unknown=self.config["ignore_unknown"], scale=self.config["scale"],
        )  # fmt: skip
        rotations, root = motion.rotations, motion.root_positions
        if self.config["mirror"]:
            perm = _mirror_permutation()
            rotations = rotations[:, perm] * np.array([-1.0, 1.0, -1.0, 1.0])
            root = root * np.array([1.0, -1.0, 1.0])
        first = 0 if (motion.frame_count == 1 or self.config["keep_reference"]) else 1
        rotations, root = rotations[first:], root[first:]
        flags = motion.flags()
        pelvis = JOINT["mPelvis"]

        def make(i: int, timestamp: float) -> SensorFrame:
            pose = PoseFrame(rotations[i].copy(), np.zeros((len(flags), 3)), flags.copy(),
                             timestamp)  # fmt: skip
            pose.positions[pelvis] = root[i]
            return SensorFrame(timestamp, POSE_JOINT_SET, pose=pose)

        self._make_frame = make
        return np.arange(len(rotations)) * motion.frame_time

    def _open_positions(self, path: str) -> np.ndarray:
        from rinions.files.positions import read_jtext, read_positions

        recording = (read_jtext if self.type == "jtext" else read_positions)(path)
        if self.config.get("mirror"):
            log.warning("%s: positions files are mirrored by the solver's mirror setting", path)

        def make(i: int, timestamp: float) -> SensorFrame:
            return recording.frame(i, timestamp)

        self._make_frame = make
        return recording.times

    def frames(self) -> Iterator[SensorFrame]:
        if not self._opened:
            raise DriverError("FileDriver.frames() before open()")
        origin = time.monotonic()
        cycle = 0
        while self._opened:
            for k, t in zip(self._index, self._times):
                timestamp = cycle * self._period + float(t)
                if self.pace:
                    delay = origin + timestamp - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    elif delay < -MAX_LAG:
                        origin -= delay  # fell behind (paused consumer): no burst
                yield self._make_frame(int(k), timestamp)
                if not self._opened:
                    return
            if not self.loop:
                log.warning("%s: played once to its end (%.1f s of motion); the driver option "
                            "loop=true repeats it", self._path(), self._period)  # fmt: skip
                return
            cycle += 1

    def close(self) -> None:
        self._opened = False


def demo_motion_path() -> str:
    """The bundled demo motion (made by ``tools/make_demo_motion.py``)."""
    return str(resources.files("rinions.files") / "data" / DEMO_MOTION)


class DemoDriver(FileDriver):
    """The bundled demo motion, looped: motion with nothing attached."""

    name = "demo"
    kind = SYNTHETIC
    options = {k: v for k, v in FileDriver.options.items() if k != "path"}
    options["loop"] = Option("start again at the end", True, boolean)

    @classmethod
    def availability(cls) -> tuple[bool, str]:
        if os.path.isfile(demo_motion_path()):
            return True, ""
        return False, f"the bundled demo motion {demo_motion_path()} is missing"

    def _path(self) -> str:
        return demo_motion_path()
