"""An example Rinions input-driver plugin: the SL rest pose with slowly swinging arms."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np

from rinions.drivers.base import SYNTHETIC, Driver
from rinions.frame import SensorFrame
from rinions.motion.jointsets import get_joint_set
from rinions.motion.skeleton import SL_SKELETON


class ExampleDriver(Driver):
    """Arms swing up and down once every two seconds."""

    name = "example"
    kind = SYNTHETIC
    options = {"fps": "frames per second (default 30)", "frames": "stop after this many"}

    def open(self) -> None:
        names = get_joint_set("generic").names
        rest = SL_SKELETON.rest_positions
        self._rest = np.array([rest[SL_SKELETON.index(n)] for n in names])
        self._arms = [
            (names.index(f"mElbow{side}"), names.index(f"mShoulder{side}"))
            for side in ("Left", "Right")
        ]
        self._wrists = [names.index(f"mWrist{side}") for side in ("Left", "Right")]
        self._opened = True

    def frames(self) -> Iterator[SensorFrame]:
        fps = float(self.config.get("fps", 30))
        count = self.config.get("frames")
        i = 0
        while self._opened and (count is None or i < int(count)):
            t = i / fps
            lift = 0.6 * math.sin(math.pi * t)
            positions = self._rest.copy()
            for (elbow, shoulder), wrist in zip(self._arms, self._wrists):
                for joint in (elbow, wrist):
                    arm = positions[joint] - positions[shoulder]
                    positions[joint] = positions[shoulder] + [
                        arm[0], arm[1] * math.cos(lift), abs(arm[1]) * math.sin(lift)
                    ]
            yield SensorFrame(t, "generic", positions, np.ones(len(positions)))
            i += 1
            if count is None:
                time.sleep(1.0 / fps)

    def close(self) -> None:
        self._opened = False
