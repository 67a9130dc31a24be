"""The only importer of the compiled extension ``rinions._shm`` (built from csrc/ by cffi).

Each concern with a C fast path reaches its C through its own ``X_native.py`` module, and that
module gets ``(ffi, lib)`` from :func:`require`, naming the feature it needs. The engine of a
concern is chosen once, at construction, with one vocabulary (:data:`ENGINES`) through
:func:`choose_engine`.

A missing extension is an error only when C is asked for: ``engine="auto"`` then falls back to the
pure-Python reference. In CI (``CI=true``) a missing C core is never silently accepted: the test
suite checks :func:`available` and fails.
"""

from __future__ import annotations

from typing import Any, Literal

from rinions.errors import NativeUnavailable

try:
    from rinions._shm import ffi, lib
except ImportError as exc:  # exercised on installs without a compiler
    ffi: Any = None
    lib: Any = None
    _IMPORT_ERROR: ImportError | None = exc
else:
    _IMPORT_ERROR = None

Engine = Literal["auto", "c", "python"]
#: The one vocabulary for choosing between a concern's C fast path and its Python reference.
ENGINES: tuple[str, ...] = ("auto", "c", "python")

#: feature -> one C symbol that the feature's unit exports (its presence proves the unit is built)
FEATURES: dict[str, str] = {
    "shm": "rj_open",
    "codec": "rn_wire_decode_joints",
    "solver": "rn_solve_poses",
    "client": "rn_rx_poll",
    "playout": "rn_playout_push",
    "relay": "rn_relay_serve",
    "fanout": "rn_fanout_send",
    "nats": "rn_nats_load",
}


def available(feature: str) -> bool:
    """True when the C core is built with ``feature`` (a key of :data:`FEATURES`)."""
    return lib is not None and hasattr(lib, FEATURES[feature])


def require(feature: str) -> tuple[Any, Any]:
    """Return (ffi, lib) for ``feature`` or raise :class:`NativeUnavailable` saying how to build."""
    symbol = FEATURES[feature]
    if lib is None:
        raise NativeUnavailable(
            f"the Rinions C core (rinions._shm) is not built, and {feature} needs it: reinstall "
            "with 'pip install .' (needs a C compiler and the Python headers) "
            f"or run 'python csrc/build_ffi.py' ({_IMPORT_ERROR})"
        )
    if not hasattr(lib, symbol):
        raise NativeUnavailable(
            f"the Rinions C core is built without {feature} ({symbol}): rebuild it with "
            "'pip install .' from this version's sources"
        )
    return ffi, lib


def choose_engine(engine: str, feature: str) -> Literal["c", "python"]:
    """Resolve ``"auto" | "c" | "python"`` for ``feature``: "c" raises when C is unavailable."""
    if engine not in ENGINES:
        from rinions.errors import ConfigError

        raise ConfigError(f"engine must be one of {', '.join(ENGINES)}, not {engine!r}")
    if engine == "python":
        return "python"
    if engine == "c":
        require(feature)
        return "c"
    return "c" if available(feature) else "python"
