"""File, demo and synthetic drivers, and the driver base helpers."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rinions.drivers import base
from rinions.drivers.file import DemoDriver, FileDriver, detect_type
from rinions.drivers.synthetic import SENSOR_VIEW_OFFSET, SyntheticDriver
from rinions.errors import DriverError, MotionFileError
from rinions.files import bvh, bvh_writer
from rinions.formats import JOINT, JOINT_COUNT, Flag
from rinions.motion import quat, skeleton
from rinions.motion.jointsets import get_joint_set


class FakeClock:
    """Stands in for the ``time`` module: sleeping advances the clock instantly."""

    def __init__(self):
        self.now = 100.0
        self.sleeps = []

    def monotonic(self):
        return self.now

    def sleep(self, seconds):
        self.sleeps.append(seconds)
        self.now += seconds


@pytest.fixture
def clip(tmp_path):
    """A 1 s BVH at 10 fps whose left elbow angle equals 10 x the frame number (degrees)."""
    angles = np.zeros((10, JOINT_COUNT, 3))
    angles[:, JOINT["mElbowLeft"], 2] = np.radians(10.0 * np.arange(10))
    root = np.zeros((10, 3))
    root[:, 0] = 0.1 * np.arange(10)
    path = tmp_path / "clip.bvh"
    bvh_writer.write_bvh(path, quat.from_euler(angles, "xyz"), root, fps=10)
    return path


def elbow_degrees(frames):
    return [round(float(np.degrees(quat.angle(f.pose.rotations[JOINT["mElbowLeft"]]))), 3)
            for f in frames]  # fmt: skip


def test_bvh_plays_as_pose_frames(clip):
    with FileDriver(path=clip, pace=False) as driver:
        frames = list(driver.frames())
    assert len(frames) == 10  # the reference frame is not played
    assert elbow_degrees(frames) == [10.0 * i for i in range(10)]
    f = frames[3]
    assert f.joint_set == "generic" and f.positions is None
    assert f.pose.flags[JOINT["mPelvis"]] == Flag.POSITION | Flag.ROTATION | Flag.TRACKING
    assert f.pose.flags[JOINT["mElbowLeft"]] & Flag.ROTATION
    assert not f.pose.flags[JOINT["mBustLeft"]]
    assert f.pose.positions[JOINT["mPelvis"], 0] == pytest.approx(0.3, abs=1e-5)
    assert f.timestamp == pytest.approx(0.3)


def test_loop_speed_start_end(clip):
    with FileDriver(path=clip, pace=False, loop=True, speed=2.0, start=0.2, end=0.5) as d:
        frames = list(itertools.islice(d.frames(), 7))
    assert elbow_degrees(frames) == [20.0, 30.0, 40.0, 20.0, 30.0, 40.0, 20.0]
    np.testing.assert_allclose([f.timestamp for f in frames], 0.05 * np.arange(7), atol=1e-9)
    with FileDriver(path=clip, pace=False, keep_reference=True) as d:
        assert elbow_degrees(d.frames())[:3] == [0.0, 0.0, 10.0]


def test_mirror_swaps_sides(clip):
    with FileDriver(path=clip, pace=False, mirror=True) as d:
        frames = list(d.frames())
    right = [np.degrees(quat.angle(f.pose.rotations[JOINT["mElbowRight"]])) for f in frames]
    np.testing.assert_allclose(right, 10.0 * np.arange(10), atol=1e-3)
    assert not np.degrees(quat.angle(frames[5].pose.rotations[JOINT["mElbowLeft"]])) > 1e-3
    assert frames[5].pose.positions[JOINT["mPelvis"], 0] == pytest.approx(0.5, abs=1e-5)


def test_pacing_follows_frame_times(clip, monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr("rinions.drivers.file.time", clock)
    with FileDriver(path=clip, speed=0.5) as d:
        frames = list(d.frames())
    assert clock.now - 100.0 == pytest.approx(frames[-1].timestamp)
    assert frames[-1].timestamp == pytest.approx(1.8)
    assert len(clock.sleeps) == 9


def test_playing_state_is_not_shared(clip):
    with FileDriver(path=clip, pace=False, loop=True) as d:
        frames = d.frames()
        first = next(frames)
        first.pose.rotations[:] = 0.0  # a consumer scribbling on its frame
        for _ in range(9):
            next(frames)
        again = next(frames)
    assert np.allclose(np.linalg.norm(again.pose.rotations, axis=1), 1.0)


def test_bad_options_and_files(tmp_path, clip):
    with pytest.raises(DriverError, match="path"):
        FileDriver().open()
    with pytest.raises(DriverError, match="speed"):
        FileDriver(path=clip, speed=0)
    with pytest.raises(DriverError, match="start"):
        FileDriver(path=clip, start=2, end=1)
    with pytest.raises(DriverError, match="no frames"), FileDriver(path=clip, start=5):
        pass
    with pytest.raises(DriverError, match="unknown option"):
        FileDriver(path=clip, looping=True)
    empty = tmp_path / "empty.bvh"
    empty.write_text("")
    with pytest.raises(MotionFileError, match="empty.bvh:1: empty"):
        detect_type(str(empty))
    other = tmp_path / "x.txt"
    other.write_text("NI_JOINTS_TEXT_FILE\n0\n PELVIS 0.1 x 0.3\n")
    with pytest.raises(MotionFileError, match="x.txt:3"):
        FileDriver(path=other).open()
    other.write_text("hello")
    with pytest.raises(MotionFileError, match="x.txt:1"):
        FileDriver(path=other).open()
    with pytest.raises(MotionFileError, match="cannot read"):
        detect_type(str(tmp_path / "missing.bvh"))


def test_name_map_option(tmp_path, clip):
    text = clip.read_text().replace("JOINT mElbowLeft", "JOINT Unterarm_L")
    renamed = tmp_path / "renamed.bvh"
    renamed.write_text(text)
    with pytest.raises(MotionFileError, match="Unterarm_L"):
        FileDriver(path=renamed).open()
    names = tmp_path / "names.txt"
    names.write_text("L_ELBOW  Unterarm_L\r\n")
    with FileDriver(path=renamed, name_map=names, pace=False) as d:
        assert elbow_degrees(d.frames())[4] == 40.0
    with FileDriver(path=renamed, ignore_unknown=True, pace=False) as d:
        frame = next(d.frames())
    assert not frame.pose.flags[JOINT["mElbowLeft"]]


def test_demo_driver_loops_the_bundled_motion():
    assert DemoDriver.availability() == (True, "")
    with DemoDriver(pace=False) as d:
        frames = list(itertools.islice(d.frames(), 1300))
    period = d.period
    assert 10.0 <= period <= bvh.MAX_ANIM_DURATION
    n = round(period * 30)
    assert frames[n].timestamp == pytest.approx(period)
    np.testing.assert_allclose(frames[n].pose.rotations, frames[0].pose.rotations)
    moving = np.degrees(quat.angle_between(frames[0].pose.rotations, frames[n // 2].pose.rotations))
    assert moving.max() > 20.0  # it is motion, not a still pose
    assert all(f.pose.flags[JOINT["mPelvis"]] & Flag.ROTATION for f in frames[:5])


# ------------------------------------------------------------------------ synthetic


@pytest.mark.parametrize("joint_set", ["nite2", "openni1", "kinect_v1", "kinect_v2", "generic"])
def test_synthetic_positions_are_the_motion_seen_by_a_sensor(joint_set):
    from rinions.motion import ground_truth as motions

    js = get_joint_set(joint_set)
    with SyntheticDriver(motion="waving", joint_set=joint_set, pace=False, seconds=1) as d:
        frames = list(d.frames())
    assert len(frames) == 30 and frames[0].joint_set == joint_set
    assert frames[0].positions.shape == (len(js), 3) and (frames[0].confidence == 1).all()
    local, root = motions.procedural_motion("waving", np.array([7 / 30]))
    world, world_rot = skeleton.forward_kinematics(local[0], root[0])
    sl, conf = js.scatter(js.to_sl(frames[7].positions), frames[7].confidence)
    fed = conf > 0
    np.testing.assert_allclose(sl[fed], (world + SENSOR_VIEW_OFFSET)[fed], atol=1e-9)
    assert (frames[0].orientations is not None) == js.orientations
    with pytest.raises(ValueError):
        frames[0].positions[0, 0] = 1.0  # read-only views into the precomputed loop


def test_synthetic_options_and_pacing(monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr("rinions.drivers.synthetic.time", clock)
    with SyntheticDriver(motion="idle", fps=10, seconds=2) as d:
        frames = list(d.frames())
    assert len(frames) == 20 and frames[-1].timestamp == pytest.approx(1.9)
    assert clock.now - 100.0 == pytest.approx(1.9)
    with pytest.raises(DriverError, match="dancing"):
        SyntheticDriver(motion="dancing")
    with pytest.raises(DriverError, match="nite3"):
        SyntheticDriver(joint_set="nite3").open()
    with SyntheticDriver(motion="walking", pace=False) as d:  # endless by default
        assert len(list(itertools.islice(d.frames(), 200))) == 200


@pytest.mark.parametrize("joint_set", ["nite2", "kinect_v2"])
def test_synthetic_motion_survives_the_solver(joint_set):
    """The solver reproduces every measured bone; all the error left is the One Euro lag.

    A bone whose two ends are measured is aimed exactly (0 degrees unfiltered). With the
    default chain, the solved bone is the bone between the *filtered* joint positions, so
    its error is the filter's own lag on 1 Hz waving (up to 13.1 degrees on the forearm).
    """
    from rinions.motion import ground_truth as motions
    from rinions.motion import solver as solver_module
    from rinions.motion.filters import OneEuro

    local, root = motions.procedural_motion("waving", np.arange(60) / 30)
    truth, _ = skeleton.forward_kinematics(local, root)
    filtered = truth.copy()
    OneEuro().apply_batch(filtered, np.ones((60, 34), dtype=bool), np.arange(60) / 30)
    bones = [(JOINT[a], JOINT[b]) for a, b in (("mShoulderLeft", "mElbowLeft"),
             ("mElbowLeft", "mWristLeft"), ("mHipRight", "mKneeRight"))]  # fmt: skip
    bones = np.array(bones)
    # 1e-5 degrees: arccos of a dot product near 1 resolves about 1e-6 degrees (2.1e-8 rad).
    for filters, reference in ((None, filtered), ((), truth)):
        solver = solver_module.Solver(joint_set, filters=filters)
        with SyntheticDriver(motion="waving", joint_set=joint_set, pace=False, seconds=2) as d:
            poses = [solver.solve(f) for f in d.frames()]
        assert all(p.tracking for p in poses)
        solved, _ = skeleton.forward_kinematics(np.array([p.rotations for p in poses]))
        err = motions.direction_errors(reference, solved, bones)
        assert err.max() < 1e-5, (filters, err.max())
    lag = motions.direction_errors(truth, filtered, bones)
    assert 5.0 < lag.max() < 14.0  # the filter does smooth (and lags) here


# ------------------------------------------------------------------------- base helpers


def test_joint_tokens_match_sdk_spellings():
    assert base.joint_tokens("NITE_JOINT_LEFT_SHOULDER") == base.joint_tokens("ShoulderLeft")
    assert base.joint_tokens("JointType_HandTipLeft") == base.joint_tokens("HAND_TIP_LEFT")
    assert base.joint_tokens("SpineBase") != base.joint_tokens("SPINE_MID")
    rows = base.slot_map(get_joint_set("kinect_v2").names, ["JointType_SpineShoulder", "Head"])
    assert rows.tolist() == [20, 3]
    with pytest.raises(DriverError, match="Tail"):
        base.slot_map(get_joint_set("nite2").names, ["Tail"])


@settings(max_examples=100, deadline=None)
@given(st.lists(st.dictionaries(st.integers(1, 6), st.floats(0.5, 5.0), max_size=4), max_size=12))
def test_user_chooser_picks_a_tracked_user_and_sticks(scenes):
    chooser = base.UserChooser("nearest")
    previous = None
    for distances in scenes:
        chosen = chooser.choose(distances)
        if not distances:
            assert chosen is None
        elif previous in distances:
            assert chosen == previous
        else:
            assert distances[chosen] == min(distances.values())
        previous = chosen
    with pytest.raises(DriverError):
        base.UserChooser("tallest")


def test_bundled_demo_is_what_the_generator_makes(tmp_path):
    import runpy
    from pathlib import Path

    from rinions.drivers.file import demo_motion_path

    tool = Path(__file__).resolve().parents[1] / "tools" / "make_demo_motion.py"
    made = tmp_path / "demo.bvh"
    assert runpy.run_path(str(tool))["main"]([str(made)]) == 0
    data, shipped = bvh.read_bvh(made), bvh.read_bvh(demo_motion_path())
    assert data.names == shipped.names and data.frame_time == shipped.frame_time
    np.testing.assert_allclose(data.motion, shipped.motion, atol=2e-6)  # print rounding
    assert data.frame_count * data.frame_time <= bvh.MAX_ANIM_DURATION  # uploadable too
