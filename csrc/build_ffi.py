"""The one cffi build script: compiles csrc/**/*.c into the private extension ``rinions._shm``.

Out-of-line API mode. The C units are grouped like the Python packages (``csrc/`` the shared
memory core, ``csrc/motion/`` the solver kernels, ``csrc/net/`` the wire codec, client receive
path and relay fast path). The declarations given to cffi come from the ``*.cdef`` files (one per
unit, sorted by path), the sources are every ``*.c``; nothing is located at run time.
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


#: The folders of C units; each unit's public header is found by its bare name.
UNIT_DIRS = (HERE, HERE / "motion", HERE / "net")


def _units(suffix: str) -> list[Path]:
    return [p for d in UNIT_DIRS for p in sorted(d.glob(f"*{suffix}"))]


ffibuilder = FFI()
ffibuilder.cdef("\n".join(p.read_text() for p in _units(".cdef")))

# Private headers (a leading underscore, e.g. net/_wire.h) are the units' own business.
_headers = "\n".join(f'#include "{p.name}"' for p in _units(".h") if not p.name.startswith("_"))
_libraries: list[str] = []
_compile_args: list[str] = []
_macros: list[tuple[str, str | None]] = []
if sys.platform == "win32":
    _macros.append(("WIN32_LEAN_AND_MEAN", None))
    if sys.version_info < (3, 13):  # time.monotonic was GetTickCount64 before 3.13 (net/_wire.h)
        _macros.append(("RN_WIRE_CLOCK_TICKCOUNT", None))
else:
    _compile_args += ["-std=c99", "-O2", "-Wall", "-Wextra"]
    if sys.platform.startswith("linux"):
        _libraries += ["rt", "pthread", "dl"]  # shm_open, pthread_mutex_*, dlopen on older glibc
        _macros.append(("_GNU_SOURCE", None))

ffibuilder.set_source(
    "rinions._shm",
    _headers,
    sources=[_relative(p) for p in _units(".c")],
    include_dirs=[_relative(d) for d in UNIT_DIRS],
    libraries=_libraries,
    extra_compile_args=_compile_args,
    define_macros=_macros,
)

if __name__ == "__main__":
    import os

    os.chdir(ROOT)
    ffibuilder.compile(tmpdir=str(ROOT), verbose=True)
