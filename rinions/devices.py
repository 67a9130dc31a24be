"""``rinions devices``: which depth sensors are attached, and which SDK bindings import.

Sensors are recognised by USB vendor and product id, read from whatever listing the
platform offers without opening anything: ``/sys/bus/usb/devices`` on Linux, ``pyusb``
when installed (any platform with libusb), and ``hidapi`` for devices that expose a HID
interface. A sensor seen by several sources is listed once.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

SYSFS_USB = Path("/sys/bus/usb/devices")

MICROSOFT = 0x045E
PRIMESENSE = 0x1D27

#: (vendor id, product id) -> (model, which driver runs it).
KNOWN_SENSORS: dict[tuple[int, int], tuple[str, str]] = {
    (MICROSOFT, 0x02AE): ("Kinect v1 (Xbox 360) camera", "openni2 or kinect (SDK 1.8)"),
    (MICROSOFT, 0x02B0): ("Kinect v1 (Xbox 360) motor", "openni2 or kinect (SDK 1.8)"),
    (MICROSOFT, 0x02AD): ("Kinect v1 (Xbox 360) audio", "openni2 or kinect (SDK 1.8)"),
    (MICROSOFT, 0x02BF): ("Kinect for Windows v1 camera", "kinect (SDK 1.8)"),
    (MICROSOFT, 0x02BE): ("Kinect for Windows v1 audio", "kinect (SDK 1.8)"),
    (MICROSOFT, 0x02C2): ("Kinect for Windows v1 motor", "kinect (SDK 1.8)"),
    (MICROSOFT, 0x02C4): ("Kinect v2 (Xbox One / Windows) sensor", "kinect (SDK 2.0)"),
    (MICROSOFT, 0x02D8): ("Kinect v2 (Xbox One / Windows) sensor", "kinect (SDK 2.0)"),
    (MICROSOFT, 0x02D9): ("Kinect v2 (Xbox One / Windows) hub", "kinect (SDK 2.0)"),
    (PRIMESENSE, 0x0500): ("PrimeSense PSDK 5.0 sensor", "openni2"),
    (PRIMESENSE, 0x0600): ("PrimeSense Carmine / ASUS Xtion PRO", "openni2"),
    (PRIMESENSE, 0x0601): ("ASUS Xtion PRO LIVE / PrimeSense Carmine 1.08", "openni2"),
    (PRIMESENSE, 0x0609): ("PrimeSense Carmine 1.09 / ASUS Xtion 2", "openni2"),
}

#: SDK binding module -> what it is for (shown with whether it imports here).
SDK_BINDINGS: dict[str, str] = {
    "openni": "OpenNI2 + NiTE2 bindings (pip install openni) - driver openni2",
    "primesense": "older PrimeSense OpenNI2 bindings (pip install primesense)",
    "pykinect2": "Kinect v2 SDK 2.0 bindings, Windows only - driver kinect",
    "pykinect": "Kinect v1 SDK 1.8 bindings, Windows only - driver kinect",
    "freenect": "libfreenect (Kinect v1, raw depth only; no skeleton)",
    "pylibfreenect2": "libfreenect2 (Kinect v2, raw depth only; no skeleton)",
    "usb": "pyusb: USB listing on any platform (pip install rinions[devices])",
    "hid": "hidapi: HID device listing (pip install rinions[devices])",
}


@dataclass(frozen=True)
class UsbDevice:
    """One USB device as a listing reports it."""

    vendor_id: int
    product_id: int
    product: str = ""
    location: str = ""
    source: str = ""


@dataclass(frozen=True)
class Sensor:
    """An attached device that is a depth sensor Rinions knows."""

    model: str
    vendor_id: str
    product_id: str
    driver: str
    location: str
    source: str


@dataclass(frozen=True)
class Binding:
    module: str
    purpose: str
    importable: bool
    detail: str  #: version or the import error


def _hex(text: str) -> int | None:
    try:
        return int(text.strip(), 16)
    except ValueError:
        return None


def sysfs_devices(root: Path = SYSFS_USB) -> Iterator[UsbDevice]:
    """USB devices from the Linux sysfs listing (nothing when it does not exist)."""
    if not root.is_dir():
        return
    for entry in sorted(root.iterdir()):
        try:
            vendor = _hex((entry / "idVendor").read_text())
            product = _hex((entry / "idProduct").read_text())
        except OSError:
            continue
        if vendor is None or product is None:
            continue
        try:
            name = (entry / "product").read_text().strip()
        except OSError:
            name = ""
        yield UsbDevice(vendor, product, name, entry.name, "sysfs")


def pyusb_devices() -> Iterator[UsbDevice]:
    """USB devices through pyusb/libusb, if both are installed."""
    try:
        import usb.core
    except Exception:
        return
    try:
        found = list(usb.core.find(find_all=True))
    except Exception:  # no libusb backend on this machine
        return
    for dev in found:
        location = f"bus {getattr(dev, 'bus', '?')} address {getattr(dev, 'address', '?')}"
        yield UsbDevice(int(dev.idVendor), int(dev.idProduct), "", location, "pyusb")


def hid_devices() -> Iterator[UsbDevice]:
    """HID interfaces through hidapi (the ``hid`` module), if installed."""
    try:
        import hid
    except Exception:
        return
    try:
        found = hid.enumerate()
    except Exception:
        return
    for info in found:
        path = info.get("path", b"")
        location = path.decode(errors="replace") if isinstance(path, bytes) else str(path)
        yield UsbDevice(
            int(info.get("vendor_id", 0)),
            int(info.get("product_id", 0)),
            str(info.get("product_string") or ""),
            location,
            "hidapi",
        )


def all_usb_devices() -> Iterator[UsbDevice]:
    """Every listing this platform offers."""
    if sys.platform.startswith("linux"):
        yield from sysfs_devices()
    yield from pyusb_devices()
    yield from hid_devices()


def find_sensors(devices: Iterable[UsbDevice]) -> list[Sensor]:
    """The known depth sensors among ``devices``.

    Each (vendor, product) pair is taken from the first listing that reported it, so a
    sensor seen by sysfs and again by pyusb or hidapi is listed once.
    """
    source_of: dict[tuple[int, int], str] = {}
    sensors = []
    for dev in devices:
        ids = (dev.vendor_id, dev.product_id)
        known = KNOWN_SENSORS.get(ids)
        if known is None or source_of.setdefault(ids, dev.source) != dev.source:
            continue
        model, driver = known
        sensors.append(
            Sensor(model, f"{ids[0]:04x}", f"{ids[1]:04x}", driver, dev.location, dev.source)
        )
    return sensors


def sdk_bindings(modules: Iterable[str] = SDK_BINDINGS) -> list[Binding]:
    """Which SDK binding modules import here (any import failure is reported, not raised)."""
    result = []
    for name in modules:
        purpose = SDK_BINDINGS.get(name, "")
        try:
            module = importlib.import_module(name)
        except Exception as exc:  # bindings may fail with OSError, ImportError, ...
            result.append(Binding(name, purpose, False, f"{type(exc).__name__}: {exc}"))
            continue
        version = getattr(module, "__version__", "") or "imported"
        result.append(Binding(name, purpose, True, str(version)))
    return result


def report(devices: Iterable[UsbDevice] | None = None) -> dict:
    """JSON-friendly summary: sensors and bindings."""
    sensors = find_sensors(all_usb_devices() if devices is None else devices)
    return {
        "sensors": [asdict(s) for s in sensors],
        "bindings": [asdict(b) for b in sdk_bindings()],
    }


def format_report(data: dict) -> str:
    """Human-readable text of :func:`report`."""
    lines = ["Depth sensors attached:"]
    if not data["sensors"]:
        lines.append("  none found (Kinect v1/v2, PrimeSense, ASUS Xtion are recognised)")
    for s in data["sensors"]:
        lines.append(
            f"  {s['model']}  [{s['vendor_id']}:{s['product_id']}]  at {s['location']} "
            f"({s['source']}) -> {s['driver']}"
        )
    lines.append("SDK bindings:")
    for b in data["bindings"]:
        mark = "yes" if b["importable"] else "no "
        lines.append(f"  {mark} {b['module']:<15} {b['purpose']}")
        if not b["importable"]:
            lines.append(f"      ({b['detail']})")
    return "\n".join(lines)
