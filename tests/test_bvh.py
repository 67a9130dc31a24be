"""BVH reading (any skeleton, spec data files), writing for SL upload, the recorder."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rinions.errors import MotionFileError
from rinions.files import bvh, bvh_names, bvh_writer
from rinions.formats import JOINT, JOINT_COUNT
from rinions.frame import PoseFrame
from rinions.motion import quat, skeleton

WRITTEN = [JOINT[n] for n in bvh_writer.WRITE_JOINTS]


def random_motion(seed: int, frames: int = 12, spread: float = 1.2):
    rng = np.random.default_rng(seed)
    rot = quat.from_rotvec(rng.normal(scale=spread, size=(frames, JOINT_COUNT, 3)))
    root = rng.uniform(-1.0, 1.0, size=(frames, 3))
    return rot, root


def angle_deg(a, b):
    return np.degrees(quat.angle_between(a, b))


def rename(text: str, names: dict[str, str]) -> str:
    def sub(m):
        return f"{m.group(1)} {names.get(m.group(2), m.group(2))}"

    return re.sub(r"^(\s*(?:ROOT|JOINT))\s+(\S+)", sub, text, flags=re.MULTILINE)


# ------------------------------------------------------------------ the spec's data files


def test_full_joints_a_pose_plays(spec_data):
    data = bvh.read_bvh(spec_data / "FullJoints_APose.bvh")
    assert len(data.names) == 26 and data.frame_count == 30
    assert data.frame_time == pytest.approx(0.0333333, abs=1e-6)
    motion = bvh.retarget(data)
    assert motion.driven.sum() == 26
    last = motion.rotations[-1]
    # every joint gets at least the 1 degree the importer needs; frame 0 is all zeros
    assert (angle_deg(last[motion.driven], quat.identity()) > 0.9).all()
    np.testing.assert_allclose(motion.rotations[0], quat.identity(JOINT_COUNT), atol=1e-12)
    pos, _ = skeleton.forward_kinematics(last)
    for side in ("Left", "Right"):  # A-pose: upper arms lowered by about 37 degrees
        arm = pos[JOINT[f"mElbow{side}"]] - pos[JOINT[f"mShoulder{side}"]]
        assert np.degrees(np.arcsin(-arm[2] / np.linalg.norm(arm))) == pytest.approx(37, abs=1.5)
    assert motion.root_positions[-1] == pytest.approx([0.0, 0.0254, 0.0])  # 1 inch, BVH X


def test_psi_pose_forearms_point_up(spec_data):
    motion = bvh.read_sl_motion(spec_data / "PSI_Pose.bvh")
    assert motion.driven.sum() == 19
    pos, _ = skeleton.forward_kinematics(motion.rotations[-1])
    for side in ("Left", "Right"):
        forearm = pos[JOINT[f"mWrist{side}"]] - pos[JOINT[f"mElbow{side}"]]
        upper = pos[JOINT[f"mElbow{side}"]] - pos[JOINT[f"mShoulder{side}"]]
        assert forearm[2] / np.linalg.norm(forearm) > 0.99
        assert abs(upper[2]) / np.linalg.norm(upper) < 0.05  # stays horizontal


def test_template_holds_one_frame_of_thirty(spec_data):
    with pytest.raises(MotionFileError, match="1 of 30 frames") as info:
        bvh.read_bvh(spec_data / "bvh_template.data")
    assert info.value.line is not None and "bvh_template.data" in str(info.value)


def test_user_name_map_from_the_spec(spec_data, tmp_path):
    user_map = bvh_names.read_map_file(spec_data / "bvh_joint_name.txt")
    assert user_map["LeftShoulder"] == "mShoulderLeft" and user_map["Chest4"] == "mChest"
    assert bvh_names.read_map_file(spec_data / "bvh_joint_name.templ.txt") == {}
    bad = tmp_path / "map.txt"
    bad.write_text("PELVIS Hips\r\nNOSE  Nose\r\n")
    with pytest.raises(MotionFileError, match="NOSE") as info:
        bvh_names.read_map_file(bad)
    assert info.value.line == 2


# --------------------------------------------------------------------- naming schemes

QAVIMATOR = {
    "mPelvis": "hip", "mTorso": "abdomen", "mChest": "chest", "mNeck": "neck",
    "mHead": "head", "mCollarLeft": "lCollar", "mShoulderLeft": "lShldr",
    "mElbowLeft": "lForeArm", "mWristLeft": "lHand", "mCollarRight": "rCollar",
    "mShoulderRight": "rShldr", "mElbowRight": "rForeArm", "mWristRight": "rHand",
    "mHipLeft": "lThigh", "mKneeLeft": "lShin", "mAnkleLeft": "lFoot",
    "mHipRight": "rThigh", "mKneeRight": "rShin", "mAnkleRight": "rFoot",
}  # fmt: skip
COMMON = {sl: common for common, sl in bvh_names.COMMON_TO_SL.items()}
CMU = {
    "mPelvis": "Hips", "mTorso": "Spine", "mChest": "Spine1", "mNeck": "Neck",
    "mHead": "Head", "mSkull": "HeadTop_End", "mEyeLeft": "LeftEye", "mEyeRight": "RightEye",
    **{f"m{part}{s}": f"{s}{cmu}" for s in ("Left", "Right") for part, cmu in (
        ("Collar", "Shoulder"), ("Shoulder", "Arm"), ("Elbow", "ForeArm"), ("Wrist", "Hand"),
        ("Hip", "UpLeg"), ("Knee", "Leg"), ("Ankle", "Foot"), ("Foot", "ToeBase"),
        ("Toe", "Toe_End"))},
}  # fmt: skip
MOTIONBUILDER = {
    "mPelvis": "Hips", "mTorso": "Chest", "mChest": "Chest4", "mNeck": "Neck", "mHead": "Head",
    "mSkull": "mSkull", "mEyeLeft": "mEyeLeft", "mEyeRight": "mEyeRight",
    **{f"m{part}{s}": f"{s}{mb}" for s in ("Left", "Right") for part, mb in (
        ("Collar", "Collar"), ("Shoulder", "Shoulder"), ("Elbow", "Elbow"),
        ("Wrist", "Wrist"), ("Hip", "Hip"), ("Knee", "Knee"), ("Ankle", "Ankle"),
        ("Foot", "Foot"), ("Toe", "Toe"))},
}  # fmt: skip


@pytest.mark.parametrize(
    "scheme, names",
    [("sl", {}), ("sl", {n: f"avatar_{n}" for n in bvh_writer.WRITE_JOINTS}),
     ("qavimator", QAVIMATOR), ("common", COMMON), ("cmu", CMU),
     ("cmu", {k: f"mixamorig:{v}" for k, v in CMU.items()}),
     ("motionbuilder", MOTIONBUILDER)],
)  # fmt: skip
def test_every_naming_scheme_plays_the_same_motion(tmp_path, scheme, names):
    rot, root = random_motion(1)
    path = tmp_path / "sl.bvh"
    bvh_writer.write_bvh(path, rot, root)
    renamed = tmp_path / f"{scheme}.bvh"
    renamed.write_text(rename(path.read_text(), names))
    data = bvh.read_bvh(renamed)
    assert bvh_names.best_scheme(data.names) == scheme
    motion = bvh.retarget(data)
    assert motion.driven.sum() == 26
    assert angle_deg(motion.rotations[1:, WRITTEN], rot[:, WRITTEN]).max() < 1e-3
    np.testing.assert_allclose(motion.root_positions[1:], root, atol=1e-5)


def test_user_map_names_a_foreign_skeleton(tmp_path, spec_data):
    rot, root = random_motion(2)
    path = tmp_path / "sl.bvh"
    bvh_writer.write_bvh(path, rot, root)
    odd = {"mPelvis": "Hips", "mTorso": "Chest", "mChest": "Chest4", "mElbowLeft": "LeftElbow"}
    renamed = tmp_path / "odd.bvh"
    renamed.write_text(rename(path.read_text(), {**odd, "mNeck": "Nackenwirbel"}))
    user_map = bvh_names.read_map_file(spec_data / "bvh_joint_name.txt")
    user_map["Nackenwirbel"] = "mNeck"
    motion = bvh.read_sl_motion(renamed, user_map=user_map)
    assert angle_deg(motion.rotations[1:, WRITTEN], rot[:, WRITTEN]).max() < 1e-3


def _cmu_like_text(arm_down_degrees: float) -> str:
    """A small CMU-style skeleton: extra joints, and arms resting ``arm_down`` degrees low."""
    a = np.radians(arm_down_degrees)
    arm = 10.0 * np.array([np.cos(a), -np.sin(a), 0.0])

    def side(sign: int, name: str) -> str:
        x = arm * [sign, 1, 1]
        return f"""
    JOINT {name}Shoulder
    {{ OFFSET {sign * 2} 8 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT {name}Arm
      {{ OFFSET {sign * 3} 0 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        JOINT {name}ForeArm
        {{ OFFSET {x[0]:.6f} {x[1]:.6f} 0
          CHANNELS 3 Zrotation Xrotation Yrotation
          JOINT {name}Hand
          {{ OFFSET {x[0]:.6f} {x[1]:.6f} 0
            CHANNELS 3 Zrotation Xrotation Yrotation
            JOINT {name}HandIndex1
            {{ OFFSET {sign} 0 0
              CHANNELS 3 Zrotation Xrotation Yrotation
              End Site {{ OFFSET {sign} 0 0 }}
            }}
          }}
        }}
      }}
    }}"""

    columns = 6 + 3 * 12
    zero = " ".join(["0"] * columns)
    return f"""HIERARCHY
