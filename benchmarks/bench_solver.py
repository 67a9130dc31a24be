"""Motion-solver figures for issue 5: accuracy, noise (jitter / lag) and speed.

Run: ``python benchmarks/bench_solver.py [--quick]``. Prints, side by side:

* mean / p95 bone-direction error per joint set and mirror mode on random poses and the
  procedural clips, parent-relative (default) against the original's root-relative form;
* with 1.5 cm Gaussian noise at 30 fps: jitter (RMS frame-to-frame change of bone
  direction, truth still) unfiltered / filtered, and the lag the filters add on 1 Hz waving;
* speed: one 15-joint NiTE frame through ``Solver.solve`` (median us) and 10,000-frame
  ``solve_batch`` (frames/s), ``engine="auto"`` (the C kernels) against ``engine="python"``
  (the pure-Python reference: no C at all, filters and limits included).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rinions.formats import JOINT
from rinions.frame import PoseFrame, SensorFrame
from rinions.motion import ground_truth as motions
from rinions.motion.filters import build_filters, original_filters
from rinions.motion.jointsets import JOINT_SETS, get_joint_set
from rinions.motion.skeleton import forward_kinematics
from rinions.motion.solver import Solver

NOISE = 0.015  # metres per coordinate
#: The original's SDKs, for which its root-relative form (spec 3.8-3.10) is defined.
ROOT_FORM_SETS = ("nite2", "openni1", "kinect_v1", "generic")
FPS = 30.0


def accuracy(n_poses: int) -> None:
    print(f"\n== Accuracy, noise-free: bone-direction error in degrees ({n_poses} random poses"
          " + walking/waving/crouching/turning) ==")  # fmt: skip
    print(f"{'joint set':10s} {'mirror':6s} | {'parent mean':>11s} {'p95':>6s} |"
          f" {'root mean':>9s} {'p95':>6s} | {'root/parent':>6s}")  # fmt: skip
    for name in JOINT_SETS:
        for mirror in (True, False):
            parent = Solver(name, mirror=mirror, filters=())
            root = Solver(name, mirror=mirror, filters=(), frame="root")
            local, root_pos = motions.harness_poses(parent, n_poses, np.random.default_rng(1))
            clips = [motions.procedural_motion(k, np.arange(0, motions.PERIODS[k], 1 / FPS))
                     for k in ("walking", "waving", "crouching", "turning")]  # fmt: skip
            e_parent, e_root = [], []
            for loc, rp in [(local, root_pos), *clips]:
                e_parent.append(motions.bone_errors(parent, loc, rp)[0].ravel())
                e_root.append(motions.bone_errors(root, loc, rp)[0].ravel())
            p, r = np.concatenate(e_parent), np.concatenate(e_root)
            root_cols = (
                f" {r.mean():9.2f} {np.percentile(r, 95):6.2f} |"
                f" {r.mean() / max(p.mean(), 1e-9):6.0f}x"
                if name in ROOT_FORM_SETS else f" {'n/a':>9s} {'':6s} |"
            )  # fmt: skip
            print(f"{name:10s} {str(mirror):6s} | {p.mean():11.4f} {np.percentile(p, 95):6.3f} |"
                  + root_cols)  # fmt: skip


def noise(seconds: float) -> None:
    print(f"\n== Noise {NOISE * 100:.1f} cm/coordinate at {FPS:.0f} fps: jitter (truth still)"
          " and added lag (1 Hz waving, forearm) ==")  # fmt: skip
    print(f"{'joint set':10s} {'chain':9s} | {'jitter raw':>10s} {'filtered':>8s} {'cut':>6s} |"
          f" {'lag frames':>10s} {'ms':>6s} | {'noise-free':>9s}")  # fmt: skip
    t = np.arange(0.0, seconds, 1 / FPS)
    still, still_root = motions.procedural_motion("idle", np.zeros_like(t))
    wave, wave_root = motions.procedural_motion("waving", t)
    truth, _ = forward_kinematics(wave, wave_root)
    elbow, wrist = JOINT["mElbowLeft"], JOINT["mWristLeft"]

    def forearm(pos: np.ndarray) -> np.ndarray:
        """The forearm direction's component along which the wave swings most."""
        d = pos[:, wrist] - pos[:, elbow]
        return (d / np.linalg.norm(d, axis=-1, keepdims=True))[30:, swing_axis]

    d = truth[:, wrist] - truth[:, elbow]
    swing_axis = int(np.argmax(np.std(d / np.linalg.norm(d, axis=-1, keepdims=True), axis=0)))

    for name in ("nite2", "kinect_v1", "kinect_v2"):
        bones = motions.compared_bones(get_joint_set(name).measured_mask())
        raw_solver = Solver(name, filters=())
        _, _, solved = motions.bone_errors(raw_solver, still, still_root, noise=NOISE,
                                           rng=np.random.default_rng(5))  # fmt: skip
        raw_jitter = motions.direction_jitter(solved, bones)
        _, _, raw_wave = motions.bone_errors(raw_solver, wave, wave_root, noise=NOISE,
                                             rng=np.random.default_rng(6))  # fmt: skip
        raw_delay = motions.delay_frames(forearm(truth), forearm(raw_wave))
        for label, make in (("default", build_filters), ("original", original_filters)):
            solver = Solver(name, filters=make())
            _, _, solved = motions.bone_errors(solver, still, still_root, noise=NOISE,
                                               rng=np.random.default_rng(5))  # fmt: skip
            jitter = motions.direction_jitter(solved, bones)
            _, _, filtered = motions.bone_errors(solver, wave, wave_root, noise=NOISE,
                                                 rng=np.random.default_rng(6))  # fmt: skip
            lag = motions.delay_frames(forearm(truth), forearm(filtered)) - raw_delay
            _, _, clean = motions.bone_errors(Solver(name, filters=make()), wave, wave_root)
            clean_lag = motions.delay_frames(forearm(truth), forearm(clean))
            print(f"{name:10s} {label:9s} | {raw_jitter:10.2f} {jitter:8.2f} "
                  f"{raw_jitter / jitter:5.1f}x | {lag:10.2f} {lag * 1000 / FPS:6.1f} |"
                  f" {clean_lag:9.2f}")  # fmt: skip


