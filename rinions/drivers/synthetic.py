"""Procedural motion as sensor input: the whole solver pipeline runs with nothing attached.

One loop of a clip from :func:`rinions.motion.ground_truth.procedural_motion` (idle breathing,
waving, walking in place, crouching, turning) is computed once, vectorised: forward kinematics on
the SL skeleton, then :meth:`JointSet.from_sl` into the chosen joint set's own coordinates
and units, as if a sensor 2.5 m in front of the avatar had measured it. Frames are then
read-only views into that loop (no per-frame computation or allocation).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from rinions.drivers.base import SYNTHETIC, Driver
from rinions.drivers.options import Option, boolean, positive_number
from rinions.errors import DriverError, DriverOptionError
from rinions.frame import SensorFrame

#: Where the simulated sensor sees the avatar: SL-frame shift of every joint (metres).
SENSOR_VIEW_OFFSET = np.array([-2.5, 0.0, -0.8])


class SyntheticDriver(Driver):
    """Endless (or ``seconds`` long) procedural motion in any joint set."""

    name = "synthetic"
    kind = SYNTHETIC
    options = {
        "motion": Option("idle, waving, walking, crouching or turning", "idle"),
        "joint_set": Option("joint set of the produced positions", "nite2"),
        "fps": Option("frames per second", 30.0, positive_number),
        "seconds": Option("stop after this many seconds (default: never)",
                          parse=positive_number),
        "pace": Option("real-time pacing (off for tests and benchmarks)", True, boolean),
        "mirror": Option("produce input for a solver in mirror mode", True, boolean),
    }  # fmt: skip

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        from rinions.motion import ground_truth as motions

        self.motion = str(self.config["motion"])
        if self.motion not in motions.MOTION_KINDS:
            raise DriverOptionError(
                f"driver 'synthetic': option motion={self.motion!r} is unknown; choose one of "
                f"{', '.join(motions.MOTION_KINDS)}"
            )
        self.joint_set_name = str(self.config["joint_set"])
        self.fps = float(self.config["fps"])
        self.seconds: float | None = self.config.get("seconds")
        self.pace = bool(self.config["pace"])
        self.mirror = bool(self.config["mirror"])
        self._loop: tuple[np.ndarray, ...] | None = None

    def open(self) -> None:
        from rinions.motion import ground_truth as motions
        from rinions.motion import skeleton
        from rinions.motion.jointsets import get_joint_set

        try:
            joint_set = get_joint_set(self.joint_set_name)
        except Exception as exc:
            raise DriverError(str(exc)) from exc
        count = max(1, int(round(motions.PERIODS[self.motion] * self.fps)))
        t = np.arange(count) / self.fps
        local, root = motions.procedural_motion(self.motion, t)
        world_pos, world_rot = skeleton.forward_kinematics(local, root)
        positions = joint_set.from_sl(world_pos + SENSOR_VIEW_OFFSET, mirror=self.mirror)
        confidence = np.ones(positions.shape[:-1])
        arrays = [positions, confidence]
        if joint_set.orientations:
            arrays.append(joint_set.orientations_from_sl(world_rot, mirror=self.mirror))
        for a in arrays:
            a.setflags(write=False)
        self._loop = tuple(arrays)
        self._opened = True

    def frames(self) -> Iterator[SensorFrame]:
        if self._loop is None:
            raise DriverError("SyntheticDriver.frames() before open()")
        positions, confidence, *orient = self._loop
        orientations = orient[0] if orient else None
        count = len(positions)
        total = None if self.seconds is None else int(round(self.seconds * self.fps))
        start = time.monotonic()
        i = 0
        while self._opened and (total is None or i < total):
            k = i % count
            timestamp = i / self.fps
            if self.pace:
                delay = start + timestamp - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            yield SensorFrame(
                timestamp, self.joint_set_name, positions[k], confidence[k],
                None if orientations is None else orientations[k],
                None if orientations is None else confidence[k],
                user_id=1,
            )  # fmt: skip
            i += 1

    def close(self) -> None:
        self._opened = False
