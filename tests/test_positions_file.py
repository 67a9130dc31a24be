"""The positions file (JSON Lines): written by foreign code, read, played, recorded."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rinions.drivers.file import FileDriver
from rinions.drivers.synthetic import SyntheticDriver
from rinions.errors import MotionFileError
from rinions.files.positions import PositionsWriter, read_jtext, read_positions
from rinions.motion.jointsets import get_joint_set

#: A stand-in for a third-party exporter (think: a MediaPipe script). Plain json, no rinions.
FOREIGN_EXPORTER = textwrap.dedent(
    """
    import json, math, sys

    # A person 2.5 m in front of an OpenNI sensor, NiTE order, millimetres; the left
    # arm (NiTE LEFT_*, x < 0 in NiTE's mirrored output) waves up and down.
    T_POSE = {
        "HEAD": (0, 700, 2500), "NECK": (0, 480, 2500),
        "LEFT_SHOULDER": (-170, 450, 2500), "RIGHT_SHOULDER": (170, 450, 2500),
        "LEFT_ELBOW": (-420, 450, 2500), "RIGHT_ELBOW": (420, 450, 2500),
        "LEFT_HAND": (-640, 450, 2500), "RIGHT_HAND": (640, 450, 2500),
        "TORSO": (0, 200, 2500), "LEFT_HIP": (-120, -50, 2500), "RIGHT_HIP": (120, -50, 2500),
        "LEFT_KNEE": (-120, -520, 2500), "RIGHT_KNEE": (120, -520, 2500),
        "LEFT_FOOT": (-120, -980, 2500), "RIGHT_FOOT": (120, -980, 2500),
    }
    names = list(T_POSE)
    with open(sys.argv[1], "w") as f:
        f.write(json.dumps({"format": "rinions-positions", "version": 1,
                            "joint_set": "nite2", "joints": names}) + "\\n")
        for i in range(60):
            lift = math.radians(60) * math.sin(2 * math.pi * i / 60)
            frame = dict(T_POSE)
            sx, sy, sz = T_POSE["LEFT_SHOULDER"]
            for joint, length in (("LEFT_ELBOW", 250), ("LEFT_HAND", 470)):
                frame[joint] = (sx - length * math.cos(lift), sy + length * math.sin(lift), sz)
            f.write(json.dumps({
                "t": i / 30,
                "positions": [list(frame[n]) for n in names],
                "confidence": [0.9] * len(names),
            }) + "\\n")
    """
)


@pytest.fixture
def foreign_file(tmp_path):
    path = tmp_path / "foreign.jsonl"
    script = tmp_path / "exporter.py"
    script.write_text(FOREIGN_EXPORTER)
    subprocess.run([sys.executable, str(script), str(path)], check=True, cwd=tmp_path)
    return path


def test_foreign_file_reads(foreign_file):
    rec = read_positions(foreign_file)
    assert rec.joint_set == "nite2" and rec.frame_count == 60
    assert rec.positions.shape == (60, 15, 3)
    np.testing.assert_allclose(rec.confidence, 0.9)
    np.testing.assert_allclose(rec.times[:3], [0.0, 1 / 30, 2 / 30])
    assert rec.positions[15, 4, 1] == pytest.approx(450 + 250 * np.sin(np.radians(60)))


def test_foreign_file_plays_through_the_solver(foreign_file):
    from rinions.formats import JOINT
    from rinions.motion import quat
    from rinions.motion import solver as solver_module

    solver = solver_module.Solver("nite2")
    with FileDriver(path=foreign_file, pace=False) as driver:
        poses = [solver.solve(frame) for frame in driver.frames()]
    assert len(poses) == 60 and all(p.tracking for p in poses[5:])
    # NiTE LEFT_* feeds the SL right side in mirror mode (spec 4.2): that shoulder waves.
    arm = np.array([p.rotations[JOINT["mShoulderRight"]] for p in poses])
    swing = np.degrees(quat.angle_between(arm[15], arm[45]))
    assert swing > 60.0
    other = np.array([p.rotations[JOINT["mShoulderLeft"]] for p in poses])
    assert np.degrees(quat.angle_between(other[15], other[45])) < 10.0


def test_subset_of_joints_and_missing_points(tmp_path):
    path = tmp_path / "subset.jsonl"
    lines = [
        {"format": "rinions-positions", "version": 1, "joint_set": "kinect_v2",
         "joints": ["head", "SPINE_BASE"]},
        {"t": 0.5, "positions": [[0, 1.6, 2.0], None]},
        {"t": 0.6, "positions": [[0, 1.7, 2.0], [0, 1.0, 2.0]], "confidence": [1, 0.5]},
    ]  # fmt: skip
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\n\n")
    rec = read_positions(path)
    js = get_joint_set("kinect_v2")
    head, base = js.index("HEAD"), js.index("SPINE_BASE")
    assert rec.positions.shape == (2, 25, 3)
    assert rec.confidence[0, head] == 1.0 and rec.confidence[0, base] == 0.0
    assert rec.confidence[1, base] == 0.5 and rec.positions[1, base, 1] == 1.0
    assert rec.confidence[:, js.index("NECK")].max() == 0.0  # not listed: unseen


@settings(max_examples=20, deadline=None)
@given(motion=st.sampled_from(["idle", "waving", "walking"]),
       joint_set=st.sampled_from(["nite2", "kinect_v2", "generic", "openni1"]))  # fmt: skip
def test_recorder_round_trip(tmp_path_factory, motion, joint_set):
    path = tmp_path_factory.mktemp("pos") / "rec.jsonl"
    with SyntheticDriver(motion=motion, joint_set=joint_set, pace=False, seconds=0.3) as d, \
            PositionsWriter(path, joint_set) as writer:  # fmt: skip
        frames = list(d.frames())
        for f in frames:
            writer.add(f)
    rec = read_positions(path)
    np.testing.assert_allclose(rec.positions, [f.positions for f in frames], atol=1e-5)
    np.testing.assert_allclose(rec.times, [f.timestamp for f in frames], atol=1e-6)
    with FileDriver(path=path, pace=False) as player:
        played = list(player.frames())
    assert [p.joint_set for p in played] == [joint_set] * len(frames)
    np.testing.assert_allclose(played[-1].positions, frames[-1].positions, atol=1e-5)


HEADER = '{"format": "rinions-positions", "version": 1, "joint_set": "nite2", "joints": ["HEAD"]}'


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("", 1, "empty"),
        (HEADER + "\n", 1, "no frames"),
        ('{"format": "other"}\n{"t": 0}\n', 1, "format"),
        (HEADER.replace('"nite2"', '"nite3"'), 1, "nite3"),
        (HEADER.replace('"HEAD"', '"NOSE"') + '\n{"t":0,"positions":[[0,0,0]]}', 1, "NOSE"),
        (HEADER + '\n{"t": 0, "positions": [[0, 0, 0]]}\n{"t": 0.1, "positions": [[0, 0]]}',
         3, "[x, y, z]"),
        (HEADER + '\n{"t": 0, "positions": [[0, 0, 0], [1, 1, 1]]}', 2, "list 1 joints"),
        (HEADER + '\n{"t": "soon", "positions": [[0, 0, 0]]}', 2, "number of seconds"),
        (HEADER + '\n{"t": 0, "positions": [["a", 0, 0]]}', 2, "[x, y, z]"),
        (HEADER + '\n{"t": 0, "positions": [[0, 0, 0]]\n', 2, "JSON"),
        (HEADER + '\n{"t": 1, "positions": [[0, 0, 0]]}\n{"t": 0.5, "positions": [null]}',
         3, "backwards"),
        (HEADER + '\n{"t": 0, "positions": [[0, 0, 0]], "confidence": [1, 1]}', 2, "confidence"),
    ],
)  # fmt: skip
def test_broken_files_name_file_and_line(tmp_path, text, line, words):
    path = tmp_path / "bad.jsonl"
    path.write_text(text)
    with pytest.raises(MotionFileError) as info:
        read_positions(path)
    assert info.value.line == line, str(info.value)
    assert f"{path}:{line}:" in str(info.value)
    assert words.lower() in str(info.value).lower()


@settings(max_examples=60, deadline=None)
@given(st.text(max_size=80))
def test_garbage_frame_lines_raise_motion_file_errors(tmp_path_factory, garbage):
    path = tmp_path_factory.mktemp("g") / "g.jsonl"
    text = HEADER + "\n" + garbage + "\n"
    path.write_text(text, encoding="utf-8")
    try:
        read_positions(path)
    except MotionFileError as exc:
        assert 1 <= exc.line <= len(text.splitlines())


def test_original_jtext_recording_plays_as_positions(tmp_path):
    """A JText file as the original writes it (spec 6.1), minute clock wrapping."""
    from rinions.files.bvh_names import COMMON_TO_SL

    common = {sl: name for name, sl in COMMON_TO_SL.items()}
    generic = get_joint_set("generic")
    with SyntheticDriver(motion="walking", joint_set="generic", pace=False, seconds=0.5) as d:
        frames = list(d.frames())
    lines = ["NI_JOINTS_TEXT_FILE", "Rinions_User"]
    for i, f in enumerate(frames):
        lines.append(str((59_900 + 33 * i) % 60_000))
        for name, p in zip(generic.names, f.positions):
            if name in common and name != "mBustLeft":
                q = (0.0, 0.0, 0.0, 1.0)
                lines.append(f" {common[name]:<10}{p[0]:11.6f}{p[1]:11.6f}{p[2]:11.6f}"
                             f"{q[0]:11.8f}{q[1]:11.8f}{q[2]:11.8f}{q[3]:11.8f} 12.5")
        lines.append(" FACE         0.0 0.0 0.0 0 0 0 1")
    path = tmp_path / "take.rin"
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode("ascii"))
    rec = read_jtext(path)
    assert rec.joint_set == "generic" and rec.frame_count == len(frames)
    np.testing.assert_allclose(rec.times, 0.033 * np.arange(len(frames)), atol=1e-9)
    pelvis, bust = generic.index("mPelvis"), generic.index("mBustLeft")
    np.testing.assert_allclose(rec.positions[:, pelvis], [f.positions[pelvis] for f in frames],
                               atol=1e-6)  # fmt: skip
    assert rec.confidence[:, pelvis].all() and not rec.confidence[:, bust].any()
    with FileDriver(path=path, pace=False) as player:
        played = list(player.frames())
    assert len(played) == len(frames) and played[0].joint_set == "generic"
    path.write_text("NI_JOINTS_TEXT_FILE\n12\n PELVIS 0.1 0.2\n")
    with pytest.raises(MotionFileError, match="take.rin:3"):
        read_jtext(path)
