"""Joint limits: the spec's table, Euler orders, clamping, and the limits file really applies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rinions.errors import ConfigError
from rinions.formats import JOINT
from rinions.motion import ground_truth as motions
from rinions.motion import quat
from rinions.motion.limits import (
    DEFAULT_LIMITS,
    JOINT_EULER_ORDERS,
    JointLimits,
    load_limits,
    parse_restriction,
)


def test_orders_and_table_values_of_the_spec() -> None:
    assert JOINT_EULER_ORDERS[JOINT["mTorso"]] == "zxy"
    assert JOINT_EULER_ORDERS[JOINT["mKneeLeft"]] == "zxy"
    assert JOINT_EULER_ORDERS[JOINT["mElbowRight"]] == "yxz"
    assert JOINT_EULER_ORDERS[JOINT["mCollarLeft"]] == "yxz"
    assert JOINT_EULER_ORDERS[JOINT["mShoulderLeft"]] == "yzx"
    assert JOINT_EULER_ORDERS[JOINT["mWristRight"]] == "yzx"
    assert JOINT_EULER_ORDERS[JOINT["mAnkleLeft"]] == "xzy"
    table = DEFAULT_LIMITS.degrees()
    assert table["R_SHLDR"] == (-97, 91, -135, 90, -98, 180)
    assert table["L_ELBOW"] == (-146, 146, -90, 79, -146, 13)
    assert not DEFAULT_LIMITS.enabled[JOINT["mPelvis"]]


def _random_rotations(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = quat.normalize(rng.normal(size=(n, 34, 4)))
    return q


def test_no_rotation_outside_its_box_after_the_limit_filter() -> None:
    q = _random_rotations(400, 1)
    assert not DEFAULT_LIMITS.contains(q).all()
    clamped = DEFAULT_LIMITS.apply(q)
    assert DEFAULT_LIMITS.contains(clamped).all()
    np.testing.assert_allclose(np.linalg.norm(clamped, axis=-1), 1.0, atol=1e-12)
    free = ~DEFAULT_LIMITS.enabled
    np.testing.assert_array_equal(clamped[:, free], q[:, free])


def test_rotations_inside_are_kept_exactly() -> None:
    local, _ = motions.random_poses(200, np.random.default_rng(2))
    np.testing.assert_array_equal(DEFAULT_LIMITS.apply(local), local)


def test_knee_box_forces_a_pure_hinge() -> None:
    knee = JOINT["mKneeLeft"]
    q = quat.identity(34)
    q[knee] = quat.from_euler(np.radians([10.0, 20.0, 60.0]), "zxy")  # z, x, y
    out = DEFAULT_LIMITS.apply(q)
    z, x, y = np.degrees(quat.to_euler(out[knee], "zxy"))
    assert abs(z) < 1e-6 and abs(x) < 1e-6 and 0 <= y <= 150


def test_the_nearer_of_the_two_clamped_solutions_is_chosen() -> None:
    """Spec 3.12 step 5, by the true rotation angle (the original used 2acos(w), 9.2.4)."""
    elbow = JOINT["mElbowLeft"]
    order = JOINT_EULER_ORDERS[elbow]
    q = _random_rotations(300, 3)
    out = DEFAULT_LIMITS.apply(q)[:, elbow]
    cols = ["xyz".index(c) for c in order]
    lo, hi = DEFAULT_LIMITS.low[elbow][cols], DEFAULT_LIMITS.high[elbow][cols]
    first, second = quat.to_euler_pair(q[:, elbow], order)
    c1 = quat.from_euler(np.clip(first, lo, hi), order)
    c2 = quat.from_euler(np.clip(second, lo, hi), order)
    d1 = quat.angle_between(c1, q[:, elbow])
    d2 = quat.angle_between(c2, q[:, elbow])
    achieved = quat.angle_between(out, q[:, elbow])
    np.testing.assert_allclose(achieved, np.minimum(d1, d2), atol=1e-9)
    assert np.any(d2 < d1 - 1e-3) and np.any(d1 < d2 - 1e-3)  # both branches exercised


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-180, 180), min_size=6, max_size=6))
def test_override_box_holds_for_any_valid_box(values: list[float]) -> None:
    lo = np.minimum(values[0::2], values[1::2])
    hi = np.maximum(values[0::2], values[1::2])
    # NECK decomposes Z-X-Y: an X bound at exactly +-90 degrees is gimbal lock, where the
    # rebuilt rotation's Euler triple is not unique and ``contains`` cannot judge it.
    lo[0], hi[0] = np.clip([lo[0], hi[0]], -89.0, 89.0)
    box = tuple(float(v) for pair in zip(lo, hi) for v in pair)
    limits = DEFAULT_LIMITS.override({"NECK": box})
    q = limits.apply(_random_rotations(20, 5))
    assert limits.contains(q, tol=1e-6)[:, JOINT["mNeck"]].all()


def test_parse_restriction_file_syntax() -> None:
    text = (
        "# comment NECK -1 1 -1 1 -1 1\r\n"
        "NAME     XMIN   XMAX   YMIN   YMAX   ZMIN   ZMAX\r\n"
        "TORSO\r\n"
        "neck  -10.0  10.0  -5  5  -2.5  2.5\r\n"
        "R_KNEE 0 0 0 90 0 0 extra words\r\n"
        "TAIL 1 2 3 4 5 6\r\n"
    )
    table = parse_restriction(text)
    assert table == {"NECK": (-10.0, 10.0, -5.0, 5.0, -2.5, 2.5), "R_KNEE": (0, 0, 0, 90, 0, 0)}
    with pytest.raises(ConfigError, match="six numbers"):
        parse_restriction("NECK a b c d e f")
    with pytest.raises(ConfigError, match="minimum"):
        parse_restriction("NECK 10 -10 0 0 0 0")


def test_the_shipped_template_changes_nothing(spec_data: Path) -> None:
    template = spec_data / "joint_restriction.txt"
    assert parse_restriction(template.read_text(encoding="latin-1")) == {}
    assert load_limits(template).degrees() == DEFAULT_LIMITS.degrees()


def test_a_limits_file_changes_the_result(tmp_path: Path) -> None:
    path = tmp_path / "joint_restriction.txt"
    path.write_text("L_ELBOW  -5 5  -5 5  -20 0\r\n", encoding="ascii")
    limits = load_limits(path)
    q = quat.identity(34)
    q[JOINT["mElbowLeft"]] = quat.from_axis_angle([0, 0, 1], np.radians(-90))
    default_out = DEFAULT_LIMITS.apply(q)
    file_out = limits.apply(q)
    assert np.allclose(default_out[JOINT["mElbowLeft"]], q[JOINT["mElbowLeft"]])
    bend = np.degrees(quat.angle(file_out[JOINT["mElbowLeft"]]))
    assert abs(bend - 20.0) < 1e-6
    with pytest.raises(ConfigError):
        load_limits(tmp_path / "missing.txt")


def test_from_degrees_rejects_unknown_names() -> None:
    with pytest.raises(ConfigError):
        JointLimits.from_degrees({"TAIL": (0, 0, 0, 0, 0, 0)})


def test_c_kernel_matches_numpy() -> None:
    q = _random_rotations(500, 9)
    np.testing.assert_allclose(
        DEFAULT_LIMITS.apply(q), DEFAULT_LIMITS.apply(q, engine="numpy"), atol=1e-12
    )
