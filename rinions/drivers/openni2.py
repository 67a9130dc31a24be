"""OpenNI 2 + NiTE 2 depth sensors (Kinect v1 / Xtion / Orbbec ...) through ``openni``.

Uses the ``openni`` PyPI bindings (``from openni import openni2, nite2``). The native
libraries are found in the folders given as options, else ``OPENNI2_REDIST`` /
``NITE2_REDIST``, else the bindings' own defaults. New users get skeleton tracking started;
the driving user is the nearest tracked one (or a given NiTE user id). Positions are NiTE
real-world millimetres with NiTE's position confidence, plus NiTE's joint orientations;
frames without a tracked user are yielded with ``tracking=False`` and zero confidence.
Spec: RINIONS_SPEC.md 3.1 (OpenNI 2 + NiTE 2).
"""

from __future__ import annotations

import ctypes
import importlib
import importlib.util
import logging
import os
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from rinions.drivers.base import DEVICE, Driver, UserChooser, slot_map, untracked_frame
from rinions.drivers.options import (
    Option,
    boolean,
    existing_file,
    existing_folder,
    number_in,
    user_choice,
)
from rinions.errors import DriverError
from rinions.frame import SensorFrame

log = logging.getLogger(__name__)

JOINT_SET = "nite2"
#: NiteJointType order (NITE_JOINT_HEAD = 0 ... NITE_JOINT_RIGHT_FOOT = 14).
NITE_JOINTS = (
    "NITE_JOINT_HEAD", "NITE_JOINT_NECK", "NITE_JOINT_LEFT_SHOULDER",
    "NITE_JOINT_RIGHT_SHOULDER", "NITE_JOINT_LEFT_ELBOW", "NITE_JOINT_RIGHT_ELBOW",
    "NITE_JOINT_LEFT_HAND", "NITE_JOINT_RIGHT_HAND", "NITE_JOINT_TORSO",
    "NITE_JOINT_LEFT_HIP", "NITE_JOINT_RIGHT_HIP", "NITE_JOINT_LEFT_KNEE",
    "NITE_JOINT_RIGHT_KNEE", "NITE_JOINT_LEFT_FOOT", "NITE_JOINT_RIGHT_FOOT",
)  # fmt: skip
#: Memory layout of one NiteSkeletonJoint, so a whole skeleton is read with one view.
NITE_JOINT_DTYPE = np.dtype(
    [
        ("jointType", "<i4"),
        ("position", "<f4", 3),
        ("positionConfidence", "<f4"),
        ("orientation", "<f4", 4),
        ("orientationConfidence", "<f4"),
    ]
)
INSTALL_HINT = (
    "install OpenNI2 and NiTE2 (their Redist folders hold libOpenNI2/OpenNI2.dll and "
    "libNiTE2/NiTE2.dll) and set OPENNI2_REDIST and NITE2_REDIST to those folders, "
    "or pass the driver options openni2_redist / nite2_redist"
)
PACKAGE_HINT = (
    "the 'openni' package is not installed: pip install openni (or rinions[openni2]), "
    "and " + INSTALL_HINT
)


def _import_bindings() -> tuple[Any, Any]:
    try:
        openni2 = importlib.import_module("openni.openni2")
        nite2 = importlib.import_module("openni.nite2")
    except ImportError as exc:
        raise DriverError(f"{PACKAGE_HINT} ({exc})") from exc
    return openni2, nite2


def _folders(option: str | None, env: str, module: Any) -> list[str]:
    if option:
        return [option]
    if os.environ.get(env):
        return [os.environ[env]]
    return list(getattr(module, "_default_dll_directories", []))


def _one_line(exc: BaseException) -> str:
    """The bindings' multi-line error texts as one line."""
    return " ".join(str(exc).split())


def _library_missing(module: Any, folders: list[str]) -> str:
    """Empty if the module's native library file is in one of the folders, else why not."""
    dll = getattr(module, "_dll_name", "")
    if not dll or any(os.path.isfile(os.path.join(d, dll)) for d in folders):
        return ""
    return f"{dll} was not found in {', '.join(folders) or 'any folder'}"


