"""The whole local pipeline at full speed: file driver -> solver (+ filters) -> shared memory.

A positions file of the synthetic walking motion (NiTE2 joint set, millimetres, as a
sensor would record it) is written to a temporary folder and played in a loop without
real-time pacing through the same :class:`rinions.pipeline.Pipeline` that ``rinions run``
uses, with the default filter chain and limits, into channel 0 of a private shared-memory
prefix. Pinned to one core where the OS allows it.

Prints frames per second and the mean time per frame of each stage. Target: over 5,000
frames/s on one core (under 1% of a core at the sensor's 30 fps).

    python benchmarks/bench_pipeline.py [--seconds 3] [--motion walking]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rinions import config, pipeline  # noqa: E402
from rinions.drivers.file import FileDriver  # noqa: E402
from rinions.drivers.synthetic import SyntheticDriver  # noqa: E402
from rinions.files.positions import PositionsWriter  # noqa: E402
from rinions.shm.segments import SegmentSet  # noqa: E402

TARGET_FPS = 5000.0


def pin_to_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity here)"


def write_positions_file(path: Path, motion: str, seconds: float) -> int:
    """Record ``seconds`` of synthetic motion as a positions file; returns the frame count."""
    source = SyntheticDriver(motion=motion, joint_set="nite2", pace=False, seconds=seconds)
    source.open()
    writer = PositionsWriter(path, "nite2")
    count = 0
    try:
        for frame in source.frames():
            writer.add(frame)
            count += 1
    finally:
        writer.close()
        source.close()
    return count


class Timed:
    """Forwards to a filter or the limits and adds the time spent in ``apply`` to a stage."""

    def __init__(self, inner: object, totals: dict[str, float], stage: str) -> None:
        self._inner, self._totals, self._stage = inner, totals, stage
        self.kind = getattr(inner, "kind", "")

    def apply(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self._inner.apply(*args, **kwargs)
        finally:
            self._totals[self._stage] += time.perf_counter() - t0

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


def timed_solver(cfg: config.RunConfig, totals: dict[str, float]):
    """The pipeline's solver with its filters and limits timed separately."""
    solver = pipeline.make_solver(cfg, "nite2")
    solver.position_filters = [Timed(f, totals, "filters") for f in solver.position_filters]
    solver.rotation_filters = [Timed(f, totals, "filters") for f in solver.rotation_filters]
    if solver.limits is not None:
        solver.limits = Timed(solver.limits, totals, "limits")
    return solver


def run_once(
    path: Path, seconds: float, cfg: config.RunConfig, totals: dict[str, float]
) -> pipeline.Pipeline:
    driver = FileDriver(path=str(path), loop=True, pace=False)
    driver.open()
    shm = SegmentSet(f"bench{os.getpid()}_")
    solver = timed_solver(cfg, totals)  # built before the clock starts
    try:
        outputs = pipeline.Outputs(shm, local=True)
        pipe = pipeline.Pipeline(
            driver, lambda joint_set: solver, outputs, fps=0.0, seconds=seconds
        )
        pipe.run()
        return pipe
    finally:
        driver.close()
        shm.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="measured run length")
    parser.add_argument("--motion", default="walking", help="synthetic motion to record")
    args = parser.parse_args()

    pinned = pin_to_one_core()
    cfg = config.RunConfig()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{args.motion}.jsonl"
        frames_in_file = write_positions_file(path, args.motion, 10.0)
        run_once(path, 0.3, cfg, {"filters": 0.0, "limits": 0.0})  # warm-up
        inner = {"filters": 0.0, "limits": 0.0}
        pipe = run_once(path, args.seconds, cfg, inner)
        wall = pipe.elapsed

    frames = pipe.counters.frames_in
    fps = frames / wall
    stages = pipe.stage_times()
    per_frame = wall / frames
    accounted = sum(stages.values())
    # split the solve stage: its filters and limits were timed from inside
    stages["filters"] = inner["filters"] / frames
    stages["limits"] = inner["limits"] / frames
    stages["solver core"] = stages["solve"] - stages["filters"] - stages["limits"]
    print(f"bench_pipeline: file driver -> solver (filter {cfg.filter}, limits {cfg.limits}) "
          f"-> shm channel 0; {pinned}")
    print(f"  positions file: {frames_in_file} frames of '{args.motion}' (nite2), looped")
    print(f"  frames: {frames} in {wall:.2f} s  ->  {fps:,.0f} frames/s  "
          f"(target > {TARGET_FPS:,.0f}: {'met' if fps > TARGET_FPS else 'NOT met'}, "
          f"{fps / TARGET_FPS:.2f}x)")
    print(f"  CPU at 30 fps: {30.0 * per_frame * 100:.3f} % of one core")
    print("  per-frame time by stage:")
    print(f"    {'stage':<10}{'us/frame':>10}{'share':>9}   (timer overhead included)")
    loop = per_frame - accounted
    rows = [("driver", stages["driver"]), ("solve", stages["solve"]),
            ("  core", stages["solver core"]), ("  filters", stages["filters"]),
            ("  limits", stages["limits"]), ("shm", stages["shm"]), ("loop", loop),
            ("total", per_frame)]  # fmt: skip
    for name, seconds in rows:
        if name == "  limits" and seconds == 0.0:
            print("      limits   (applied inside the solver core, not timed apart)")
            continue
        print(f"    {name:<10}{seconds * 1e6:>10.2f}{seconds / per_frame:>9.1%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
