"""Fake ``openni._nite2``: the NiTE2 enums and ctypes structures with the real field names."""

import ctypes

from openni.utils import CEnum

NITE_JOINT_COUNT = 15


class NiteJointType(CEnum):
    _names_ = {
        "NITE_JOINT_HEAD": 0, "NITE_JOINT_NECK": 1,
        "NITE_JOINT_LEFT_SHOULDER": 2, "NITE_JOINT_RIGHT_SHOULDER": 3,
        "NITE_JOINT_LEFT_ELBOW": 4, "NITE_JOINT_RIGHT_ELBOW": 5,
        "NITE_JOINT_LEFT_HAND": 6, "NITE_JOINT_RIGHT_HAND": 7,
        "NITE_JOINT_TORSO": 8, "NITE_JOINT_LEFT_HIP": 9, "NITE_JOINT_RIGHT_HIP": 10,
        "NITE_JOINT_LEFT_KNEE": 11, "NITE_JOINT_RIGHT_KNEE": 12,
        "NITE_JOINT_LEFT_FOOT": 13, "NITE_JOINT_RIGHT_FOOT": 14,
    }  # fmt: skip


class NiteSkeletonState(CEnum):
    _names_ = {
        "NITE_SKELETON_NONE": 0, "NITE_SKELETON_CALIBRATING": 1, "NITE_SKELETON_TRACKED": 2,
        "NITE_SKELETON_CALIBRATION_ERROR_NOT_IN_POSE": 3,
        "NITE_SKELETON_CALIBRATION_ERROR_HANDS": 4, "NITE_SKELETON_CALIBRATION_ERROR_HEAD": 5,
        "NITE_SKELETON_CALIBRATION_ERROR_LEGS": 6, "NITE_SKELETON_CALIBRATION_ERROR_TORSO": 7,
    }  # fmt: skip


class NiteUserState(CEnum):
    _names_ = {"NITE_USER_STATE_VISIBLE": 1, "NITE_USER_STATE_NEW": 3, "NITE_USER_STATE_LOST": 4}


NiteUserId = ctypes.c_short


class NitePoint3f(ctypes.Structure):
    _fields_ = [("x", ctypes.c_float), ("y", ctypes.c_float), ("z", ctypes.c_float)]


class NiteQuaternion(ctypes.Structure):
    _fields_ = [
        ("x", ctypes.c_float), ("y", ctypes.c_float), ("z", ctypes.c_float),
        ("w", ctypes.c_float),
    ]  # fmt: skip


class NiteSkeletonJoint(ctypes.Structure):
    _fields_ = [
        ("jointType", NiteJointType),
        ("position", NitePoint3f),
        ("positionConfidence", ctypes.c_float),
        ("orientation", NiteQuaternion),
        ("orientationConfidence", ctypes.c_float),
    ]


class NiteBoundingBox(ctypes.Structure):
    _fields_ = [("min", NitePoint3f), ("max", NitePoint3f)]


class NiteSkeleton(ctypes.Structure):
    _fields_ = [
        ("joints", NiteSkeletonJoint * NITE_JOINT_COUNT),
        ("state", NiteSkeletonState),
        ("internalState", ctypes.c_int),
    ]


class NiteUserData(ctypes.Structure):
    _fields_ = [
        ("id", NiteUserId),
        ("boundingBox", NiteBoundingBox),
        ("centerOfMass", NitePoint3f),
        ("state", ctypes.c_int),
        ("skeleton", NiteSkeleton),
    ]
