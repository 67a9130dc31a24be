"""Scene script of the fake Kinect v2 runtime (not part of the real package).

A scene is a list of body frames; each maps a body slot (0..5) to a ``Body`` with a
tracking id, 25 joint positions in camera space (metres) and per-joint tracking states.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Body:
    tracking_id: int
    positions: np.ndarray  #: (25, 3) metres, JointType order
    states: np.ndarray | None = None  #: (25,) TrackingState_*, default Tracked
    orientations: np.ndarray | None = None  #: (25, 4) x y z w


@dataclass
class FakeState:
    scene: list = field(default_factory=list)
    sensor_present: bool = True
    calls: list = field(default_factory=list)


STATE = FakeState()


def reset(scene=None, sensor_present=True):
    global STATE
    STATE = FakeState(scene=list(scene or []), sensor_present=sensor_present)
    return STATE
