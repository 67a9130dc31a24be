"""The solver: per-frame behaviour (origin, confidence, hold, flags, profiles, modes)."""

from __future__ import annotations

import ast
import os
from pathlib import Path

import numpy as np
import pytest

from rinions import _native
from rinions.errors import ConfigError, NativeUnavailable
from rinions.formats import JOINT, Flag
from rinions.frame import PoseFrame, SensorFrame
from rinions.motion import ground_truth as motions
from rinions.motion import quat
from rinions.motion import solver as solver_module
from rinions.motion.filters import build_filters, original_filters
from rinions.motion.jointsets import get_joint_set
from rinions.motion.limits import DEFAULT_LIMITS, ORDER_GROUPS
from rinions.motion.skeleton import forward_kinematics
from rinions.motion.solver import Solver

NITE = get_joint_set("nite2")


@pytest.fixture(params=["c", "python"])
def engine(request: pytest.FixtureRequest) -> str:
    """Each behaviour test runs on both engines (C: unless not built outside CI)."""
    if request.param == "c" and not _native.available("solver") and os.environ.get("CI") != "true":
        pytest.skip("C core not built (in CI this is a failure)")
    return request.param


def _sensor_frames(kind: str, seconds: float = 2.0, joint_set=NITE, mirror=True, fps=30.0):
    t = np.arange(0.0, seconds, 1 / fps)
    local, root = motions.procedural_motion(kind, t)
    pos, world = forward_kinematics(local, root)
    sdk = joint_set.from_sl(pos, mirror)
    return t, local, root, pos, world, sdk


def _frame(t: float, positions: np.ndarray, confidence=None, **kw) -> SensorFrame:
    conf = np.ones(len(positions)) if confidence is None else confidence
    return SensorFrame(timestamp=t, joint_set="nite2", positions=positions, confidence=conf, **kw)


def test_solve_writes_into_out_and_sets_flags(engine: str) -> None:
    t, local, root, pos, _, sdk = _sensor_frames("waving", 0.2)
    solver = Solver("nite2", engine=engine, filters=())
    out = PoseFrame()
    result = solver.solve(_frame(0.0, sdk[0]), out)
    assert result is out
    assert out.flags[JOINT["mPelvis"]] == Flag.TRACKING | Flag.ROTATION | Flag.POSITION
    for name in ("mTorso", "mNeck", "mShoulderLeft", "mElbowRight", "mHipLeft", "mKneeRight"):
        assert out.flags[JOINT[name]] == Flag.TRACKING | Flag.ROTATION
    assert out.flags[JOINT["mChest"]] == 0 and out.flags[JOINT["L_Hand"]] == 0
    assert out.tracking and out.valid[JOINT["mElbowLeft"]]
    np.testing.assert_allclose(np.linalg.norm(out.rotations, axis=-1), 1.0)


def test_solve_matches_truth_and_solve_batch(engine: str) -> None:
    t, local, root, pos, _, sdk = _sensor_frames("walking", 1.0)
    solver = Solver("nite2", engine=engine, filters=())
    batch_rot, batch_root, batch_flags = solver.solve_batch(sdk)
    out = PoseFrame()
    for i in range(len(t)):
        solver.solve(_frame(t[i], sdk[i]), out)
        np.testing.assert_allclose(out.rotations, batch_rot[i], atol=1e-12)
        np.testing.assert_allclose(out.positions[JOINT["mPelvis"]], batch_root[i], atol=1e-12)
        np.testing.assert_array_equal(out.flags, batch_flags[i])
    solved, _ = forward_kinematics(batch_rot, root)
    bones = motions.compared_bones(NITE.measured_mask())
    assert motions.direction_errors(pos, solved, bones).max() < 0.1  # limits: near-straight knees


def test_origin_is_the_pelvis_at_first_detection(engine: str) -> None:
    t, local, root, pos, _, sdk = _sensor_frames("walking", 1.0)
    solver = Solver("nite2", engine=engine, filters=())
    out = PoseFrame()
    solver.solve(_frame(0.0, sdk[0]), out)
    np.testing.assert_allclose(out.positions[JOINT["mPelvis"]], 0.0, atol=1e-12)
    solver.solve(_frame(t[15], sdk[15]), out)
    np.testing.assert_allclose(out.positions[JOINT["mPelvis"]], root[15] - root[0], atol=1e-9)
    np.testing.assert_allclose(out.positions[JOINT["Avatar"]], root[15], atol=1e-9)
    solver.reset()
    solver.solve(_frame(t[15], sdk[15]), out)
    np.testing.assert_allclose(out.positions[JOINT["mPelvis"]], 0.0, atol=1e-12)


