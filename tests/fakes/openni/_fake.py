"""Scene script and call log of the fake OpenNI2/NiTE2 (not part of the real package).

A scene is a list of SDK frames; each frame maps a NiTE user id to that user's 15 joint
positions (millimetres, NiTE real-world coordinates) and optional confidences. The fake user
tracker turns it into NiTE semantics: a user is NEW in its first frame, VISIBLE after, and
reported once as LOST in the frame after it disappears; its skeleton stays NONE until
``start_skeleton_tracking(id)``, is CALIBRATING for one frame, then TRACKED.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class UserPose:
    positions: np.ndarray  #: (15, 3) mm, NiteJointType order
    confidence: np.ndarray | None = None  #: (15,) 0..1, default 1.0
    orientations: np.ndarray | None = None  #: (15, 4) x y z w, default identity


@dataclass
class FakeState:
    scene: list = field(default_factory=list)  #: list[dict[int, UserPose]]
    libraries_present: bool = True
    frame_period_us: int = 33333
    calls: list = field(default_factory=list)  #: (name, args) in call order


STATE = FakeState()


def reset(scene=None, libraries_present=True):
    """Start a new scene and clear the call log."""
    global STATE
    STATE = FakeState(scene=list(scene or []), libraries_present=libraries_present)
    from openni import nite2, openni2

    openni2._initialized = False
    nite2._initialized = False
    return STATE


def record(name, *args):
    STATE.calls.append((name, args))


def called(name):
    return [args for n, args in STATE.calls if n == name]
