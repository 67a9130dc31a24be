"""Issue 12: the default chain (filter none) keeps correct poses drawn across the limit boxes.

Independent ground truth (``rinions.motion.fidelity``): SL default skeleton, forward
kinematics, poses uniform in the spec 3.12 boxes, NiTE2 / Kinect v1 / SL-frame positions, each
bone between the viewer joints scored by direction, both engines, value by value.
"""

from __future__ import annotations

import numpy as np
import pytest

from rinions import _native
from rinions.motion import fidelity
from rinions.motion.filters import build_filters
from rinions.motion.limits import DEFAULT_LIMITS
from rinions.motion.solver import Solver

ENGINES = ["python"] + (["c"] if _native.available("solver") else [])


def _solver(name: str, engine: str) -> Solver:
    return Solver(name, filters=build_filters("none"), engine=engine)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("name", ["nite2", "kinect_v1", "generic"])
@pytest.mark.parametrize("elbows", ["free", "hinge"])
def test_default_chain_keeps_poses_uniform_in_the_boxes(
    name: str, elbows: str, engine: str
) -> None:
    solver = _solver(name, engine)
    local, root = fidelity.uniform_poses(solver, 300, np.random.default_rng(1), elbows=elbows)
    errors, _ = fidelity.pose_errors(solver, local, root)
    mean, p95, worst = fidelity.summary(errors)
    assert mean < 0.3 and p95 < 1.0 and worst < 5.0, (mean, p95, worst)


def test_limited_results_stay_in_their_boxes() -> None:
    solver = _solver("nite2", "python")
    local, root = fidelity.uniform_poses(solver, 200, np.random.default_rng(2))
    truth = fidelity.SL_SKELETON.forward_kinematics(local, root)[0]
    sdk = solver.joint_set.from_sl(truth, solver.mirror)
    rotations, _, _ = solver.solve_batch(sdk)
    assert DEFAULT_LIMITS.contains(rotations, tol=1e-6)[:, DEFAULT_LIMITS.enabled].all()


@pytest.mark.skipif(len(ENGINES) < 2, reason="C solver not built")
def test_engines_agree_on_the_twist_first_limits() -> None:
    out = []
    for engine in ENGINES:
        solver = _solver("kinect_v1", engine)
        local, root = fidelity.uniform_poses(solver, 100, np.random.default_rng(3))
        truth = fidelity.SL_SKELETON.forward_kinematics(local, root)[0]
        out.append(solver.solve_batch(solver.joint_set.from_sl(truth, solver.mirror))[0])
    dot = np.abs(np.sum(out[0] * out[1], axis=-1))
    assert np.all(dot > 1 - 1e-9)


@pytest.mark.skipif(len(ENGINES) < 2, reason="C solver not built")
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_c_twist_first_matches_python_on_any_rotations(seed: int) -> None:
    from rinions.motion.solver_native import NativeLimits

    rng = np.random.default_rng(seed)
    q = rng.normal(size=(100, 34, 4))  # frames in a row: each turn follows the one before
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    a = DEFAULT_LIMITS.apply(q)
    b = NativeLimits.like(DEFAULT_LIMITS).apply(q)
    dot = np.abs(np.sum(a * b, axis=-1))
    assert np.mean(dot > 1 - 1e-9) == 1.0, np.mean(dot > 1 - 1e-9)


@pytest.mark.parametrize("mirror", [True, False])
def test_the_mirror_setting_reaches_the_driver_switch(mirror: bool) -> None:
    from rinions import config, pipeline
    from rinions.drivers.synthetic import SyntheticDriver

    effective = config.load({"mirror": mirror, "driver": "synthetic"}, environ={})
    given = effective.sources["mirror"] != config.DEFAULT
    options = pipeline.driver_options(SyntheticDriver, effective.config, mirror_given=given)
    assert options["mirror"] is mirror
    assert SyntheticDriver(**options).mirror is mirror


def test_without_a_mirror_option_each_driver_keeps_its_default() -> None:
    """VMC and rotation files are not mirrored unless the user says so (issue 15)."""
    from rinions import config, pipeline
    from rinions.drivers.vmc import VmcDriver

    effective = config.load({"driver": "vmc"}, environ={})
    assert effective.sources["mirror"] == config.DEFAULT
    assert "mirror" not in pipeline.driver_options(VmcDriver, effective.config)
    assert VmcDriver().config["mirror"] is False


@pytest.mark.parametrize("mirror", [True, False])
def test_both_mirror_settings_keep_the_pose(mirror: bool) -> None:
    """Sensor data made in the solver's mirror setting comes back as the pose itself."""
    solver = Solver("nite2", mirror=mirror, filters=build_filters("none"))
    local, root = fidelity.uniform_poses(solver, 200, np.random.default_rng(8))
    mean, p95, worst = fidelity.summary(fidelity.pose_errors(solver, local, root)[0])
    assert mean < 0.3 and p95 < 1.0 and worst < 5.0, (mean, p95, worst)
