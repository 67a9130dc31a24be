"""The C headers and rinions/formats.py must state the same numbers, and both the spec's.

The numbers are compared with what the compiled library reports, never read from C source."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from cffi import FFI

from rinions import formats
from rinions._native import ffi, lib
from rinions.net import codec_native

CSRC = Path(__file__).resolve().parents[1] / "csrc"


def test_segment_names_match_c_and_spec_order() -> None:
    names = [ffi.string(lib.rj_segment_name(i)).decode() for i in range(formats.JOINT_COUNT)]
    assert names == list(formats.SEGMENT_NAMES)
    assert ffi.string(lib.rj_segment_name(lib.RJ_INDEX_SEGMENT)).decode() == "AnimationIndex"
    assert lib.rj_segment_name(lib.RJ_SEGMENT_COUNT) == ffi.NULL
    assert names[0] == "mPelvis" and names[33] == "Avatar" and names[19] == "mFingertipRight"
    assert len(names) == 34


def test_sizes_and_offsets_match() -> None:
    pairs = {
        "RJ_JOINT_COUNT": formats.JOINT_COUNT,
        "RJ_CHANNEL_COUNT": formats.CHANNEL_COUNT,
        "RJ_VIEWER_CHANNEL_COUNT": formats.VIEWER_CHANNEL_COUNT,
        "RJ_LOCAL_CHANNEL": formats.LOCAL_CHANNEL,
        "RJ_FIRST_NETWORK_CHANNEL": formats.FIRST_NETWORK_CHANNEL,
        "RJ_LAST_NETWORK_CHANNEL": formats.LAST_NETWORK_CHANNEL,
        "RJ_RECORD_SIZE": formats.RECORD_SIZE,
        "RJ_INDEX_RECORD_SIZE": formats.INDEX_RECORD_SIZE,
        "RJ_UUID_LENGTH": formats.UUID_LENGTH,
        "RJ_SEGMENT_SIZE": formats.SEGMENT_SIZE,
        "RJ_INDEX_SEGMENT_SIZE": formats.INDEX_SEGMENT_SIZE,
        "RJ_REC_OFF_FLAGS": formats.REC_OFF_FLAGS,
        "RJ_REC_OFF_NUMBER": formats.REC_OFF_NUMBER,
        "RJ_REC_OFF_SEQ": formats.REC_OFF_SEQ,
        "RJ_REC_OFF_POSITION": formats.REC_OFF_POSITION,
        "RJ_REC_OFF_ROTATION": formats.REC_OFF_ROTATION,
    }
    for c_name, value in pairs.items():
        assert getattr(lib, c_name) == value, c_name
    assert ffi.sizeof("rj_record") == formats.RECORD_SIZE == formats.RECORD_STRUCT.size
    assert ffi.offsetof("rj_record", "flags") == formats.REC_OFF_FLAGS
    assert ffi.offsetof("rj_record", "number") == formats.REC_OFF_NUMBER
    assert ffi.offsetof("rj_record", "seq") == formats.REC_OFF_SEQ
    assert ffi.offsetof("rj_record", "position") == formats.REC_OFF_POSITION
    assert ffi.offsetof("rj_record", "rotation") == formats.REC_OFF_ROTATION
    assert formats.INDEX_RECORD_STRUCT.size == formats.INDEX_RECORD_SIZE


def test_spec_sizes() -> None:
    # spec 1.1: 1408/880 bytes created by Rinions, 1344/840 mapped by the viewer
    assert (formats.SEGMENT_SIZE, formats.INDEX_SEGMENT_SIZE) == (1408, 880)
    assert (formats.VIEWER_SEGMENT_SIZE, formats.VIEWER_INDEX_SEGMENT_SIZE) == (1344, 840)
    assert len(formats.VIEWER_JOINTS) == 19


def test_flag_bits_match() -> None:
    for flag in formats.Flag:
        assert getattr(lib, f"RJ_FLAG_{flag.name}") == flag.value, flag.name
    assert formats.Flag.TRACKING == 0x0100 and formats.Flag.AVATAR_TRAILER == 0x2000


def test_every_header_define_is_declared_for_cffi() -> None:
    header = (CSRC / "shm_joint.h").read_text()
    cdef = (CSRC / "shm_joint.cdef").read_text()
    defined = set(re.findall(r"^#define (RJ_\w+) ", header, re.M))
    declared = set(re.findall(r"^#define (RJ_\w+) \.\.\.", cdef, re.M))
    assert defined == declared
    for fn in re.findall(r"^\w[\w *]*?\b(rj_\w+)\(", header, re.M):
        assert fn + "(" in cdef, fn


def test_other_c_cores_use_the_same_numbers() -> None:
    assert lib.RN_SOLVER_JOINTS == formats.JOINT_COUNT
    assert lib.RN_WIRE_E_RUNT < 0  # the codec's error codes are its public API
    assert lib.RN_RX_REMOTES == formats.LAST_NETWORK_CHANNEL - formats.FIRST_NETWORK_CHANNEL + 1
    assert lib.RN_RX_SLOT == lib.RN_FANOUT_SLOT  # what the relay forwards fits
    assert lib.RN_RELAY_KEY_LENGTH == formats.KEY_LENGTH
    assert lib.RN_RELAY_UUID_LENGTH == formats.UUID_LENGTH


def test_client_receive_path_declares_every_define_and_function_for_cffi() -> None:
    header = (CSRC / "net" / "net_rx.h").read_text()
    cdef = (CSRC / "net" / "net_rx.cdef").read_text()
    assert set(re.findall(r"^#define (RN_RX_\w+) ", header, re.M)) == set(
        re.findall(r"^#define (RN_RX_\w+) \.\.\.", cdef, re.M)
    )
    for fn in re.findall(r"^\w[\w *]*?\b(rn_rx_\w+)\(", header, re.M):
        assert fn + "(" in cdef, fn


# -- the wire's numbers: rinions/formats.py against what the compiled C reports -------------


def test_wire_constants_are_the_ones_the_c_library_was_built_with() -> None:
    """csrc/net/_wire.h (shared by every C unit that reads datagrams) says what formats says."""
    assert codec_native.check_constants(ffi, lib) == []
    reported = codec_native.reported(ffi, lib)
    assert reported["RN_WIRE_OFF_UUID"] == formats.HDR_OFF_UUID == 21
    assert reported["RN_WIRE_CMD_TRANSFER"] == formats.Command.TRANSFER == 4
    assert len(reported) == len(codec_native.expected()) == 29


def test_the_constant_check_catches_a_library_built_with_other_numbers(tmp_path) -> None:
    """A throw-away build of the codec with two constants overridden: both are reported."""
    module = _build_codec(
        tmp_path, {"RN_WIRE_OFF_KEY": "5", "RN_WIRE_CMD_TRANSFER": "9"}, "_rn_wire_mismatch"
    )
    faults = codec_native.check_constants(module.ffi, module.lib)
    assert faults == [
        "RN_WIRE_OFF_KEY: formats.py says 4, the C library 5",
        "RN_WIRE_CMD_TRANSFER: formats.py says 4, the C library 9",
    ]


def test_the_c_clock_is_the_clock_of_time_monotonic() -> None:
    """Every C unit stamps with _wire.h's clock; Python compares the stamps with its own."""
    assert ffi.string(lib.rn_wire_clock_name()).decode() == (
        time.get_clock_info("monotonic").implementation
    )
    for _ in range(100):
        before = time.monotonic_ns()
        stamp = lib.rn_wire_clock_ns()
        after = time.monotonic_ns()
        assert before <= stamp <= after


