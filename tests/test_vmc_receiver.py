"""The VMC receiver and driver: frame completeness, model state, silence, hostile input."""

from __future__ import annotations

import importlib.util
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from rinions.config import RunConfig
from rinions.drivers.vmc import VmcDriver
from rinions.errors import DriverError
from rinions.formats import JOINT
from rinions.frame import PoseFrame, SensorFrame
from rinions.pipeline import make_solver
from rinions.vmc.bones import BONE_INDEX
from rinions.vmc.receiver import VmcState


def _load_fake():
    """tests/fakes/vmc_performer.py by path: the fakes folder stays off sys.path (it also
    holds fake SDK packages that other tests must not import by accident)."""
    path = Path(__file__).parent / "fakes" / "vmc_performer.py"
    spec = importlib.util.spec_from_file_location("vmc_performer", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


fake = _load_fake()

TURN = tuple(Rotation.from_euler("y", 40, degrees=True).as_quat())


def feed_all(state: VmcState, datagrams) -> int:
    return sum(state.feed(d, 0.0) for d in datagrams)


# -- frames --------------------------------------------------------------------------------


def test_a_frame_spread_over_bundles_completes_on_its_time_mark():
    state = VmcState()
    datagrams = fake.frame_datagrams({"Head": TURN}, 1.5, bones_per_bundle=5)
    assert len(datagrams) >= 6  # the performer split it
    assert feed_all(state, datagrams[:-1]) == 0  # no /VMC/Ext/T yet: not complete
    assert feed_all(state, datagrams[-1:]) == 1
    assert state.sender_time == 1.5 and state.time_marked(0.5)
    unmapped = [b for b in fake.HUMANOID_BONES if b not in BONE_INDEX]  # Jaw, fingers
    assert state.counts.unknown_bones == len(unmapped) == 13  # ignored, not errors
    assert state.counts.ignored == len(fake.BLEND_SHAPES) + 1
    assert state.counts.malformed == 0
    np.testing.assert_allclose(state.take()[0][BONE_INDEX["Head"]], TURN, atol=1e-7)


def test_single_messages_work_as_bundles_do():
    a, b = VmcState(), VmcState()
    feed_all(a, fake.frame_datagrams({"LeftHand": TURN}, 0.0))
    feed_all(b, fake.frame_datagrams({"LeftHand": TURN}, 0.0, bundled=False))
    for x, y in zip(a.take(), b.take()):
        np.testing.assert_array_equal(x, y)
    assert b.counts.frames == 1


def test_a_sender_without_time_marks_is_recognised():
    state = VmcState()
    feed_all(state, fake.frame_datagrams({}, 0.0, time_marks=False))
    assert state.fresh and not state.time_marked(0.0)


def test_model_state():
    state = VmcState()
    state.feed(fake.osc_message("/VMC/Ext/OK", 0), 0.0)
    assert state.lost
    state.feed(fake.osc_message("/VMC/Ext/OK", 1, 3, 0, 1), 0.0)
    assert not state.lost and state.state_note is None
    state.feed(fake.osc_message("/VMC/Ext/OK", 1, 3, 0, 0), 0.0)  # V2.7: tracking lost
    assert state.lost
    state.feed(fake.osc_message("/VMC/Ext/OK", 1, 9, 0, 1), 0.0)
    assert state.counts.unknown_state == 1 and "9" in state.state_note
    state.state_note = None  # reported
    state.feed(fake.osc_message("/VMC/Ext/OK", 1, 9, 0, 1), 0.0)
    assert state.counts.unknown_state == 2 and state.state_note is None  # not again


# -- hostile input -------------------------------------------------------------------------

_GOOD = fake.frame_datagrams({"Head": TURN}, 2.0)


def _nested(depth: int) -> bytes:
    inner = fake.osc_message("/VMC/Ext/T", 1.0)
    for _ in range(depth):
        inner = fake.osc_bundle([inner])
    return inner


@pytest.mark.parametrize(
    "datagram",
    [
        b"",
        b"#bundle\0",  # no time tag
        b"#bundle\0" + b"\0" * 8 + struct.pack(">i", 0x7FFFFFF0) + b"/VMC",  # huge size
        b"#bundle\0" + b"\0" * 8 + struct.pack(">i", -8) + b"\0" * 8,  # negative size
        fake.osc_string("/VMC/Ext/Bone/Pos") + fake.osc_string("," + "f" * 5000),  # huge count
        fake.osc_string("/VMC/Ext/Bone/Pos") + b",sff",  # tags not terminated
        b"\xff\xfe/VMC\0\0\0\0,s\0\0\xff\xff\0\0",  # not UTF-8
        b"#bundle\0" * 3000,  # nesting without end
        _nested(40),  # sizes right, but nested deeper than any performer does
        fake.osc_bundle([b"#bundle\0" + b"\0" * 8 + struct.pack(">i", -4)]),  # inner negative
        b"garbage that is not OSC at all",
    ],
)
def test_garbage_never_raises_and_counts(datagram):
    state = VmcState()
    assert state.feed(datagram, 0.0) == 0
    assert state.counts.malformed == 1


@pytest.mark.parametrize(
    "message",
    [
        fake.osc_message("/VMC/Ext/Bone/Pos", "Head", 0, 0, 0, 0, 0, 0, 1) [:-4],  # truncated
        fake.osc_message("/VMC/Ext/Bone/Pos", "Head", 0.0, 0.0, 0.0),  # too few arguments
        fake.osc_message("/VMC/Ext/Bone/Pos", 5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),  # no name
        fake.osc_message("/VMC/Ext/Bone/Pos", "Head", "x", 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
        fake.osc_message("/VMC/Ext/Bone/Pos", "Head", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # zero q
        fake.osc_message("/VMC/Ext/Bone/Pos", "Head", 0.0, 0.0, 0.0, float("nan"), 0.0, 0.0, 1.0),
        fake.osc_message("/VMC/Ext/Root/Pos", "root", 0.0, 0.0),
        fake.osc_message("/VMC/Ext/T", "now"),
        fake.osc_message("/VMC/Ext/OK", 1.0),
        fake.osc_message("/VMC/Ext/OK", 1, 2),
    ],
)
def test_wrong_arguments_are_skipped_and_counted(message):
    state = VmcState()
    before = [x.copy() for x in state.take()]
    assert state.feed(fake.osc_bundle([message]), 0.0) == 0
    assert state.counts.malformed == 1
    for x, y in zip(before, state.take()):
        np.testing.assert_array_equal(x, y)


def test_nesting_a_performer_might_use_is_fine():
    assert VmcState().feed(_nested(3), 0.0) == 1


@given(st.binary(max_size=600))
def test_random_bytes_never_raise(data):
    state = VmcState()
    state.feed(data, 0.0)
    assert state.counts.datagrams == 1


@given(st.integers(0, len(_GOOD[0]) - 1), st.integers(0, 255), st.booleans())
def test_damaged_real_bundles_never_raise(at, value, cut):
    data = bytearray(_GOOD[0])
    if cut:
        data = data[:at]
    else:
        data[at] = value
    state = VmcState()
    state.feed(bytes(data), 0.0)
    rotations = state.take()[0]
    np.testing.assert_allclose(np.linalg.norm(rotations, axis=1), 1.0)  # never a bad quaternion


# -- the driver on a real socket -------------------------------------------------------------


class Collect:
    """Run ``driver.frames()`` in a thread and keep what it yields."""

    def __init__(self, driver: VmcDriver) -> None:
        self.driver = driver
        self.frames: list[SensorFrame] = []
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        for frame in self.driver.frames():
            self.frames.append(frame)

    def __enter__(self) -> Collect:
        self.driver.open()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.driver.close()
        self._thread.join(5)

    def wait(self, predicate, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self.frames):
                return True
            time.sleep(0.01)
        return False


def _driver(**options) -> VmcDriver:
    return VmcDriver(port=0, bind="127.0.0.1", **options)


def pose_at(t: float) -> dict:
    return {"LeftUpperArm": tuple(Rotation.from_euler("z", 30 + 10 * t, degrees=True).as_quat())}


def test_driver_yields_one_frame_per_time_mark_and_survives_garbage():
    with Collect(_driver()) as run:
        with fake.Performer(run.driver.address, pose_at, rate=60.0) as performer:
            for junk in (b"junk", b"#bundle\0\0\0", fake.osc_string("/VMC/Ext/T")):
                performer.sock.sendto(junk, run.driver.address)
            assert run.wait(lambda f: len(f) >= 30)
        time.sleep(0.1)
        sent = len(performer.sent)
    tracked = [f for f in run.frames if f.tracking]
    assert sent - 2 <= len(tracked) <= sent
    assert run.driver.counts.malformed >= 3
    last = tracked[-1].pose.rotations[JOINT["mShoulderLeft"]]
    assert abs(abs(np.dot(last, [0, 0, 0, 1])) - 1) > 1e-3  # the arm moved


def test_driver_without_time_marks_uses_its_rate():
    with Collect(_driver(rate=20)) as run, fake.Performer(
        run.driver.address, pose_at, rate=60.0, time_marks=False
    ):
        time.sleep(1.0)
    tracked = [f for f in run.frames if f.tracking]
    assert 12 <= len(tracked) <= 24  # about 20 per second, not 60


def test_driver_without_a_sender_still_lets_the_pipeline_end():
    from rinions.pipeline import Outputs, Pipeline

    driver = _driver()
    driver.open()
    try:
        run = Pipeline(driver, lambda js: make_solver(RunConfig(), js), Outputs(None, local=False),
                       seconds=1.0)  # fmt: skip
        started = time.monotonic()
        assert run.run() == 0
        assert time.monotonic() - started < 3.0
        assert 1 <= run.counters.frames_in <= 4 and run.counters.frames_out == 0
    finally:
        driver.close()


def test_driver_reports_a_silent_sender_as_no_user(caplog):
    with Collect(_driver(silence=0.3)) as run:
        with fake.Performer(run.driver.address, pose_at):
            assert run.wait(lambda f: len(f) >= 5)
        assert run.wait(lambda f: not f[-1].tracking, 3.0)
        assert run.driver.silent
    assert "silent" in caplog.text


def test_driver_reports_a_sender_without_avatar(caplog):
    with Collect(_driver()) as run, fake.Performer(run.driver.address, pose_at, ok=(0,)):
        assert run.wait(lambda f: len(f) >= 5)
    assert not any(f.tracking for f in run.frames)
    assert "no avatar" in caplog.text


def test_bad_options_and_busy_port_are_one_line_errors():
    with pytest.raises(DriverError, match="rate"):
        VmcDriver(rate=0)
    with pytest.raises(DriverError, match="calibrate"):
        VmcDriver(calibrate="maybe")
    first = _driver()
    first.open()
    try:
        with pytest.raises(DriverError, match="cannot listen"):
            VmcDriver(port=first.address[1], bind="127.0.0.1").open()
    finally:
        first.close()


# -- into the chain: rotations, smoothing and limits apply, no mirror ---------------------------


def _frame(rotation, joint="mElbowLeft", t=0.0) -> SensorFrame:
    pose = PoseFrame(flags=np.full(34, 0x102, np.uint16), timestamp=t)
    pose.rotations[JOINT[joint]] = rotation
    return SensorFrame(t, "generic", pose=pose)


def test_the_solver_applies_limits_and_smoothing_to_vmc_frames():
    bent_back = Rotation.from_euler("z", 170, degrees=True).as_quat()  # no elbow does this
    free = make_solver(RunConfig(limits="off"), "generic").solve(_frame(bent_back))
    limited = make_solver(RunConfig(), "generic").solve(_frame(bent_back))
    np.testing.assert_allclose(free.rotations[JOINT["mElbowLeft"]], bent_back)
    assert not np.allclose(limited.rotations[JOINT["mElbowLeft"]], bent_back, atol=1e-3)
    smooth = make_solver(RunConfig(rotation_smoothing="ema", limits="off"), "generic")
    smooth.solve(_frame([0, 0, 0, 1]))
    out = smooth.solve(_frame(bent_back, t=0.033))
    assert not np.allclose(out.rotations[JOINT["mElbowLeft"]], bent_back, atol=1e-3)
    mirrored_default = make_solver(RunConfig(limits="off"), "generic")
    assert mirrored_default.mirror  # the sensor default is on, yet a VMC pose is not mirrored:
    np.testing.assert_allclose(free.rotations[JOINT["mElbowRight"]], [0, 0, 0, 1])


# -- the struct fast path agrees with python-osc -------------------------------------------


def _states_equal(a: VmcState, b: VmcState) -> None:
    for x, y in zip(a.take(), b.take()):
        np.testing.assert_array_equal(x, y)
    assert a.counts == b.counts
    assert (a.loaded, a.tracking_status, a.sender_time) == (b.loaded, b.tracking_status,
                                                            b.sender_time)  # fmt: skip


def test_fast_path_and_python_osc_agree_on_performer_frames():
    fast, reference = VmcState(), VmcState(fast=False)
    for k in range(3):
        for d in fake.frame_datagrams(pose_at(k), k, bundled=k != 1):
            assert fast.feed(d, 0.0) == reference.feed(d, 0.0)
    _states_equal(fast, reference)


@given(st.integers(0, 2), st.lists(st.tuples(st.integers(0, 1199), st.integers(0, 255)),
                                   max_size=4), st.integers(1, 1200))  # fmt: skip
def test_fast_path_and_python_osc_agree_on_damaged_frames(which, changes, cut):
    data = bytearray(_GOOD[which])
    for at, value in changes:
        if at < len(data):
            data[at] = value
    data = bytes(data[:cut])
    fast, reference = VmcState(), VmcState(fast=False)
    assert fast.feed(data, 0.0) == reference.feed(data, 0.0)
    _states_equal(fast, reference)
