"""The input-driver interface every built-in and plugin driver implements.

A driver turns one motion source (a depth sensor SDK, a motion file, procedural motion)
into a stream of :class:`rinions.frame.SensorFrame`. It says up front whether it can run on
this machine (:meth:`Driver.availability`) so the registry and ``auto`` can choose without
opening hardware, and it owns the source's resources between :meth:`open` and
:meth:`close` (also usable as a context manager).
"""

from __future__ import annotations

import abc
import re
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from rinions.drivers.options import Option, OptionSpec, parse_options
from rinions.errors import DriverError
from rinions.frame import SensorFrame

__all__ = [
    "DEVICE", "FILE", "KINDS", "SYNTHETIC", "Driver", "Option", "UserChooser", "joint_tokens",
    "require_option", "slot_map", "untracked_frame",
]  # fmt: skip

DEVICE = "device"
FILE = "file"
SYNTHETIC = "synthetic"
KINDS = (DEVICE, FILE, SYNTHETIC)


class Driver(abc.ABC):
    """Base class of an input driver.

    Subclasses set ``name`` and ``kind`` and implement :meth:`open`, :meth:`frames` and
    :meth:`close`. Options come as keyword arguments and are declared in ``options``
    (:class:`~rinions.drivers.options.Option`: help, default, parser): an unknown option or a bad
    value raises :class:`~rinions.errors.DriverError` naming it, so a typo on the command line
    is not silently ignored, and ``self.config`` holds the parsed values with the defaults.
    """

    name: ClassVar[str] = ""
    kind: ClassVar[str] = DEVICE
    #: option name -> :class:`Option` (or one-line help); documents and validates the options.
    options: ClassVar[dict[str, OptionSpec]] = {}

    def __init__(self, **options: Any) -> None:
        self.config: dict[str, Any] = parse_options(self.name, self.options, options)
        self._opened = False

    @classmethod
    def availability(cls) -> tuple[bool, str]:
        """(can run here, why not). Must be cheap and must not open any device."""
        return True, ""

    @classmethod
    def check(cls, options: Mapping[str, Any]) -> tuple[bool, str]:
        """(can run here with these options, why not): :meth:`availability` unless a driver's
        options change the answer (an SDK folder given as an option, for example)."""
        return cls.availability()

    @abc.abstractmethod
    def open(self) -> None:
        """Acquire the source (load the SDK, open the device or file)."""

    @abc.abstractmethod
    def frames(self) -> Iterator[SensorFrame]:
        """Yield frames until the source ends (files without loop) or :meth:`close`."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release everything :meth:`open` acquired; safe to call twice."""

    def __enter__(self) -> Driver:
        self.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} name={self.name!r} kind={self.kind!r}>"


def untracked_frame(timestamp: float, joint_set: str, joints: int) -> SensorFrame:
    """A frame with no tracked user: zero positions and confidence, ``tracking=False``."""
    positions, confidence = np.zeros((joints, 3)), np.zeros(joints)
    return SensorFrame(timestamp, joint_set, positions, confidence, tracking=False)


def require_option(driver: Driver, key: str) -> Any:
    """The value of a mandatory option, or a DriverError naming it."""
    value = driver.config.get(key)
    if value is None:
        raise DriverError(f"driver {driver.name!r} needs the option {key!r}")
    return value


# --------------------------------------------------------------------------------------
# Helpers shared by the device drivers
# --------------------------------------------------------------------------------------

_CAMEL = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+")
_SDK_PREFIXES = ("NITE_JOINT_", "XN_SKEL_", "JointType_", "JOINT_")


def joint_tokens(name: str) -> frozenset[str]:
    """Order-free word set of a joint name: ``LEFT_SHOULDER`` == ``ShoulderLeft``."""
    for prefix in _SDK_PREFIXES:
        if name.startswith(prefix):
            name = name[len(prefix) :]
    return frozenset(w.lower() for part in name.split("_") for w in _CAMEL.findall(part))


def slot_map(joint_set_names: Sequence[str], sdk_names: Sequence[str]) -> np.ndarray:
    """For each SDK joint, its row in the joint set (matched by :func:`joint_tokens`).

    Raises DriverError when the joint set lacks one of the SDK's joints: driver and joint
    set disagree, and guessing would put a hand where an elbow belongs.
    """
    rows = {joint_tokens(n): i for i, n in enumerate(joint_set_names)}
    missing = [n for n in sdk_names if joint_tokens(n) not in rows]
    if missing:
        raise DriverError(f"joint set lacks the SDK joints {', '.join(missing)}")
    return np.array([rows[joint_tokens(n)] for n in sdk_names], dtype=np.intp)


class UserChooser:
    """Which tracked user drives the avatar.

    ``"nearest"`` (default): the tracked user nearest the sensor when none is chosen yet,
    then that user for as long as it stays tracked (no flip-flopping between two people at
    similar distances). An integer: only the user with that SDK id.
    """

    def __init__(self, choice: str | int | None = "nearest") -> None:
        if choice is None or choice == "nearest":
            self.wanted: int | None = None
        else:
            try:
                self.wanted = int(choice)
            except (TypeError, ValueError):
                raise DriverError(f"user must be 'nearest' or a user id, not {choice!r}") from None
        self.current: int | None = None

    def choose(self, distances: dict[int, float]) -> int | None:
        """Pick among tracked users (id -> distance from the sensor); None if nobody fits."""
        if self.wanted is not None:
            self.current = self.wanted if self.wanted in distances else None
        elif self.current not in distances:
            self.current = min(distances, key=distances.__getitem__) if distances else None
        return self.current
