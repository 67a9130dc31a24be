"""``rinions convert INPUT OUTPUT``: the motion chain of ``rinions run``, offline, into a file.

The input is anything the file driver plays (BVH, positions file, JText recording); the chain
is the one ``rinions run`` builds from the same options (``stage_setup.make_solver``, the same
filters, limits, mirror rule and frame), fed by the file driver without pacing or looping.
The output is chosen by its extension: ``.bvh`` an uploadable SL animation written by the
recorder of ``--record`` (split at SL's upload limit), ``.jsonl`` one JSON object per frame
with the viewer's 19 joints (``rinions.files.pose_jsonl``).
"""

from __future__ import annotations

import argparse
import os
from typing import Any

from rinions.errors import ConfigError, MotionFileError

OUTPUTS = (".bvh", ".jsonl")
#: The run options that shape motion; everything else of ``rinions run`` is about live output.
CONVERT_KEYS = (
    "driver_option", "mirror", "filter", "window", "min_cutoff", "beta", "rotation_smoothing",
    "bone_lengths", "confidence", "hold", "canceller", "limits", "frame", "fps",
    "record_names", "engine",
)  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rinions import cli

    parser.add_argument("input", metavar="INPUT", help="motion file: BVH, positions file, JText")
    parser.add_argument(
        "destination",
        metavar="OUTPUT",
        help="file to write: .bvh (SL animation) or .jsonl (joints per frame)",
    )
    cli.add_run_options(parser, CONVERT_KEYS)


def _writer(path: str, cfg: Any) -> Any:
    """The recorder for the output's extension; one-line errors for what cannot work."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in OUTPUTS:
        raise ConfigError(
            f"output {path}: write .bvh (an SL animation) or .jsonl (the joints per frame)"
        )
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ConfigError(f"output {path}: the folder {folder} does not exist")
    if ext == ".bvh" and cfg.frame != "parent":
        raise ConfigError("frame=root is not an animation: write .jsonl, or leave --frame out")
    try:
        if ext == ".bvh":
            from rinions.files.bvh_writer import BvhRecorder

            return BvhRecorder(path, cfg.fps or 30.0, names=cfg.record_names)
        from rinions.files.pose_jsonl import PoseJsonlWriter

        return PoseJsonlWriter(path)
    except OSError as exc:
        raise ConfigError(f"output {path}: cannot write: {exc.strerror or exc}") from None


def convert(effective: Any, destination: str) -> Any:
    """Play ``effective``'s input through the run chain into ``destination``; the writer."""
    from rinions import pipeline
    from rinions.config import DEFAULT
    from rinions.drivers import registry

    cfg = effective.config
    if os.path.abspath(destination) == os.path.abspath(cfg.input):
        raise ConfigError(f"output {destination}: the same file as the input")
    mirror_given = effective.sources.get("mirror", DEFAULT) != DEFAULT
    cls = registry.load_driver("file")
    options = pipeline.driver_options(cls, cfg, mirror_given=mirror_given)
    options.update(loop=False, pace=False)  # offline: every frame once, as fast as it goes
    driver = cls(**options)
    writer = _writer(destination, cfg)
    outputs = pipeline.Outputs(None, recorder=writer, local=False)
    run = pipeline.Pipeline(
        driver,
        lambda js: pipeline.make_solver(
            pipeline.solver_config(cfg, js, mirror_given=mirror_given), js
        ),
        outputs,
    )
    try:
        driver.open()
        run.run()
    finally:
        writer.close()
        driver.close()
    if writer.frames_written == 0:
        raise MotionFileError(cfg.input, None, "no frame with a tracked body to convert")
    return writer


def run(args: argparse.Namespace) -> int:
    from rinions import cli

    args.driver = "file"
    writer = convert(cli.load_effective(args), args.destination)
    print(f"wrote {writer.frames_written} frames to {', '.join(writer.paths)}")
    return 0
