"""The shared-memory core: byte layout, index, sizes, isolation, errors, lifecycle."""

from __future__ import annotations

import mmap
import os
import struct
import subprocess
import sys
import textwrap
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import pytest

from rinions import formats
from rinions.errors import ShmArgumentError, ShmBusy, ShmChannelsFull, ShmError
from rinions.formats import Flag
from rinions.frame import PoseFrame
from rinions.shm.segments import SegmentSet, ViewerReader

posix_only = pytest.mark.skipif(
    not Path("/dev/shm").is_dir(), reason="platform: needs POSIX /dev/shm"
)
UUID = formats.DEFAULT_UUID


def uuid_n(n: int) -> str:
    return f"{n:08x}-0000-4000-8000-{n:012x}"


def raw(prefix: str, name: str) -> bytes:
    """The bytes of a segment as another program sees them."""
    return Path("/dev/shm", prefix + name).read_bytes()


def sample_frame(seed: float = 1.0) -> PoseFrame:
    frame = PoseFrame()
    joints = np.array(formats.VIEWER_JOINT_NUMBERS)
    frame.flags[joints] = Flag.ROTATION | Flag.TRACKING
    frame.flags[0] |= Flag.POSITION
    frame.positions[:] = np.arange(formats.JOINT_COUNT * 3).reshape(-1, 3) * 0.01 + seed
    frame.rotations[:] = [0.0, 0.6, 0.0, 0.8]
    frame.rotations[4] = [0.5, 0.5, 0.5, 0.5]
    return frame


@posix_only
def test_record_bytes_are_the_spec_layout(shm_prefix: str) -> None:
    with SegmentSet(shm_prefix) as shm:
        frame = sample_frame()
        assert shm.publish(5, frame) == 19
        shm.set_uuid(5, UUID)
        head = raw(shm_prefix, "mHead")
        assert len(head) == 1408 and len(raw(shm_prefix, "AnimationIndex")) == 880
        rec = head[64 * 5 : 64 * 6]
        flags, number, spare1, spare2, *values = struct.unpack("<HHHH7d", rec)
        assert flags == Flag.ROTATION | Flag.TRACKING and number == formats.JOINT["mHead"]
        assert (spare1, spare2) == (0, 0)
        assert values[3:] == [0.5, 0.5, 0.5, 0.5]  # x y z w at bytes 32..63
        assert values[:3] == [0.0, 0.0, 0.0]  # no POSITION bit: position slots untouched
        pelvis = raw(shm_prefix, "mPelvis")[64 * 5 : 64 * 6]
        assert (
            struct.unpack_from("<H", pelvis, 0)[0] == Flag.ROTATION | Flag.TRACKING | Flag.POSITION
        )
        assert struct.unpack_from("<3d", pelvis, 8) == tuple(frame.positions[0])
        seq = struct.unpack_from("<I", pelvis, 4)[0]
        assert seq % 2 == 0 and seq > 0  # our seqlock extension, whole between frames
        # untouched channels and joints stay all-zero
        assert raw(shm_prefix, "mSkull") == bytes(1408)
        assert head[: 64 * 5] == bytes(64 * 5)
        index = raw(shm_prefix, "AnimationIndex")
        assert index[40 * 5 : 40 * 5 + 36] == UUID.encode()
        assert index[40 * 5 + 36 : 40 * 6] == bytes(4)
        assert index[: 40 * 5] == bytes(200)
    # closed: zero-filled and unlinked (this process created them)
    assert not list(Path("/dev/shm").glob(shm_prefix + "*"))


