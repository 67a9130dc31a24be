"""Input drivers: the interface, the entry-point registry and the built-in drivers.

Built-in drivers live in submodules (imported only when used, so a missing SDK binding
costs nothing); outside packages add drivers through the ``rinions.drivers`` entry-point
group (see ``examples/rinions-example-driver``).
"""

from rinions.drivers.base import DEVICE, FILE, SYNTHETIC, Driver
from rinions.drivers.registry import (
    DriverInfo,
    auto_driver,
    list_drivers,
    load_driver,
    refresh,
)

__all__ = [
    "DEVICE",
    "FILE",
    "SYNTHETIC",
    "Driver",
    "DriverInfo",
    "auto_driver",
    "list_drivers",
    "load_driver",
    "refresh",
]