def test_low_confidence_joint_is_held_then_expires(engine: str) -> None:
    t, local, root, pos, _, sdk = _sensor_frames("waving", 2.0)
    hand = NITE.index("RIGHT_HAND")  # feeds mWristLeft in mirror mode
    solver = Solver("nite2", engine=engine, filters=(), limits=False, hold_time=0.5)
    reference = Solver("nite2", engine=engine, filters=(), limits=False)
    out, expected = PoseFrame(), PoseFrame()
    solver.solve(_frame(0.0, sdk[0]), out)
    conf = np.ones(15)
    conf[hand] = 0.3  # below the 0.7 threshold
    solver.solve(_frame(0.3, sdk[9], conf), out)
    # The hand position is held from t=0, the elbow aims at it.
    held_input = sdk[9].copy()
    held_input[hand] = sdk[0][hand]
    reference.solve(_frame(0.3, held_input), expected)
    np.testing.assert_allclose(out.rotations, expected.rotations, atol=1e-12)
    # Past the hold time the hand is lost, the elbow rotation is held a while, then expires.
    solver.solve(_frame(0.6, sdk[18], conf), out)
    assert not solver.fresh[JOINT["mElbowLeft"]]
    np.testing.assert_allclose(
        out.rotations[JOINT["mElbowLeft"]], expected.rotations[JOINT["mElbowLeft"]], atol=1e-12
    )
    solver.solve(_frame(1.0, sdk[30], conf), out)
    np.testing.assert_allclose(out.rotations[JOINT["mElbowLeft"]], [0, 0, 0, 1], atol=1e-12)
    solver.solve(_frame(1.1, sdk[33]), out)
    assert solver.fresh[JOINT["mElbowLeft"]]
    assert quat.angle(out.rotations[JOINT["mElbowLeft"]]) > np.radians(30)


def test_pelvis_rotation_follows_the_hips_when_turning(engine: str) -> None:
    t, local, root, pos, world, sdk = _sensor_frames("turning", 8.0, fps=2.0)
    rot, _, _ = Solver("nite2", engine=engine, filters=()).solve_batch(sdk, fps=2.0)
    err = quat.angle_between(rot[:, JOINT["mPelvis"]], local[:, JOINT["mPelvis"]])
    assert np.degrees(err).max() < 1e-6


def test_mirror_off_and_on_are_reflections(engine: str) -> None:
    t, local, root, pos, _, sdk_on = _sensor_frames("waving", 0.1)
    mirrored_user = NITE.from_sl(pos, mirror=True)
    on = Solver("nite2", engine=engine, filters=(), mirror=True).solve_batch(mirrored_user)[0]
    off = Solver("nite2", engine=engine, filters=(), mirror=False).solve_batch(mirrored_user)[0]
    p_on, _ = forward_kinematics(on, root)
    p_off, _ = forward_kinematics(off, root)
    # The same sensor data drive the left hand with mirror on and the right one with it off.
    assert p_on[0, JOINT["mWristLeft"], 2] > 1.8
    assert p_off[0, JOINT["mWristRight"], 2] > 1.8 and p_off[0, JOINT["mWristLeft"], 2] < 1.3


def test_upper_body_profile_keeps_legs_still_and_root_at_zero(engine: str) -> None:
    t, local, root, pos, _, sdk = _sensor_frames("crouching", 2.0)
    solver = Solver("nite2", engine=engine, filters=())
    out = PoseFrame()
    for i in (0, 30):
        solver.solve(_frame(t[i], sdk[i], upper_body=True), out)
        assert np.all(out.flags[out.valid] & Flag.PROFILE_UPPER)
        np.testing.assert_allclose(out.positions[JOINT["mPelvis"]], 0.0)
        solved, _ = forward_kinematics(out.rotations[None], root[:1])
        thigh = solved[0, JOINT["mKneeLeft"]] - solved[0, JOINT["mHipLeft"]]
        assert thigh[2] / np.linalg.norm(thigh) < -0.99  # legs hang straight down
        np.testing.assert_allclose(out.rotations[JOINT["mKneeLeft"]], [0, 0, 0, 1])


