"""Finding 6 of the trust issue: junk must not reach shared memory, nor hold its channels.

Both receive engines (Python reference and C) get the same datagrams: finite garbage
(non-unit quaternions, positions above 1e6, a quaternion (0, 0, 1e38, 1)) is dropped per
record and counted, near-unit rotations are normalised, and a channel whose sender went
silent is freed, so UUIDs that came and went cannot fill the 21 channels and lock out the
client's own echo. On the old main every assertion on what shared memory holds failed.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from client_support import make_uuid
from conftest import require_c
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from rinions.formats import JOINT_COUNT, Flag
from rinions.net.client.channels import (
    DEFAULT_RELEASE_AFTER,
    POSITION_LIMIT,
    ROTATION_LENGTH,
    RemoteChannels,
)
from rinions.net.codec import DecodedJoints
from rinions.shm.segments import SegmentSet

ENGINES = ["python", "c"]
BOTH = Flag.ROTATION | Flag.POSITION


class _Engine:
    """An engine and its drop counts (the C engine counts records in C, datagrams in ours)."""

    def __init__(self, name: str, shm: SegmentSet, **kw) -> None:
        self.counter: Counter = Counter()
        if name == "python":
            self.engine = RemoteChannels(shm, self.counter, **kw)
        else:
            require_c("client")
            from rinions.net.client.channels_native import NativeRemoteChannels

            self.engine = NativeRemoteChannels(shm, self.counter, **kw)

    def drops(self) -> Counter:
        native = getattr(self.engine, "drop_counts", None)
        return +(self.counter + (native() if native is not None else Counter()))


def _engine(name: str, shm: SegmentSet, **kw) -> _Engine:
    return _Engine(name, shm, **kw)


def _drops(wrapped: _Engine) -> Counter:
    return wrapped.drops()


def _joints(numbers, modes, positions, rotations) -> DecodedJoints:
    return DecodedJoints(
        np.asarray(numbers, np.uint16), np.asarray(modes, np.uint16),
        np.asarray(positions, np.float64).reshape(-1, 3),
        np.asarray(rotations, np.float64).reshape(-1, 4),
    )  # fmt: skip


@pytest.fixture(params=ENGINES)
def rig(request, shm_prefix):
    shm = SegmentSet(shm_prefix + request.param[0])
    try:
        yield request.param, shm
    finally:
        shm.close()


def test_garbage_records_are_dropped_and_counted_the_rest_normalised(rig) -> None:
    name, shm = rig
    engine = _engine(name, shm)
    joints = _joints(
        [0, 1, 2, 3, 4],
        [BOTH, Flag.ROTATION, Flag.ROTATION, BOTH, Flag.ROTATION],
        [[0.1, 0.2, 0.3], [0, 0, 0], [0, 0, 0], [2e6, 0, 0], [0, 0, 0]],
        [[0, 0, 0, 1.3], [0, 0, 1e38, 1], [0, 0.6, 0, 0.8], [0, 0, 0, 1], [0, 0, 0, 0]],
    )
    channel = engine.engine.write(make_uuid(1).encode(), 100, joints, 1.0)
    assert channel is not None
    frame = shm.read_channel(channel)
    np.testing.assert_allclose(frame.rotations[0], [0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(frame.rotations[2], [0, 0.6, 0, 0.8], atol=1e-12)
    np.testing.assert_allclose(frame.positions[0], [0.1, 0.2, 0.3])
    assert not frame.flags[1] & Flag.ROTATION  # (0, 0, 1e38, 1) never written
    assert not frame.flags[3] & Flag.POSITION  # 2e6 m never written
    assert not frame.flags[4] & Flag.ROTATION  # a zero quaternion is no rotation
    drops = _drops(engine)
    assert drops["absurd_rotation"] == 2 and drops["absurd_position"] == 1


def test_a_datagram_of_garbage_only_takes_no_channel(rig) -> None:
    name, shm = rig
    engine = _engine(name, shm)
    joints = _joints([0], [Flag.ROTATION], [[0, 0, 0]], [[0, 0, 1e38, 1]])
    assert engine.engine.write(make_uuid(2).encode(), 100, joints, 1.0) is None
    assert engine.engine.channels_in_use == 0
    assert _drops(engine)["empty"] == 1


def test_silent_senders_free_their_channels_for_the_echo(rig) -> None:
    name, shm = rig
    engine = _engine(name, shm, release_after=2.0)
    good = _joints([0], [BOTH], [[0, 0, 0]], [[0, 0, 0, 1]])
    for n in range(30):  # fuzzed UUIDs: every channel taken
        engine.engine.write(make_uuid(100 + n).encode(), 100, good, 10.0)
    assert engine.engine.channels_in_use == 21
    own = make_uuid(999).encode()
    assert engine.engine.write(own, 200, good, 11.0) is None  # channels_full
    assert engine.engine.expire(11.5) == 0  # silent for 1.5 s: kept
    assert engine.engine.expire(12.5) == 21
    assert engine.engine.channels_in_use == 0
    assert all(uuid is None for uuid in shm.index_uuids()[1:])
    assert engine.engine.write(own, 300, good, 13.0) is not None  # the echo finds a channel
    assert _drops(engine)["idle_released"] == 21


def test_release_is_on_by_default_and_zero_keeps_channels(shm_prefix) -> None:
    assert DEFAULT_RELEASE_AFTER > 0
    shm = SegmentSet(shm_prefix)
    try:
        engine = RemoteChannels(shm, Counter(), release_after=0)
        engine.write(make_uuid(3).encode(), 100, _joints([0], [BOTH], [[0] * 3], [[0, 0, 0, 1]]), 0)
        assert engine.expire(1e6) == 0 and engine.channels_in_use == 1
    finally:
        shm.close()


_value = st.one_of(
    st.floats(-2.0, 2.0), st.floats(-1e38, 1e38), st.sampled_from([0.0, 1e6, -1e6, 999.9])
)
_record = st.tuples(
    st.integers(0, JOINT_COUNT - 1),
    st.sampled_from([int(BOTH), int(Flag.ROTATION), int(Flag.POSITION), 0x0100]),
    st.lists(_value, min_size=3, max_size=3),
    st.lists(_value, min_size=4, max_size=4),
)


@settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(records=st.lists(_record, min_size=1, max_size=12))
@example(records=[(0, int(BOTH), [0.0, 0.0, 0.0], [0.0, 0.0, 1e38, 1.0])])
def test_both_engines_write_only_sane_values_and_agree(records, shm_prefix) -> None:
    require_c("client")
    joints = _joints(*zip(*records))
    frames = {}
    for name in ENGINES:
        shm = SegmentSet(f"{shm_prefix}{name[0]}h")
        try:
            engine = _engine(name, shm)
            channel = engine.engine.write(make_uuid(4).encode(), 100, joints, 1.0)
            frames[name] = None if channel is None else shm.read_channel(channel)
            drops = _drops(engine)
            frames[name + "drops"] = drops
        finally:
            shm.close()
    assert frames["pythondrops"] == frames["cdrops"]
    python, c = frames["python"], frames["c"]
    assert (python is None) == (c is None)
    if python is None:
        return
    np.testing.assert_array_equal(python.flags, c.flags)
    written = (python.flags & Flag.ROTATION) != 0
    np.testing.assert_allclose(python.rotations[written], c.rotations[written], atol=1e-6)
    placed = (python.flags & Flag.POSITION) != 0
    np.testing.assert_allclose(python.positions[placed], c.positions[placed], rtol=1e-6)
    for frame in (python, c):  # the viewer's float32 record: unit within its precision
        assert np.all(np.isfinite(frame.rotations)) and np.all(np.isfinite(frame.positions))
        lengths = np.linalg.norm(frame.rotations[written], axis=1)
        np.testing.assert_allclose(lengths, 1.0, atol=1e-5)
        assert np.all(np.abs(frame.positions[placed]) <= POSITION_LIMIT * (1 + 1e-6))
    assert ROTATION_LENGTH[0] < 1 < ROTATION_LENGTH[1]


def test_the_limits_are_the_same_in_both_languages() -> None:
    require_c("client")
    from rinions.net.client.channels_native import limits

    assert limits() == (*ROTATION_LENGTH, POSITION_LIMIT)
