"""Joint sets: tables, SDK <-> SL conversion, mirror behaviour of the original (spec 3.1-4.2)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rinions.errors import ConfigError
from rinions.formats import JOINT
from rinions.motion import ground_truth as motions
from rinions.motion import quat
from rinions.motion.jointsets import JOINT_SETS, get_joint_set, mirror_name
from rinions.motion.skeleton import forward_kinematics


def test_every_required_set_with_its_sdk_joint_count() -> None:
    counts = {"nite2": 15, "openni1": 24, "kinect_v1": 20, "kinect_v2": 25}
    for name, n in counts.items():
        assert len(get_joint_set(name).names) == n
    assert "generic" in JOINT_SETS
    assert get_joint_set("NITE2") is JOINT_SETS["nite2"]
    with pytest.raises(ConfigError, match="unknown joint set"):
        get_joint_set("leap")


def test_sdk_order_and_index() -> None:
    nite = get_joint_set("nite2")
    assert nite.names[0] == "HEAD" and nite.names[8] == "TORSO" and nite.names[14] == "RIGHT_FOOT"
    assert nite.index("left_hand") == 6
    kinect = get_joint_set("kinect_v1")
    assert kinect.names[0] == "HIP_CENTER" and kinect.names[19] == "FOOT_RIGHT"
    assert get_joint_set("kinect_v2").names[20] == "SPINE_SHOULDER"
    assert get_joint_set("openni1").names[0] == "HEAD"  # XN_SKEL_HEAD = 1
    with pytest.raises(KeyError):
        nite.index("TAIL")


def test_mirror_on_reproduces_the_original_tables() -> None:
    nite = get_joint_set("nite2")
    fed = dict(zip(nite.names, nite.sl_joints(mirror=True)))
    # spec 4.2: NiTE LEFT_* feed the SL Right joints, hands the wrists, feet the ankles.
    assert fed["LEFT_HAND"] == JOINT["mWristRight"]
    assert fed["RIGHT_SHOULDER"] == JOINT["mShoulderLeft"]
    assert fed["LEFT_FOOT"] == JOINT["mAnkleRight"]
    assert fed["TORSO"] == JOINT["mTorso"]
    kinect = get_joint_set("kinect_v1")
    mirrored = dict(zip(kinect.names, kinect.sl_joints(mirror=True)))
    plain = dict(zip(kinect.names, kinect.sl_joints(mirror=False)))
    assert mirrored["WRIST_LEFT"] == JOINT["mWristRight"]
    assert plain["WRIST_LEFT"] == JOINT["mWristLeft"]
    assert plain["HIP_CENTER"] == mirrored["HIP_CENTER"] == JOINT["mPelvis"]


def test_coordinate_formulas_of_the_spec() -> None:
    nite = get_joint_set("nite2")
    p = np.array([[100.0, 200.0, 3000.0]])
    np.testing.assert_allclose(nite.to_sl(p, True), [[-3.0, 0.1, 0.2]])  # (-Z, X, Y)/1000
    np.testing.assert_allclose(nite.to_sl(p, False), [[-3.0, 0.1, 0.2]])  # SDK mirrors
    kinect = get_joint_set("kinect_v1")
    k = np.array([[0.1, 0.2, 3.0]])
    np.testing.assert_allclose(kinect.to_sl(k, True), [[-3.0, 0.1, 0.2]])  # (-z, x, y)
    np.testing.assert_allclose(kinect.to_sl(k, False), [[-3.0, -0.1, 0.2]])  # x negated


def test_mirrored_skeleton_stays_left_right_consistent() -> None:
    """With mirror on the avatar is the user's reflection: SL left stays on +y."""
    local, root = motions.procedural_motion("idle", np.zeros(1))
    pos, _ = forward_kinematics(local, root)
    for js in JOINT_SETS.values():
        for mirror in (True, False):
            sl = js.to_sl(js.from_sl(pos, mirror), mirror)
            out, conf = js.scatter(sl, None, mirror)
            left = out[0, JOINT["mShoulderLeft"], 1] - out[0, JOINT["mShoulderRight"], 1]
            assert left > 0.2, (js.name, mirror)


@pytest.mark.parametrize("name", sorted(JOINT_SETS))
@pytest.mark.parametrize("mirror", [True, False])
def test_from_sl_inverts_to_sl_for_every_fed_joint(name: str, mirror: bool) -> None:
    js = get_joint_set(name)
    local, root = motions.random_poses(20, np.random.default_rng(3))
    pos, world = forward_kinematics(local, root)
    sdk = js.from_sl(pos, mirror)
    assert sdk.shape == (20, len(js), 3)
    out, conf = js.scatter(js.to_sl(sdk, mirror), None, mirror)
    mask = js.measured_mask()
    np.testing.assert_allclose(out[:, mask], pos[:, mask], atol=1e-12)
    assert np.all(conf[:, mask] == 1.0) and np.all(conf[:, ~mask] == -1.0)
    if js.orientations:
        back = js.orientations_to_sl(js.orientations_from_sl(world, mirror), mirror)
        fed = js.sl_joints(mirror)
        assert np.max(quat.angle_between(back[:, fed >= 0], world[:, fed[fed >= 0]])) < 1e-9


def test_scatter_carries_confidence_to_the_fed_joints() -> None:
    nite = get_joint_set("nite2")
    conf = np.linspace(0.0, 1.0, 15)
    _, c = nite.scatter(np.zeros((15, 3)), conf, True)
    assert c[JOINT["mWristRight"]] == conf[nite.index("LEFT_HAND")]
    assert c[JOINT["mPelvis"]] == -1.0  # synthesised later by the solver


finite = st.floats(-5000.0, 5000.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (15, 3), elements=finite), st.booleans())
def test_conversion_is_linear_and_invertible(points: np.ndarray, mirror: bool) -> None:
    nite = get_joint_set("nite2")
    sl = nite.to_sl(points, mirror)
    back = sl @ np.linalg.inv(nite.to_sl(np.eye(3), mirror))
    np.testing.assert_allclose(back, points, atol=1e-9)


def test_mirror_name() -> None:
    assert mirror_name("mWristLeft") == "mWristRight"
    assert mirror_name("R_Hand") == "L_Hand"
    assert mirror_name("mTorso") == "mTorso"
