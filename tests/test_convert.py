"""``rinions convert``: the run chain offline into .bvh or .jsonl, one-line errors."""

from __future__ import annotations

import numpy as np
import pytest

from rinions import cli
from rinions.files import bvh
from rinions.files.pose_jsonl import read_pose_jsonl
from rinions.files.positions import PositionsWriter
from rinions.formats import JOINT, VIEWER_JOINTS
from rinions.frame import SensorFrame
from rinions.motion import ground_truth as gt
from rinions.motion import quat
from rinions.motion.jointsets import get_joint_set
from rinions.motion.skeleton import SL_SKELETON

FRAMES = 60


@pytest.fixture
def walk(tmp_path):
    """A positions file (generic, SL frame) of the walking clip, and its truth."""
    local, root = gt.procedural_motion("walking", np.arange(FRAMES) / 30.0)
    positions, _ = SL_SKELETON.forward_kinematics(local, root)
    js = get_joint_set("generic")
    path = tmp_path / "walk.jsonl"
    writer = PositionsWriter(path, "generic")
    for i in range(FRAMES):
        writer.add(SensorFrame(i / 30.0, "generic", js.from_sl(positions[i], False)))
    writer.close()
    return path, local, root


def _bone_error(rotations: np.ndarray, truth_local: np.ndarray, root: np.ndarray) -> float:
    truth, _ = SL_SKELETON.forward_kinematics(truth_local, root)
    solved, _ = SL_SKELETON.forward_kinematics(rotations, root)
    bones = gt.compared_bones(get_joint_set("nite2").measured_mask())
    return float(gt.direction_errors(truth, solved, bones).max())


def test_convert_to_jsonl_writes_the_viewer_joints_of_the_run_chain(walk, tmp_path, capsys):
    path, local, root = walk
    out = tmp_path / "walk_solved.jsonl"
    assert cli.main(["convert", str(path), str(out), "--filter", "none", "--no-canceller"]) == 0
    assert f"wrote {FRAMES} frames to {out}" in capsys.readouterr().out
    times, rot, roots = read_pose_jsonl(out)
    np.testing.assert_allclose(times, np.arange(FRAMES) / 30.0, atol=1e-6)
    assert rot.shape == (FRAMES, len(VIEWER_JOINTS), 4)
    full = quat.identity((FRAMES, 34))
    full[:, [JOINT[n] for n in VIEWER_JOINTS]] = rot
    assert _bone_error(full, local, root) < 1.0  # an SL-frame file plays as written
    np.testing.assert_allclose(roots, root - root[0], atol=1e-6)  # start-relative root


def test_convert_mirror_option_reaches_the_solver(walk, tmp_path):
    path, local, root = walk
    plain, mirrored = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    assert cli.main(["convert", str(path), str(plain), "--filter", "none", "--no-canceller"]) == 0
    assert (
        cli.main(
            ["convert", str(path), str(mirrored), "--filter", "none", "--no-canceller", "--mirror"]
        )
        == 0
    )
    a, b = read_pose_jsonl(plain)[1], read_pose_jsonl(mirrored)[1]
    left, right = VIEWER_JOINTS.index("mShoulderLeft"), VIEWER_JOINTS.index("mShoulderRight")
    reflect = np.array([-1.0, 1.0, -1.0, 1.0])  # the mirror image of a rotation
    dot = np.abs(np.sum(a[:, left] * (b[:, right] * reflect), axis=-1))
    assert np.all(dot > 1 - 1e-6)


def test_convert_to_bvh_is_the_recorders_uploadable_file(walk, tmp_path):
    path, local, root = walk
    out = tmp_path / "walk.bvh"
    assert cli.main(["convert", str(path), str(out), "--filter", "none", "--no-canceller"]) == 0
    motion = bvh.read_sl_motion(str(out))
    assert motion.frame_count == FRAMES + 1  # the reference frame first
    assert _bone_error(motion.rotations[1:], local, root) < 1.0


def test_convert_frame_root_writes_the_root_relative_form(walk, tmp_path):
    path, _, _ = walk
    out = tmp_path / "root.jsonl"
    assert cli.main(["convert", str(path), str(out), "--frame", "root"]) == 0
    parent = tmp_path / "parent.jsonl"
    assert cli.main(["convert", str(path), str(parent)]) == 0
    assert not np.allclose(read_pose_jsonl(out)[1], read_pose_jsonl(parent)[1], atol=1e-3)


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["missing.jsonl", "out.bvh"], "no such file"),
        (["{walk}", "out.txt"], "write .bvh"),
        (["{walk}", "nowhere/out.bvh"], "does not exist"),
        (["{walk}", "out.bvh", "--frame", "root"], "frame=root"),
        (["{walk}", "{walk}"], "same file"),
    ],
)
def test_convert_errors_are_one_line(walk, tmp_path, monkeypatch, capsys, args, says):
    monkeypatch.chdir(tmp_path)
    code = cli.main(["convert", *[a.format(walk=walk[0]) for a in args]])
    err = capsys.readouterr().err
    assert code == 2 and says in err and err.count("\n") == 1, err