def _build_codec(tmp_path: Path, defines: dict[str, str], name: str):
    """Compile csrc/net/wire_codec.c alone, with ``defines``, into a module ``name``."""
    builder = FFI()
    builder.cdef(
        "typedef struct rn_wire_constant { const char *name; long value; } rn_wire_constant;"
        "const rn_wire_constant *rn_wire_constants(void);"
    )
    builder.set_source(
        name,
        '#include "wire_codec.h"',
        sources=[str(CSRC / "net" / "wire_codec.c")],
        include_dirs=[str(CSRC / "net")],
        define_macros=list(defines.items()),
    )
    built = builder.compile(tmpdir=str(tmp_path))
    spec = importlib.util.spec_from_file_location(name, built)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_c_core_that_is_not_built_fails_in_ci_and_skips_elsewhere(monkeypatch) -> None:
    """tests/conftest.py require_c: CI=true turns the skip of a C-engine test into a failure."""
    from conftest import require_c

    from rinions import _native

    monkeypatch.setattr(_native, "available", lambda feature: False)
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI must build and test the C engines"):
        require_c("codec")
    monkeypatch.setenv("CI", "")
    with pytest.raises(pytest.skip.Exception, match="C core without codec"):
        require_c("codec")


@pytest.mark.parametrize(
    ("compiler", "flags"),
    [
        ("cc", ["-D_GNU_SOURCE"]),  # Linux
        ("cc", ["-U__linux__"]),  # other POSIX systems
        ("x86_64-w64-mingw32-gcc", []),  # Windows, Python 3.13+: QueryPerformanceCounter
        ("x86_64-w64-mingw32-gcc", ["-DRN_WIRE_CLOCK_TICKCOUNT"]),  # older: GetTickCount64
    ],
)
def test_the_wire_header_compiles_cleanly_on_every_platform_branch(compiler, flags, tmp_path):
    """csrc/net/_wire.h's clock and case fold, through the codec that reports them."""
    tool = shutil.which(compiler) or (shutil.which("gcc") if compiler == "cc" else None)
    if tool is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"{compiler} is missing: CI must build every platform branch")
        pytest.skip(f"{compiler} not installed")
    cmd = [tool, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", *flags,
           "-I", str(CSRC / "net"), "-c", str(CSRC / "net" / "wire_codec.c"),
           "-o", str(tmp_path / "wire_codec.o")]  # fmt: skip
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