def test_root_mode_reproduces_the_original_and_its_error(engine: str) -> None:
    """Spec 9.2.3: arm forward + forearm up comes out as forearm forward in the viewer."""
    local = quat.identity(34)
    local[JOINT["mShoulderLeft"]] = quat.from_axis_angle([0, 0, 1], -np.pi / 2)
    local[JOINT["mElbowLeft"]] = quat.from_axis_angle([1, 0, 0], np.pi / 2)
    pos, _ = forward_kinematics(local[None])
    sdk = NITE.from_sl(pos, True)
    kw = dict(engine=engine, filters=(), limits=False)
    parent = Solver("nite2", **kw).solve_batch(sdk)[0]
    root = Solver("nite2", frame="root", **kw).solve_batch(sdk)[0]
    for rot, expect_up in ((parent, True), (root, False)):
        p, _ = forward_kinematics(rot)
        forearm = p[0, JOINT["mWristLeft"]] - p[0, JOINT["mElbowLeft"]]
        forearm /= np.linalg.norm(forearm)
        assert (forearm[2] > 0.99) == expect_up
        if not expect_up:
            assert forearm[0] > 0.99
    # The root form is ~Qp·S·Qp with S the world swing from the upper arm to the forearm.
    swing = quat.from_two_vectors(
        pos[0, JOINT["mElbowLeft"]] - pos[0, JOINT["mShoulderLeft"]],
        pos[0, JOINT["mWristLeft"]] - pos[0, JOINT["mElbowLeft"]],
    )
    assert quat.angle_between(root[0, JOINT["mElbowLeft"]], swing) < 1e-9


def test_twist_from_sdk_orientations(engine: str) -> None:
    rng = np.random.default_rng(7)
    joints = ("mTorso", "mNeck", "mHead", "mShoulderLeft", "mShoulderRight", "mElbowLeft",
              "mElbowRight", "mHipLeft", "mHipRight", "mKneeLeft", "mKneeRight")  # fmt: skip
    local, root = motions.random_poses(50, rng, joints=joints)
    pos, world = forward_kinematics(local, root)
    sdk = NITE.from_sl(pos, True)
    orient = NITE.orientations_from_sl(world, True)
    solver = Solver("nite2", engine=engine, filters=(), limits=False)
    without = solver.solve_batch(sdk)[0]
    with_orient = solver.solve_batch(sdk, orientations=orient,
                                     orientation_confidence=np.ones((50, 15)))[0]  # fmt: skip
    head = JOINT["mHead"]
    assert np.degrees(quat.angle_between(with_orient[:, head], local[:, head])).max() < 1e-6
    assert np.degrees(quat.angle_between(without[:, head], local[:, head])).max() > 5
    solved = [j for j in map(JOINT.get, joints)]
    err = np.degrees(quat.angle_between(with_orient[:, solved], local[:, solved]))
    assert err.max() < 1e-5  # the full local rotations, twist included
    # Low orientation confidence: ignored.
    low = solver.solve_batch(sdk, orientations=orient, orientation_confidence=np.zeros((50, 15)))
    np.testing.assert_allclose(low[0], without, atol=1e-12)


def test_pose_pass_through_applies_limits(engine: str) -> None:
    pose = PoseFrame()
    pose.rotations[JOINT["mKneeLeft"]] = quat.from_axis_angle([1, 0, 0], 1.0)
    pose.flags[JOINT["mKneeLeft"]] = int(Flag.ROTATION)
    out = Solver("nite2", engine=engine, filters=()).solve(SensorFrame(0.0, "bvh", pose=pose))
    assert DEFAULT_LIMITS.contains(out.rotations).all()
    assert out.flags[JOINT["mKneeLeft"]] == Flag.ROTATION


def test_not_tracking_clears_output_and_bad_options_raise() -> None:
    out = Solver("nite2").solve(SensorFrame(0.0, "nite2", positions=None, tracking=False))
    assert not out.valid.any() and not out.tracking
    with pytest.raises(ConfigError):
        Solver("nite2", frame="world")
    with pytest.raises(ConfigError):
        Solver("nosuchset")