def test_read_back_and_partial_update(shm_prefix: str) -> None:
    with SegmentSet(shm_prefix) as shm:
        frame = sample_frame()
        shm.publish(0, frame)
        got = shm.read_channel(0)
        np.testing.assert_array_equal(got.flags, frame.flags)
        np.testing.assert_array_equal(got.rotations[frame.valid], frame.rotations[frame.valid])
        # a network-style update of rotation only keeps the previous position
        update = PoseFrame()
        update.flags[0] = Flag.ROTATION
        update.rotations[0] = [0, 0, 1, 0]
        shm.publish(0, update)
        flags, number, position, rotation = shm.read_record(0, 0)
        assert flags == Flag.ROTATION and number == 0
        np.testing.assert_array_equal(position, frame.positions[0])
        np.testing.assert_array_equal(rotation, [0, 0, 1, 0])
        shm.write_record(3, 7, Flag.POSITION, position=[1, 2, 3], number=99)
        assert shm.read_record(3, 7)[1] == 99
        shm.clear_channel(0)
        assert not shm.read_channel(0).flags.any()


def test_another_process_reads_what_we_write(shm_prefix: str) -> None:
    with SegmentSet(shm_prefix) as shm:
        shm.publish(0, sample_frame(2.0))
        shm.set_local_uuid(UUID)
        code = textwrap.dedent(
            f"""
            from rinions.shm.segments import ViewerReader
            with ViewerReader({shm_prefix!r}) as r:
                pose = r.read({UUID.upper()!r})
                print(pose.channel, *pose.positions[0], *pose.rotations[4])
            """
        )
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 0, out.stderr
        values = out.stdout.split()
        assert values[0] == "0"
        np.testing.assert_allclose([float(v) for v in values[1:4]], sample_frame(2.0).positions[0])
        assert [float(v) for v in values[4:]] == [0.5, 0.5, 0.5, 0.5]


def test_viewer_reader_rules(shm_prefix: str) -> None:
    with SegmentSet(shm_prefix) as shm, ViewerReader(shm_prefix) as viewer:
        assert viewer.read(UUID) is None  # not in the index: keyframes play
        shm.publish(2, sample_frame())
        channel = shm.allocate_channel(UUID)
        assert channel == 1
        shm.publish(channel, sample_frame(3.0))
        assert viewer.read(UUID).channel == 1
        shm.set_local_uuid(UUID)  # slot 0 is scanned first: local beats the echo
        shm.publish(0, sample_frame(4.0))
        pose = viewer.read(UUID)
        assert pose.channel == 0 and len(pose.joints) == 19
        np.testing.assert_allclose(pose.positions[0], sample_frame(4.0).positions[0])


def test_index_allocation_order_and_full_table(shm_prefix: str) -> None:
    with SegmentSet(shm_prefix) as shm:
        channels = [shm.allocate_channel(uuid_n(i)) for i in range(21)]
        assert channels == list(range(1, 22))  # 1..20 first, 21 last
        assert shm.allocate_channel(uuid_n(5).upper()) == 6  # case-insensitive: existing
        with pytest.raises(ShmChannelsFull):
            shm.allocate_channel(uuid_n(99))
        assert shm.find_channel(uuid_n(20)) == 21
        assert shm.find_channel(uuid_n(99)) is None
        # releasing frees that slot, and it is reused before 21 would be
        assert shm.release_uuid(uuid_n(3)) == 4
        assert shm.uuid_at(4) is None
        assert shm.allocate_channel(uuid_n(50)) == 4
        shm.clear_network()
        assert shm.index_uuids() == [None] * 22


def test_release_clears_the_right_channel(shm_prefix: str) -> None:
    """The original zeroes the next channel (9.1.1); we clear the one we found."""
    with SegmentSet(shm_prefix) as shm:
        a, b = shm.allocate_channel(uuid_n(1)), shm.allocate_channel(uuid_n(2))
        shm.publish(a, sample_frame())
        shm.publish(b, sample_frame())
        shm.set_local_uuid(uuid_n(1))  # a local slot with the same UUID must not be matched
        assert shm.release_uuid(uuid_n(1).upper()) == a
        assert not shm.read_channel(a).flags.any()
        assert shm.read_channel(b).flags.any()
        assert shm.uuid_at(0) == uuid_n(1) and shm.uuid_at(b) == uuid_n(2)
        assert shm.release_uuid(uuid_n(7)) is None