ROOT Hips
{{ OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT LowerBack
  {{ OFFSET 0 2 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Spine
    {{ OFFSET 0 3 0
      CHANNELS 3 Zrotation Xrotation Yrotation
{side(1, "Left")}
{side(-1, "Right")}
    }}
  }}
}}
MOTION
Frames: 2
Frame Time: 0.04
{zero}
{zero}
"""


def test_foreign_rest_pose_is_retargeted(tmp_path):
    path = tmp_path / "cmu_like.bvh"
    path.write_text(_cmu_like_text(arm_down_degrees=45.0))
    motion = bvh.read_sl_motion(path)  # all channels zero: the file's rest pose
    pos, _ = skeleton.forward_kinematics(motion.rotations[1])
    for name in ("Left", "Right"):
        upper = pos[JOINT[f"mElbow{name}"]] - pos[JOINT[f"mShoulder{name}"]]
        down = np.degrees(np.arcsin(-upper[2] / np.linalg.norm(upper)))
        assert down == pytest.approx(45.0, abs=0.5)  # the SL arm follows the file's rest arm
    # A rotation of the unmapped LowerBack folds into the SL torso.
    text = _cmu_like_text(0.0).splitlines()
    text[-1] = "0 0 0 0 0 0 30 0 0" + " 0" * 33
    path.write_text("\n".join(text) + "\n")
    torso = bvh.read_sl_motion(path).rotations[1, JOINT["mTorso"]]
    assert np.degrees(quat.angle(torso)) == pytest.approx(30.0, abs=1e-6)


# ------------------------------------------------------------------- writing, round trip


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), spread=st.floats(0.0, 3.0))
def test_round_trip_write_read(tmp_path_factory, seed, spread):
    rot, root = random_motion(seed, frames=5, spread=spread)
    path = tmp_path_factory.mktemp("rt") / "rt.bvh"
    bvh_writer.write_bvh(path, rot, root, fps=25)
    motion = bvh.read_sl_motion(path)
    assert motion.frame_count == 6 and motion.frame_time == pytest.approx(0.04)
    np.testing.assert_allclose(motion.rotations[0], quat.identity(JOINT_COUNT), atol=1e-9)
    assert angle_deg(motion.rotations[1:, WRITTEN], rot[:, WRITTEN]).max() < 1e-3
    np.testing.assert_allclose(motion.root_positions[1:], root, atol=1e-5)


def test_written_file_is_uploadable(tmp_path):
    rot, root = random_motion(3, frames=4)
    path = tmp_path / "up.bvh"
    bvh_writer.write_bvh(path, rot, root, fps=30)
    data = bvh.read_bvh(path)
    assert data.names == bvh_writer.WRITE_JOINTS and len(data.names) <= bvh.MAX_JOINTS
    assert data.frame_count == 5  # reference frame + 4
    assert data.channels[0][:3] == ("Xposition", "Yposition", "Zposition")
    np.testing.assert_allclose(data.offsets[0], 0.0)
    hip_height = data.motion[0, 1] * bvh.INCH
    assert hip_height == pytest.approx(skeleton.SL_SKELETON.offsets[0, 2])
    np.testing.assert_allclose(data.motion[0, 3:], 0.0)  # reference frame: rest pose
    assert bvh_writer.max_frames(30) == 1799
    with pytest.raises(MotionFileError, match="60 s"):
        bvh_writer.write_bvh(path, *random_motion(4, frames=1800, spread=0.1), fps=30)


def test_pelvis_clamped_to_sl_limit(tmp_path):
    rot, _ = random_motion(5, frames=2)
    path = tmp_path / "far.bvh"
    bvh_writer.write_bvh(path, rot, np.array([[0.0, 0.0, 0.0], [12.0, 0.0, 0.0]]))
    motion = bvh.read_sl_motion(path)
    assert np.linalg.norm(motion.root_positions[2]) == pytest.approx(bvh.MAX_PELVIS_OFFSET)


# ------------------------------------------------------------------------ recorder


def pose(rot, root, t):
    frame = PoseFrame(rot.copy(), np.zeros((JOINT_COUNT, 3)), np.zeros(JOINT_COUNT, np.uint16), t)
    frame.positions[JOINT["mPelvis"]] = root
    return frame


def test_recorder_file_is_valid_after_every_frame(tmp_path):
    rot, root = random_motion(6, frames=6)
    path = tmp_path / "rec.bvh"
    recorder = bvh_writer.BvhRecorder(path, fps=30)
    assert bvh.read_bvh(path).frame_count == 1  # reference frame only
    for i in range(6):
        recorder.add(pose(rot[i], root[i], 0.0))  # no timestamps: one frame per add
        motion = bvh.read_sl_motion(path)  # readable mid-recording
        assert motion.frame_count == i + 2
    recorder.close()
    recorder.close()
    assert angle_deg(bvh.read_sl_motion(path).rotations[1:, WRITTEN], rot[:, WRITTEN]).max() < 1e-3


def test_recorder_survives_ctrl_c(tmp_path):
    rot, root = random_motion(7, frames=4)
    path = tmp_path / "int.bvh"
    with pytest.raises(KeyboardInterrupt), bvh_writer.BvhRecorder(path, fps=30) as recorder:
        for i in range(4):
            recorder.add(pose(rot[i], root[i], i / 30))
        raise KeyboardInterrupt
    assert bvh.read_sl_motion(path).frame_count == 5


def test_recorder_resamples_onto_its_frame_rate(tmp_path):
    t = np.arange(61) / 60.0  # 60 Hz input, 1 s
    angles = np.zeros((61, JOINT_COUNT, 3))
    angles[:, JOINT["mElbowLeft"], 2] = np.radians(90.0) * t
    rot = quat.from_euler(angles, "xyz")
    path = tmp_path / "rs.bvh"
    with bvh_writer.BvhRecorder(path, fps=30) as recorder:
        for i in range(61):
            recorder.add(pose(rot[i], np.zeros(3), t[i]))
    motion = bvh.read_sl_motion(path)
    assert motion.frame_count == 1 + 31
    elbow = np.degrees(quat.angle(motion.rotations[1:, JOINT["mElbowLeft"]]))
    np.testing.assert_allclose(elbow, 90.0 * np.arange(31) / 30.0, atol=1e-3)


def test_recorder_splits_at_the_upload_limit(tmp_path):
    rot, root = random_motion(8, frames=130, spread=0.3)
    path = tmp_path / "long.bvh"
    with bvh_writer.BvhRecorder(path, fps=1) as recorder:
        for i in range(130):
            recorder.add(pose(rot[i], root[i] * 0, float(i)))
    assert [p.rsplit("/", 1)[-1] for p in recorder.paths] == [
        "long.bvh", "long_02.bvh", "long_03.bvh"
    ]
    counts = [bvh.read_bvh(p).frame_count for p in recorder.paths]
    assert counts == [60, 60, 13] and all(c <= bvh.MAX_ANIM_DURATION for c in counts)
    joined = np.concatenate([bvh.read_sl_motion(p).rotations[1:] for p in recorder.paths])
    assert angle_deg(joined[:, WRITTEN], rot[:, WRITTEN]).max() < 1e-3


def test_recorded_demo_motion_plays_back_within_half_a_degree(tmp_path):
    import itertools

    from rinions.drivers.file import DemoDriver, FileDriver

    with DemoDriver(pace=False, loop=False) as demo:
        originals = [f.pose for f in itertools.islice(demo.frames(), 300)]
    path = tmp_path / "demo_rec.bvh"
    with bvh_writer.BvhRecorder(path, fps=30) as recorder:
        for p in originals:
            recorder.add(p)
    with FileDriver(path=path, pace=False) as player:
        played = [f.pose for f in player.frames()]
    assert len(played) == len(originals)
    err = [angle_deg(a.rotations[WRITTEN], b.rotations[WRITTEN]).max()
           for a, b in zip(originals, played)]  # fmt: skip
    assert max(err) < 0.5
    pelvis = JOINT["mPelvis"]
    np.testing.assert_allclose(
        [p.positions[pelvis] for p in played], [p.positions[pelvis] for p in originals], atol=1e-4
    )


# -------------------------------------------------------------------- broken inputs

GOOD = """HIERARCHY
ROOT hip
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT abdomen
  {
    OFFSET 0 3 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 3 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.033333
0 40 0 0 0 0 1 2 3
0 40 0 0 0 0 4 5 6
"""


def broken(tmp_path, text):
    path = tmp_path / "broken.bvh"
    path.write_text(text)
    with pytest.raises(MotionFileError) as info:
        bvh.read_sl_motion(path)
    assert str(path) in str(info.value)
    return info.value


def test_good_fixture_parses(tmp_path):
    path = tmp_path / "good.bvh"
    path.write_text(GOOD)
    motion = bvh.read_sl_motion(path)
    assert motion.frame_count == 2 and motion.driven.sum() == 2


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("", 1, "empty"),
        ("   \n\n", 1, "empty"),
        (GOOD.split("MOTION")[0][:-25], 12, "truncated"),
        (GOOD[: GOOD.index("0 40 0 0 0 0 4")], 19, "1 of 2 frames"),
        (GOOD.replace("CHANNELS 3 Zrotation Xrotation Yrotation",
                      "CHANNELS 3 Zrotation Xrotation"), 9, "channel"),
        (GOOD.replace("CHANNELS 3 Z", "CHANNELS 4 Z"), 9, "must be 0, 3 or 6"),
        (GOOD.replace("3 Zrotation Xrotation Y", "3 Zrotation Zrotation Y"), 9, "twice"),
        (GOOD.replace("0 40 0 0 0 0 4 5 6", "0 40 0 0 0 0 4 5"), 20, "expected 9 values"),
        (GOOD.replace("0 40 0 0 0 0 4 5 6", "0 40 0 0 0 0 4 five 6"), 20, "'five'"),
        (GOOD.replace("OFFSET 0 3 0\n    CHANNELS", "OFFSET 0 x3 0\n    CHANNELS"), 8, "'x3'"),
        (GOOD.replace("JOINT abdomen", "JOINT wingLeft"), 6, "unknown joint name 'wingLeft'"),
        (GOOD.replace("Frames: 2", "Frames: two"), 17, "frames"),
        (GOOD.replace("Frame Time: 0.033333", "Frame Time: 0"), 18, "positive"),
        ("HIERARCHY\nROOT hip\n{\n  OFFSET 0 0 0\n", 4, "truncated"),
        ("MOTION\nFrames: 1\n", 1, "HIERARCHY"),
    ],
)  # fmt: skip
def test_broken_inputs_name_file_and_line(tmp_path, text, line, words):
    error = broken(tmp_path, text)
    assert error.line == line, str(error)
    assert words.lower() in str(error).lower()
    assert f":{line}:" in str(error)


def test_unknown_joints_can_be_ignored(tmp_path):
    path = tmp_path / "wing.bvh"
    path.write_text(GOOD.replace("JOINT abdomen", "JOINT wingLeft"))
    motion = bvh.read_sl_motion(path, ignore_unknown=True)
    assert motion.driven.sum() == 1


@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_mangled_files_raise_only_motion_file_errors(data):
    lines = GOOD.splitlines()
    k = data.draw(st.integers(0, len(lines) - 1))
    action = data.draw(st.sampled_from(["drop", "garble", "cut"]))
    if action == "drop":
        lines.pop(k)
    elif action == "cut":
        lines = lines[:k]
    else:
        tokens = lines[k].split() or [""]
        i = data.draw(st.integers(0, len(tokens) - 1))
        tokens[i] = data.draw(st.text(alphabet="{}x-.e1 ", max_size=4))
        lines[k] = " ".join(tokens)
    try:
        data_ = bvh.parse_bvh("\n".join(lines), "mangled.bvh")
        bvh.retarget(data_, ignore_unknown=True)
    except MotionFileError as exc:
        assert str(exc).startswith("mangled.bvh")


#: How the viewer's importer names its joints for QAvimator files (the names it maps onto SL
#: joints; "lFoot" is the ankle there).
IMPORTER_QAVIMATOR = {
    "hip": "mPelvis", "abdomen": "mTorso", "chest": "mChest", "neck": "mNeck", "head": "mHead",
    "lCollar": "mCollarLeft", "lShldr": "mShoulderLeft", "lForeArm": "mElbowLeft",
    "lHand": "mWristLeft", "rCollar": "mCollarRight", "rShldr": "mShoulderRight",
    "rForeArm": "mElbowRight", "rHand": "mWristRight", "lThigh": "mHipLeft", "lShin": "mKneeLeft",
    "lFoot": "mAnkleLeft", "rThigh": "mHipRight", "rShin": "mKneeRight", "rFoot": "mAnkleRight",
}  # fmt: skip


def test_qavimator_names_give_each_sl_joint_one_curve(tmp_path):
    path = tmp_path / "q.bvh"
    bvh_writer.write_bvh(path, *random_motion(3), names="qavimator")
    data = bvh.read_bvh(path)
    as_imported = [IMPORTER_QAVIMATOR.get(n, n) for n in data.names]
    assert len(as_imported) == len(set(as_imported)), "two curves for one joint"
    assert {"mAnkleLeft", "mFootLeft", "mAnkleRight", "mFootRight"} <= set(as_imported)
    assert data.names[0] == "hip"
    parent = {n: data.names[p] for n, p in zip(data.names, data.parents) if p >= 0}
    assert parent["lFoot"] == "lShin" and parent["mFootLeft"] == "lFoot"


def stated_length(path) -> tuple[float, float]:
    """A file's length as importers compute it: frames x frame time and (frames - 1) x frame
    time, from the numbers the file states (not from the fps it was written at)."""
    text = path.read_text()
    frames = int(re.search(r"^Frames:\s*(\d+)", text, re.M).group(1))
    frame_time = float(re.search(r"^Frame Time:\s*([\d.]+)", text, re.M).group(1))
    return frames * frame_time, (frames - 1) * frame_time


@pytest.mark.parametrize("fps", [24, 25, 29.97, 30, 45, 60, 90, 120])
def test_longest_uploadable_file_fits_as_importers_compute(tmp_path, fps):
    path = tmp_path / "max.bvh"
    frames = bvh_writer.max_frames(fps)
    bvh_writer.write_bvh(path, *random_motion(9, frames=frames, spread=0.1), fps=fps)
    both_ways = stated_length(path)
    assert max(both_ways) <= bvh.MAX_ANIM_DURATION, both_ways
    with pytest.raises(MotionFileError, match="at most"):
        bvh_writer.write_bvh(path, *random_motion(9, frames=frames + 1, spread=0.1), fps=fps)


@pytest.mark.parametrize("fps", [24, 60])
def test_recorder_parts_fit_as_importers_compute(tmp_path, fps):
    path = tmp_path / "rec.bvh"
    rot, root = random_motion(5, frames=2, spread=0.1)
    with bvh_writer.BvhRecorder(path, fps=fps) as recorder:
        for i in range(int(fps * 61)):
            recorder.add(pose(rot[i % 2], root[i % 2] * 0, i / fps))
    assert len(recorder.paths) == 2
    for part in recorder.paths:
        assert max(stated_length(Path(part))) <= bvh.MAX_ANIM_DURATION
