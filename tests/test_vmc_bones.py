"""VMC humanoid rotations -> SL joint rotations, bone by bone, through real OSC datagrams.

Expected values come from an independent route: scipy's rotation matrices conjugated by
the axis map written out here (Unity +x right, +y up, +z forward -> SL +x forward, +y
left, +z up), and, for a few poses, from where the SL skeleton's forward kinematics puts
a limb ("left arm hanging down" must hang down in both frames).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from rinions.formats import JOINT, JOINT_COUNT, Flag
from rinions.motion import quat
from rinions.motion.skeleton import SL_SKELETON
from rinions.vmc import bones
from rinions.vmc.pose import PoseMapper
from rinions.vmc.receiver import VmcState


def _load_fake():
    """tests/fakes/vmc_performer.py by path: the fakes folder stays off sys.path (it also
    holds fake SDK packages that other tests must not import by accident)."""
    path = Path(__file__).parent / "fakes" / "vmc_performer.py"
    spec = importlib.util.spec_from_file_location("vmc_performer", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


vmc_performer = _load_fake()

#: SL vector = AXES @ Unity vector, written independently of rinions.vmc.bones.
AXES = np.array([[0, 0, 1], [-1, 0, 0], [0, 1, 0]], dtype=float)
SINGLE = [(name, sl) for name, sl, _ in bones.BONES if name not in ("Chest", "UpperChest")]


def expected_sl(unity_xyzw) -> Rotation:
    return Rotation.from_matrix(AXES @ Rotation.from_quat(unity_xyzw).as_matrix() @ AXES.T)


def receive(bone_rotations: dict, **options) -> np.ndarray:
    """Send one frame with the fake performer's own OSC encoder; the SL rotations (34, 4)."""
    state = VmcState()
    for datagram in vmc_performer.frame_datagrams(bone_rotations, 0.5, **options):
        state.feed(datagram, 0.0)
    assert state.counts.malformed == 0
    return PoseMapper().to_pose(*state.take(), 0.0).rotations


def same_rotation(q: np.ndarray, r: Rotation, tol: float = 1e-6) -> bool:
    return abs(abs(float(np.dot(q, r.as_quat()))) - 1.0) < tol


def unity_axis_angle(axis, degrees: float) -> np.ndarray:
    return Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis, float)).as_quat()