def test_bad_arguments_are_errors(shm_prefix: str) -> None:
    with SegmentSet(shm_prefix) as shm:
        with pytest.raises(ShmArgumentError):
            shm.write_record(0, 34, Flag.ROTATION)
        with pytest.raises(ShmArgumentError):
            shm.publish(22, sample_frame())
        with pytest.raises(ShmArgumentError):
            shm.read_channel(-1)
        with pytest.raises(ShmArgumentError):
            shm.allocate_channel("too-short")
        with pytest.raises(ShmArgumentError):
            shm.set_local_uuid(UUID + "x")
        with pytest.raises(ShmArgumentError):
            shm.publish(0, PoseFrame(flags=np.zeros(33, np.uint16)))
    with pytest.raises(ShmArgumentError):
        SegmentSet("bad/prefix")


def test_prefixes_isolate(shm_prefix: str) -> None:
    other = shm_prefix + "b_"
    with SegmentSet(shm_prefix) as one, SegmentSet(other) as two:
        one.publish(0, sample_frame())
        one.set_local_uuid(UUID)
        assert not two.read_channel(0).flags.any()
        assert two.uuid_at(0) is None


def test_second_writer_is_refused(shm_prefix: str) -> None:
    with SegmentSet(shm_prefix), pytest.raises(ShmError, match="another live writer"):
        SegmentSet(shm_prefix)


@posix_only
def test_smaller_segment_made_by_someone_else(shm_prefix: str) -> None:
    """A viewer's 21-channel objects: never write past them, never unlink them."""
    made = []
    for name in formats.SEGMENT_NAMES:
        made.append(shared_memory.SharedMemory(shm_prefix + name, create=True, size=1344))
    index = shared_memory.SharedMemory(shm_prefix + "AnimationIndex", create=True, size=840)
    made.append(index)
    try:
        with SegmentSet(shm_prefix) as shm:
            assert shm.channel_count == 21
            assert shm.segment_size(0) == 1344 and shm.segment_size(34) == 840
            shm.publish(20, sample_frame())
            with pytest.raises(ShmError, match="beyond the size"):
                shm.publish(21, sample_frame())
            channels = [shm.allocate_channel(uuid_n(i)) for i in range(20)]
            assert channels == list(range(1, 21))
            with pytest.raises(ShmChannelsFull):
                shm.allocate_channel(uuid_n(20))
            assert os.path.getsize(f"/dev/shm/{shm_prefix}mPelvis") == 1344
        # someone else's objects survive our close (zero-filled)
        assert os.path.getsize(f"/dev/shm/{shm_prefix}AnimationIndex") == 840
        assert raw(shm_prefix, "mHead") == bytes(1344)
    finally:
        for seg in made:
            seg.close()
            seg.unlink()


