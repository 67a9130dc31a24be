"""The one cffi build script: compiles csrc/*.c into the private extension ``rinions._shm``.

Out-of-line API mode. The declarations given to cffi come from ``csrc/*.cdef`` (one file
per area, sorted), the sources are every ``csrc/*.c``; nothing is located at run time.
Run by setuptools through ``setup.py`` (``cffi_modules``), or by hand for a quick local
build: ``python csrc/build_ffi.py`` (writes the module next to this file's package).
"""

from __future__ import annotations

import sys
from pathlib import Path

from cffi import FFI

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _relative(path: Path) -> str:
    # setuptools wants source paths relative to the project root.
    return path.relative_to(ROOT).as_posix()


ffibuilder = FFI()
ffibuilder.cdef("\n".join(p.read_text() for p in sorted(HERE.glob("*.cdef"))))

_headers = "\n".join(f'#include "{p.name}"' for p in sorted(HERE.glob("*.h")))
_libraries: list[str] = []
_compile_args: list[str] = []
_macros: list[tuple[str, str | None]] = []
if sys.platform == "win32":
    _macros.append(("WIN32_LEAN_AND_MEAN", None))
else:
    _compile_args += ["-std=c99", "-O2", "-Wall", "-Wextra"]
    if sys.platform.startswith("linux"):
        _libraries += ["rt", "pthread"]  # shm_open, pthread_mutex_* on older glibc
        _macros.append(("_GNU_SOURCE", None))

ffibuilder.set_source(
    "rinions._shm",
    _headers,
    sources=[_relative(p) for p in sorted(HERE.glob("*.c"))],
    include_dirs=[_relative(HERE)],
    libraries=_libraries,
    extra_compile_args=_compile_args,
    define_macros=_macros,
)

if __name__ == "__main__":
    import os

    os.chdir(ROOT)
    ffibuilder.compile(tmpdir=str(ROOT), verbose=True)
