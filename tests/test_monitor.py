"""``rinions monitor`` reads shared memory the way the patched viewer does."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from rinions import cli, monitor
from rinions.formats import JOINT, LAST_NETWORK_CHANNEL, Flag
from rinions.frame import PoseFrame
from rinions.shm import segments as shm

UUID_A = "aaaaaaaa-1111-2222-3333-444444444444"
UUID_B = "bbbbbbbb-1111-2222-3333-444444444444"


@pytest.fixture
def writer(shm_prefix):
    segments = shm.SegmentSet(shm_prefix)
    yield segments
    segments.close()


def pose(angle_deg: float = 30.0) -> PoseFrame:
    frame = PoseFrame()
    frame.flags[:] = Flag.ROTATION | Flag.TRACKING
    frame.flags[0] |= Flag.POSITION
    frame.positions[0] = (0.5, -0.25, 1.0)
    frame.rotations[JOINT["mHead"]] = Rotation.from_euler("z", angle_deg, degrees=True).as_quat()
    frame.rotations[JOINT["mElbowLeft"]] = Rotation.from_euler("y", 90, degrees=True).as_quat()
    return frame


def test_channel_in_use_shows_uuid_joints_root_and_angles(writer):
    writer.set_local_uuid(UUID_A)
    writer.publish(0, pose())
    views = monitor.Monitor(writer.prefix).sample()
    assert len(views) == 1
    view = views[0]
    assert (view.channel, view.uuid, view.viewer_visible) == (0, UUID_A, True)
    assert len(view.live_joints) == 19 and view.tracking
    assert view.root_position == [0.5, -0.25, 1.0]
    assert view.head_roll_pitch_yaw[2] == pytest.approx(30.0, abs=0.01)
    assert view.angles_deg["mElbowLeft"] == pytest.approx(90.0, abs=0.01)
    assert view.age_s is None  # no change observed yet


def test_an_unchanged_channel_explains_its_age_on_screen(writer):
    writer.set_local_uuid(UUID_A)
    writer.publish(0, pose())
    mon = monitor.Monitor(writer.prefix)
    text = monitor.format_text(mon.sample())
    assert "age -" in text and "still pose" in text and "no time stamp" in text
    writer.publish(0, pose(40.0))
    moving = monitor.format_text(mon.sample())
    assert "age 0." in moving and "still pose" not in moving


def test_only_written_joints_are_live(writer):
    frame = PoseFrame()
    frame.flags[JOINT["mHead"]] = Flag.ROTATION
    writer.set_uuid(4, UUID_B)
    writer.publish(4, frame)
    (view,) = monitor.Monitor(writer.prefix).sample()
    assert view.channel == 4 and view.live_joints == ["mHead"] and not view.tracking


def test_viewer_visibility_follows_index_scan(writer):
    writer.set_local_uuid(UUID_A)
    writer.set_uuid(2, UUID_A.upper())  # echo of the local UUID: slot 0 wins in the viewer
    writer.set_uuid(LAST_NETWORK_CHANNEL, UUID_B)  # channel 21: the viewer maps 0..20 only
    views = {v.channel: v for v in monitor.Monitor(writer.prefix).sample()}
    assert views[0].viewer_visible
    assert not views[2].viewer_visible
    assert not views[LAST_NETWORK_CHANNEL].viewer_visible


def test_age_measures_time_since_last_change(writer):
    writer.set_local_uuid(UUID_A)
    writer.publish(0, pose(10))
    mon = monitor.Monitor(writer.prefix)
    mon.sample(now=100.0)
    writer.publish(0, pose(20))
    mon.sample(now=101.0)
    (view,) = mon.sample(now=103.5)
    assert view.age_s == pytest.approx(2.5)


def test_once_json_command(writer, capsys):
    writer.set_local_uuid(UUID_A)
    writer.publish(0, pose(45))
    assert cli.main(["monitor", "--prefix", writer.prefix, "--once", "--json",
                     "--window", "0"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["prefix"] == writer.prefix
    (channel,) = data["channels"]
    assert channel["uuid"] == UUID_A
    head = np.array(channel["rotations"]["mHead"])
    np.testing.assert_allclose(head, Rotation.from_euler("z", 45, degrees=True).as_quat(),
                               atol=1e-6)


def test_nothing_running_gives_empty_snapshot(capsys, shm_prefix):
    prefix = shm_prefix
    assert cli.main(["monitor", "--prefix", prefix, "--once", "--json", "--window", "0"]) == 0
    assert json.loads(capsys.readouterr().out)["channels"] == []
    assert cli.main(["monitor", "--prefix", prefix, "--once", "--window", "0"]) == 0
    assert "no channel in use" in capsys.readouterr().out


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_angles_match_scipy(q):
    q = np.array(q) / np.linalg.norm(q)
    expected = np.degrees(Rotation.from_quat(q).magnitude())
    assert monitor.rotation_angles_deg(q) == pytest.approx(expected, abs=1e-6)
    roll, pitch, yaw = monitor.roll_pitch_yaw_deg(q)
    assume(abs(pitch) < 89.0)  # at gimbal lock roll and yaw are not separable
    rebuilt = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True)
    assert np.degrees((rebuilt.inv() * Rotation.from_quat(q)).magnitude()) < 0.05


class BusyAfterFirstRead:
    """A reader whose channel reads report "busy" (a writer mid-frame) after the first one."""

    def __init__(self, segments):
        self._segments = segments
        self.reads = 0

    def __getattr__(self, name):
        return getattr(self._segments, name)

    def snapshot(self, channel):
        self.reads += 1
        if self.reads > 1:
            raise shm.ShmBusy("writer mid-frame")
        return self._segments.snapshot(channel)


def test_busy_channel_shows_the_last_good_read(writer):
    writer.set_local_uuid(UUID_A)
    writer.publish(0, pose(10))
    reader = BusyAfterFirstRead(shm.SegmentSet(writer.prefix, writable=False, clear=False))
    mon = monitor.Monitor(writer.prefix, segments=reader)
    (good,) = mon.sample()
    assert mon.sample() == [good] and reader.reads == 2
    mon.close()
