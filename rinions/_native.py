"""The only importer of the compiled extension ``rinions._shm`` (built from csrc/ by cffi).

``ffi`` and ``lib`` are None when the extension was not built; ``require()`` then raises
an error that says how to build it.
"""

from __future__ import annotations

from typing import Any

from rinions.errors import RinionsError

try:
    from rinions._shm import ffi, lib
except ImportError as exc:  # pragma: no cover - exercised only on broken installs
    ffi: Any = None
    lib: Any = None
    _IMPORT_ERROR: ImportError | None = exc
else:
    _IMPORT_ERROR = None


def require() -> tuple[Any, Any]:
    """Return (ffi, lib) or raise with a hint on how to build the C core."""
    if lib is None:
        raise RinionsError(
            "the Rinions C core (rinions._shm) is not built: reinstall with "
            "'pip install -e .' (needs a C compiler) or run 'python csrc/build_ffi.py'"
            f" ({_IMPORT_ERROR})"
        )
    return ffi, lib
