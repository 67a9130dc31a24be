"""Ground-truth motion generator: shapes, smoothness, looping, limits."""

from __future__ import annotations

import numpy as np
import pytest

from rinions.formats import JOINT
from rinions.motion import ground_truth as motions
from rinions.motion import quat
from rinions.motion.limits import DEFAULT_LIMITS
from rinions.motion.skeleton import forward_kinematics


@pytest.mark.parametrize("kind", motions.MOTION_KINDS)
def test_clip_shapes_limits_smoothness_and_loop(kind: str) -> None:
    period = motions.PERIODS[kind]
    t = np.arange(0.0, period + 1e-9, 1 / 30)
    local, root = motions.procedural_motion(kind, t)
    assert local.shape == (t.size, 34, 4) and root.shape == (t.size, 3)
    np.testing.assert_allclose(np.linalg.norm(local, axis=-1), 1.0, atol=1e-12)
    assert DEFAULT_LIMITS.contains(local).all()
    step = quat.angle_between(local[1:], local[:-1])
    assert step.max() < np.radians(15)  # smooth at 30 fps
    assert np.max(quat.angle_between(local[0], local[-1])) < 1e-9  # loops
    np.testing.assert_allclose(root[0], root[-1], atol=1e-9)
    assert step.max() > np.radians(0.05)  # it does move


def test_waving_raises_the_left_hand_above_the_head() -> None:
    local, root = motions.procedural_motion("waving", np.array([0.0, 0.25]))
    pos, _ = forward_kinematics(local, root)
    assert np.all(pos[:, JOINT["mWristLeft"], 2] > pos[:, JOINT["mHead"], 2])
    assert np.all(pos[:, JOINT["mWristRight"], 2] < pos[:, JOINT["mChest"], 2])


def test_crouching_lowers_the_pelvis_and_keeps_feet_low() -> None:
    t = np.array([0.0, motions.PERIODS["crouching"] / 2])
    local, root = motions.procedural_motion("crouching", t)
    pos, _ = forward_kinematics(local, root)
    assert root[1, 2] < root[0, 2] - 0.3
    assert np.all(pos[:, JOINT["mAnkleLeft"], 2] < 0.3)


def test_turning_covers_every_heading() -> None:
    t = np.linspace(0, motions.PERIODS["turning"], 9)[:-1]
    local, _ = motions.procedural_motion("turning", t)
    forward = quat.rotate(local[:, JOINT["mPelvis"]], [1.0, 0.0, 0.0])
    headings = np.degrees(np.arctan2(forward[:, 1], forward[:, 0]))
    assert np.ptp(np.unwrap(np.radians(headings))) > np.radians(300)


def test_random_poses_are_within_limits_and_reproducible() -> None:
    a, ra = motions.random_poses(300, np.random.default_rng(4))
    b, _ = motions.random_poses(300, np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (300, 34, 4) and ra.shape == (300, 3)
    assert DEFAULT_LIMITS.contains(a).all()
    spread = quat.angle(a[:, JOINT["mShoulderLeft"]])
    assert spread.std() > np.radians(10)


def test_unknown_motion_raises() -> None:
    with pytest.raises(ValueError, match="unknown motion"):
        motions.procedural_motion("moonwalk", np.zeros(1))