class OpenNI2Driver(Driver):
    """Live OpenNI 2 device or ``.oni`` recording, skeletons from NiTE 2."""

    name = "openni2"
    kind = DEVICE
    options = {
        "openni2_redist": Option("folder holding the OpenNI2 library (default $OPENNI2_REDIST)",
                                 parse=existing_folder),
        "nite2_redist": Option("folder holding the NiTE2 library (default $NITE2_REDIST)",
                               parse=existing_folder),
        "path": Option("play this .oni recording instead of a live device (rinions run --input)",
                       parse=existing_file),
        "user": Option("'nearest' or the NiTE user id that drives the avatar", "nearest",
                       parse=user_choice),
        "smoothing": Option("NiTE skeleton smoothing factor 0..1 (0 is the original's)", 0.0,
                            number_in(0.0, 1.0)),
        "mirror": Option("the SDK's global mirror switch (on, as the original)", True, boolean),
    }  # fmt: skip

    @classmethod
    def availability(cls) -> tuple[bool, str]:
        return cls.check({})

    @classmethod
    def check(cls, options: Mapping[str, Any]) -> tuple[bool, str]:
        """The bindings importable and both native libraries found, in the folders the options
        name, else in $OPENNI2_REDIST / $NITE2_REDIST, else where the bindings look."""
        if importlib.util.find_spec("openni") is None:
            return False, PACKAGE_HINT
        try:
            openni2, nite2 = _import_bindings()
        except DriverError as exc:
            return False, str(exc)
        missing = [
            _library_missing(openni2, _folders(options.get("openni2_redist"), "OPENNI2_REDIST",
                                               openni2)),
            _library_missing(nite2, _folders(options.get("nite2_redist"), "NITE2_REDIST", nite2)),
        ]  # fmt: skip
        missing = [m for m in missing if m]
        if missing:
            return False, f"{'; '.join(missing)}: {INSTALL_HINT}"
        return True, ""

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self._chooser = UserChooser(self.config["user"])
        self.smoothing = float(self.config["smoothing"])
        self._openni2: Any = None
        self._nite2: Any = None
        self._device: Any = None
        self._tracker: Any = None
        self._depth: Any = None
        self._rows: np.ndarray | None = None
        self._size = 0

    def open(self) -> None:
        from rinions.motion.jointsets import get_joint_set

        names = get_joint_set(JOINT_SET).names
        self._rows, self._size = slot_map(names, NITE_JOINTS), len(names)
        openni2, nite2 = _import_bindings()
        self._openni2, self._nite2 = openni2, nite2
        init_error = importlib.import_module("openni.utils").InitializationError
        try:
            openni2.initialize(
                _folders(self.config.get("openni2_redist"), "OPENNI2_REDIST", openni2)
            )
        except init_error as exc:  # its text already says "OpenNI2 could not be loaded: ..."
            raise DriverError(f"{_one_line(exc)}: {INSTALL_HINT}") from exc
        recording = self.config.get("path")
        try:
            if recording:
                self._device = openni2.Device.open_file(os.fsencode(os.fspath(recording)))
            else:
                self._device = openni2.Device.open_any()
        except Exception as exc:
            self.close()
            what = f"the recording {recording}" if recording else "a depth sensor"
            raise DriverError(f"OpenNI2 could not open {what}: {exc}") from exc
        self._set_mirroring(self.config["mirror"])
        try:
            nite2.initialize(_folders(self.config.get("nite2_redist"), "NITE2_REDIST", nite2))
            self._tracker = nite2.UserTracker(self._device)
        except Exception as exc:
            self.close()
            raise DriverError(
                f"NiTE2 could not start ({_one_line(exc)}): {INSTALL_HINT}; NiTE2 also needs "
                "its NiTE2 data folder next to the library"
            ) from exc
        self._tracker.set_skeleton_smoothing_factor(self.smoothing)
        self._opened = True

    def _set_mirroring(self, mirror: bool) -> None:
        """NiTE reports skeletons in the device's depth mirroring; set it for the device."""
        try:
            self._depth = self._device.create_depth_stream()
            if self._depth is not None:
                self._depth.set_mirroring_enabled(mirror)
        except Exception as exc:  # recordings and some devices refuse: keep their setting
            log.warning("could not set OpenNI2 mirroring to %s: %s", mirror, exc)

    def frames(self) -> Iterator[SensorFrame]:
        if not self._opened:
            raise DriverError("OpenNI2Driver.frames() before open()")
        tracked_state = self._nite2.SkeletonState.NITE_SKELETON_TRACKED
        while self._opened:
            sdk_frame = self._tracker.read_frame()
            timestamp = int(sdk_frame.timestamp) / 1e6
            tracked = {}
            for user in sdk_frame.users:
                if user.is_new():
                    self._tracker.start_skeleton_tracking(user.id)
                elif not user.is_lost() and user.skeleton.state == tracked_state:
                    tracked[int(user.id)] = user
            distances = {uid: float(u.centerOfMass.z) for uid, u in tracked.items()}
            chosen = self._chooser.choose(distances)
            if chosen is None:
                yield self._empty(timestamp)
            else:
                yield self._frame(timestamp, chosen, tracked[chosen].skeleton.joints)

    def _empty(self, timestamp: float) -> SensorFrame:
        return untracked_frame(timestamp, JOINT_SET, self._size)

    def _frame(self, timestamp: float, user_id: int, joints: Any) -> SensorFrame:
        raw = _joint_records(joints)
        positions = np.zeros((self._size, 3))
        confidence = np.zeros(self._size)
        orientations = np.zeros((self._size, 4))
        orientations[:, 3] = 1.0
        orientation_confidence = np.zeros(self._size)
        rows = self._rows
        positions[rows] = raw["position"]
        confidence[rows] = raw["positionConfidence"]
        orientations[rows] = raw["orientation"]
        orientation_confidence[rows] = raw["orientationConfidence"]
        unknown = np.linalg.norm(orientations, axis=1) < 1e-6  # NiTE leaves zeros when unsure
        orientations[unknown] = (0.0, 0.0, 0.0, 1.0)
        orientation_confidence[unknown] = 0.0
        return SensorFrame(
            timestamp, JOINT_SET, positions, confidence, orientations,
            orientation_confidence, user_id=user_id, tracking=True,
        )  # fmt: skip

    def close(self) -> None:
        self._opened = False
        for obj in (self._tracker, self._depth, self._device):
            if obj is not None and hasattr(obj, "close"):
                try:
                    obj.close()
                except Exception:
                    log.exception("closing %r failed", obj)
        self._tracker = self._depth = self._device = None
        for module in (self._nite2, self._openni2):
            if module is not None:
                try:
                    module.unload()
                except Exception:
                    log.exception("unloading %s failed", module.__name__)
        self._nite2 = self._openni2 = None


def _joint_records(joints: Any) -> np.ndarray:
    """The 15 NiteSkeletonJoint structs as one structured view (no per-joint loop)."""
    if ctypes.sizeof(joints) != NITE_JOINT_DTYPE.itemsize * len(NITE_JOINTS):
        raise DriverError("unexpected NiteSkeletonJoint layout in the openni bindings")
    return np.frombuffer(joints, dtype=NITE_JOINT_DTYPE)
