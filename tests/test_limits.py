"""Joint limits: the spec's table, Euler orders, clamping, and the limits file really applies."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from rinions import _native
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

#: Spec 3.12 "Effective built-in limits in degrees", copied here by hand from the spec (not
#: from rinions.motion.limits): (X min, X max, Y min, Y max, Z min, Z max).
SPEC_3_12: dict[str, tuple[int, int, int, int, int, int]] = {
    "TORSO": (-40, 40, -50, 90, -35, 35),
    "CHEST": (-30, 30, -45, 22, -45, 45),
    "NECK": (-30, 30, -37, 22, -45, 45),
    "HEAD": (-30, 30, -37, 22, -45, 45),
    "L_COLLAR": (-30, 30, 0, 0, -30, 10),
    "R_COLLAR": (-30, 30, 0, 0, -10, 30),
    "L_SHLDR": (-91, 97, -135, 90, -180, 98),
    "R_SHLDR": (-97, 91, -135, 90, -98, 180),
    "L_ELBOW": (-146, 146, -90, 79, -146, 13),
    "R_ELBOW": (-146, 146, -90, 79, -13, 146),
    "L_WRIST": (-90, 86, -45, 45, -25, 36),
    "R_WRIST": (-86, 90, -45, 45, -36, 25),
    "L_HIP": (-17, 88, -155, 45, -85, 105),
    "R_HIP": (-88, 17, -155, 45, -105, 85),
    "L_KNEE": (0, 0, 0, 150, 0, 0),
    "R_KNEE": (0, 0, 0, 150, 0, 0),
    "L_ANKLE": (-74, 15, -31, 63, -26, 26),
    "R_ANKLE": (-15, 74, -31, 63, -26, 26),
}
#: Spec 3.12 order table: the SHM joint of each limit name and its extrinsic Euler order.
SPEC_ORDERS = {
    "TORSO": ("mTorso", "zxy"), "CHEST": ("mChest", "zxy"), "NECK": ("mNeck", "zxy"),
    "HEAD": ("mHead", "zxy"), "L_HIP": ("mHipLeft", "zxy"), "R_HIP": ("mHipRight", "zxy"),
    "L_KNEE": ("mKneeLeft", "zxy"), "R_KNEE": ("mKneeRight", "zxy"),
    "L_COLLAR": ("mCollarLeft", "yxz"), "R_COLLAR": ("mCollarRight", "yxz"),
    "L_ELBOW": ("mElbowLeft", "yxz"), "R_ELBOW": ("mElbowRight", "yxz"),
    "L_SHLDR": ("mShoulderLeft", "yzx"), "R_SHLDR": ("mShoulderRight", "yzx"),
    "L_WRIST": ("mWristLeft", "yzx"), "R_WRIST": ("mWristRight", "yzx"),
    "L_ANKLE": ("mAnkleLeft", "xzy"), "R_ANKLE": ("mAnkleRight", "xzy"),
}  # fmt: skip

needs_c = pytest.mark.skipif(
    not _native.available("solver") and os.environ.get("CI") != "true",
    reason="C core not built (in CI this is a failure)",
)


#: The spec 3.12 box clamp alone, without the twist-first step before it (issue 12).
CLAMP_ONLY = JointLimits(
    DEFAULT_LIMITS.low, DEFAULT_LIMITS.high, DEFAULT_LIMITS.enabled, twist_first=False
)


def _engines(base: JointLimits = CLAMP_ONLY) -> list[JointLimits]:
    """The built-in boxes as each engine applies them (Python; C when built or in CI)."""
    out = [base]
    if _native.available("solver") or os.environ.get("CI") == "true":
        from rinions.motion.solver_native import NativeLimits

        out.append(NativeLimits.like(base))
    return out


def test_every_row_of_the_spec_table_and_its_order() -> None:
    table = DEFAULT_LIMITS.degrees()
    assert set(table) == set(SPEC_3_12)
    for name, box in SPEC_3_12.items():
        np.testing.assert_allclose(table[name], box, rtol=0, atol=1e-9, err_msg=name)
        joint, order = SPEC_ORDERS[name]
        assert JOINT_EULER_ORDERS[JOINT[joint]] == order, name
    limited = {JOINT[joint] for joint, _ in SPEC_ORDERS.values()}
    assert set(np.flatnonzero(DEFAULT_LIMITS.enabled)) == limited  # pelvis, hands, feet: free


def test_the_copied_table_is_the_spec_document(spec_data: Path) -> None:
    spec = spec_data.parent / "RINIONS_SPEC.md"
    if not spec.is_file():
        pytest.skip(f"no {spec}")
    text = spec.read_text(encoding="utf-8").split("### 3.12", 1)[1].split("### 3.13", 1)[0]
    rows = {}
    for line in text.splitlines():
        cells = [c.strip().replace("\u2212", "-") for c in line.strip("|").split("|")]
        if len(cells) == 8 and cells[0] in SPEC_3_12:
            rows[cells[0]] = tuple(int(c) for c in cells[1:7])
    assert rows == SPEC_3_12


_MIDDLE = {order: order[1] for _, order in SPEC_ORDERS.values()}


def _probes():
    """(limit name, axis, bound in degrees, outward sign) for every bound a lone rotation
    about that axis can cross: not +-180 (no beyond) and not past 90 on the middle axis of
    the order (there the Euler triple folds over)."""
    for name, box in SPEC_3_12.items():
        order = SPEC_ORDERS[name][1]
        for k, axis in enumerate("xyz"):
            for bound, outward in ((box[2 * k], -1.0), (box[2 * k + 1], 1.0)):
                if abs(bound) >= 180 or (axis == _MIDDLE[order] and abs(bound) >= 90):
                    continue
                yield name, axis, bound, outward


@pytest.mark.parametrize("limits", _engines(), ids=lambda lim: type(lim).__name__)
def test_each_bound_of_the_table_clamps_at_the_spec_value(limits: JointLimits) -> None:
    probes = list(_probes())
    assert len(probes) > 80  # nearly all of the 108 bounds
    for name, axis, bound, outward in probes:
        joint = JOINT[SPEC_ORDERS[name][0]]
        unit = np.eye(3)["xyz".index(axis)]
        at_bound = quat.from_axis_angle(unit, np.radians(bound))
        for step, expected in ((5.0, at_bound), (-5.0, None)):
            q = quat.identity(34)
            q[joint] = quat.from_axis_angle(unit, np.radians(bound + outward * step))
            box = SPEC_3_12[name][2 * "xyz".index(axis) : 2 * "xyz".index(axis) + 2]
            if expected is None and box[0] == box[1]:
                continue  # a pinned axis has no inside
            out = limits.apply(q)[joint]
            target = q[joint] if expected is None else expected
            err = np.degrees(quat.angle_between(out, target))
            assert err < 1e-6, (name, axis, bound, step, err)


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
    """Spec 3.12 step 5, by the true rotation angle (the original used 2acos(w), 9.2.4); the
    clamps that pass an angle's excess on near gimbal lock can only come nearer still."""
    elbow = JOINT["mElbowLeft"]
    order = JOINT_EULER_ORDERS[elbow]
    q = _random_rotations(300, 3)
    out = CLAMP_ONLY.apply(q)[:, elbow]
    cols = ["xyz".index(c) for c in order]
    lo, hi = DEFAULT_LIMITS.low[elbow][cols], DEFAULT_LIMITS.high[elbow][cols]
    # each angle at its turn nearest the box's middle (-180 and 180 degrees are one angle)
    middle = 0.5 * (lo + hi)
    first, second = (
        e - 2 * np.pi * np.round((e - middle) / (2 * np.pi))
        for e in quat.to_euler_pair(q[:, elbow], order)
    )
    c1 = quat.from_euler(np.clip(first, lo, hi), order)
    c2 = quat.from_euler(np.clip(second, lo, hi), order)
    d1 = quat.angle_between(c1, q[:, elbow])
    d2 = quat.angle_between(c2, q[:, elbow])
    achieved = quat.angle_between(out, q[:, elbow])
    assert np.all(achieved <= np.minimum(d1, d2) + 1e-9)
    assert np.any(d2 < d1 - 1e-3) and np.any(d1 < d2 - 1e-3)  # both branches exercised
    assert CLAMP_ONLY.contains(CLAMP_ONLY.apply(q))[:, elbow].all()


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-180, 180), min_size=6, max_size=6))
# z pinned at -180 (or 180): the clamp rebuilds z = -180, its decomposition reads +180.
@example([89.0, 89.0, -148.55484561684474, 25.000888839333243, -180.0, -180.0])
@example([-10.0, 10.0, -30.0, 30.0, 180.0, 180.0])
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


@needs_c
@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    frames=st.integers(1, 50),
    boxes=st.dictionaries(
        st.sampled_from(sorted(SPEC_3_12)),
        st.lists(st.floats(-180, 180), min_size=6, max_size=6),
        max_size=6,
    ),
)
def test_c_limits_kernel_matches_python(seed: int, frames: int, boxes: dict) -> None:
    from rinions.motion.solver_native import NativeLimits

    table = {
        name: tuple(float(v) for lo, hi in zip(b[0::2], b[1::2]) for v in sorted((lo, hi)))
        for name, b in boxes.items()
    }
    python = DEFAULT_LIMITS.override(table)
    native = NativeLimits.like(python)
    q = _random_rotations(frames, seed)
    expected, got = python.apply(q), native.apply(q)
    err = np.minimum(np.abs(expected - got).max(-1), np.abs(expected + got).max(-1))
    assert err.max() < 1e-12
    single = q[0].copy()
    native.apply(single, out=single)  # in place, one frame
    np.testing.assert_allclose(single, expected[0], atol=1e-12)
