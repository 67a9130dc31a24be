"""Motion-fidelity figures for issue 12 (default chain, ``--filter none`` unless said).

Run: ``python benchmarks/bench_fidelity.py [--quick]``. Prints:

* noise-free error of the bones between the viewer joints on poses uniform in the spec 3.12
  boxes, free and hinge elbows, NiTE2 / Kinect v1 / SL-frame input, twist-first limits
  against the plain box clamp;
* 1.5 cm noise, each pose held 30 frames, full default chain: the largest frame-to-frame
  bone step, how many poses step over 20 degrees, the error in the settled frames 10-29;
  and what the filter costs: the jitter cut on a still pose, the lag added on 1 Hz waving
  (the figures tests/test_accuracy.py asserts: >= 5x, <= 1 frame), and the error the
  filter's lag leaves on the walking clip without noise;
* single-frame dropouts of each SDK joint (by confidence, or a doubled bone that the bone-length
  check drops) on held poses and moving clips: the largest bone change in that frame;
* solve_batch speed with the default chain, twist-first against the plain clamp, one run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rinions.formats import JOINT
from rinions.motion import fidelity
from rinions.motion import ground_truth as gt
from rinions.motion.filters import build_filters
from rinions.motion.limits import DEFAULT_LIMITS, JointLimits
from rinions.motion.solver import Solver

SETS = ("nite2", "kinect_v1", "generic")
CLAMP_ONLY = JointLimits(DEFAULT_LIMITS.low, DEFAULT_LIMITS.high, DEFAULT_LIMITS.enabled, False)


def noise_free(n: int) -> None:
    print(f"\n== Noise-free, filter none, {n} poses uniform in the boxes: degrees ==")
    print(f"{'input':10s} {'elbows':6s} | {'twist-first mean':>16s} {'p95':>6s} {'max':>6s} |"
          f" {'clamp-only mean':>15s} {'p95':>6s} {'max':>6s}")  # fmt: skip
    for name in SETS:
        for elbows in ("free", "hinge"):
            cells = []
            for limits in (None, CLAMP_ONLY):
                s = Solver(name, filters=build_filters("none"), limits=limits)
                local, root = fidelity.uniform_poses(s, n, np.random.default_rng(1), elbows=elbows)
                cells.append(fidelity.summary(fidelity.pose_errors(s, local, root)[0]))
            (a, b, c), (d, e, f) = cells
            print(f"{name:10s} {elbows:6s} | {a:16.3f} {b:6.3f} {c:6.2f} |"
                  f" {d:15.3f} {e:6.3f} {f:6.2f}")  # fmt: skip


def held_noise(n: int) -> None:
    print(f"\n== 1.5 cm noise, {n} poses held 30 frames, full default chain ==")
    print(f"{'input':10s} | {'max step 10-29':>14s} {'poses > 20':>10s} {'settled mean':>12s}"
          f" {'p95':>6s}")  # fmt: skip
    for name in SETS:
        s = Solver(name)
        local, root = fidelity.uniform_poses(s, n, np.random.default_rng(4), elbows="hinge")
        err, dirs = fidelity.pose_errors(s, local, root, hold=30, noise=0.015,
                                         rng=np.random.default_rng(5))  # fmt: skip
        cos = np.sum(dirs[:, 11:30] * dirs[:, 10:29], axis=-1)
        step = np.degrees(np.arccos(np.clip(cos, -1, 1))).max(axis=(1, 2))
        m, p, _ = fidelity.summary(err[:, 10:30])
        print(f"{name:10s} | {step.max():14.2f} {int(np.sum(step > 20)):10d} {m:12.3f} {p:6.3f}")


def jitter_and_lag(seconds: float) -> None:
    """The filter's side of the held-noise figures: the waving test of tests/test_accuracy.py."""
    print(f"\n== 1.5 cm noise, default chain: jitter cut on a still pose ({seconds:.0f} s) and the"
          " lag added on 1 Hz waving (forearm), frames ==")  # fmt: skip
    print(f"{'input':10s} | {'jitter raw':>10s} {'filtered':>8s} {'cut':>6s} | {'lag':>5s} |"
          f" {'walking, noise-free: error mean':>31s} {'max':>5s}")  # fmt: skip
    t = np.arange(0.0, seconds, 1 / 30)
    walk, walk_root = gt.procedural_motion("walking", t)
    still, still_root = gt.procedural_motion("idle", np.zeros_like(t))
    wave, wave_root = gt.procedural_motion("waving", t)
    truth = fidelity.SL_SKELETON.forward_kinematics(wave, wave_root)[0]
    elbow, wrist = JOINT["mElbowLeft"], JOINT["mWristLeft"]

    def forearm(pos: np.ndarray) -> np.ndarray:
        d = pos[:, wrist] - pos[:, elbow]
        return (d / np.linalg.norm(d, axis=-1, keepdims=True))[30:, 1]  # SL y: the swing

    for name in SETS:
        bones = gt.compared_bones(Solver(name).joint_set.measured_mask())
        jitter, delay = {}, {}
        for label, filters in (("raw", ()), ("filtered", None)):
            s = Solver(name, filters=filters)
            rng = np.random.default_rng(5)
            solved = gt.bone_errors(s, still, still_root, noise=0.015, rng=rng)[2]
            jitter[label] = gt.direction_jitter(solved, bones)
            waved = gt.bone_errors(s, wave, wave_root, noise=0.015, rng=rng)[2]
            delay[label] = gt.delay_frames(forearm(truth), forearm(waved))
        cut, lag = jitter["raw"] / jitter["filtered"], delay["filtered"] - delay["raw"]
        walked = gt.bone_errors(Solver(name), walk, walk_root)[0][60:]  # the filter's lag
        print(f"{name:10s} | {jitter['raw']:10.2f} {jitter['filtered']:8.2f} {cut:5.1f}x |"
              f" {lag:5.2f} | {walked.mean():31.2f} {walked.max():5.1f}")  # fmt: skip