@pytest.mark.parametrize("name", ["kinect_v1", "kinect_v2", "openni1", "generic"])
def test_other_joint_sets_solve_and_flag(name: str, engine: str) -> None:
    js = get_joint_set(name)
    t, local, root, pos, _, sdk = _sensor_frames("walking", 0.5, joint_set=js)
    rot, root_out, flags = Solver(js, engine=engine, filters=()).solve_batch(sdk)
    assert rot.shape == (len(t), 34, 4) and root_out.shape == (len(t), 3)
    np.testing.assert_allclose(root_out[0], 0.0, atol=1e-12)
    assert np.all(flags[:, JOINT["mPelvis"]] & Flag.POSITION)
    solved, _ = forward_kinematics(rot, root)
    bones = motions.compared_bones(js.measured_mask())
    assert motions.direction_errors(pos, solved, bones).mean() < 0.5


def _rotation_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Largest component difference of quaternions up to sign (q and -q: one rotation)."""
    a, b = np.asarray(a), np.asarray(b)
    return np.minimum(np.abs(a - b).max(axis=-1), np.abs(a + b).max(axis=-1))


def _same_rotations(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> None:
    err = _rotation_error(a, b)
    assert err.max() <= atol, (err.max(), np.unravel_index(np.argmax(err), err.shape))


def _at_the_wrap(rotations: np.ndarray) -> np.ndarray:
    """(..., 34) True where an Euler angle of the limit decomposition is +-180 degrees.

    There the clamp of spec 3.12 is discontinuous: 1e-16 of rounding decides between the
    boxes' two ends, so two correct engines may differ (the limits rule, issue 12).
    """
    wrap = np.zeros(rotations.shape[:-1], dtype=bool)
    for order, joints in ORDER_GROUPS:
        e1, e2 = quat.to_euler_pair(rotations[..., joints, :], order)
        near = np.abs(np.abs(np.concatenate((e1, e2), axis=-1)) - np.pi) < 1e-6
        wrap[..., joints] = near.any(axis=-1)
    return wrap


def _same_limited_rotations(limited, raw) -> None:
    """C and Python outputs agree, the same before the limits and after them (but at a wrap)."""
    _same_rotations(raw[0], raw[1])
    err = _rotation_error(limited[0], limited[1])
    apart = err > 1e-9
    assert not np.any(apart & ~_at_the_wrap(raw[1])), err.max()


def _noisy_motion(js, seed: int, frames: int = 60):
    """Random poses blended into a walk, sensor noise, confidence dropouts (some long)."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 30
    local, root = motions.procedural_motion("walking", t)
    poses, _ = motions.random_poses(frames, rng)
    local = quat.slerp(local, poses, 0.3)
    pos, world = forward_kinematics(local, root)
    sdk = js.from_sl(pos, True) + rng.normal(0, 0.01 / js.scale, (frames, len(js), 3))
    conf = rng.uniform(0.4, 1.0, (frames, len(js)))  # some joints drop below the threshold
    conf[20:42, rng.integers(len(js))] = 0.0  # one joint lost longer than the hold time
    return t, sdk, conf, world


#: Solver configurations compared between the engines (filters, limits on or off).
ENGINE_CONFIGS = {
    "default chain": {},  # bone lengths, One Euro, the limits table
    "no filters, no limits": dict(filters=(), limits=False),
    "original filters, limits": dict(filters="original"),
    "root form": dict(frame="root"),  # the original's form: numpy geometry, engine's hold
}


def _solvers(js, config: str, limits: bool = True) -> list[Solver]:
    """A C and a Python solver of one configuration (optionally without its limits)."""
    out = []
    for engine in ("c", "python"):
        kw = dict(ENGINE_CONFIGS[config])
        if kw.get("filters") == "original":
            kw["filters"] = original_filters()
        if not limits:
            kw["limits"] = False
        out.append(Solver(js, engine=engine, **kw))
    return out


needs_c = pytest.mark.skipif(
    not _native.available("solver") and os.environ.get("CI") != "true",
    reason="C core not built (in CI this is a failure)",
)


#: (joint set, upper-body profile, configuration) of the engine comparisons.
ENGINE_CASES = [
    *((name, False, config) for name in ("nite2", "openni1", "kinect_v1", "kinect_v2", "generic")
      for config in ("default chain", "no filters, no limits")),
    ("nite2", True, "default chain"), ("kinect_v2", True, "default chain"),
    ("nite2", False, "original filters, limits"), ("kinect_v2", False, "original filters, limits"),
    ("nite2", False, "root form"), ("kinect_v1", False, "root form"),
]  # fmt: skip


