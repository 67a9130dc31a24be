"""The looping dummy "target" animation the patched viewer needs uploaded (spec 1.9).

The viewer only replaces curves that the playing animation already has. SL's importer
drops frame 0 (the reference pose) and every joint whose keys never differ from it, so the
target gives **every** SL joint a small rotation that keeps changing, and the pelvis a
changing translation (for body movement). Without live data the avatar shows the
animation itself: an A-pose (arms lowered 37 degrees, like the original's
``FullJoints_APose.bvh``) or a T-pose. Upload it looped; its asset UUID is the
``uuid`` setting (``rinions --uuid UUID`` or ``uuid = "..."`` in the config file).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from rinions.files.bvh import INCH, MAX_ANIM_DURATION
from rinions.files.bvh_writer import write_bvh
from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion import quat

A_POSE_DEGREES = 37.0  #: shoulders lowered about the forward axis (spec 8.1)
WIGGLE_DEGREES = 1.0  #: mean key rotation, enough for the importer to keep the curve


def target_motion(
    frames: int = 30, pose: str = "a", wiggle_degrees: float = WIGGLE_DEGREES
) -> tuple[np.ndarray, np.ndarray]:
    """(rotations (frames, 34, 4), pelvis displacement (frames, 3)) of the target loop.

    Every joint turns about its sideways (SL y, BVH X) axis, as in the original's file, by
    0.5..1.5 x ``wiggle_degrees`` along one sine period, so each key differs from the
    reference frame and from its neighbours, and the loop closes smoothly; the pelvis
    sways sideways 0.5..1.5 inch.
    """
    if pose not in ("a", "t"):
        raise ValueError(f"pose must be 'a' or 't', not {pose!r}")
    if frames < 2:
        raise ValueError("the target needs at least 2 frames")
    phase = 2.0 * np.pi * np.arange(frames) / frames
    wave = 1.0 + 0.5 * np.sin(phase)  # 0.5..1.5, never 0
    angles = np.zeros((frames, JOINT_COUNT, 3))
    angles[..., 1] = np.radians(wiggle_degrees) * wave[:, None]
    if pose == "a":
        angles[:, JOINT["mShoulderLeft"], 0] -= np.radians(A_POSE_DEGREES)
        angles[:, JOINT["mShoulderRight"], 0] += np.radians(A_POSE_DEGREES)
    rotations = quat.from_euler(angles, "xyz")
    displacement = np.zeros((frames, 3))
    displacement[:, 1] = INCH * wave
    return rotations, displacement


def write_target_bvh(
    path: str | os.PathLike[str],
    *,
    fps: float = 30.0,
    seconds: float = 1.0,
    pose: str = "a",
    names: str = "sl",
) -> None:
    """Write the target animation: a reference frame plus ``seconds`` of looping keys."""
    frames = int(round(seconds * fps))
    rotations, displacement = target_motion(frames, pose)
    write_bvh(path, rotations, displacement, fps, names=names)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rinions target-bvh``."""
    parser.add_argument("output", help="BVH file to write (upload it looped)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    parser.add_argument(
        "--seconds", type=float, default=1.0,
        help=f"loop length in seconds (default 1, at most {MAX_ANIM_DURATION:g} with frame 0)",
    )  # fmt: skip
    parser.add_argument(
        "--pose", choices=("a", "t"), default="a",
        help="pose shown while no live data arrive: A-pose (default) or T-pose",
    )  # fmt: skip
    parser.add_argument(
        "--names", choices=("sl", "qavimator"), default="sl",
        help="joint names: SL (mPelvis..., default) or QAvimator (hip, abdomen...) for old viewers",
    )  # fmt: skip


def _usage_problem(args: argparse.Namespace) -> str:
    """What is wrong with the command line's numbers (empty when nothing is)."""
    from rinions.files.bvh_writer import fits_upload, frame_time, max_frames

    if not 1.0 <= args.fps <= 120.0:
        return f"--fps {args.fps:g}: give a frame rate from 1 to 120"
    frames = int(round(args.seconds * args.fps))
    if frames < 2:
        return f"--seconds {args.seconds:g}: the loop needs at least 2 frames at {args.fps:g} fps"
    if not fits_upload(frames + 1, args.fps):
        longest = max_frames(args.fps) * frame_time(args.fps)
        return (f"--seconds {args.seconds:g}: the loop and its reference frame must fit SL's "
                f"{MAX_ANIM_DURATION:g} s upload limit: use --seconds {longest:.2f} or less")
    return ""


def run(args: argparse.Namespace) -> int:
    """``rinions target-bvh``: write the file, say where; 1 on failure."""
    from rinions.errors import RinionsError

    usage = _usage_problem(args)
    if usage:
        print(f"rinions target-bvh: error: {usage}", file=sys.stderr)
        return 2
    try:
        write_target_bvh(
            args.output, fps=args.fps, seconds=args.seconds, pose=args.pose, names=args.names
        )
    except OSError as exc:
        folder = os.path.dirname(os.path.abspath(args.output))
        why = f"the folder {folder} does not exist" if not os.path.isdir(folder) else exc.strerror
        print(f"rinions target-bvh: error: cannot write {args.output}: {why}", file=sys.stderr)
        return 1
    except (ValueError, RinionsError) as exc:
        print(f"rinions target-bvh: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.output}: upload it as a looping animation, copy its asset UUID and "
          "give it to rinions: 'rinions --uuid UUID' or uuid = \"UUID\" in the config file")
    return 0
