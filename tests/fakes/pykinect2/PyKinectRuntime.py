"""Fake ``pykinect2.PyKinectRuntime``: body frames replayed from ``pykinect2._fake``."""

import ctypes

import numpy

from pykinect2 import PyKinectV2, _fake
from pykinect2.PyKinectV2 import *  # noqa: F403  (the real module re-exports it too)

KINECT_MAX_BODY_COUNT = 6


class KinectBody:
    def __init__(self, body=None):
        self.is_restricted = False
        self.tracking_id = -1
        self.is_tracked = body is not None
        if body is None:
            return
        self.tracking_id = body.tracking_id
        n = PyKinectV2.JointType_Count
        joints = (PyKinectV2._Joint * n)()
        orients = (PyKinectV2._JointOrientation * n)()
        states = body.states if body.states is not None else [PyKinectV2.TrackingState_Tracked] * n
        for j in range(n):
            joints[j].JointType = j
            joints[j].Position.x, joints[j].Position.y, joints[j].Position.z = body.positions[j]
            joints[j].TrackingState = int(states[j])
            q = (0.0, 0.0, 0.0, 1.0) if body.orientations is None else body.orientations[j]
            orients[j].JointType = j
            o = orients[j].Orientation
            o.x, o.y, o.z, o.w = q
        self.joints = ctypes.cast(joints, ctypes.POINTER(PyKinectV2._Joint))
        self.joint_orientations = ctypes.cast(orients, ctypes.POINTER(PyKinectV2._JointOrientation))
        self._keep = (joints, orients)


class KinectBodyFrameData:
    def __init__(self, bodies, relative_time):
        self.floor_clip_plane = None
        self.relative_time = relative_time  # 100 ns ticks
        self.bodies = numpy.ndarray((KINECT_MAX_BODY_COUNT,), dtype=object)
        for i in range(KINECT_MAX_BODY_COUNT):
            self.bodies[i] = KinectBody(bodies.get(i))

    def copy(self):
        return self


class PyKinectRuntime:
    def __init__(self, frame_source_types):
        if not _fake.STATE.sensor_present:
            raise OSError("[WinError -2147221164] Class not registered")
        _fake.STATE.calls.append(("PyKinectRuntime", frame_source_types))
        self.frame_source_types = frame_source_types
        self.max_body_count = KINECT_MAX_BODY_COUNT
        self._index = 0
        self._sensor = object()

    def has_new_body_frame(self):
        return self._index < len(_fake.STATE.scene)

    def get_last_body_frame(self):
        if self._index >= len(_fake.STATE.scene):
            return None
        bodies = _fake.STATE.scene[self._index]
        frame = KinectBodyFrameData(bodies, self._index * 333333)
        self._index += 1
        return frame

    def close(self):
        if self._sensor is not None:
            _fake.STATE.calls.append(("close",))
        self._sensor = None