@needs_c
@pytest.mark.parametrize(("name", "upper", "config"), ENGINE_CASES)
def test_c_and_python_engines_agree_frame_by_frame(name: str, upper: bool, config: str) -> None:
    js = get_joint_set(name)
    t, sdk, conf, world = _noisy_motion(js, seed=21)
    orient = js.orientations_from_sl(world, True) if js.orientations else None
    limited, raw = _solvers(js, config), _solvers(js, config, limits=False)
    outs = [PoseFrame() for _ in range(4)]
    for i in range(len(t)):
        frame = SensorFrame(t[i], name, positions=sdk[i], confidence=conf[i], upper_body=upper,
                            orientations=None if orient is None else orient[i],
                            orientation_confidence=None if orient is None else conf[i])  # fmt: skip
        for solver, out in zip(limited + raw, outs):
            solver.solve(frame, out)
        rot = [out.rotations for out in outs]
        _same_limited_rotations(rot[:2], rot[2:])
        for a, b in (outs[:2], outs[2:]):
            np.testing.assert_allclose(a.positions, b.positions, atol=1e-9)
            np.testing.assert_array_equal(a.flags, b.flags)
        np.testing.assert_array_equal(limited[0].fresh, limited[1].fresh)


@needs_c
@pytest.mark.parametrize("config", list(ENGINE_CONFIGS))
@pytest.mark.parametrize("name", ["nite2", "openni1", "kinect_v1", "kinect_v2", "generic"])
@pytest.mark.parametrize("upper", [False, True])
def test_c_and_python_engines_agree_on_recordings(name: str, upper: bool, config: str) -> None:
    js = get_joint_set(name)
    t, sdk, conf, world = _noisy_motion(js, seed=22)
    kw = {}
    if js.orientations:
        kw = dict(orientations=js.orientations_from_sl(world, True), orientation_confidence=conf)
    limited = [s.solve_batch(sdk, conf, upper_body=upper, **kw) for s in _solvers(js, config)]
    raw = [s.solve_batch(sdk, conf, upper_body=upper, **kw)[0]
           for s in _solvers(js, config, limits=False)]  # fmt: skip
    _same_limited_rotations([r[0] for r in limited], raw)
    np.testing.assert_allclose(limited[0][1], limited[1][1], atol=1e-9)  # root positions
    np.testing.assert_array_equal(limited[0][2], limited[1][2])  # flags


@needs_c
@pytest.mark.parametrize("delta", [2e-9, 5e-9, 3.3e-8, 1e-5])
@pytest.mark.parametrize(("name", "axis"), [("mElbowLeft", 0), ("mElbowLeft", 2), ("mTorso", 1),
                                            ("mKneeLeft", 0)])  # fmt: skip
def test_a_joint_folded_back_on_itself_is_unit_and_alike_in_both_engines(name, axis, delta):
    """A bone turned by 180 degrees less ``delta`` from its parent's: its direction and the
    one carried from the parent are nearly opposite, the case where 1 + cos cancels and a
    norm floor bent the swing (quat.from_two_vectors and its C twin, test_quat's examples)."""
    local = np.tile([0.0, 0.0, 0.0, 1.0], (1, len(JOINT), 1))
    local[0, JOINT[name]] = quat.from_axis_angle(np.eye(3)[axis], np.pi - delta)
    pos, _ = forward_kinematics(local)
    sdk = NITE.from_sl(pos, True)
    out = [Solver(NITE, engine=e, filters=(), limits=False).solve_batch(sdk)[0]
           for e in ("c", "python")]  # fmt: skip
    for rotations in out:
        np.testing.assert_allclose(np.linalg.norm(rotations, axis=-1), 1.0, atol=1e-12)
    _same_rotations(out[0], out[1])


def test_engine_option_is_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError):
        Solver("nite2", engine="gpu")
    with pytest.warns(DeprecationWarning, match="engine='python'"):
        assert Solver("nite2", engine="numpy").engine == "python"
    monkeypatch.setattr(_native, "lib", None)  # as on an install without a compiler
    assert Solver("nite2").engine == "python"
    with pytest.raises(NativeUnavailable, match="pip install"):
        Solver("nite2", engine="c")