def dropouts(n: int) -> None:
    print("\n== Single-frame dropout of each SDK joint (confidence 0, or for the checked limbs"
          " a doubled bone): largest bone change in that frame, degrees ==")  # fmt: skip
    print(f"{'input':10s} | {f'{n} held poses':>14s} {'waving':>8s} {'walking':>8s} | worst joint")
    for name in SETS:
        s = Solver(name)
        local, root = fidelity.uniform_poses(s, n, np.random.default_rng(6), elbows="hinge")
        held = fidelity.dropout_steps(s, local, root, learned=12)
        clips = {k: fidelity.clip_dropout_steps(s, k) for k in ("waving", "walking")}
        worst = max(clips["waving"], key=clips["waving"].get)
        print(f"{name:10s} | {max(held.values()):14.2f} {max(clips['waving'].values()):8.2f}"
              f" {max(clips['walking'].values()):8.2f} | {worst}")  # fmt: skip


def _fps(solver: Solver, sdk: np.ndarray) -> float:
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        solver.solve_batch(sdk)
        best = min(best, time.perf_counter() - t0)
    return len(sdk) / best


def speed(frames: int) -> None:
    print(f"\n== solve_batch speed, default chain, NiTE2, {frames} frames (frames/s, best of 3):"
          " the spec box clamp alone (today's rule) against twist first, one run ==")  # fmt: skip
    js = Solver("nite2").joint_set
    walk, walk_root = gt.procedural_motion("walking", np.arange(frames) / 30.0)
    inputs = {"walking (bench_solver)": (walk, walk_root)}
    inputs["uniform in the boxes"] = fidelity.uniform_poses(
        Solver("nite2"), frames, np.random.default_rng(7)
    )
    for label, (local, root) in inputs.items():
        sdk = js.from_sl(fidelity.SL_SKELETON.forward_kinematics(local, root)[0], True)
        for engine in ("c", "python"):
            old = _fps(Solver("nite2", limits=CLAMP_ONLY, engine=engine), sdk)
            new = _fps(Solver("nite2", engine=engine), sdk)
            print(f"{label:24s} {engine:7s} clamp only {old:9.0f}  twist first {new:9.0f}"
                  f"  slowdown {old / new:.2f}x")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer poses")
    args = parser.parse_args()
    n = 100 if args.quick else 300
    noise_free(n)
    held_noise(n)
    jitter_and_lag(6.0)
    dropouts(30 if args.quick else 60)
    speed(1000 if args.quick else 3000)


if __name__ == "__main__":
    main()
