"""The C library from plain C: the example reader, and the Windows build under wine."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from tool_support import need

from rinions.formats import DEFAULT_UUID, VIEWER_JOINT_NUMBERS, Flag
from rinions.frame import PoseFrame
from rinions.shm.segments import SegmentSet

ROOT = Path(__file__).resolve().parents[1]
CSRC = ROOT / "csrc"
CC = shutil.which("cc") or shutil.which("gcc")


def build(compiler: str, source: Path, out: Path, extra: list[str]) -> Path:
    cmd = [
        compiler,
        "-std=c99",
        "-O2",
        "-Wall",
        "-Wextra",
        "-Werror",
        f"-I{CSRC}",
        str(source),
        str(CSRC / "shm_joint.c"),
        "-o",
        str(out),
        *extra,
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return out


@pytest.mark.skipif(sys.platform == "win32", reason="platform: POSIX build")
def test_example_reader_prints_the_channel_like_the_viewer(tmp_path: Path, shm_prefix: str) -> None:
    exe = build(
        need(CC, "a C compiler"),
        ROOT / "examples" / "c" / "print_channel.c",
        tmp_path / "print_channel",
        ["-D_GNU_SOURCE", "-lrt"],
    )
    with SegmentSet(shm_prefix) as shm:
        frame = PoseFrame()
        frame.flags[list(VIEWER_JOINT_NUMBERS)] = Flag.ROTATION | Flag.TRACKING
        frame.rotations[4] = [0.0, 0.0, 0.6, 0.8]
        shm.publish(2, frame)
        missing = subprocess.run(
            [str(exe), DEFAULT_UUID, shm_prefix], capture_output=True, text=True
        )
        assert missing.returncode == 2 and "not in the index" in missing.stdout
        shm.set_uuid(2, DEFAULT_UUID)
        out = subprocess.run(
            [str(exe), DEFAULT_UUID.upper(), shm_prefix], capture_output=True, text=True, timeout=60
        )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "channel 2" and len(lines) == 20
    head = next(line for line in lines if line.startswith("mHead"))
    assert "flags=0x0102" in head and "rot=(0.000000 0.000000 0.600000 0.800000)" in head


@pytest.mark.skipif(sys.platform == "win32", reason="platform: POSIX build")
def test_c_writer_and_reader_processes(tmp_path: Path, shm_prefix: str) -> None:
    exe = build(
        need(CC, "a C compiler"),
        ROOT / "tests" / "c" / "shm_cross_process.c",
        tmp_path / "shm_cross_process",
        ["-D_GNU_SOURCE", "-lrt"],
    )
    out = subprocess.run(
        [str(exe), "write", shm_prefix], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "OK reader saw channel 3" in out.stdout


def test_windows_build_under_wine(tmp_path: Path) -> None:
    """CreateFileMappingA/OpenFileMappingA path: mingw-w64 cross build, run under wine."""
    mingw = need(shutil.which("x86_64-w64-mingw32-gcc"), "mingw-w64 (gcc-mingw-w64-x86-64)")
    wine = need(shutil.which("wine64") or shutil.which("wine"), "wine (wine64)")
    exe = build(mingw, ROOT / "tests" / "c" / "shm_cross_process.c", tmp_path / "shmx.exe", [])
    env = dict(os.environ, WINEDEBUG="-all", WINEPREFIX=str(tmp_path / "wineprefix"))
    for mode, expect in (
        ("write", "OK write+read"),
        ("small", "OK viewer-sized segment respected"),
    ):
        out = subprocess.run(
            [wine, str(exe), mode, f"rjw{os.getpid()}{mode}_"],
            capture_output=True,
            text=True,
            timeout=600,
            env=env,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        assert expect in out.stdout
