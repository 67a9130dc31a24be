"""The viewer integration kit (viewer/): its keyframe-loop harness against live writers.

tests/viewer/keyframe_harness.cpp models LLKeyframeMotion patched as docs/viewer.md says;
it runs against a live ``rinions`` (Linux) and against a mingw build of the C core's
writer in the same wine server (the Windows named-mapping path).
"""

from __future__ import annotations

import json
import math
import mmap
import os
import queue
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid as uuidlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tool_support import need

from rinions.formats import JOINT, REC_OFF_SEQ, VIEWER_JOINTS, Flag
from rinions.shm import ViewerReader

ROOT = Path(__file__).resolve().parents[1]
CSRC, KIT, HERE = ROOT / "csrc", ROOT / "viewer", ROOT / "tests" / "viewer"
STRICT = ["-O2", "-Wall", "-Wextra", "-Werror", f"-I{CSRC}", f"-I{KIT}"]
STALE = 0.4  # seconds; the harness's stale-writer timeout
ANIMATED = {
    "mPelvis", "mTorso", "mChest", "mNeck", "mHead", "mCollarLeft", "mShoulderLeft",
    "mElbowLeft", "mCollarRight", "mShoulderRight", "mElbowRight", "mWristRight", "mHipLeft",
    "mKneeLeft", "mAnkleLeft", "mHipRight", "mKneeRight", "mSkull", "mFootLeft",
}  # fmt: skip
POSIX = pytest.mark.skipif(sys.platform == "win32", reason="POSIX build")


def compile_(*cmds: list[str]) -> None:
    """Run the compiler commands side by side; each must succeed."""
    procs = [subprocess.Popen(c, stderr=subprocess.PIPE, text=True) for c in cmds]
    for cmd, proc in zip(cmds, procs):
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, " ".join(cmd) + "\n" + err


class Lines:
    """A child process spoken to one line at a time (stdout read by a thread, with timeouts)."""

    def __init__(self, cmd: list[str], env: dict[str, str], timeout: float = 30.0) -> None:
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, env=env, bufsize=1,
        )  # fmt: skip
        self._lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        assert self.read(timeout) == "ready"

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line.strip())
        self._lines.put(None)

    def read(self, timeout: float = 30.0) -> str:
        try:
            line = self._lines.get(timeout=timeout)
        except queue.Empty:
            pytest.fail(f"no answer from {self.proc.args[0]} within {timeout} s")
        if line is None:
            err = self.proc.stderr.read() if self.proc.stderr else ""
            pytest.fail(f"{self.proc.args[0]} ended (rc {self.proc.wait()}): {err}")
        return line

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def ask(self, command: str, timeout: float = 30.0) -> str:
        self.send(command)
        return self.read(timeout)

    def json(self, command: str, timeout: float = 30.0) -> Any:
        return json.loads(self.ask(command, timeout))

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("quit")
                self.proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def linux_build(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The harness (g++, the kit compiled as C++ as a viewer does) and the test writer."""
    if sys.platform == "win32":
        pytest.skip("POSIX build")
    gxx = need(shutil.which("g++"), "a C++ compiler (g++)")
    cc = need(shutil.which("cc") or shutil.which("gcc"), "a C compiler")
    out = tmp_path_factory.mktemp("viewer_linux")
    harness, writer = out / "keyframe_harness", out / "frame_writer"
    compile_(
        [gxx, "-std=c++17", *STRICT, str(HERE / "keyframe_harness.cpp"),
         str(KIT / "rinions_viewer.c"), "-o", str(harness), "-lrt"],
        [cc, "-std=c99", *STRICT, "-D_GNU_SOURCE", str(HERE / "frame_writer.c"),
         str(CSRC / "shm_joint.c"), "-o", str(writer), "-lrt"],
    )  # fmt: skip
    return {"harness": harness, "writer": writer}


def new_uuid() -> str:
    return str(uuidlib.uuid4())


def env_for(prefix: str) -> dict[str, str]:
    return dict(os.environ, RINIONS_SHM_PREFIX=prefix)


def all_keyframes(frame: dict[str, Any]) -> bool:
    """Every joint shows its curve value (nothing from shared memory)."""
    for j in frame["joints"].values():
        if j["rs"] or j.get("ps") or j.get("ss"):
            return False
        assert j["r"] == j["kr"] and j.get("p") == j.get("kp")
    return True


def frame_number(frame: dict[str, Any]) -> float:
    """The writer's frame k, after checking every record of the frame carries it."""
    ks = set()
    for name, j in frame["joints"].items():
        if name in ("mSkull", "mFootLeft"):
            assert j["rs"] == 0 and j["r"] == j["kr"]  # unknown to the viewer: keyframes
            continue
        x, y, z, w = j["r"]
        assert j["rs"] == 1 and (y, z, w) == (JOINT[name], -x, 1.0)
        ks.add(x)
        if "p" in j:
            assert j["ps"] == 1 and j["p"] == [x, JOINT[name], 0.5]
        if "s" in j:
            assert j["ss"] == 0  # scale always keeps the keyframe value
    assert len(ks) == 1, ks
    return ks.pop()


def wait_for(predicate: Any, timeout: float, what: str) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


# ---- the sources themselves -----------------------------------------------------------------
def test_kit_compiles_as_c99_and_cpp17(tmp_path: Path) -> None:
    """Viewers build the kit's C into C++: both must be warning-free."""
    src = str(KIT / "rinions_viewer.c")
    gxx = need(shutil.which("g++"), "a C++ compiler (g++)")
    compile_([gxx, "-x", "c++", "-std=c++17", *STRICT, "-c", src, "-o", str(tmp_path / "a.o")])
    compile_(
        [gxx, "-x", "c++", "-std=c++17", *STRICT, "-fsyntax-only", str(KIT / "rinions_viewer.hpp")]
    )
    cc = need(shutil.which("cc") or shutil.which("gcc"), "a C compiler")
    posix = [] if sys.platform == "win32" else ["-D_POSIX_C_SOURCE=200809L"]
    compile_([cc, "-std=c99", "-pedantic", *STRICT, *posix, "-c", src, "-o", str(tmp_path / "b.o")])


@POSIX
def test_kit_calls_no_allocator_lock_or_sleep(tmp_path: Path) -> None:
    """Render-loop safety at link level: the only heap call is rv_source_open's calloc."""
    gxx = need(shutil.which("g++"), "a C++ compiler (g++)")
    nm = need(shutil.which("nm"), "nm (binutils)")
    obj = tmp_path / "kit.o"
    compile_(
        [
            gxx,
            "-x",
            "c++",
            "-std=c++17",
            *STRICT,
            "-c",
            str(KIT / "rinions_viewer.c"),
            "-o",
            str(obj),
        ]
    )
    out = subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True, check=True).stdout
    used = {line.split()[-1] for line in out.splitlines() if line.strip()}
    forbidden = ("malloc", "realloc", "_Zn", "mutex", "sleep", "futex", "sem_", "print", "puts",
                 "write", "flock", "poll", "select", "wait", "yield")  # fmt: skip
    assert not {sym for sym in used if any(word in sym for word in forbidden)}, used
    assert "calloc" in used and "shm_open" in used


