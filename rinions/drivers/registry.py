"""Find input drivers through the ``rinions.drivers`` entry-point group.

The built-in drivers are declared in Rinions' own ``pyproject.toml`` in the same group as
third-party plugins, so there is one discovery path. Each entry point is loaded in its own
``try``: a plugin that fails to import, or that is not a :class:`Driver`, is logged and
listed with its error, and never hides the others. Discovery runs once and is memoised;
:func:`refresh` forgets it (after installing a plugin in the same process).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from importlib import metadata

from rinions.drivers.base import DEVICE, Driver
from rinions.drivers.options import spec
from rinions.errors import DriverError

log = logging.getLogger(__name__)

GROUP = "rinions.drivers"
BUILTIN = "builtin"
PLUGIN = "plugin"
#: ``auto`` tries these built-in device drivers in order (the original's SDK detection).
AUTO_ORDER = ("openni2", "kinect")

#: Used only when Rinions runs from a source tree that is not installed (no entry points
#: to read); ``tests/test_plugin_registry.py`` checks it equals ``pyproject.toml``.
SOURCE_TREE_BUILTINS = {
    "openni2": "rinions.drivers.openni2:OpenNI2Driver",
    "kinect": "rinions.drivers.kinect:KinectDriver",
    "file": "rinions.drivers.file:FileDriver",
    "synthetic": "rinions.drivers.synthetic:SyntheticDriver",
    "demo": "rinions.drivers.file:DemoDriver",
    "vmc": "rinions.drivers.vmc:VmcDriver",
}


@dataclass(frozen=True)
class DriverInfo:
    """What discovery found under one name."""

    name: str
    origin: str  #: "builtin" or "plugin"
    available: bool
    reason: str = ""  #: why it cannot run here (empty when available)
    error: str = ""  #: load failure of a broken plugin (then available is False)
    target: str = ""  #: "module:Class" of the entry point
    kind: str = ""
    #: (option, default as typed, meaning) of every option the driver declares
    options: tuple[tuple[str, str, str], ...] = ()


@dataclass(frozen=True)
class _Entry:
    name: str
    origin: str
    target: str
    cls: type[Driver] | None
    error: str


def _origin(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    if dist is not None and dist.metadata is not None:
        return BUILTIN if dist.metadata["Name"] == "rinions" else PLUGIN
    return BUILTIN if ep.value.startswith("rinions.drivers.") else PLUGIN


def _load(ep: metadata.EntryPoint) -> tuple[type[Driver] | None, str]:
    try:
        obj = ep.load()
    except Exception as exc:  # a broken plugin must not stop discovery
        log.exception("driver plugin %r (%s) failed to load", ep.name, ep.value)
        return None, f"{type(exc).__name__}: {exc}"
    if not (isinstance(obj, type) and issubclass(obj, Driver)):
        log.error("driver plugin %r (%s) is not a rinions Driver subclass", ep.name, ep.value)
        return None, f"{ep.value} is not a subclass of rinions.drivers.base.Driver"
    return obj, ""


def _entry_points() -> list[metadata.EntryPoint]:
    try:
        eps = list(metadata.entry_points(group=GROUP))
    except TypeError:  # Python 3.9: entry_points() takes no selection
        eps = list(metadata.entry_points().get(GROUP, ()))
    try:
        metadata.distribution("rinions")
    except metadata.PackageNotFoundError:
        names = {ep.name for ep in eps}
        eps += [
            metadata.EntryPoint(name, value, GROUP)
            for name, value in SOURCE_TREE_BUILTINS.items()
            if name not in names
        ]
    return eps


@functools.cache
def _discover() -> dict[str, _Entry]:
    found: dict[str, _Entry] = {}
    # Built-ins first so a plugin cannot shadow one of their names.
    eps = sorted(_entry_points(), key=lambda ep: (_origin(ep) != BUILTIN, ep.name))
    for ep in eps:
        origin = _origin(ep)
        if ep.name in found:
            if found[ep.name].target != ep.value:
                log.error("driver name %r of %s is already taken", ep.name, ep.value)
                found[f"{ep.name}@{ep.value}"] = _Entry(
                    ep.name, origin, ep.value, None, f"name {ep.name!r} is already taken"
                )
            continue
        cls, error = _load(ep)
        found[ep.name] = _Entry(ep.name, origin, ep.value, cls, error)
    return found


def refresh() -> None:
    """Forget the memoised discovery (e.g. after installing a plugin)."""
    _discover.cache_clear()


def _availability(cls: type[Driver]) -> tuple[bool, str]:
    try:
        ok, reason = cls.availability()
    except Exception as exc:  # a plugin's check must not break the listing
        log.exception("availability check of %s failed", cls.__name__)
        return False, f"availability check failed: {type(exc).__name__}: {exc}"
    return bool(ok), "" if ok else str(reason)


def list_drivers() -> list[DriverInfo]:
    """Every discovered driver, built-ins first, with whether it can run here and why not."""
    infos = []
    for entry in _discover().values():
        if entry.cls is None:
            infos.append(
                DriverInfo(entry.name, entry.origin, False, "", entry.error, entry.target)
            )
            continue
        ok, reason = _availability(entry.cls)
        options = tuple(
            (key, option.default_text(), option.help)
            for key, option in ((k, spec(v)) for k, v in entry.cls.options.items())
        )
        infos.append(
            DriverInfo(
                entry.name, entry.origin, ok, reason, "", entry.target, entry.cls.kind, options
            )
        )
    return infos


def load_driver(name: str) -> type[Driver]:
    """The driver class registered under ``name``; DriverError if unknown or broken."""
    entry = _discover().get(name)
    if entry is None:
        known = ", ".join(sorted(e.name for e in _discover().values() if e.cls is not None))
        raise DriverError(f"no input driver named {name!r} (installed: {known})")
    if entry.cls is None:
        raise DriverError(f"input driver {name!r} ({entry.target}) is broken: {entry.error}")
    return entry.cls


def auto_driver() -> type[Driver] | None:
    """The first built-in device driver that can run here, else None (caller falls back)."""
    entries = _discover()
    for name in AUTO_ORDER:
        entry = entries.get(name)
        if entry is None or entry.cls is None or entry.origin != BUILTIN:
            continue
        if entry.cls.kind == DEVICE and _availability(entry.cls)[0]:
            return entry.cls
    return None
