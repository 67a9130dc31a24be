"""Issue 12: held poses under sensor noise do not flip, and a lost joint holds its chain.

Poses uniform in the limit boxes (``rinions.motion.fidelity``), each held 30 frames with
1.5 cm of noise per coordinate through the full default chain; single-frame dropouts of
every SDK joint on moving clips. The big samples run in the C engine (the default); the
Python reference is compared with it value by value on smaller ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from rinions import _native
from rinions.motion import fidelity
from rinions.motion.solver import Solver

C_BUILT = _native.available("solver")
needs_c = pytest.mark.skipif(not C_BUILT, reason="C solver not built")
NOISE = 0.015


def _held(solver: Solver, n: int, seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Errors (P, 30, K) and bone directions (P, 30, K, 3) of n noisy held poses."""
    local, root = fidelity.uniform_poses(solver, n, np.random.default_rng(seed), elbows="hinge")
    rng = np.random.default_rng(seed + 1)
    return fidelity.pose_errors(solver, local, root, hold=30, noise=NOISE, rng=rng)


def _steps(dirs: np.ndarray) -> np.ndarray:
    """(P,) largest frame-to-frame bone step in the settled frames 10-29, degrees."""
    cos = np.sum(dirs[:, 11:30] * dirs[:, 10:29], axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max(axis=(1, 2))


@needs_c
@pytest.mark.parametrize("name", ["nite2", "kinect_v1", "generic"])
def test_held_noisy_poses_settle_without_flips(name: str) -> None:
    """Issue 12's targets: no bone steps over 20 degrees between settled frames (10-29) of
    any of 300 held poses, and the settled error is below 2.5 degrees on average."""
    err, dirs = _held(Solver(name, engine="c"), 300)
    steps = _steps(dirs)
    assert steps.max() <= 20.0, np.sort(steps)[-5:]
    assert err[:, 10:30].mean() < 2.5, err[:, 10:30].mean()


@needs_c
def test_engines_agree_on_held_noisy_poses() -> None:
    """The frame-to-frame choice of the limits is the same rule in both engines."""
    out = [_held(Solver("nite2", engine=e), 12, seed=9)[1] for e in ("python", "c")]
    cos = np.sum(out[0] * out[1], axis=-1)
    assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max() < 1e-4


@needs_c
def test_live_and_batch_make_the_same_choices() -> None:
    """The solver's limit memory carries the previous frame exactly as solve_batch does."""
    from rinions.frame import SensorFrame

    solver = Solver("kinect_v1", engine="c")
    local, root = fidelity.uniform_poses(solver, 6, np.random.default_rng(3), elbows="hinge")
    truth = fidelity.SL_SKELETON.forward_kinematics(local, root)[0]
    sdk = np.repeat(solver.joint_set.from_sl(truth, True), 20, axis=0)
    sdk = sdk + np.random.default_rng(4).normal(0.0, NOISE, sdk.shape)
    batch = solver.solve_batch(sdk)[0]
    live = np.stack([
        solver.solve(SensorFrame(i / 30.0, "kinect_v1", sdk[i], tracking=True)).rotations.copy()
        for i in range(len(sdk))
    ])  # fmt: skip
    dot = np.abs(np.sum(batch * live, axis=-1))
    assert dot.min() > 1 - 1e-9


@pytest.mark.parametrize("name", ["nite2", "kinect_v1", "generic"])
@pytest.mark.parametrize("kind", ["waving", "walking"])
def test_a_single_frame_dropout_of_any_joint_moves_no_bone_over_10_degrees(
    name: str, kind: str
) -> None:
    engine = "c" if C_BUILT else "python"
    worst = fidelity.clip_dropout_steps(Solver(name, engine=engine), kind)
    assert max(worst.values()) < 10.0, worst


def test_a_dropout_holds_the_chain_in_the_python_engine_too() -> None:
    worst = fidelity.clip_dropout_steps(Solver("nite2", engine="python"), "waving", seconds=3.5)
    assert max(worst.values()) < 10.0, worst


def test_dropouts_of_held_poses_change_nothing() -> None:
    solver = Solver("kinect_v1", engine="c" if C_BUILT else "python")
    local, root = fidelity.uniform_poses(solver, 30, np.random.default_rng(6), elbows="hinge")
    worst = fidelity.dropout_steps(solver, local, root, learned=12)
    assert max(worst.values()) < 1e-3, worst  # degrees: the position is held exactly
