"""Old import paths of the flat layout (0.1), kept working for one release.

``import rinions.protocol`` still works and gives :mod:`rinions.net.codec` itself (not a copy),
with a ``DeprecationWarning`` that names the new path. Remove after the next release.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from types import ModuleType

#: old module name (under ``rinions.``) -> its module in the layout by concern
MOVED: dict[str, str] = {
    "quat": "rinions.motion.quat",
    "skeleton": "rinions.motion.skeleton",
    "jointsets": "rinions.motion.jointsets",
    "solver": "rinions.motion.solver",
    "filters": "rinions.motion.filters",
    "limits": "rinions.motion.limits",
    "motions": "rinions.motion.ground_truth",
    "protocol": "rinions.net.codec",
    "minute_clock": "rinions.net.minute_clock",
    "client": "rinions.net.client.network_client",
    "client_config": "rinions.net.client.config",
    "client_session": "rinions.net.client.session",
    "client_channels": "rinions.net.client.channels",
    "client_native": "rinions.net.client.channels_native",
    "client_pacing": "rinions.net.client.pacing",
    "client_stats": "rinions.net.client.stats",
    "relay_state": "rinions.net.relay.state",
    "relay_config": "rinions.net.relay.config",
    "datalog": "rinions.net.relay.datalog",
    "bvh": "rinions.files.bvh",
    "bvh_names": "rinions.files.bvh_names",
    "positions_file": "rinions.files.positions",
    "target": "rinions.files.target",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds ``rinions.<old>`` and hands out the module at its new path."""

    def find_spec(self, fullname: str, path: object = None, target: object = None):  # noqa: ANN201
        package, _, name = fullname.rpartition(".")
        if package != "rinions" or name not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        new = MOVED[spec.name.rpartition(".")[2]]
        warnings.warn(
            f"{spec.name} moved to {new}; the old path goes away in the next release",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(new)

    def exec_module(self, module: ModuleType) -> None:
        """The module is already executed at its new path."""


def install() -> None:
    """Put the alias finder on ``sys.meta_path`` once."""
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
