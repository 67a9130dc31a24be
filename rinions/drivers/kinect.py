"""Microsoft Kinect sensors: v2 through ``pykinect2``, v1 through ``pykinect.nui``.

Both SDKs are Windows-only, so the bindings are imported lazily and a failing import is
explained (platform, SDK, package). Kinect v2: body frames of up to six bodies, 25 joints
in camera space (metres), each joint's tracking state mapped to a confidence (tracked 1.0,
inferred 0.5, not tracked 0.0; the original ignored it, spec 9.2.5) and the SDK's joint
orientations. Kinect v1 (20 joints, no per-joint orientation) is used when ``pykinect``
imports and ``version`` allows it. The driving body is the nearest tracked one (by its
spine base depth) or a given tracking id. Spec: RINIONS_SPEC.md 3.1 (Kinect).
"""

from __future__ import annotations

import ctypes
import importlib
import importlib.util
import logging
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from rinions.drivers.base import DEVICE, Driver, UserChooser, untracked_frame
from rinions.drivers.options import Option, choice, user_choice
from rinions.errors import DriverError
from rinions.frame import SensorFrame

log = logging.getLogger(__name__)

V2_JOINT_SET = "kinect_v2"
V1_JOINT_SET = "kinect_v1"
V2_JOINTS = 25
V1_JOINTS = 20
#: TrackingState_NotTracked / _Inferred / _Tracked -> confidence.
TRACKING_CONFIDENCE = np.array([0.0, 0.5, 1.0])
#: _Joint: JointType i32, Position 3 x f32, TrackingState i32.
V2_JOINT_DTYPE = np.dtype([("JointType", "<i4"), ("Position", "<f4", 3), ("TrackingState", "<i4")])
#: _JointOrientation: JointType i32, Orientation 4 x f32 (x y z w).
V2_ORIENTATION_DTYPE = np.dtype([("JointType", "<i4"), ("Orientation", "<f4", 4)])
TICKS_PER_SECOND = 10_000_000  #: RelativeTime unit: 100 ns
POLL_SECONDS = 0.002

WINDOWS_HINT = (
    "the Kinect SDKs run on Windows only: install the Kinect for Windows SDK 2.0 "
    "(Kinect v2) or 1.8 (Kinect v1) and pip install pykinect2 (or rinions[kinect])"
)