class _NoC:
    """Stands in for the C library: any use of it fails the test."""

    def __getattr__(self, name: str):
        raise AssertionError(f"the python engine touched the C core ({name})")


def test_the_python_engine_runs_no_c(monkeypatch: pytest.MonkeyPatch) -> None:
    t, sdk, conf, _ = _noisy_motion(NITE, seed=5, frames=40)
    frames = [_frame(t[i], sdk[i], conf[i]) for i in range(len(t))]
    pose = PoseFrame()
    pose.rotations[JOINT["mKneeLeft"]] = quat.from_axis_angle([1, 0, 0], 1.0)
    pose.flags[JOINT["mKneeLeft"]] = int(Flag.ROTATION)

    def run(engine: str):
        # Every filter there is (bone lengths and One Euro have C twins) and the limits.
        chain = build_filters(vibration=True, rotation_smoothing="ema")
        solver = Solver("nite2", engine=engine, filters=chain)
        live = [solver.solve(f).rotations for f in frames]
        live.append(solver.solve(SensorFrame(2.0, "bvh", pose=pose)).rotations)
        return np.array(live), solver.solve_batch(sdk, conf)[0]

    reference = run("c") if _native.available("solver") else None
    monkeypatch.setattr(_native, "lib", _NoC())
    monkeypatch.setattr(_native, "ffi", _NoC())
    live, batch = run("python")
    assert np.isfinite(live).all() and np.isfinite(batch).all()
    if reference is not None:
        _same_rotations(live, reference[0])
        _same_rotations(batch, reference[1])


def test_dropouts_and_nans_agree_between_frame_and_batch_paths(engine: str) -> None:
    t, local, root, pos, _, sdk = _sensor_frames("walking", 2.0)
    rng = np.random.default_rng(3)
    conf = np.where(rng.uniform(size=(len(t), 15)) < 0.1, 0.0, 1.0)
    conf[20:40, NITE.index("LEFT_HIP")] = 0.0  # hips lost longer than the hold time
    sdk = sdk.copy()
    sdk[5, NITE.index("HEAD")] = np.nan
    conf[5, NITE.index("HEAD")] = 1.0  # a NaN position counts as not seen
    batch_rot, batch_root, _ = Solver("nite2", engine=engine).solve_batch(sdk, conf)
    solver, out = Solver("nite2", engine=engine), PoseFrame()
    for i in range(len(t)):
        solver.solve(_frame(t[i], sdk[i], conf[i]), out)
        assert np.all(np.isfinite(out.rotations)) and np.all(np.isfinite(out.positions))
        np.testing.assert_allclose(out.positions[JOINT["mPelvis"]], batch_root[i], atol=1e-9)
        np.testing.assert_allclose(out.rotations, batch_rot[i], atol=1e-9)
    lost = batch_root[36:40]  # the hip is held 0.5 s (15 frames), then the body stays put
    np.testing.assert_allclose(lost, np.broadcast_to(batch_root[35], lost.shape))
    assert np.ptp(batch_root[21:35], axis=0).max() > 1e-3  # while held, the body still moves


def test_only_solver_native_reaches_the_solver_c() -> None:
    """The seam: the rules modules never touch rinions._native; solver.py only chooses."""
    folder = Path(solver_module.__file__).parent
    for path in sorted(folder.glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        imported = any(
            (isinstance(n, ast.ImportFrom) and n.module == "rinions"
             and any(a.name == "_native" for a in n.names))
            or (isinstance(n, ast.ImportFrom) and (n.module or "").startswith("rinions._"))
            or (isinstance(n, ast.Import) and any(a.name.startswith("rinions._") for a in n.names))
            for n in ast.walk(tree)
        )  # fmt: skip
        used = {n.attr for n in ast.walk(tree)
                if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)
                and n.value.id == "_native"}  # fmt: skip
        kernels = {n.attr for n in ast.walk(tree)
                   if isinstance(n, ast.Attribute) and n.attr.startswith("rn_")}  # fmt: skip
        if path.name == "solver_native.py":
            assert used == {"require"} and kernels, path.name
        elif path.name == "solver.py":
            assert used == {"choose_engine"} and not kernels, path.name
        else:
            assert not imported and not used and not kernels, path.name
