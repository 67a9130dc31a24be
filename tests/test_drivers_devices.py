"""Device drivers against the faithful SDK fakes in tests/fakes (no hardware)."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from rinions.errors import DriverError
from rinions.motion.jointsets import get_joint_set
from rinions.motion.skeleton import SL_SKELETON

FAKES = Path(__file__).parent / "fakes"
STAND = np.array([-2.5, 0.0, -0.8])  # SL-frame shift: the user 2.5 m from the sensor


def _install_fake(monkeypatch, package: str, control: str = "_fake"):
    monkeypatch.syspath_prepend(str(FAKES))
    for name in [n for n in sys.modules if n == package or n.startswith(package + ".")]:
        monkeypatch.delitem(sys.modules, name)
    fake = __import__(f"{package}.{control}", fromlist=["_fake"])
    fake.reset()
    return fake


def _forget(package: str) -> None:
    for name in [n for n in sys.modules if n == package or n.startswith(package + ".")]:
        del sys.modules[name]


@pytest.fixture
def fake_openni(monkeypatch):
    yield _install_fake(monkeypatch, "openni")
    _forget("openni")


@pytest.fixture
def fake_kinect(monkeypatch):
    yield _install_fake(monkeypatch, "pykinect2")
    _forget("pykinect2")


@pytest.fixture
def fake_kinect_v1(monkeypatch):
    yield _install_fake(monkeypatch, "pykinect", "nui._fake")
    _forget("pykinect")


def nite_pose(distance_m: float = 2.5) -> np.ndarray:
    """The SL rest pose as NiTE would report it: (15, 3) millimetres."""
    shift = STAND + [2.5 - distance_m, 0.0, 0.0]
    return get_joint_set("nite2").from_sl(SL_SKELETON.rest_positions + shift)


def take(driver, n):
    return list(itertools.islice(driver.frames(), n))


# --------------------------------------------------------------------------- OpenNI 2


def test_openni2_user_appears_tracking_starts_frames_flow(fake_openni):
    from rinions.drivers.openni2 import OpenNI2Driver

    pose = nite_pose()
    conf = np.linspace(0.3, 1.0, 15)
    orient = np.tile([0.0, 0.0, np.sin(0.1), np.cos(0.1)], (15, 1))
    user = fake_openni.UserPose(pose, conf, orient)
    fake_openni.reset([{}, {}] + [{1: user}] * 5)
    with OpenNI2Driver() as driver:
        frames = take(driver, 7)
    assert fake_openni.called("start_skeleton_tracking") == [(1,)]
    assert [f.tracking for f in frames] == [False, False, False] + [True] * 4
    tracked = frames[-1]
    assert tracked.joint_set == "nite2" and tracked.user_id == 1
    np.testing.assert_allclose(tracked.positions, pose, atol=1e-3)  # millimetres, as NiTE
    assert 500 < tracked.positions[0, 1] < 2000  # head above the sensor, in mm not metres
    np.testing.assert_allclose(tracked.confidence, conf, atol=1e-6)
    np.testing.assert_allclose(tracked.orientations, orient, atol=1e-6)
    np.testing.assert_allclose(tracked.orientation_confidence, conf, atol=1e-6)
    assert frames[3].timestamp == pytest.approx(3 * 0.033333)
    assert not frames[0].confidence.any()


def test_openni2_lost_user_stops_valid_frames(fake_openni):
    from rinions.drivers.openni2 import OpenNI2Driver

    user = fake_openni.UserPose(nite_pose())
    fake_openni.reset([{1: user}] * 4 + [{}] * 3)
    with OpenNI2Driver() as driver:
        frames = take(driver, 7)
    assert [f.tracking for f in frames] == [False, True, True, True, False, False, False]
    lost = frames[4]
    assert lost.user_id is None and not lost.confidence.any()


def test_openni2_two_users_nearest_drives_and_stays(fake_openni):
    from rinions.drivers.openni2 import OpenNI2Driver

    far = fake_openni.UserPose(nite_pose(3.5))
    near = fake_openni.UserPose(nite_pose(2.0))
    closer = fake_openni.UserPose(nite_pose(1.5))
    fake_openni.reset([{1: far, 2: near}] * 3 + [{1: far, 2: near, 3: closer}] * 3)
    with OpenNI2Driver() as driver:
        frames = take(driver, 6)
    assert [f.user_id for f in frames] == [None, 2, 2, 2, 2, 2]  # stays with the first choice
    np.testing.assert_allclose(frames[2].positions, near.positions, atol=1e-3)


def test_openni2_user_option_picks_that_user(fake_openni):
    from rinions.drivers.openni2 import OpenNI2Driver

    far = fake_openni.UserPose(nite_pose(3.5))
    near = fake_openni.UserPose(nite_pose(2.0))
    fake_openni.reset([{1: far, 2: near}] * 3 + [{2: near}] * 2)
    with OpenNI2Driver(user=1) as driver:
        frames = take(driver, 5)
    assert [f.user_id for f in frames] == [None, 1, 1, None, None]
    np.testing.assert_allclose(frames[1].positions, far.positions, atol=1e-3)


def test_openni2_options_reach_the_sdk(fake_openni, tmp_path, monkeypatch):
    from rinions.drivers.openni2 import OpenNI2Driver

    monkeypatch.setenv("NITE2_REDIST", str(tmp_path / "nite"))
    (tmp_path / "oni").mkdir()
    (tmp_path / "take.oni").write_bytes(b"")
    fake_openni.reset([{}])
    driver = OpenNI2Driver(
        openni2_redist=str(tmp_path / "oni"), smoothing=0.4, mirror=False,
        path=tmp_path / "take.oni",
    )  # fmt: skip
    with driver:
        take(driver, 1)
    assert fake_openni.called("openni2.initialize") == [([str(tmp_path / "oni")],)]
    assert fake_openni.called("nite2.initialize") == [([str(tmp_path / "nite")],)]
    assert fake_openni.called("set_skeleton_smoothing_factor") == [(0.4,)]
    assert fake_openni.called("set_mirroring_enabled") == [(False,)]
    assert fake_openni.called("Device.open") == [(bytes(tmp_path / "take.oni"),)]
    closing = [n for n, _ in fake_openni.STATE.calls][-3:]
    assert closing == ["Device.close", "nite2.unload", "openni2.unload"]


def test_openni2_unknown_orientations_become_identity(fake_openni):
    from rinions.drivers.openni2 import OpenNI2Driver

    orient = np.tile([0.0, 0.0, 0.0, 1.0], (15, 1))
    orient[5] = 0.0  # what NiTE reports for a joint it cannot orient
    fake_openni.reset([{3: fake_openni.UserPose(nite_pose(), orientations=orient)}] * 2)
    with OpenNI2Driver() as driver:
        frame = take(driver, 2)[1]
    np.testing.assert_array_equal(frame.orientations[5], [0.0, 0.0, 0.0, 1.0])
    assert frame.orientation_confidence[5] == 0.0 and frame.orientation_confidence[4] == 1.0
    with pytest.raises(DriverError, match="smoothing"):
        OpenNI2Driver(smoothing=1.5)


def test_openni2_default_smoothing_is_the_originals(fake_openni):
    from rinions.drivers.openni2 import OpenNI2Driver

    with OpenNI2Driver():
        pass
    assert fake_openni.called("set_skeleton_smoothing_factor") == [(0.0,)]


def test_openni2_missing_native_libraries_say_what_to_install(fake_openni):
    from rinions.drivers.openni2 import OpenNI2Driver

    fake_openni.reset([], libraries_present=False)
    with pytest.raises(DriverError, match="OPENNI2_REDIST") as info:
        OpenNI2Driver().open()
    assert "NiTE2" in str(info.value)


def test_openni2_availability(fake_openni, tmp_path, monkeypatch):
    import openni.nite2
    import openni.openni2

    from rinions.drivers.openni2 import OpenNI2Driver

    for module, env in ((openni.openni2, "OPENNI2_REDIST"), (openni.nite2, "NITE2_REDIST")):
        monkeypatch.delenv(env, raising=False)  # a developer's real SDK must not interfere
        monkeypatch.setattr(module, "_default_dll_directories", [str(tmp_path / "nowhere")])
    ok, reason = OpenNI2Driver.availability()
    assert not ok and "OPENNI2_REDIST" in reason
    for env, lib in (("OPENNI2_REDIST", "libOpenNI2.so"), ("NITE2_REDIST", "libNiTE2.so")):
        folder = tmp_path / env
        folder.mkdir()
        (folder / lib).write_bytes(b"")
        monkeypatch.setenv(env, str(folder))
    monkeypatch.setattr(openni.openni2, "_dll_name", "libOpenNI2.so")
    monkeypatch.setattr(openni.nite2, "_dll_name", "libNiTE2.so")
    assert OpenNI2Driver.availability() == (True, "")


def test_openni2_without_package(monkeypatch):
    from rinions.drivers import openni2

    monkeypatch.setattr(openni2.importlib.util, "find_spec", lambda name: None)
    ok, reason = openni2.OpenNI2Driver.availability()
    assert not ok and "pip install openni" in reason


def test_openni2_frames_through_the_solver(fake_openni):
    from rinions.drivers.openni2 import OpenNI2Driver
    from rinions.formats import JOINT
    from rinions.motion import ground_truth as motions
    from rinions.motion import quat
    from rinions.motion import solver as solver_module
    from rinions.motion.skeleton import forward_kinematics

    # The rest pose: every rotation is the identity, the avatar stands where the user does.
    fake_openni.reset([{1: fake_openni.UserPose(nite_pose())}] * 4)
    solver = solver_module.Solver("nite2")
    with OpenNI2Driver() as driver:
        poses = [solver.solve(f) for f in take(driver, 4)]
    assert poses[-1].tracking
    assert np.degrees(quat.angle(poses[-1].rotations)).max() < 1e-4
    np.testing.assert_allclose(poses[-1].positions[JOINT["mPelvis"]], 0.0, atol=1e-9)
    pelvis = SL_SKELETON.rest_positions[JOINT["mPelvis"]] + STAND
    np.testing.assert_allclose(poses[-1].positions[JOINT["Avatar"]], pelvis, atol=1e-6)
    # A known waving pose with NiTE's joint orientations: every joint the solver rotates
    # comes out as the truth's local rotation (float32 millimetres: 1e-5 degrees).
    local, root = motions.procedural_motion("waving", np.array([0.4]))
    truth, world = forward_kinematics(local, root + STAND)
    nite = get_joint_set("nite2")
    sdk, orient = nite.from_sl(truth), nite.orientations_from_sl(world)
    fake_openni.reset([{1: fake_openni.UserPose(sdk[0], orientations=orient[0])}] * 4)
    solver.reset()
    with OpenNI2Driver() as driver:
        pose = [solver.solve(f) for f in take(driver, 4)][-1]
    rotated = solver.rotated_joints
    assert len(rotated) == 16 and pose.valid[rotated].all()
    err = np.degrees(quat.angle_between(pose.rotations[rotated], local[0, rotated]))
    assert err.max() < 1e-4, err
    assert np.degrees(quat.angle(local[0, rotated])).max() > 30  # not the rest pose again


# --------------------------------------------------------------------------- Kinect v2


def kinect_pose(distance_m: float = 2.5) -> np.ndarray:
    shift = STAND + [2.5 - distance_m, 0.0, 0.0]
    return get_joint_set("kinect_v2").from_sl(SL_SKELETON.rest_positions + shift)


def test_kinect_v2_bodies_states_and_orientations(fake_kinect):
    from rinions.drivers.kinect import KinectDriver

    states = np.full(25, 2)
    states[[3, 7]] = 1  # inferred
    states[[21, 23]] = 0  # not tracked
    orient = np.tile([0.0, np.sin(0.2), 0.0, np.cos(0.2)], (25, 1))
    orient[[3, 15]] = 0.0  # the SDK gives leaf joints (head, feet ...) no orientation
    body = fake_kinect.Body(72057594037931101, kinect_pose(), states, orient)
    fake_kinect.reset([{}, {4: body}, {4: body}, {}])
    with KinectDriver() as driver:
        frames = take(driver, 4)
    assert [f.tracking for f in frames] == [False, True, True, False]
    f = frames[1]
    assert f.joint_set == "kinect_v2" and f.user_id == 72057594037931101
    np.testing.assert_allclose(f.positions, kinect_pose(), atol=1e-6)  # metres
    assert f.positions[0, 2] == pytest.approx(2.5, abs=1e-6)
    expected = np.where(states == 2, 1.0, np.where(states == 1, 0.5, 0.0))
    np.testing.assert_array_equal(f.confidence, expected)
    orient[[3, 15]] = (0.0, 0.0, 0.0, 1.0)
    np.testing.assert_allclose(f.orientations, orient, atol=1e-6)
    expected[[3, 15]] = 0.0
    np.testing.assert_array_equal(f.orientation_confidence, expected)
    assert frames[2].timestamp == pytest.approx(2 * 0.0333333)
    assert fake_kinect.STATE.calls[0] == ("PyKinectRuntime", 32)  # FrameSourceTypes_Body
    assert fake_kinect.STATE.calls[-1] == ("close",)


def test_kinect_two_bodies_nearest_or_chosen(fake_kinect):
    from rinions.drivers.kinect import KinectDriver

    far, near = fake_kinect.Body(11, kinect_pose(3.0)), fake_kinect.Body(22, kinect_pose(2.0))
    fake_kinect.reset([{0: far, 5: near}] * 2)
    with KinectDriver() as driver:
        assert [f.user_id for f in take(driver, 2)] == [22, 22]
    fake_kinect.reset([{0: far, 5: near}] * 2)
    with KinectDriver(user=11) as driver:
        assert [f.user_id for f in take(driver, 2)] == [11, 11]


def test_kinect_without_sensor_explains(fake_kinect):
    from rinions.drivers.kinect import KinectDriver

    fake_kinect.reset([], sensor_present=False)
    with pytest.raises(DriverError, match="Kinect for Windows SDK 2.0"):
        KinectDriver().open()


def test_kinect_availability_off_windows(monkeypatch):
    from rinions.drivers import kinect

    monkeypatch.setattr(kinect, "_find", lambda name: False)
    monkeypatch.setattr(kinect.sys, "platform", "linux")
    ok, reason = kinect.KinectDriver.availability()
    assert not ok and "Windows" in reason and "pykinect2" in reason


def test_kinect_bad_options():
    from rinions.drivers.kinect import KinectDriver

    with pytest.raises(DriverError, match="version"):
        KinectDriver(version="3")
    with pytest.raises(DriverError, match="unknown option"):
        KinectDriver(colour=True)


# --------------------------------------------------------------------------- Kinect v1


def test_kinect_v1_skeletons(fake_kinect_v1):
    from rinions.drivers.kinect import KinectDriver

    pose = get_joint_set("kinect_v1").from_sl(SL_SKELETON.rest_positions + STAND)
    states = np.full(20, 2)
    states[7] = 1
    nearer = (6, pose - [0, 0, 1], states)
    fake_kinect_v1.reset([{}, {2: (5, pose, states)}, {2: (5, pose, states), 4: nearer}])
    with KinectDriver(version="1") as driver:
        frames = take(driver, 3)
    assert ("skeleton_engine.enabled", True) in fake_kinect_v1.STATE.calls
    assert [f.tracking for f in frames] == [False, True, True]
    assert [f.user_id for f in frames] == [None, 5, 5]
    assert frames[1].joint_set == "kinect_v1" and frames[1].timestamp == pytest.approx(0.033)
    np.testing.assert_allclose(frames[1].positions, pose, atol=1e-6)
    assert frames[1].confidence[7] == 0.5 and frames[1].confidence[0] == 1.0
    assert fake_kinect_v1.STATE.calls[-1] == ("close",)


def test_openni2_folders_given_as_options_count(fake_openni, tmp_path, monkeypatch):
    """The hint says to pass openni2_redist / nite2_redist: the check before opening honours
    them, and the pipeline asks the driver with the user's options."""
    import openni.nite2
    import openni.openni2

    from rinions import pipeline
    from rinions.drivers.openni2 import OpenNI2Driver

    for module, env in ((openni.openni2, "OPENNI2_REDIST"), (openni.nite2, "NITE2_REDIST")):
        monkeypatch.delenv(env, raising=False)
        monkeypatch.setattr(module, "_default_dll_directories", [str(tmp_path / "nowhere")])
    monkeypatch.setattr(openni.openni2, "_dll_name", "libOpenNI2.so")
    monkeypatch.setattr(openni.nite2, "_dll_name", "libNiTE2.so")
    options = {}
    for key, lib in (("openni2_redist", "libOpenNI2.so"), ("nite2_redist", "libNiTE2.so")):
        folder = tmp_path / key
        folder.mkdir()
        (folder / lib).write_bytes(b"")
        options[key] = str(folder)
    assert not OpenNI2Driver.availability()[0]
    assert OpenNI2Driver.check(options) == (True, "")
    assert pipeline.choose_driver("openni2", options=options) is OpenNI2Driver
    with pytest.raises(DriverError, match="cannot run here"):
        pipeline.choose_driver("openni2", options={})


def test_openni2_load_failure_is_one_line_said_once(fake_openni, tmp_path):
    from rinions.drivers.openni2 import OpenNI2Driver

    fake_openni.reset([{}], libraries_present=False)
    with pytest.raises(DriverError) as info:
        OpenNI2Driver(openni2_redist=str(tmp_path)).open()
    text = str(info.value)
    assert text.count("could not be loaded") == 1 and "\n" not in text
    assert str(tmp_path) in text
