"""Fake ``pykinect.nui``: ``Runtime`` whose skeleton engine replays ``pykinect.nui._fake``.

The structures keep the real ctypes layouts and field names (``SkeletonFrame.liTimeStamp``,
``SkeletonData.eTrackingState`` ... ``eSkeletonPositionTrackingState``), metres.
"""

import ctypes

from pykinect.nui import _fake

NUI_SKELETON_COUNT = 6
NUI_SKELETON_POSITION_COUNT = 20


class _Enumeration(ctypes.c_int):
    def __eq__(self, other):
        return int(self.value) == int(getattr(other, "value", other))

    def __hash__(self):
        return hash(int(self.value))


class SkeletonTrackingState(_Enumeration):
    pass


SkeletonTrackingState.NOT_TRACKED = SkeletonTrackingState(0)
SkeletonTrackingState.POSITION_ONLY = SkeletonTrackingState(1)
SkeletonTrackingState.TRACKED = SkeletonTrackingState(2)


class JointTrackingState(_Enumeration):
    pass


JointTrackingState.NOT_TRACKED = JointTrackingState(0)
JointTrackingState.INFERRED = JointTrackingState(1)
JointTrackingState.TRACKED = JointTrackingState(2)


class Vector(ctypes.Structure):
    _fields_ = [("x", ctypes.c_float), ("y", ctypes.c_float), ("z", ctypes.c_float),
                ("w", ctypes.c_float)]  # fmt: skip


class SkeletonData(ctypes.Structure):
    _fields_ = [
        ("eTrackingState", SkeletonTrackingState),
        ("dwTrackingID", ctypes.c_uint32),
        ("dwEnrollmentIndex", ctypes.c_uint32),
        ("dwUserIndex", ctypes.c_uint32),
        ("Position", Vector),
        ("SkeletonPositions", Vector * NUI_SKELETON_POSITION_COUNT),
        ("eSkeletonPositionTrackingState", JointTrackingState * NUI_SKELETON_POSITION_COUNT),
        ("Quality", ctypes.c_int),
    ]


class SkeletonFrame(ctypes.Structure):
    _pack_ = 16
    _fields_ = [
        ("liTimeStamp", ctypes.c_longlong),
        ("dwFrameNumber", ctypes.c_uint32),
        ("Quality", ctypes.c_int),
        ("vFloorClipPlane", Vector),
        ("vNormalToGravity", Vector),
        ("SkeletonData", SkeletonData * NUI_SKELETON_COUNT),
    ]


class SkeletonEngine:
    def __init__(self, runtime):
        self.runtime = runtime
        self._enabled = False
        self._index = 0

    @property
    def enabled(self):
        return self._enabled

    @enabled.setter
    def enabled(self, value):
        _fake.STATE.calls.append(("skeleton_engine.enabled", bool(value)))
        self._enabled = bool(value)

    def get_next_frame(self, timeout=-1):
        scene = _fake.STATE.scene
        frame = SkeletonFrame()
        frame.liTimeStamp = self._index * 33
        frame.dwFrameNumber = self._index
        bodies = scene[self._index] if self._index < len(scene) else {}
        for slot, (tracking_id, positions, states) in bodies.items():
            data = frame.SkeletonData[slot]
            data.eTrackingState = 2
            data.dwTrackingID = tracking_id
            data.Position.x, data.Position.y, data.Position.z = positions[0]
            for j in range(NUI_SKELETON_POSITION_COUNT):
                p = data.SkeletonPositions[j]
                p.x, p.y, p.z, p.w = (*positions[j], 1.0)
                data.eSkeletonPositionTrackingState[j] = int(states[j])
        self._index += 1
        return frame


class Runtime:
    def __init__(self, nui_init_flags=0, index=0):
        if not _fake.STATE.sensor_present:
            raise OSError("Unable to create Kinect runtime")
        _fake.STATE.calls.append(("Runtime", index))
        self.skeleton_engine = SkeletonEngine(self)

    def close(self):
        _fake.STATE.calls.append(("close",))