@POSIX
def test_joint_table_is_the_viewers_19(linux_build: dict[str, Path], shm_prefix: str) -> None:
    harness = Lines([str(linux_build["harness"]), new_uuid()], env_for(shm_prefix))
    try:
        table = harness.json("joints")
    finally:
        harness.close()
    assert list(table) == list(VIEWER_JOINTS)
    assert table == {name: JOINT[name] for name in VIEWER_JOINTS}


# ---- against a live rinions ---------------------------------------------------------------
def start_rinions(prefix: str, uuid: str) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "rinions", "run", "--driver", "demo", "--uuid", uuid,
           "--shm-prefix", prefix, "-q", "--fps", "30"]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def check_against_reader(frame: dict[str, Any], pose: Any) -> None:
    """The harness's joints equal what rinions' own reader sees (float precision)."""
    row = {name: i for i, name in enumerate(VIEWER_JOINTS)}
    assert frame["state"] == 1 and frame["channel"] == pose.channel
    assert "mWristLeft" not in frame["joints"] and "mAnkleRight" not in frame["joints"]
    for name, j in frame["joints"].items():
        if name not in row:  # mSkull, mFootLeft: not one of the 19
            assert j["rs"] == 0 and j["r"] == j["kr"]
            continue
        i = row[name]
        flags = int(pose.flags[i])
        assert j["rs"] == bool(flags & Flag.ROTATION)
        if j["rs"]:
            np.testing.assert_allclose(j["r"], pose.rotations[i], atol=1e-6)
        if "p" in j:  # the animation has a position curve here
            assert j["ps"] == bool(flags & Flag.POSITION)
            expect = pose.positions[i] if j["ps"] else j["kp"]
            np.testing.assert_allclose(j["p"], expect, atol=1e-6)
        if "s" in j:
            assert j["ss"] == 0  # scale always keeps the keyframe value


