"""Fake ``openni.openni2``: initialize/unload and ``Device`` as in the real bindings."""

import os
import sys

from openni import _fake
from openni.utils import InitializationError

_default_dll_directories = [os.environ["OPENNI2_REDIST"]] if "OPENNI2_REDIST" in os.environ else []
_default_dll_directories.append(".")
_dll_name = "OpenNI2.dll" if sys.platform == "win32" else "libOpenNI2.so"
_initialized = False


def initialize(dll_directories=_default_dll_directories):
    global _initialized
    if _initialized:
        return
    if isinstance(dll_directories, str):
        dll_directories = [dll_directories]
    _fake.record("openni2.initialize", list(dll_directories))
    if not _fake.STATE.libraries_present:
        raise InitializationError(
            "OpenNI2 could not be loaded:\n    "
            + "\n    ".join(f"{os.path.join(d, _dll_name)}: file does not exist"
                           for d in dll_directories)
        )
    _initialized = True


def is_initialized():
    return _initialized


def unload():
    global _initialized
    if _initialized:
        _fake.record("openni2.unload")
    _initialized = False


class Device:
    def __init__(self, uri, mode=None):
        self.uri = uri
        self._handle = object()
        self.mirroring = True  #: the depth mirroring NiTE reports skeletons in
        _fake.record("Device.open", uri)

    @classmethod
    def open_any(cls):
        return cls(None)

    @classmethod
    def open_file(cls, filename):
        return cls(filename)

    def is_file(self):
        return self.uri is not None

    def close(self):
        if self._handle is not None:
            _fake.record("Device.close", self.uri)
        self._handle = None


class VideoStream:
    def __init__(self, device, sensor_type):
        self.device = device
        self.sensor_type = sensor_type
        self._mirroring = True

    def get_mirroring_enabled(self):
        return self._mirroring

    def set_mirroring_enabled(self, enabled):
        _fake.record("set_mirroring_enabled", bool(enabled))
        self._mirroring = bool(enabled)
        if self.sensor_type == SENSOR_DEPTH:
            self.device.mirroring = self._mirroring

    mirroring_enabled = property(get_mirroring_enabled, set_mirroring_enabled)

    def start(self):
        _fake.record("VideoStream.start")

    def stop(self):
        _fake.record("VideoStream.stop")

    def close(self):
        _fake.record("VideoStream.close")


SENSOR_DEPTH = 3


def _create_depth_stream(self):
    return VideoStream(self, SENSOR_DEPTH)


Device.create_depth_stream = _create_depth_stream