def test_the_issue_example_hips_turning_right():
    q = unity_axis_angle([0, 1, 0], 90)  # +90 about Unity +y: the avatar turns to its right
    pelvis = receive({"Hips": q})[JOINT["mPelvis"]]
    np.testing.assert_allclose(quat.to_rotvec(pelvis), [0, 0, -np.pi / 2], atol=1e-6)
    forward = quat.rotate(pelvis, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(forward, [0, -1, 0], atol=1e-6)  # now facing SL right (-y)


@pytest.mark.parametrize(("bone", "joint"), SINGLE)
def test_each_mapped_bone_lands_on_its_joint(bone, joint):
    q = unity_axis_angle(np.array([1.0, 2.0, -3.0]) / np.sqrt(14.0), 50)
    rotations = receive({bone: q})
    assert same_rotation(rotations[JOINT[joint]], expected_sl(q))
    others = np.delete(np.arange(JOINT_COUNT), JOINT[joint])
    np.testing.assert_allclose(rotations[others], quat.identity(JOINT_COUNT - 1), atol=1e-7)


def test_chest_and_upper_chest_compose_into_mchest():
    a, b = unity_axis_angle([1, 0, 0], 20), unity_axis_angle([0, 1, 0], 30)
    chest = receive({"Chest": a, "UpperChest": b})[JOINT["mChest"]]
    assert same_rotation(chest, expected_sl(a) * expected_sl(b))


def test_root_rotation_composes_before_hips():
    root, hips = unity_axis_angle([0, 1, 0], 45), unity_axis_angle([1, 0, 0], 10)
    pelvis = receive({"Hips": hips}, root_rotation=root)[JOINT["mPelvis"]]
    assert same_rotation(pelvis, expected_sl(root) * expected_sl(hips))


def test_identity_is_the_t_pose_in_both_frames():
    rotations = receive({})
    np.testing.assert_allclose(rotations, quat.identity(JOINT_COUNT), atol=1e-7)
    positions, _ = SL_SKELETON.forward_kinematics(rotations)
    arm = positions[JOINT["mWristLeft"]] - positions[JOINT["mShoulderLeft"]]
    assert arm[1] > 0.4 and abs(arm[2]) < 1e-9  # straight out to the avatar's left


def _limb(rotations: np.ndarray, joint: str, child: str) -> np.ndarray:
    positions, _ = SL_SKELETON.forward_kinematics(rotations)
    v = positions[JOINT[child]] - positions[JOINT[joint]]
    return v / np.linalg.norm(v)


@pytest.mark.parametrize(
    ("bone", "axis", "degrees", "joint", "child", "direction"),
    [
        # Unity's left arm points -x; +90 about +z swings it down (-y): SL down is -z
        ("LeftUpperArm", [0, 0, 1], 90, "mShoulderLeft", "mElbowLeft", [0, 0, -1]),
        ("RightUpperArm", [0, 0, 1], -90, "mShoulderRight", "mElbowRight", [0, 0, -1]),
        # the arm forward: Unity left arm -x -> +z (forward) is +90 about +y
        ("LeftUpperArm", [0, 1, 0], 90, "mShoulderLeft", "mElbowLeft", [1, 0, 0]),
        # the thigh raised forward: Unity leg -y -> +z is -90 about +x; SL forward is +x
        ("LeftUpperLeg", [1, 0, 0], -90, "mHipLeft", "mKneeLeft", [1, 0, 0]),
        ("RightUpperLeg", [1, 0, 0], -90, "mHipRight", "mKneeRight", [1, 0, 0]),
    ],
)
def test_limb_directions_agree(bone, axis, degrees, joint, child, direction):
    before = _limb(quat.identity(JOINT_COUNT), joint, child)
    after = _limb(receive({bone: unity_axis_angle(axis, degrees)}), joint, child)
    # the SL rest limb is not exactly axis-aligned (avatar proportions): compare the turn
    expected = Rotation.align_vectors([direction], [AXES @ _unity_rest(bone)])[0]
    np.testing.assert_allclose(after, expected.apply(before), atol=1e-6)


def _unity_rest(bone: str) -> np.ndarray:
    return {"LeftUpperArm": np.array([-1.0, 0, 0]), "RightUpperArm": np.array([1.0, 0, 0]),
            "LeftUpperLeg": np.array([0, -1.0, 0]),
            "RightUpperLeg": np.array([0, -1.0, 0])}[bone]  # fmt: skip


def test_missing_optional_bones_count_as_identity():
    state = VmcState()
    q = unity_axis_angle([0, 0, 1], 30)
    for datagram in (vmc_performer.bone_message("Head", q),
                     vmc_performer.osc_message("/VMC/Ext/T", 1.0)):  # fmt: skip
        state.feed(datagram, 0.0)
    rotations = PoseMapper().to_pose(*state.take(), 0.0).rotations
    assert same_rotation(rotations[JOINT["mHead"]], expected_sl(q))
    for name in ("mNeck", "mChest", "mEyeLeft", "mToeLeft"):
        np.testing.assert_allclose(rotations[JOINT[name]], [0, 0, 0, 1])


def test_flags_cover_the_mapped_joints_and_the_pelvis_position():
    pose = PoseMapper().to_pose(*VmcState().take(), 0.0)
    for name in ("mPelvis", "mChest", "mWristLeft", "mFootRight", "mSkull", "mToeLeft"):
        assert pose.flags[JOINT[name]] & Flag.ROTATION and pose.flags[JOINT[name]] & Flag.TRACKING
    assert pose.flags[JOINT["mPelvis"]] & Flag.POSITION
    assert not pose.flags[JOINT["mFingertipLeft"]] and not pose.flags[JOINT["mBustLeft"]]


def test_pelvis_position_is_the_hips_world_position_relative_to_the_first_frame():
    state, mapper = VmcState(), PoseMapper()
    turn = unity_axis_angle([0, 1, 0], 90)
    for step, hips in enumerate(([0.0, 0.9, 0.0], [0.0, 0.9, 0.5])):
        for datagram in vmc_performer.frame_datagrams({}, step, root_rotation=turn,
                                                      root_position=[1.0, 0.0, 0.0],
                                                      hips_position=hips):  # fmt: skip
            state.feed(datagram, 0.0)
        pose = mapper.to_pose(*state.take(), 0.0)
    # the hips moved 0.5 m along the root's +z, which the root turned to Unity +x (right)
    np.testing.assert_allclose(pose.positions[JOINT["mPelvis"]], [0.0, -0.5, 0.0], atol=1e-6)


def test_mirror_swaps_sides():
    state = VmcState()
    q = unity_axis_angle([0, 0, 1], 60)
    for datagram in vmc_performer.frame_datagrams({"LeftUpperArm": q}, 0.0):
        state.feed(datagram, 0.0)
    plain = PoseMapper().to_pose(*state.take(), 0.0)
    mirrored = PoseMapper(mirror=True).to_pose(*state.take(), 0.0)
    left, right = JOINT["mShoulderLeft"], JOINT["mShoulderRight"]
    np.testing.assert_allclose(mirrored.rotations[right], plain.rotations[left] * [-1, 1, -1, 1])
    np.testing.assert_allclose(mirrored.rotations[left], [0, 0, 0, 1])


def test_calibration_turns_a_non_normalised_rig_into_the_normalised_pose():
    rng = np.random.default_rng(7)
    rest_world = quat.normalize(rng.normal(size=(bones.BONE_COUNT, 4)))  # odd bone frames
    pose = quat.normalize(rng.normal(size=(bones.BONE_COUNT, 4)) * [0.3, 0.3, 0.3, 1.0])

    def raw_local(normalised_local):
        world = quat.multiply(bones.world_rotations(normalised_local), rest_world)
        parent = np.where(bones.PARENTS[:, None] >= 0, world[np.maximum(bones.PARENTS, 0)],
                          quat.identity(1))  # fmt: skip
        return quat.multiply(quat.conjugate(parent), world)

    calibration = bones.Calibration(raw_local(quat.identity(bones.BONE_COUNT)))
    got = calibration.normalise(raw_local(pose))
    np.testing.assert_allclose(np.abs(np.sum(got * pose, axis=1)), 1.0, atol=1e-9)


unit_quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1
).map(lambda v: np.asarray(v) / np.linalg.norm(v))


@given(unit_quats, unit_quats)
def test_frame_change_matches_scipy_and_composes(a, b):
    assert same_rotation(bones.unity_to_sl_quat(a), expected_sl(a))
    np.testing.assert_allclose(bones.sl_to_unity_quat(bones.unity_to_sl_quat(a)), a, atol=1e-12)
    np.testing.assert_allclose(
        bones.unity_to_sl_quat(quat.multiply(a, b)),
        quat.multiply(bones.unity_to_sl_quat(a), bones.unity_to_sl_quat(b)), atol=1e-12,
    )


@given(st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3))
def test_vectors_map_as_the_axes_say(v):
    np.testing.assert_allclose(bones.unity_to_sl_vector(v), AXES @ np.asarray(v), atol=1e-12)
    np.testing.assert_allclose(bones.sl_to_unity_vector(bones.unity_to_sl_vector(v)), v,
                               atol=1e-12)  # fmt: skip