@POSIX
def test_follows_live_rinions_and_falls_back_when_it_stops(
    linux_build: dict[str, Path], shm_prefix: str
) -> None:
    uuid = new_uuid()
    writer = start_rinions(shm_prefix, uuid)
    reader = ViewerReader(shm_prefix)
    harness = Lines([str(linux_build["harness"]), uuid.upper(), str(STALE)], env_for(shm_prefix))
    try:
        # rinions names the UUID before its first frame: all-zero records mean keyframes
        wait_for(lambda: (p := reader.read(uuid)) and p.flags.all(), 30, "rinions' first frame")
        # 1. the joints follow shared memory: frames where the reader saw no change around
        matched = 0
        for _ in range(80):
            before = reader.read(uuid)
            frame = harness.json("frame")
            after = reader.read(uuid)
            if before is None or after is None:
                continue
            if np.array_equal(before.rotations, after.rotations) and np.array_equal(
                before.positions, after.positions
            ):
                check_against_reader(frame, before)
                matched += 1
            if matched >= 8:
                break
        assert matched >= 8, f"only {matched} frames could be compared"

        bench = harness.json("bench 20000")
        assert bench["state"] == 1 and bench["sink"] == 1
        print(
            f"\nviewer kit: {bench['ns_per_frame']:.0f} ns per frame for 19 joints"
            f" (fastest batch; median {bench['ns_median']:.0f} ns on this machine)"
        )
        assert bench["ns_per_frame"] < 10_000  # target 2 us; room for a slow shared CI machine

        # 2. a clean stop clears the index: keyframes at once
        writer.send_signal(signal.SIGTERM)
        assert writer.wait(timeout=30) == 0, writer.stderr.read() if writer.stderr else ""
        frame = harness.json("frame")
        assert frame["state"] == 0 and all_keyframes(frame)

        # 3. a new rinions (new segments) is found again without restarting the viewer
        writer = start_rinions(shm_prefix, uuid)
        wait_for(lambda: harness.json("frame")["state"] == 1, 30, "the harness to follow again")

        # 4. kill -9 leaves the UUID in the index: the frozen seqlock counter turns it off
        writer.kill()
        writer.wait(timeout=30)
        killed = time.monotonic()
        frame = wait_for(
            lambda: (f := harness.json("frame"))["state"] == 3 and f, 10, "stale detection"
        )
        assert time.monotonic() - killed >= STALE * 0.9
        assert frame["channel"] == 0 and all_keyframes(frame)
    finally:
        harness.close()
        reader.close()
        if writer.poll() is None:
            writer.kill()
            writer.wait()


# ---- against the C test writer --------------------------------------------------------------
@POSIX
def test_uuid_removed_or_other_uuid_means_keyframes(
    linux_build: dict[str, Path], shm_prefix: str
) -> None:
    uuid = new_uuid()
    writer = Lines([str(linux_build["writer"]), shm_prefix, uuid], env_for(shm_prefix))
    harness = Lines([str(linux_build["harness"]), uuid, str(STALE)], env_for(shm_prefix))
    other = Lines([str(linux_build["harness"]), new_uuid(), str(STALE)], env_for(shm_prefix))
    try:
        assert frame_number(harness.json("frame")) == 0
        assert writer.ask("publish") == "1"
        assert frame_number(harness.json("frame")) == 1
        assert all_keyframes(other.json("frame"))  # a motion with another UUID
        assert writer.ask("unindex") == "ok"
        frame = harness.json("frame")
        assert frame["state"] == 0 and frame["channel"] == -1 and all_keyframes(frame)
        assert writer.ask("index") == "ok"
        assert writer.ask("publish") == "2"
        assert frame_number(harness.json("frame")) == 2
        assert writer.ask("quit") == "closed"  # a clean close clears the index
        assert all_keyframes(harness.json("frame"))
    finally:
        for proc in (other, harness, writer):
            proc.close()


@POSIX
def test_writer_dead_mid_frame_keeps_the_last_frame_then_keyframes(
    linux_build: dict[str, Path], shm_prefix: str
) -> None:
    """A counter left odd (a writer killed inside a frame): busy, then stale."""
    if not Path("/dev/shm").is_dir():
        pytest.skip("needs the segments as files in /dev/shm")
    uuid = new_uuid()
    writer = Lines([str(linux_build["writer"]), shm_prefix, uuid], env_for(shm_prefix))
    harness = Lines([str(linux_build["harness"]), uuid, str(STALE)], env_for(shm_prefix))
    try:
        assert writer.ask("publish") == "1"
        assert frame_number(harness.json("frame")) == 1
        with open(f"/dev/shm/{shm_prefix}mPelvis", "r+b") as f, mmap.mmap(f.fileno(), 0) as shm:
            (seq,) = struct.unpack_from("<I", shm, REC_OFF_SEQ)  # channel 0
            assert seq % 2 == 0 and seq > 0
            struct.pack_into("<I", shm, REC_OFF_SEQ, seq + 1)  # "mid-frame", forever
            frame = harness.json("frame")
            assert frame["state"] == 2 and frame_number(frame) == 1  # the last frame kept
            frame = wait_for(
                lambda: (f := harness.json("frame"))["state"] == 3 and f, 10, "stale detection"
            )
            assert all_keyframes(frame)
            struct.pack_into("<I", shm, REC_OFF_SEQ, seq + 2)  # a writer again
        assert frame_number(harness.json("frame")) == 1
    finally:
        harness.close()
        writer.close()


