"""The BVH reader against an independent oracle: the spec's files read by a few lines of text
handling here and composed by scipy's ``Rotation.from_euler`` (not by our quaternion code).

BVH channels compose in the listed order about moving axes (intrinsic: ``Xrotation Zrotation
Yrotation`` is R = Rx·Rz·Ry, scipy's upper-case ``"XZY"``); BVH (X, Y, Z) is SL (y, z, x), a
cyclic permutation, so a BVH quaternion's vector part permutes into SL axes unchanged in sign.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rinions.files import bvh

SPEC_FILES = ("FullJoints_APose.bvh", "PSI_Pose.bvh")
SL_FROM_BVH = [2, 0, 1]  #: SL x, y, z = BVH Z, X, Y


def oracle(path: Path) -> tuple[list[str], list[list[str]], np.ndarray]:
    """Joint names, their channel lists and the MOTION values, by plain text handling."""
    names: list[str] = []
    channels: list[list[str]] = []
    lines = path.read_text().splitlines()
    motion_at = next(i for i, line in enumerate(lines) if line.strip() == "MOTION")
    for line in lines[:motion_at]:
        words = line.split()
        if words and words[0] in ("ROOT", "JOINT"):
            names.append(words[1])
        elif words and words[0] == "CHANNELS":
            assert int(words[1]) == len(words) - 2
            channels.append(words[2:])
    values = [
        [float(v) for v in line.split()] for line in lines[motion_at + 3 :] if line.strip()
    ]
    return names, channels, np.array(values)


def oracle_quaternions(channels: list[list[str]], motion: np.ndarray) -> np.ndarray:
    """(frames, joints, 4) x y z w in SL axes, composed by scipy."""
    frames = motion.shape[0]
    out = np.zeros((frames, len(channels), 4))
    col = 0
    for j, chans in enumerate(channels):
        rot = [k for k, c in enumerate(chans) if c.endswith("rotation")]
        seq = "".join(chans[k][0] for k in rot)  # e.g. "XZY", upper case: intrinsic
        q_bvh = Rotation.from_euler(seq, motion[:, [col + k for k in rot]], degrees=True).as_quat()
        out[:, j, :3] = q_bvh[:, :3][:, SL_FROM_BVH]
        out[:, j, 3] = q_bvh[:, 3]
        col += len(chans)
    return out


def same_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between two stacks of unit quaternions (sign-blind)."""
    dot = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(dot))


@pytest.mark.parametrize("name", SPEC_FILES)
def test_local_rotations_match_scipy_on_the_spec_files(spec_data: Path, name: str) -> None:
    path = spec_data / name
    names, channels, motion = oracle(path)
    data = bvh.read_bvh(path)
    assert list(data.names) == names
    assert [list(c) for c in data.channels] == channels
    np.testing.assert_allclose(data.motion, motion, atol=0)
    assert np.abs(motion[:, 3:]).max() > 10.0  # the files really rotate: not a trivial check
    angle = same_rotation(bvh.local_rotations(data), oracle_quaternions(channels, motion))
    assert angle.max() < 1e-6


@pytest.mark.parametrize("name", SPEC_FILES)
def test_root_translation_matches_the_files_position_channels(spec_data: Path, name: str) -> None:
    path = spec_data / name
    names, channels, motion = oracle(path)
    root = channels[0]
    bvh_xyz = np.stack([motion[:, root.index(f"{a}position")] for a in "XYZ"], axis=1)
    np.testing.assert_allclose(
        bvh.root_translation(bvh.read_bvh(path)), bvh_xyz[:, SL_FROM_BVH], atol=0
    )


def test_written_files_read_back_through_the_oracle(tmp_path: Path) -> None:
    """Our writer's output, composed by scipy from its own text, gives the rotations written."""
    from rinions.files import bvh_writer
    from rinions.formats import JOINT

    rng = np.random.default_rng(7)
    rot = Rotation.random(5 * 34, random_state=rng).as_quat().reshape(5, 34, 4)
    path = tmp_path / "w.bvh"
    bvh_writer.write_bvh(path, rot, np.zeros((5, 3)), fps=10)
    names, channels, motion = oracle(path)
    got = oracle_quaternions(channels, motion)[1:]  # frame 0 is the reference frame
    want = rot[:, [JOINT[n] for n in names]]
    assert same_rotation(got, want).max() < 1e-3  # the file keeps 6 decimals of a degree