def _find(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def _import_v2() -> tuple[Any, Any]:
    try:
        runtime = importlib.import_module("pykinect2.PyKinectRuntime")
        v2 = importlib.import_module("pykinect2.PyKinectV2")
    except Exception as exc:  # comtypes/windll missing off Windows raise various errors
        where = "" if sys.platform == "win32" else f" (this is {sys.platform})"
        raise DriverError(f"pykinect2 cannot be imported: {exc}{where}; {WINDOWS_HINT}") from exc
    return runtime, v2


class KinectDriver(Driver):
    """Kinect v2 (or v1) skeletons."""

    name = "kinect"
    kind = DEVICE
    options = {
        "version": Option("'auto' (v2, else v1), '2' or '1'", "auto", choice("auto", "1", "2")),
        "user": Option("'nearest' or the Kinect tracking id that drives the avatar", "nearest",
                       user_choice),
    }  # fmt: skip

    @classmethod
    def availability(cls) -> tuple[bool, str]:
        if _find("pykinect2"):
            return True, ""
        if _find("pykinect"):
            return True, ""
        if sys.platform != "win32":
            return False, f"not on Windows ({sys.platform}): {WINDOWS_HINT}"
        return False, f"the 'pykinect2' package is not installed: {WINDOWS_HINT}"

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self.version = str(self.config["version"])
        self._chooser = UserChooser(self.config["user"])
        self._runtime: Any = None
        self._v2: Any = None
        self._nui: Any = None
        self.joint_set = V2_JOINT_SET

    def open(self) -> None:
        if self.version in ("auto", "2") and (self.version == "2" or _find("pykinect2")):
            runtime_module, self._v2 = _import_v2()
            try:
                self._runtime = runtime_module.PyKinectRuntime(self._v2.FrameSourceTypes_Body)
            except Exception as exc:
                raise DriverError(
                    f"no Kinect v2 sensor could be opened ({exc}): connect it and check the "
                    "Kinect for Windows SDK 2.0 (KinectService) is running"
                ) from exc
            self.joint_set = V2_JOINT_SET
        else:
            self._open_v1()
        self._opened = True

    def _open_v1(self) -> None:
        try:
            self._nui = importlib.import_module("pykinect.nui")
        except Exception as exc:
            raise DriverError(
                f"pykinect (Kinect v1) cannot be imported: {exc}; {WINDOWS_HINT}"
            ) from exc
        try:
            self._runtime = self._nui.Runtime()
            self._runtime.skeleton_engine.enabled = True
        except Exception as exc:
            raise DriverError(f"no Kinect v1 sensor could be opened: {exc}") from exc
        self.joint_set = V1_JOINT_SET

    def frames(self) -> Iterator[SensorFrame]:
        if not self._opened:
            raise DriverError("KinectDriver.frames() before open()")
        if self._v2 is not None:
            yield from self._frames_v2()
        else:
            yield from self._frames_v1()

    # ------------------------------------------------------------------ v2
    def _frames_v2(self) -> Iterator[SensorFrame]:
        while self._opened:
            if not self._runtime.has_new_body_frame():
                time.sleep(POLL_SECONDS)
                continue
            body_frame = self._runtime.get_last_body_frame()
            if body_frame is None:
                continue
            timestamp = int(getattr(body_frame, "relative_time", 0) or 0) / TICKS_PER_SECOND
            bodies = {}
            for body in body_frame.bodies:
                if body is not None and body.is_tracked:
                    bodies[int(body.tracking_id)] = body
            distances = {}
            joints_of = {}
            for tid, body in bodies.items():
                joints_of[tid] = _records(body.joints, V2_JOINT_DTYPE, V2_JOINTS)
                distances[tid] = float(joints_of[tid]["Position"][0, 2])
            chosen = self._chooser.choose(distances)
            if chosen is None:
                yield untracked_frame(timestamp, V2_JOINT_SET, V2_JOINTS)
                continue
            joints = joints_of[chosen]
            state = np.clip(joints["TrackingState"], 0, 2)
            orient = _records(bodies[chosen].joint_orientations, V2_ORIENTATION_DTYPE, V2_JOINTS)
            confidence = TRACKING_CONFIDENCE[state]
            orientations = orient["Orientation"].astype(float)
            orientation_confidence = confidence.copy()
            unknown = np.linalg.norm(orientations, axis=1) < 1e-6  # leaf joints: all zero
            orientations[unknown] = (0.0, 0.0, 0.0, 1.0)
            orientation_confidence[unknown] = 0.0
            yield SensorFrame(
                timestamp, V2_JOINT_SET, joints["Position"].astype(float), confidence,
                orientations, orientation_confidence, user_id=chosen,
            )  # fmt: skip

    # ------------------------------------------------------------------ v1
    def _frames_v1(self) -> Iterator[SensorFrame]:
        tracked = _value(self._nui.SkeletonTrackingState.TRACKED)
        engine = self._runtime.skeleton_engine
        while self._opened:
            frame = engine.get_next_frame()
            timestamp = float(getattr(frame, "liTimeStamp", 0) or 0) / 1000.0  # ms
            skeletons = {
                int(s.dwTrackingID): s for s in frame.SkeletonData
                if _value(s.eTrackingState) == tracked
            }  # fmt: skip
            chosen = self._chooser.choose({k: float(s.Position.z) for k, s in skeletons.items()})
            if chosen is None:
                yield untracked_frame(timestamp, V1_JOINT_SET, V1_JOINTS)
                continue
            skeleton = skeletons[chosen]
            points = np.frombuffer(skeleton.SkeletonPositions, dtype="<f4").reshape(-1, 4)
            states = np.frombuffer(skeleton.eSkeletonPositionTrackingState, dtype="<i4")
            yield SensorFrame(
                timestamp, V1_JOINT_SET, points[:V1_JOINTS, :3].astype(float),
                TRACKING_CONFIDENCE[np.clip(states[:V1_JOINTS], 0, 2)], user_id=chosen,
            )  # fmt: skip

    def close(self) -> None:
        self._opened = False
        if self._runtime is not None:
            try:
                self._runtime.close()
            except Exception:
                log.exception("closing the Kinect runtime failed")
        self._runtime = None


def _value(enum: Any) -> int:
    """The integer of a ctypes enum instance or a plain int."""
    return int(getattr(enum, "value", enum))


def _records(pointer: Any, dtype: np.dtype, count: int) -> np.ndarray:
    """``count`` ctypes structs behind a pointer as one structured numpy view."""
    buffer = (ctypes.c_char * (dtype.itemsize * count)).from_address(
        ctypes.addressof(pointer.contents)
    )
    return np.frombuffer(buffer, dtype=dtype, count=count)
