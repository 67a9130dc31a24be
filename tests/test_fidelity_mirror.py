"""Issue 12: one mirror setting reaches the SDK switch and the solver alike, per input default.

The fake NiTE (tests/fakes/openni) reports its scene as NiTE's default mirrored output and,
with the depth mirroring switched off, x negated with the anatomical labels kept (the model
of spec 10.3's open question, see ``_unmirrored`` there). A user doing pose U then shows as
U's mirror image with ``--mirror`` (the default) and as U itself with ``--no-mirror``.
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from rinions import config, pipeline
from rinions.formats import JOINT, SEGMENT_NAMES
from rinions.motion import fidelity
from rinions.motion import ground_truth as gt
from rinions.motion.jointsets import get_joint_set, mirror_name
from rinions.motion.skeleton import SL_SKELETON

FAKES = Path(__file__).parent / "fakes"
STAND = np.array([-2.5, 0.0, -0.8])  # SL-frame shift: the user 2.5 m from the sensor
POSES = 40


@pytest.fixture
def fake_openni(monkeypatch):
    monkeypatch.syspath_prepend(str(FAKES))
    for name in [n for n in sys.modules if n == "openni" or n.startswith("openni.")]:
        monkeypatch.delitem(sys.modules, name)
    from openni import _fake

    _fake.reset()
    yield _fake
    for name in [n for n in sys.modules if n == "openni" or n.startswith("openni.")]:
        del sys.modules[name]


def _mirror_image(positions: np.ndarray) -> np.ndarray:
    """World positions (..., 34, 3) of the mirror-image skeleton (left <-> right, y negated)."""
    perm = [JOINT[mirror_name(n)] for n in SEGMENT_NAMES]
    return positions[..., perm, :] * np.array([1.0, -1.0, 1.0])


def _run_openni2(fake: object, cli: dict) -> tuple[np.ndarray, np.ndarray, bool]:
    """Solved world positions of POSES random poses played by the fake NiTE through the
    CLI's option chain; returns (truth, solved, the SDK mirror switch the driver set)."""
    from rinions.drivers.openni2 import OpenNI2Driver

    effective = config.load({"driver": "openni2", "filter": "none", **cli}, environ={})
    cfg = effective.config
    given = effective.sources["mirror"] != config.DEFAULT
    solver = pipeline.make_solver(pipeline.solver_config(cfg, "nite2", mirror_given=given), "nite2")
    local, root = fidelity.uniform_poses(solver, POSES, np.random.default_rng(11))
    truth, world = SL_SKELETON.forward_kinematics(local, root)
    js = get_joint_set("nite2")
    scene = [
        {1: fake.UserPose(js.from_sl(truth[i] + STAND), None, js.orientations_from_sl(world[i]))}
        for i in range(POSES)
    ]
    fake.reset(scene[:1] * 2 + scene)  # NEW, CALIBRATING, then TRACKED
    driver = OpenNI2Driver(**pipeline.driver_options(OpenNI2Driver, cfg, mirror_given=given))
    driver.open()
    try:
        frames = list(itertools.islice(driver.frames(), POSES + 2))[2:]
    finally:
        driver.close()
    switch = fake.called("set_mirroring_enabled")[-1][0]
    rotations = np.stack([solver.solve(f).rotations.copy() for f in frames])
    solved, _ = SL_SKELETON.forward_kinematics(rotations, root)
    return truth, solved, switch


@pytest.mark.parametrize("mirror", [True, False])
def test_openni2_mirror_setting_reaches_the_sdk_and_keeps_the_pose(fake_openni, mirror):
    cli = {"mirror": mirror}
    truth, solved, switch = _run_openni2(fake_openni, cli)
    assert switch is mirror
    # The scene is the mirrored output of pose `truth`: the user did its mirror image.
    expected = truth if mirror else _mirror_image(truth)
    bones = fidelity.viewer_bones(get_joint_set("nite2").measured_mask())
    mean, p95, worst = fidelity.summary(gt.direction_errors(expected, solved, bones))
    assert mean < 0.3 and p95 < 1.0 and worst < 5.0, (mean, p95, worst)


def test_openni2_mirrors_by_default(fake_openni):
    truth, solved, switch = _run_openni2(fake_openni, {})
    assert switch is True
    bones = fidelity.viewer_bones(get_joint_set("nite2").measured_mask())
    assert gt.direction_errors(truth, solved, bones).max() < 5.0


@pytest.mark.parametrize(
    ("cli", "joint_set", "mirror"),
    [
        ({}, "generic", False),  # SL-frame positions play as written
        ({}, "kinect_v1", True),  # a depth sensor faces the user
        ({}, "nite2", True),
        ({"mirror": True}, "generic", True),  # an explicit setting applies to every input
        ({"mirror": False}, "kinect_v1", False),
    ],
)
def test_the_mirror_default_follows_the_input(cli, joint_set, mirror):
    effective = config.load({"driver": "synthetic", **cli}, environ={})
    given = effective.sources["mirror"] != config.DEFAULT
    cfg = pipeline.solver_config(effective.config, joint_set, mirror_given=given)
    assert pipeline.make_solver(cfg, joint_set).mirror is mirror
