"""Accuracy harness: ground truth on the SL skeleton -> sensor coordinates -> solve -> FK.

Targets (issue 5): noise-free mean bone-direction error < 1 degree and p95 < 3 degrees for
every joint set, parent-relative mode, both mirror modes; the root-relative mode is shown
to be off on the same poses; the default filters cut jitter >= 5x for <= 1 frame of lag.
"""

from __future__ import annotations

import numpy as np
import pytest

from rinions.formats import JOINT
from rinions.motion import ground_truth as motions
from rinions.motion.jointsets import JOINT_SETS
from rinions.motion.skeleton import forward_kinematics
from rinions.motion.solver import Solver


@pytest.mark.parametrize("name", sorted(JOINT_SETS))
@pytest.mark.parametrize("mirror", [True, False])
def test_random_poses_within_targets(name: str, mirror: bool) -> None:
    solver = Solver(name, mirror=mirror, filters=())
    local, root = motions.harness_poses(solver, 200, np.random.default_rng(11))
    errors, _, _ = motions.bone_errors(solver, local, root)
    assert errors.mean() < 1.0, errors.mean()
    assert np.percentile(errors, 95) < 3.0


@pytest.mark.parametrize("name", ["nite2", "kinect_v1", "kinect_v2"])
@pytest.mark.parametrize("kind", ["walking", "waving", "crouching", "turning"])
def test_procedural_motions_within_targets(name: str, kind: str) -> None:
    solver = Solver(name, filters=())
    t = np.arange(0.0, motions.PERIODS[kind], 1 / 15)
    local, root = motions.procedural_motion(kind, t)
    errors, _, _ = motions.bone_errors(solver, local, root)
    assert errors.mean() < 1.0 and np.percentile(errors, 95) < 3.0


def test_root_relative_mode_is_off_on_the_same_poses() -> None:
    parent = Solver("nite2", filters=())
    root_mode = Solver("nite2", filters=(), frame="root")
    local, root = motions.harness_poses(parent, 200, np.random.default_rng(12))
    e_parent, _, _ = motions.bone_errors(parent, local, root)
    e_root, _, _ = motions.bone_errors(root_mode, local, root)
    assert e_root.mean() > 10 * max(e_parent.mean(), 0.1)


def test_noise_jitter_reduction_and_lag_of_the_default_filters() -> None:
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 6.0, 1 / 30)
    still, still_root = motions.procedural_motion("idle", np.zeros_like(t))
    bones = motions.compared_bones(JOINT_SETS["nite2"].measured_mask())
    jitter = {}
    for label, filters in (("raw", ()), ("filtered", None)):
        solver = Solver("nite2", filters=filters)
        _, _, solved = motions.bone_errors(solver, still, still_root, noise=0.015, rng=rng)
        jitter[label] = motions.direction_jitter(solved, bones)
    assert jitter["raw"] / jitter["filtered"] >= 5.0

    wave, wave_root = motions.procedural_motion("waving", t)
    truth, _ = forward_kinematics(wave, wave_root)
    elbow, wrist = JOINT["mElbowLeft"], JOINT["mWristLeft"]

    def forearm_signal(pos: np.ndarray, axis: int = 1) -> np.ndarray:
        """The forearm direction's component along which the wave swings (SL y)."""
        d = pos[:, wrist] - pos[:, elbow]
        return (d / np.linalg.norm(d, axis=-1, keepdims=True))[30:, axis]

    assert np.argmax([np.std(forearm_signal(truth, k)) for k in range(3)]) == 1

    delays = {}
    for label, filters in (("raw", ()), ("filtered", None)):
        _, _, solved = motions.bone_errors(
            Solver("nite2", filters=filters), wave, wave_root, noise=0.015, rng=rng
        )
        delays[label] = motions.delay_frames(forearm_signal(truth), forearm_signal(solved))
    assert delays["filtered"] - delays["raw"] <= 1.0