def torn_check(writer: Lines, harness: Lines, seconds: float) -> dict[str, int]:
    """Writer flat out while the harness runs frames; returns the harness's counts."""
    writer.send(f"flat {seconds + 0.5}")
    time.sleep(0.2)
    stats = harness.json(f"loop {seconds}", timeout=60 + seconds)
    frames, last_k = (int(v) for v in writer.read(60 + seconds).split())
    assert frames > 1000 and last_k >= frames
    return stats


@POSIX
def test_never_a_torn_frame_under_a_writer_flat_out(
    linux_build: dict[str, Path], shm_prefix: str
) -> None:
    uuid = new_uuid()
    writer = Lines([str(linux_build["writer"]), shm_prefix, uuid], env_for(shm_prefix))
    # a long stale time: a writer preempted on a busy machine is not a dead one here
    harness = Lines([str(linux_build["harness"]), uuid, "5"], env_for(shm_prefix))
    try:
        stats = torn_check(writer, harness, 1.5)
    finally:
        harness.close()
        writer.close()
    print(f"\nflat-out writer: {stats}")
    assert stats["torn"] == 0, stats
    assert stats["live"] > 0 and stats["distinct"] >= 2, stats
    assert stats["off"] == 0 and stats["stale"] == 0, stats


# ---- Windows named mappings, under wine -----------------------------------------------------
def test_windows_mapping_path_under_wine(tmp_path: Path) -> None:
    """mingw builds of the harness and of the C core's writer in one wine server."""
    gcc = need(shutil.which("x86_64-w64-mingw32-gcc"), "mingw-w64 (gcc-mingw-w64-x86-64)")
    gxx = need(shutil.which("x86_64-w64-mingw32-g++"), "mingw-w64 C++ (g++-mingw-w64-x86-64)")
    wine = need(shutil.which("wine64") or shutil.which("wine"), "wine (wine64)")
    harness_exe, writer_exe = tmp_path / "harness.exe", tmp_path / "writer.exe"
    prefix, uuid = f"rvw{os.getpid()}_", new_uuid()
    env = dict(env_for(prefix), WINEDEBUG="-all", WINEPREFIX=str(tmp_path / "wineprefix"))
    boot = subprocess.Popen([wine, "wineboot", "--init"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip  # the new prefix, meanwhile
    compile_(
        [gxx, "-std=c++17", *STRICT, "-static", str(HERE / "keyframe_harness.cpp"),
         str(KIT / "rinions_viewer.c"), "-o", str(harness_exe)],
        [gcc, "-std=c99", *STRICT, str(HERE / "frame_writer.c"), str(CSRC / "shm_joint.c"),
         "-o", str(writer_exe)],
    )  # fmt: skip
    boot.wait(timeout=300)
    writer = Lines([wine, str(writer_exe), prefix, uuid], env, timeout=180)
    harness = Lines([wine, str(harness_exe), uuid, str(STALE)], env, timeout=120)
    try:
        assert harness.json("joints") == {name: JOINT[name] for name in VIEWER_JOINTS}
        assert frame_number(harness.json("frame")) == 0
        assert writer.ask("publish") == "1"
        assert frame_number(harness.json("frame")) == 1
        assert writer.ask("unindex") == "ok"
        assert all_keyframes(harness.json("frame"))
        assert writer.ask("index") == "ok"
        assert frame_number(harness.json("frame")) == 1
        stats = torn_check(writer, harness, 1.0)
        assert stats["torn"] == 0 and stats["live"] > 0 and stats["distinct"] >= 2, stats
        bench = harness.json("bench 20000")
        assert bench["state"] == 1 and math.isfinite(bench["ns_per_frame"])
        print(
            f"\nviewer kit under wine: {bench['ns_per_frame']:.0f} ns per frame for 19 joints"
            f" (median {bench['ns_median']:.0f} ns)"
        )
        writer.send("crash")  # dies without clearing the index, like kill -9
        writer.proc.wait(timeout=60)
        frame = wait_for(
            lambda: (f := harness.json("frame"))["state"] == 3 and f, 10, "stale detection"
        )
        assert all_keyframes(frame)
    finally:
        harness.close()
        writer.close()