@posix_only
def test_stale_segments_of_a_crashed_writer_are_reopened(shm_prefix: str) -> None:
    code = textwrap.dedent(
        f"""
        import os
        from rinions.shm.segments import SegmentSet
        from rinions.frame import PoseFrame
        s = SegmentSet({shm_prefix!r})
        f = PoseFrame(); f.flags[:] = 2
        s.publish(0, f)
        s.set_local_uuid({UUID!r})
        os._exit(0)  # crash: no close, nothing unlinked
        """
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    assert raw(shm_prefix, "mPelvis")[:2] != b"\0\0"
    # a reader attached to the crashed writer's segments
    with ViewerReader(shm_prefix) as viewer:
        assert viewer.read(UUID) is not None
        with SegmentSet(shm_prefix) as shm:  # adopts and zero-fills them
            assert shm.uuid_at(0) is None and not shm.read_channel(0).flags.any()
            shm.set_local_uuid(UUID)
            shm.publish(0, sample_frame())
            assert viewer.read(UUID).channel == 0
        # the writer went away and unlinked: the reader notices and drops the mappings
        assert viewer.read(UUID) is None
        with SegmentSet(shm_prefix) as again:  # a new writer: the reader picks it up
            again.set_local_uuid(UUID)
            again.publish(0, sample_frame(5.0))
            pose = viewer.read(UUID)
            np.testing.assert_allclose(pose.positions[0], sample_frame(5.0).positions[0])
    assert not list(Path("/dev/shm").glob(shm_prefix + "*"))


def test_keep_leaves_segments(shm_prefix: str) -> None:
    shm = SegmentSet(shm_prefix, keep=True, clear=False)
    shm.publish(0, sample_frame())
    shm.close()
    with SegmentSet(shm_prefix, writable=False) as reader:
        assert reader.read_channel(0).flags.any()
    with SegmentSet(shm_prefix):
        pass  # adopt and remove


def test_reader_treats_missing_segments_as_absent(shm_prefix: str) -> None:
    with SegmentSet(shm_prefix, writable=False) as reader:
        assert reader.uuid_at(0) is None
        snap = reader.snapshot(0)
        assert snap.missing.all() and not snap.frame.flags.any()
        with pytest.raises(ShmError):
            reader.publish(0, sample_frame())


def test_read_only_mapping_cannot_be_written(shm_prefix: str) -> None:
    with SegmentSet(shm_prefix) as shm, SegmentSet(shm_prefix, writable=False) as reader:
        shm.publish(0, sample_frame())
        with pytest.raises(ShmError, match="read-only"):
            reader.set_local_uuid(UUID)
        if Path("/dev/shm").is_dir():
            with open(f"/dev/shm/{shm_prefix}mPelvis", "rb") as fh:
                view = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
                assert len(view) == 1408
                view.close()


def test_a_new_channel_holds_its_first_frame_before_the_index_names_it(shm_prefix: str) -> None:
    """A reader that finds the UUID must never see its channel empty (no all-zero pose)."""
    import threading

    uuid = uuid_n(7)
    frame = sample_frame(6.0)
    stop = threading.Event()
    # releases started and finished: a read that overlaps a release (one in progress when the
    # watcher looked the UUID up, or one started before it read) may see the cleared channel
    releases = [0, 0]
    empty_hits: list[int] = []
    found_hits: list[int] = []
    with SegmentSet(shm_prefix) as shm, SegmentSet(shm_prefix, writable=False) as reader:

        def watch() -> None:
            while not stop.is_set():
                before = releases[0]
                if releases[1] != before:
                    continue  # a release is under way
                channel = reader.find_channel(uuid)
                if channel is not None:
                    found_hits.append(channel)
                    try:
                        empty = not reader.read_channel(channel).flags.any()
                    except ShmBusy:  # the writer was descheduled mid-frame: read again later
                        continue
                    if empty and releases[0] == before:
                        empty_hits.append(channel)

        thread = threading.Thread(target=watch)
        thread.start()
        # Under load the watcher may get no time slice during a fixed number of rounds (that
        # made this test flaky): the writer goes on until the watcher has found the UUID often.
        deadline = time.monotonic() + 20.0
        rounds = 0
        try:
            while rounds < 3000 or (len(found_hits) < 200 and time.monotonic() < deadline):
                channel = shm.allocate_channel(uuid, frame)
                assert shm.allocate_channel(uuid, frame) == channel  # existing: same channel
                releases[0] += 1
                shm.release_uuid(uuid)
                releases[1] += 1
                rounds += 1
                if rounds % 500 == 0:
                    time.sleep(0.001)  # hand the GIL over even where C calls keep it
        finally:
            stop.set()
            thread.join()
        channel = shm.allocate_channel(uuid, frame)
        np.testing.assert_array_equal(shm.read_channel(channel).flags, frame.flags)
    assert found_hits, "the watcher must have seen the UUID"
    assert empty_hits == []
