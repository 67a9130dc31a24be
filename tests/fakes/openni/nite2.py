"""Fake ``openni.nite2``: ``UserTracker`` replaying the scene of ``openni._fake``."""

import os
import sys

import numpy as np

from openni import _fake, openni2
from openni import _nite2 as c_api
from openni._nite2 import NiteJointType as JointType
from openni._nite2 import NiteSkeletonState as SkeletonState
from openni._nite2 import NiteUserState as UserState
from openni.utils import InitializationError

__all__ = ["JointType", "SkeletonState", "UserState", "UserTracker", "initialize", "unload"]

_default_dll_directories = [os.environ["NITE2_REDIST"]] if "NITE2_REDIST" in os.environ else []
_default_dll_directories.append(".")
_dll_name = "NiTE2.dll" if sys.platform == "win32" else "libNiTE2.so"
_initialized = False


def initialize(dll_directories=_default_dll_directories):
    global _initialized
    if _initialized:
        return
    if isinstance(dll_directories, str):
        dll_directories = [dll_directories]
    if not openni2.is_initialized():
        openni2.initialize()
    _fake.record("nite2.initialize", list(dll_directories))
    if not _fake.STATE.libraries_present:
        raise InitializationError(
            "NiTE2 could not be loaded:\n    ./libNiTE2.so: file does not exist"
        )
    _initialized = True


def is_initialized():
    return _initialized


def unload():
    global _initialized
    if _initialized:
        _fake.record("nite2.unload")
    _initialized = False


class Skeleton:
    __slots__ = ["_skeleton"]

    def __init__(self, skeleton):
        self._skeleton = skeleton

    @property
    def joints(self):
        return self._skeleton.joints

    @property
    def state(self):
        return self._skeleton.state

    def get_joint(self, jointtype):
        return self.joints[jointtype]


class UserData:
    __slots__ = ["_userdata"]

    def __init__(self, userdata):
        self._userdata = userdata

    id = property(lambda self: self._userdata.id)
    state = property(lambda self: self._userdata.state)
    centerOfMass = property(lambda self: self._userdata.centerOfMass)
    boundingBox = property(lambda self: self._userdata.boundingBox)
    skeleton = property(lambda self: Skeleton(self._userdata.skeleton))

    def is_new(self):
        return self.state == UserState.NITE_USER_STATE_NEW

    def is_visible(self):
        return self.state == UserState.NITE_USER_STATE_VISIBLE

    def is_lost(self):
        return self.state == UserState.NITE_USER_STATE_LOST


class UserTrackerFrame:
    def __init__(self, users, timestamp, frame_index):
        self.users = users
        self.users_by_id = {u.id: u for u in users}
        self.timestamp = timestamp  # microseconds
        self.frameIndex = frame_index
        self.userCount = len(users)


class UserTracker:
    def __init__(self, device):
        if not _initialized:
            raise InitializationError("NiTE2 is not initialized")
        self.device = device
        self._index = 0
        self._skeleton_state: dict[int, int] = {}  # id -> NiteSkeletonState value
        self._previous: dict[int, _fake.UserPose] = {}
        self._smoothing = 0.0
        _fake.record("UserTracker", device.uri if device else None)

    @classmethod
    def open_any(cls):
        return cls(None)

    def close(self):
        _fake.record("UserTracker.close")

    def set_skeleton_smoothing_factor(self, factor):
        _fake.record("set_skeleton_smoothing_factor", factor)
        self._smoothing = factor

    def get_skeleton_smoothing_factor(self):
        return self._smoothing

    def start_skeleton_tracking(self, userid):
        _fake.record("start_skeleton_tracking", userid)
        if self._skeleton_state.get(userid, 0) == SkeletonState.NITE_SKELETON_NONE:
            self._skeleton_state[userid] = int(SkeletonState.NITE_SKELETON_CALIBRATING)

    def stop_skeleton_tracking(self, userid):
        self._skeleton_state[userid] = int(SkeletonState.NITE_SKELETON_NONE)

    def read_frame(self):
        scene = _fake.STATE.scene
        current = scene[self._index] if self._index < len(scene) else {}
        users = []
        for uid, pose in current.items():
            new = uid not in self._previous
            if new:
                self._skeleton_state[uid] = int(SkeletonState.NITE_SKELETON_NONE)
            elif self._skeleton_state[uid] == SkeletonState.NITE_SKELETON_CALIBRATING:
                self._skeleton_state[uid] = int(SkeletonState.NITE_SKELETON_TRACKED)
            state = UserState.NITE_USER_STATE_NEW if new else UserState.NITE_USER_STATE_VISIBLE
            users.append(self._user(uid, pose, int(state)))
        for uid, pose in self._previous.items():
            if uid not in current:  # reported once as lost, skeleton gone
                self._skeleton_state[uid] = int(SkeletonState.NITE_SKELETON_NONE)
                users.append(self._user(uid, pose, int(UserState.NITE_USER_STATE_LOST)))
        self._previous = dict(current)
        frame = UserTrackerFrame(users, self._index * _fake.STATE.frame_period_us, self._index)
        self._index += 1
        return frame

    def _user(self, uid, pose, state):
        data = c_api.NiteUserData()
        data.id = uid
        data.state = state
        skeleton_state = self._skeleton_state[uid]
        data.skeleton.state = skeleton_state
        positions = np.asarray(pose.positions, dtype=float)
        orient = pose.orientations
        if self.device is not None and not getattr(self.device, "mirroring", True):
            positions, orient = _unmirrored(positions, orient)
        tracked = skeleton_state == SkeletonState.NITE_SKELETON_TRACKED
        conf = np.ones(15) if pose.confidence is None else np.asarray(pose.confidence, float)
        for k in range(c_api.NITE_JOINT_COUNT):
            joint = data.skeleton.joints[k]
            joint.jointType = k
            if tracked:  # NiTE fills joints only for tracked skeletons
                joint.position.x, joint.position.y, joint.position.z = positions[k]
                joint.positionConfidence = conf[k]
                q = (0.0, 0.0, 0.0, 1.0) if orient is None else orient[k]
                joint.orientation.x, joint.orientation.y, joint.orientation.z = q[:3]
                joint.orientation.w = q[3]
                joint.orientationConfidence = conf[k]
        com = positions.mean(axis=0)
        data.centerOfMass.x, data.centerOfMass.y, data.centerOfMass.z = com
        return UserData(data)


def _unmirrored(positions, orientations):
    """What the fake reports with the depth mirroring off (spec 10.3 leaves NiTE open).

    The model: the scene is NiTE's default mirrored output; with mirroring off x is negated
    (a reflection in the sensor's y-z plane) and the joints keep their anatomical labels
    (NiTE's LEFT_HAND stays the user's left hand), as the rinions nite2 tables assume.
    """
    positions = positions * np.array([-1.0, 1.0, 1.0])
    if orientations is not None:  # the same reflection of a rotation: (x, -y, -z, w)
        orientations = np.asarray(orientations, dtype=float) * np.array([1.0, -1.0, -1.0, 1.0])
    return positions, orientations
