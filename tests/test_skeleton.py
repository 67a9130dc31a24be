"""The SL skeleton model and forward kinematics."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from rinions.formats import JOINT, SEGMENT_NAMES
from rinions.motion import quat
from rinions.motion.skeleton import SL_SKELETON, forward_kinematics


def test_names_follow_shm_numbering_and_parents_precede_children() -> None:
    assert SL_SKELETON.names == SEGMENT_NAMES
    position = {int(j): i for i, j in enumerate(SL_SKELETON.order)}
    for j, p in enumerate(SL_SKELETON.parents):
        if p >= 0:
            assert position[int(p)] < position[j]
    assert SL_SKELETON.parents[JOINT["mPelvis"]] == -1
    for name in ("L_Hand", "R_Hand", "Expression", "Avatar"):
        assert SL_SKELETON.parents[JOINT[name]] == -1


def test_children_and_known_offsets() -> None:
    assert SL_SKELETON.children(JOINT["mChest"]) == [
        JOINT[n] for n in ("mNeck", "mBustLeft", "mBustRight", "mCollarLeft", "mCollarRight")
    ]
    np.testing.assert_allclose(SL_SKELETON.offsets[JOINT["mElbowLeft"]], [0, 0.248, 0])
    np.testing.assert_allclose(SL_SKELETON.offsets[JOINT["mKneeRight"]], [-0.001, 0.049, -0.491])


def test_rest_pose_is_a_t_pose_facing_forward() -> None:
    pos = SL_SKELETON.rest_positions
    np.testing.assert_allclose(pos[JOINT["mHead"]], [-0.025, 0.0, 1.683], atol=1e-9)
    assert pos[JOINT["mWristLeft"], 1] > 0.6 and pos[JOINT["mWristRight"], 1] < -0.6
    assert pos[JOINT["mAnkleLeft"], 2] < 0.1
    assert pos[JOINT["mEyeLeft"], 0] > pos[JOINT["mHead"], 0]  # eyes forward (+x)


def _naive_fk(local: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint-by-joint FK with scipy rotations (independent of the vectorised version)."""
    n = len(SL_SKELETON)
    world = [None] * n
    pos = np.zeros((n, 3))
    for j in SL_SKELETON.order:
        p = SL_SKELETON.parents[j]
        r = Rotation.from_quat(local[j])
        if p < 0:
            world[j], pos[j] = r, root
        else:
            world[j] = world[p] * r
            pos[j] = pos[p] + world[p].apply(np.array(SL_SKELETON.offsets[j]))
    return pos, np.array([w.as_quat() for w in world])


def test_forward_kinematics_matches_naive_composition_over_frames() -> None:
    local = Rotation.random(3 * 34, random_state=1).as_quat().reshape(3, 34, 4)
    root = np.random.default_rng(2).normal(size=(3, 3))
    pos, rot = forward_kinematics(local, root)
    assert pos.shape == (3, 34, 3) and rot.shape == (3, 34, 4)
    for f in range(3):
        p, r = _naive_fk(local[f], root[f])
        np.testing.assert_allclose(pos[f], p, atol=1e-12)
        assert np.max(quat.angle_between(rot[f], r)) < 1e-9


def test_child_after_parent_elbow_example() -> None:
    """Upper arm forward and forearm up must put the wrist above the elbow (spec 9.2.3)."""
    local = quat.identity(34)
    local[JOINT["mShoulderLeft"]] = quat.from_axis_angle([0, 0, 1], -np.pi / 2)  # arm forward
    local[JOINT["mElbowLeft"]] = quat.from_axis_angle([1, 0, 0], np.pi / 2)
    pos, _ = forward_kinematics(local)
    forearm = pos[JOINT["mWristLeft"]] - pos[JOINT["mElbowLeft"]]
    upper = pos[JOINT["mElbowLeft"]] - pos[JOINT["mShoulderLeft"]]
    np.testing.assert_allclose(upper / np.linalg.norm(upper), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(forearm / np.linalg.norm(forearm), [0, 0, 1], atol=1e-12)


def test_local_from_world_inverts_fk_rotations() -> None:
    local = Rotation.random(34, random_state=3).as_quat()
    _, world = forward_kinematics(local)
    back = SL_SKELETON.local_from_world(world)
    assert np.max(quat.angle_between(back, local)) < 1e-9


def test_ancestry() -> None:
    assert SL_SKELETON.is_ancestor(JOINT["mChest"], JOINT["mWristLeft"])
    assert not SL_SKELETON.is_ancestor(JOINT["mHipLeft"], JOINT["mWristLeft"])
