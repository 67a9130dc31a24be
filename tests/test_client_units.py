"""Sans-I/O parts of the network client: clock, pacing, stats, options, channel writer."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from client_support import make_uuid, pose, transfer
from conftest import require_c, unique_prefix
from hypothesis import given, settings
from hypothesis import strategies as st

from rinions.errors import ConfigError, ProtocolError
from rinions.formats import MINUTE_CLOCK_MODULO
from rinions.net import codec as protocol
from rinions.net.client.channels import RemoteChannels
from rinions.net.client.channels_native import NativeRemoteChannels
from rinions.net.client.config import ClientConfig
from rinions.net.client.pacing import Backoff, FrameRateCap
from rinions.net.client.stats import ClientStats, RateMeter, rate_request
from rinions.net.minute_clock import minute_clock, minute_delta, minute_elapsed
from rinions.shm.segments import SegmentSet

# -- minute clock -------------------------------------------------------------------------


@given(st.integers(0, MINUTE_CLOCK_MODULO - 1), st.integers(-30000, 29999))
def test_minute_delta_recovers_signed_steps_across_the_wrap(start, step):
    later = (start + step) % MINUTE_CLOCK_MODULO
    assert minute_delta(later, start) == step


def test_minute_clock_is_milliseconds_within_the_minute():
    assert minute_clock(60.0 * 12345 + 7.25) == 7250
    assert 0 <= minute_clock() < MINUTE_CLOCK_MODULO
    assert minute_elapsed(59990, now=20) == 30  # the original's delay, wrapped


# -- pacing -------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 0.2), min_size=1, max_size=300), st.floats(5.0, 120.0))
def test_rate_cap_never_exceeds_fps_over_any_window(gaps, fps):
    cap = FrameRateCap(fps)
    times = np.cumsum(gaps)
    sent = np.array([t for t in times if cap.allow(float(t))])
    window = 1.0
    for t0 in sent:
        inside = np.count_nonzero((sent >= t0) & (sent < t0 + window))
        assert inside <= window * fps + 2.5


def test_rate_cap_keeps_every_frame_of_a_jittery_source_at_the_cap():
    rng = np.random.default_rng(1)
    cap = FrameRateCap(30)
    times = np.arange(300) / 30 + rng.uniform(-0.01, 0.01, 300)
    assert all(cap.allow(float(t)) for t in times)


def test_rate_cap_drops_the_excess_of_a_fast_source():
    cap = FrameRateCap(30)
    sent = sum(cap.allow(i / 100) for i in range(1000))  # 10 s at 100 fps
    assert 290 <= sent <= 310


def test_backoff_doubles_up_to_the_maximum_and_resets():
    backoff = Backoff(0.5, 4.0, jitter=0.0)
    assert [backoff.next_delay() for _ in range(5)] == [0.5, 1.0, 2.0, 4.0, 4.0]
    backoff.reset()
    assert backoff.next_delay() == 0.5


# -- statistics ---------------------------------------------------------------------------


def test_rate_request_follows_the_original_formula():
    assert rate_request(300, None) == 100  # default kbpf 3
    assert rate_request(300, 0) == 100  # fallback
    assert rate_request(300, 4) == 75
    assert rate_request(2000, 3) == 666
    assert rate_request(65535, 1) == 65535


def test_rate_meter_measures_rates_and_whole_kbit_packet_size():
    meter = RateMeter()
    for i in range(31):
        meter.add(504, i / 30)  # 504 bytes = 4.032 kbit
    assert meter.kbpf == 4
    assert meter.packets_per_s == pytest.approx(31, rel=0.05)
    pps, kbps = meter.rates(1.0)
    assert kbps == pytest.approx(31 * 4.032, rel=0.05)
    assert meter.rates(5.0)[0] < 1.0  # falls away when packets stop


def test_status_line_names_rates_rtt_and_drops():
    stats = ClientStats("joined", "G", 30.0, 100.0, 60.0, 200.0, 3, 2, 1, 75, 10, 20, 1,
                        drops={"fps_cap": 4})  # fmt: skip
    line = stats.status_line()
    assert "30.0 fps" in line and "rtt 3 ms" in line and "drops 4" in line


# -- options ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "changes, word",
    [
        ({"group": "G" * 17}, "group"),
        ({"group": ""}, "group"),
        ({"uuid": "x" * 35}, "uuid"),
        ({"uuid": "é" * 36}, "uuid"),
        ({"port": 0}, "port"),
        ({"client_port": 70000}, "client_port"),
        ({"fps": 0}, "fps"),
        ({"send_positions": "some"}, "send_positions"),
        ({"output": "shm"}, "output"),
        ({"max_kbps": 0}, "max_kbps"),
    ],
)
def test_bad_options_are_refused_by_name(changes, word):
    with pytest.raises(ConfigError, match=word):
        ClientConfig(**changes)


def test_default_options_match_the_issue():
    cfg = ClientConfig()
    assert (cfg.port, cfg.client_port, cfg.fps, cfg.keepalive, cfg.max_kbps) == (
        8200, 8100, 30.0, 20.0, 300)  # fmt: skip
    assert cfg.effective_silence_timeout == 60.0
    assert ClientConfig(group="G" * 16).group == "G" * 16


# -- remote channel writer (real shared memory) -------------------------------------------


@pytest.fixture
def shm(shm_prefix):
    segments = SegmentSet(shm_prefix)
    try:
        yield segments
    finally:
        segments.close()


#: the channel rules in Python (the reference) and in C (csrc/net_rx.c): same results
CHANNEL_ENGINES = [
    pytest.param(RemoteChannels, id="python"),
    pytest.param(NativeRemoteChannels, id="c"),
]  # fmt: skip
by_engine = pytest.mark.parametrize("make", CHANNEL_ENGINES)


def _decoded(uuid: str, msec: int, seed: float):
    data = transfer(uuid, msec, seed)
    header = protocol.decode_header(data)
    return header, protocol.decode_joints(data, header.num)


@by_engine
def test_channels_write_present_records_and_keep_the_rest(shm, make):
    drops = Counter()
    channels = make(shm, drops)
    uuid = make_uuid()
    h, joints = _decoded(uuid, 100, 0.25)
    assert channels.write(h.uuid, h.msec, joints, now=0.0) == 1
    got = shm.read_channel(1)
    want = pose(0.25)
    assert np.array_equal(got.flags, want.flags)
    np.testing.assert_allclose(got.rotations[want.valid], want.rotations[want.valid], atol=1e-7)
    np.testing.assert_allclose(got.positions[0], want.positions[0], atol=1e-7)
    assert shm.index_uuids()[1] == uuid
    # a record with only joint 4 leaves the other joints as they were
    only_head = pose(0.5, joints=(4,))
    only_head.flags[0] = 0
    data = protocol.encode_transfer(b"k" * 16, uuid, 1, 200, only_head)
    channels.write(uuid.encode(), 200, protocol.decode_joints(data, 1), 0.01)
    after = shm.read_channel(1)
    np.testing.assert_allclose(after.rotations[4], only_head.rotations[4], atol=1e-7)
    np.testing.assert_allclose(after.rotations[1], want.rotations[1], atol=1e-7)


@by_engine
def test_channels_drop_duplicates_and_reordered_but_resync_after_a_clock_jump(shm, make):
    drops = Counter()
    channels = make(shm, drops, resync_ms=5000, resync_after=1.0)
    uuid = make_uuid()
    for msec, seed, now in [(59990, 0.1, 0.0), (20, 0.2, 0.03), (59995, 0.3, 0.04),
                            (20, 0.4, 0.05)]:  # fmt: skip
        h, joints = _decoded(uuid, msec, seed)
        channels.write(h.uuid, h.msec, joints, now)
    assert drops["stale"] == 2
    assert shm.read_channel(1).positions[0, 0] == pytest.approx(0.2)  # newest, past the wrap
    h, joints = _decoded(uuid, 40000, 0.7)  # 20 s "back": the sender's clock was reset
    assert channels.write(h.uuid, h.msec, joints, 0.06) == 1
    assert shm.read_channel(1).positions[0, 0] == pytest.approx(0.7)


@by_engine
@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(-300, 300), min_size=2, max_size=40))
def test_channels_never_move_backwards_in_time(make, offsets):
    published: list[int] = []
    with SegmentSet(unique_prefix("tch")) as segments:

        def observe(uuid, channel, msec, frame):
            published.append(msec)

        channels = make(segments, Counter(), on_frame=observe)
        uuid = make_uuid()
        for i, offset in enumerate(offsets):  # jittered arrival order around a steady clock
            msec = (59000 + 33 * i + offset) % MINUTE_CLOCK_MODULO
            h, joints = _decoded(uuid, msec, 0.1)
            channels.write(h.uuid, msec, joints, now=i * 0.001)
    steps = [minute_delta(b, a) for a, b in zip(published, published[1:])]
    assert all(step > 0 for step in steps)


@by_engine
def test_channels_fill_1_to_21_then_count_the_refused(shm, make):
    drops = Counter()
    channels = make(shm, drops, retry_full_after=1.0)
    uuids = [make_uuid() for _ in range(22)]
    for i, uuid in enumerate(uuids):
        h, joints = _decoded(uuid, 10, i / 100)
        channels.write(h.uuid, h.msec, joints, now=0.0)
    assert shm.index_uuids()[1:] == uuids[:21]
    assert channels.channel_of(uuids[20]) == 21
    assert drops["channels_full"] == 1
    h, joints = _decoded(uuids[21], 20, 0.5)
    assert channels.write(h.uuid, h.msec, joints, now=0.5) is None  # not retried yet
    assert channels.delete(uuids[3].upper().encode()) == 4
    assert channels.write(h.uuid, h.msec, joints, now=1.5) == 4  # retried after the pause
    assert drops["channels_full"] == 2


@by_engine
def test_delete_clears_the_slot_and_the_channel(shm, make):
    channels = make(shm, Counter())
    uuid = make_uuid()
    h, joints = _decoded(uuid, 10, 0.3)
    channels.write(h.uuid, h.msec, joints, now=0.0)
    assert channels.delete(uuid.encode()) == 1
    assert shm.index_uuids()[1] is None
    assert not shm.read_channel(1).flags.any()
    assert channels.channels_in_use == 0


@by_engine
def test_bad_uuid_bytes_are_counted_not_written(shm, make):
    drops = Counter()
    channels = make(shm, drops)
    h, joints = _decoded(make_uuid(), 10, 0.3)
    assert channels.write(b"\xff" * 36, 10, joints, now=0.0) is None
    assert channels.write(b"short", 10, joints, now=0.0) is None
    assert drops["bad_uuid"] == 2
    assert shm.index_uuids()[1] is None


_OPS = st.lists(
    st.tuples(
        st.sampled_from(["write", "write", "write", "delete"]),
        st.integers(0, 3),  # which sender (two channels are free: some get refused)
        st.booleans(),  # its UUID in upper case
        st.integers(-400, 400),  # minute-clock step from the last msec
        st.sampled_from([0.0, 0.01, 0.5, 1.5]),  # time since the last operation
        st.sampled_from([(0, 1, 2, 4), (4,), (0, 3, 3, 5)]),  # joints in the datagram
    ),
    min_size=1,
    max_size=30,
)


@settings(max_examples=60, deadline=None)
@given(_OPS)
def test_c_channel_rules_leave_the_same_shared_memory_as_the_python_reference(ops):
    require_c("client")
    uuids = [make_uuid(9000 + i) for i in range(4)]
    with SegmentSet(unique_prefix("tpy")) as a, SegmentSet(unique_prefix("tc")) as b:
        for shm in (a, b):  # 19 channels taken by others: 2 left for our 4 senders
            for channel in range(1, 20):
                shm.set_uuid(channel, make_uuid(8000 + channel))
        drops_a, drops_b = Counter(), Counter()
        ref = RemoteChannels(a, drops_a, resync_ms=5000, resync_after=1.0, retry_full_after=1.0)
        nat = NativeRemoteChannels(b, drops_b, resync_ms=5000, resync_after=1.0,
                                   retry_full_after=1.0)  # fmt: skip
        msec, now = 30000, 0.0
        for i, (op, who, upper, step, pause, joints) in enumerate(ops):
            uuid = uuids[who].upper() if upper else uuids[who]
            now += pause
            if op == "delete":
                assert ref.delete(uuid.encode()) == nat.delete(uuid.encode())
                continue
            msec = (msec + step) % MINUTE_CLOCK_MODULO
            frame = pose(i / 40, joints=joints)
            data = protocol.encode_transfer(b"k" * 16, uuid, 1, msec, frame)
            decoded = protocol.decode_joints(data, protocol.decode_header(data).num)
            got = ref.write(uuid.encode(), msec, decoded, now)
            assert nat.write(uuid.encode(), msec, decoded, now) == got
        assert drops_a == drops_b
        assert a.index_uuids() == b.index_uuids()
        assert ref.channels_in_use == nat.channels_in_use
        for uuid in uuids:
            assert ref.channel_of(uuid.upper()) == nat.channel_of(uuid.upper())
        for channel in range(1, 22):
            x, y = a.read_channel(channel), b.read_channel(channel)
            assert np.array_equal(x.flags, y.flags)
            assert np.array_equal(x.positions, y.positions)
            assert np.array_equal(x.rotations, y.rotations)


# -- the one codec: C engine and the Python reference agree on what the client receives ----


def _decode_with(engine: str, data: bytes, num: int):
    try:
        return protocol.for_engine(engine).decode_joints(data, num)
    except ProtocolError as exc:
        return exc.reason


def _same(a, b) -> bool:
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    return all(
        np.array_equal(getattr(a, name), getattr(b, name))
        for name in ("numbers", "modes", "positions", "rotations")
    )


def test_client_datagrams_decode_the_same_with_both_engines():
    require_c("codec")
    uuid = make_uuid()
    for seed in (0.1, 0.2, 0.3):
        data = transfer(uuid, 10, seed)
        num = protocol.decode_header(data).num
        got = _decode_with("c", data, num)
        assert not isinstance(got, str) and _same(got, _decode_with("python", data, num))
    other = pose(0.4, joints=(0, 3, 5))  # another layout from the same sender
    data = protocol.encode_transfer(b"k" * 16, uuid, 1, 10, other)
    assert _same(_decode_with("c", data, 3), _decode_with("python", data, 3))


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast")  # the fallback, on NaN
@settings(max_examples=200, deadline=None)
@given(st.integers(64, 250), st.integers(0, 255), st.integers(0, 3))
def test_mutated_client_datagrams_get_the_same_verdict_from_both_engines(
    position, value, num_change
):
    """Mutate a client datagram: same values or the same ProtocolError reason."""
    require_c("codec")
    good = transfer(make_uuid(1), 10, 0.2)
    header = protocol.decode_header(good)
    mutated = bytearray(good)
    if position < len(mutated):
        mutated[position] = value
    num = max(0, header.num - num_change)
    assert _same(_decode_with("c", bytes(mutated), num),
                 _decode_with("python", bytes(mutated), num))  # fmt: skip


@pytest.mark.parametrize("engine", ["c", "python"])
def test_channels_write_the_same_with_either_engine(shm, engine):
    if engine == "c":
        require_c("codec")
    codec = protocol.for_engine(engine)
    channels = RemoteChannels(shm, Counter())
    data = transfer(make_uuid(), 100, 0.25)
    h = codec.decode_header(data)
    assert channels.write(h.uuid, h.msec, codec.decode_joints(data, h.num), now=0.0) == 1
    got, want = shm.read_channel(1), pose(0.25)
    assert np.array_equal(got.flags, want.flags)
    np.testing.assert_allclose(got.rotations[want.valid], want.rotations[want.valid], atol=1e-7)
