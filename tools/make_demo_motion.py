"""Generate the bundled demo motion ``rinions/data/demo_motion.bvh`` from our own code.

The demo is a sequence of Rinions' procedural clips (``rinions.motion.ground_truth``): a wave, idle
breathing, walking in place and a turn, each played for a whole number of its periods so
that the seams and the loop are smooth enough. It is written with ``rinions.files.bvh`` (SL joint
names, reference frame 0, within SL's upload limits). Run from the repository root::

    python tools/make_demo_motion.py
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rinions.files import bvh_writer
from rinions.motion import ground_truth as motions
from rinions.motion import quat

FPS = 30.0
#: (clip, seconds): each a whole number of the clip's period.
PROGRAMME = (("waving", 4.0), ("idle", 4.0), ("walking", 4.0), ("turning", 8.0))
BLEND_SECONDS = 0.5
OUTPUT = Path(__file__).resolve().parents[1] / "rinions" / "data" / "demo_motion.bvh"


def demo_motion() -> tuple[np.ndarray, np.ndarray]:
    """(rotations (F, 34, 4), pelvis displacement (F, 3)) of the whole demo."""
    rotations, roots = [], []
    for kind, seconds in PROGRAMME:
        t = np.arange(int(round(seconds * FPS))) / FPS
        rot, root = motions.procedural_motion(kind, t)
        rotations.append(rot)
        roots.append(root)
    rot = np.concatenate(rotations)
    root = np.concatenate(roots)
    # Soften each seam (including the loop back to the start) with a short SLERP ramp.
    blend = int(BLEND_SECONDS * FPS)
    seams = np.cumsum([int(round(s * FPS)) for _, s in PROGRAMME])
    for seam in seams:
        before = rot[seam - blend - 1]
        after = rot[seam % len(rot)]
        for k in range(blend):
            a = (k + 1) / (blend + 1)
            i = seam - blend + k
            rot[i] = quat.slerp(before, quat.align_signs(after, before), a)
    rest = np.zeros(3)
    rest[2] = motions.REST_HEIGHT
    displacement = root - rest
    displacement[:, :2] -= displacement[0, :2]
    return quat.normalize(rot), displacement


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output", nargs="?", default=str(OUTPUT))
    args = parser.parse_args(argv)
    rotations, displacement = demo_motion()
    bvh_writer.write_bvh(args.output, rotations, displacement, FPS)
    seconds = len(rotations) / FPS
    print(f"wrote {args.output}: {len(rotations)} frames, {seconds:.1f} s at {FPS:g} fps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
