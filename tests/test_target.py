"""The dummy target animation (spec 1.9) and the ``rinions target-bvh`` entry points."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from rinions.files import bvh, target
from rinions.formats import JOINT, VIEWER_JOINTS
from rinions.motion import skeleton


@pytest.fixture
def target_file(tmp_path):
    path = tmp_path / "target.bvh"
    target.write_target_bvh(path)
    return path


def test_every_viewer_joint_has_changing_keys(target_file):
    data = bvh.read_bvh(target_file)
    assert set(VIEWER_JOINTS) <= set(data.names)
    reference, keys = data.motion[0], data.motion[1:]
    for j, name in enumerate(data.names):
        col = data.column(j)
        rot_cols = [col + k for k, c in enumerate(data.channels[j]) if c.endswith("rotation")]
        assert len(rot_cols) == 3, name
        differs = np.abs(keys[:, rot_cols] - reference[rot_cols]).max(axis=1) > 0.1
        assert differs.all(), f"{name}: a key equals the reference frame"
        assert len(np.unique(keys[:, rot_cols].round(4), axis=0)) > 2, f"{name}: keys never change"


def test_hip_translation_changes(target_file):
    data = bvh.read_bvh(target_file)
    hip = data.motion[:, :3]
    assert data.channels[0][:3] == ("Xposition", "Yposition", "Zposition")
    assert (np.linalg.norm(hip[1:] - hip[0], axis=1) > 0.1).all()
    assert len(np.unique(hip[1:].round(4), axis=0)) > 2


def test_target_loops_and_fits_the_upload_limits(target_file):
    data = bvh.read_bvh(target_file)
    assert data.frame_count == 31 and len(data.names) <= bvh.MAX_JOINTS
    assert data.frame_count * data.frame_time <= bvh.MAX_ANIM_DURATION
    keys = data.motion[1:]
    step = np.abs(np.diff(keys, axis=0)).max()
    assert np.abs(keys[0] - keys[-1]).max() <= step + 1e-6  # the loop seam is one ordinary step


@pytest.mark.parametrize("pose, degrees", [("a", 37.0), ("t", 0.0)])
def test_pose_shown_without_live_data(tmp_path, pose, degrees):
    path = tmp_path / f"{pose}.bvh"
    target.write_target_bvh(path, pose=pose)
    motion = bvh.read_sl_motion(path)
    pos, _ = skeleton.forward_kinematics(motion.rotations[1])
    for side in ("Left", "Right"):
        arm = pos[JOINT[f"mElbow{side}"]] - pos[JOINT[f"mShoulder{side}"]]
        lowered = np.degrees(np.arcsin(-arm[2] / np.linalg.norm(arm)))
        assert lowered == pytest.approx(degrees, abs=2.5)


def test_cli_entry_points(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    target.add_arguments(parser)
    out = tmp_path / "t.bvh"
    args = parser.parse_args([str(out), "--fps", "20", "--seconds", "2", "--names", "qavimator"])
    assert target.run(args) == 0
    data = bvh.read_bvh(out)
    assert data.frame_count == 41 and data.names[0] == "hip"
    assert str(out) in capsys.readouterr().out
    bad = parser.parse_args([str(tmp_path / "no" / "dir.bvh")])
    assert target.run(bad) == 1
    assert "target-bvh" in capsys.readouterr().err
    assert target.run(parser.parse_args([str(out), "--seconds", "61"])) == 2  # a usage error
