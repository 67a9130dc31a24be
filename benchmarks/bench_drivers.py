"""Input-driver costs: SDK skeleton decoding, file decoding and playback, BVH recording.

Side by side in one run: NiTE / Kinect skeletons read through one numpy view of the ctypes
structs (what the drivers do) versus reading each joint's fields in Python (the obvious
alternative), with the ratio; then BVH decode + retarget, file and synthetic playback
rates and the BVH recorder. Uses the SDK fakes in tests/fakes (the same ctypes layouts
as the real bindings). Run: ``python benchmarks/bench_drivers.py``.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "fakes"))

from openni import _nite2  # noqa: E402  (the fake, for the ctypes layout)
from pykinect2 import PyKinectV2, _fake  # noqa: E402
from pykinect2.PyKinectRuntime import KinectBody  # noqa: E402

from rinions.drivers import kinect, openni2  # noqa: E402
from rinions.drivers.file import DemoDriver, FileDriver, demo_motion_path  # noqa: E402
from rinions.drivers.synthetic import SyntheticDriver  # noqa: E402
from rinions.files import bvh, bvh_writer  # noqa: E402


def best(fn, repeat: int, number: int) -> float:
    """Best per-call seconds over ``repeat`` runs of ``number`` calls."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return min(times)


def nite_per_joint(joints) -> tuple[np.ndarray, ...]:
    pos = np.array([(j.position.x, j.position.y, j.position.z) for j in joints])
    conf = np.array([j.positionConfidence for j in joints])
    orient = np.array([(j.orientation.x, j.orientation.y, j.orientation.z, j.orientation.w)
                       for j in joints])  # fmt: skip
    return pos, conf, orient


def nite_view(joints) -> tuple[np.ndarray, ...]:
    raw = openni2._joint_records(joints)
    return raw["position"].astype(float), raw["positionConfidence"].astype(float), raw[
        "orientation"
    ].astype(float)


def kinect_per_joint(body) -> tuple[np.ndarray, ...]:
    n = PyKinectV2.JointType_Count
    pos = np.array([(body.joints[i].Position.x, body.joints[i].Position.y,
                     body.joints[i].Position.z) for i in range(n)])  # fmt: skip
    state = np.array([body.joints[i].TrackingState for i in range(n)])
    o = body.joint_orientations
    orient = np.array([(o[i].Orientation.x, o[i].Orientation.y, o[i].Orientation.z,
                        o[i].Orientation.w) for i in range(n)])  # fmt: skip
    return pos, state, orient


def kinect_view(body) -> tuple[np.ndarray, ...]:
    joints = kinect._records(body.joints, kinect.V2_JOINT_DTYPE, kinect.V2_JOINTS)
    orient = kinect._records(body.joint_orientations, kinect.V2_ORIENTATION_DTYPE, 25)
    return joints["Position"].astype(float), joints["TrackingState"], orient["Orientation"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args(argv)
    repeat, number = (3, 200) if args.quick else (7, 2000)

    skeleton = _nite2.NiteSkeleton()
    for k in range(15):
        skeleton.joints[k].position.x = k
        skeleton.joints[k].positionConfidence = 0.5
    assert np.allclose(nite_per_joint(skeleton.joints)[0], nite_view(skeleton.joints)[0])
    body = KinectBody(_fake.Body(1, np.arange(75.0).reshape(25, 3)))
    assert np.allclose(kinect_per_joint(body)[0], kinect_view(body)[0])

    print("skeleton decoding per frame        per-joint loop   numpy view   ratio")
    for label, slow, fast, arg in (
        ("NiTE 2 (15 joints)", nite_per_joint, nite_view, skeleton.joints),
        ("Kinect v2 (25 joints)", kinect_per_joint, kinect_view, body),
    ):
        t_slow = best(lambda s=slow, a=arg: s(a), repeat, number)
        t_fast = best(lambda f=fast, a=arg: f(a), repeat, number)
        print(f"  {label:30s} {t_slow * 1e6:10.1f} us  {t_fast * 1e6:9.1f} us  "
              f"{t_slow / t_fast:5.1f}x")  # fmt: skip

    data = bvh.read_bvh(demo_motion_path())
    t_parse = best(lambda: bvh.read_bvh(demo_motion_path()), 3, 1)
    t_retarget = best(lambda: bvh.retarget(data), 3, 1)
    n = data.frame_count
    print(f"\nBVH decode, {n} frames x {len(data.names)} joints")
    print(f"  parse     {t_parse * 1e3:8.1f} ms  ({n / t_parse:9.0f} frames/s)")
    print(f"  retarget  {t_retarget * 1e3:8.1f} ms  ({n / t_retarget:9.0f} frames/s)")

    frames = 3000 if not args.quick else 600
    print(f"\nplayback, unpaced, {frames} frames")
    for label, make in (
        ("demo (BVH pose frames)", lambda: DemoDriver(pace=False)),
        ("synthetic nite2", lambda: SyntheticDriver(pace=False, motion="walking")),
        ("synthetic kinect_v2", lambda: SyntheticDriver(pace=False, joint_set="kinect_v2")),
    ):
        with make() as driver:
            t0 = time.perf_counter()
            for _ in itertools.islice(driver.frames(), frames):
                pass
            dt = time.perf_counter() - t0
        print(f"  {label:28s} {dt / frames * 1e6:8.1f} us/frame  ({frames / dt:9.0f} frames/s)")

    with DemoDriver(pace=False, loop=False) as driver:
        poses = [f.pose for f in driver.frames()]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rec.bvh"
        t0 = time.perf_counter()
        with bvh_writer.BvhRecorder(path, fps=30) as recorder:
            for p in poses:
                recorder.add(p)
        dt = time.perf_counter() - t0
        with FileDriver(path=path, pace=False) as player:
            assert sum(1 for _ in player.frames()) == len(poses)
    print(f"\nBVH recorder: {dt / len(poses) * 1e6:8.1f} us/frame "
          f"({len(poses) / dt:7.0f} frames/s, a 30 fps capture needs 30)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
