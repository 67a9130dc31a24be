"""Scene of the fake Kinect v1 runtime: frames of {slot: (tracking id, (20, 3) m, states)}."""

from __future__ import annotations

from dataclasses import dataclass, field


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