def _single_frame_us(solver: Solver, sdk: np.ndarray, repeats: int) -> tuple[float, float]:
    """(median over all calls, lowest median of 5 stretches): the second is less
    sensitive to other processes on a shared machine."""
    frames = [SensorFrame(timestamp=i / FPS, joint_set="nite2", positions=sdk[i % len(sdk)],
                          confidence=np.ones(sdk.shape[1])) for i in range(repeats)]  # fmt: skip
    out = PoseFrame()
    for f in frames[:50]:
        solver.solve(f, out)
    times = np.empty(repeats)
    for i, f in enumerate(frames):
        t0 = time.perf_counter()
        solver.solve(f, out)
        times[i] = time.perf_counter() - t0
    stretches = np.array_split(times, 5)
    return float(np.median(times) * 1e6), float(min(np.median(c) for c in stretches) * 1e6)


def _batch_fps(solver: Solver, sdk: np.ndarray, rounds: int = 3) -> float:
    best = np.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        solver.solve_batch(sdk)
        best = min(best, time.perf_counter() - t0)
    return len(sdk) / best


def speed(repeats: int) -> None:
    js = get_joint_set("nite2")
    local, root = motions.procedural_motion("walking", np.arange(10_000) / FPS)
    pos, _ = forward_kinematics(local, root)
    sdk = js.from_sl(pos, True)
    print("\n== Speed: one 15-joint NiTE frame via Solver.solve (median us), "
          "10,000 frames via solve_batch (frames/s, best of 3) ==")  # fmt: skip
    print(f"{'configuration':40s} | {'C us':>7s} {'(quiet)':>7s} {'Python us':>9s} | "
          f"{'C fps':>9s} {'Python fps':>10s}")  # fmt: skip
    configs = (
        ("geometry only (no filters, no limits)", dict(filters=(), limits=False)),
        ("+ joint limits", dict(filters=())),
        ("default (bone lengths, One Euro, limits)", dict()),
    )
    for label, kw in configs:
        row = []
        for engine in ("auto", "python"):
            solver = Solver("nite2", engine=engine, **kw)
            n = repeats if engine == "auto" else max(repeats // 20, 50)
            row.append((_single_frame_us(solver, sdk, n), _batch_fps(solver, sdk)))
        ((c_us, c_quiet), c_fps), ((py_us, _), py_fps) = row
        print(f"{label:40s} | {c_us:7.1f} {c_quiet:7.1f} {py_us:9.1f} | "
              f"{c_fps:9.0f} {py_fps:10.0f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer poses and repeats")
    parser.add_argument("--speed", action="store_true", help="only the speed table")
    args = parser.parse_args()
    if not args.speed:
        accuracy(300 if args.quick else 2000)
        noise(6.0 if args.quick else 20.0)
    speed(500 if args.quick else 3000)


if __name__ == "__main__":
    main()
