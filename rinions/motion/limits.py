"""Joint rotation limits (spec 3.12) and the ``joint_restriction.txt`` file that overrides them.

A limit is a box of extrinsic Euler angles, always given as X, Y and Z ranges in degrees
about the SL axes, decomposed in the joint's own axis order (first-named axis applied
first). Clamping follows the original: decompose into both Euler solutions, keep the
rotation if either already lies in the box, otherwise clamp both and keep the clamped
rotation closer to the original. Two of the original's bugs are fixed: the file is really
applied (9.2.2) and the closer candidate is chosen by the true rotation angle (9.2.4).

Before the clamp, ``twist_first`` (default on, issue 12) turns each joint about its own
bone into its box where a turn can (``twist_limits``): positions do not show that turn, so
the clamp then only moves a bone whose direction is out of reach. The boxes and orders are
unchanged, so ``joint_restriction.txt`` files keep their meaning.

This module is the pure-Python reference and never calls C; ``solver_native.NativeLimits``
is the same ``JointLimits`` run by ``rn_twist_limits`` and ``rn_limit_rotations``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rinions.errors import ConfigError
from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion import quat

#: The original's limit names -> SHM joint names.
LIMIT_JOINTS: dict[str, str] = {
    "TORSO": "mTorso", "CHEST": "mChest", "NECK": "mNeck", "HEAD": "mHead",
    "L_COLLAR": "mCollarLeft", "L_SHLDR": "mShoulderLeft", "L_ELBOW": "mElbowLeft",
    "L_WRIST": "mWristLeft", "R_COLLAR": "mCollarRight", "R_SHLDR": "mShoulderRight",
    "R_ELBOW": "mElbowRight", "R_WRIST": "mWristRight", "L_HIP": "mHipLeft",
    "L_KNEE": "mKneeLeft", "L_ANKLE": "mAnkleLeft", "R_HIP": "mHipRight",
    "R_KNEE": "mKneeRight", "R_ANKLE": "mAnkleRight",
}  # fmt: skip

#: Built-in limits in degrees: (xmin, xmax, ymin, ymax, zmin, zmax), spec 3.12 table.
DEFAULT_LIMITS_DEG: dict[str, tuple[float, float, float, float, float, float]] = {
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

_ORDER_BY_KIND = {"COLLAR": "yxz", "ELBOW": "yxz", "SHLDR": "yzx", "WRIST": "yzx", "ANKLE": "xzy"}
DEFAULT_ORDER = "zxy"  #: TORSO, CHEST, NECK, HEAD, HIP, KNEE and any other joint


def euler_order(limit_name: str) -> str:
    """Extrinsic Euler order of a limit name (spec 3.12 order table)."""
    return _ORDER_BY_KIND.get(limit_name.split("_")[-1], DEFAULT_ORDER)


#: Euler order of every SHM joint.
JOINT_EULER_ORDERS: tuple[str, ...] = tuple(
    next((euler_order(k) for k, v in LIMIT_JOINTS.items() if v == name), DEFAULT_ORDER)
    for name in JOINT
)


@dataclass(frozen=True, eq=False)
class JointLimits:
    """Limit boxes for the 34 SHM joints, radians; joints without a box are not limited."""

    low: np.ndarray  #: (34, 3) x y z minimum
    high: np.ndarray  #: (34, 3) x y z maximum
    enabled: np.ndarray  #: (34,) bool
    twist_first: bool = True  #: turn about the bone before clamping (``twist_limits``)

    @classmethod
    def from_degrees(cls, table: Mapping[str, tuple[float, ...]]) -> JointLimits:
        """Build from {limit name: (xmin, xmax, ymin, ymax, zmin, zmax)} in degrees."""
        low = np.zeros((JOINT_COUNT, 3))
        high = np.zeros((JOINT_COUNT, 3))
        enabled = np.zeros(JOINT_COUNT, dtype=bool)
        for name, box in table.items():
            key = name.upper()
            if key not in LIMIT_JOINTS:
                raise ConfigError(f"unknown joint limit name {name!r}")
            values = np.radians(np.asarray(box, dtype=float)).reshape(3, 2)
            if np.any(values[:, 0] > values[:, 1]):
                raise ConfigError(f"joint limit {name}: a minimum exceeds its maximum")
            j = JOINT[LIMIT_JOINTS[key]]
            low[j], high[j], enabled[j] = values[:, 0], values[:, 1], True
        return cls(low, high, enabled)

    def degrees(self) -> dict[str, tuple[float, ...]]:
        """The enabled boxes back as a {limit name: 6 degrees} table."""
        out = {}
        for key, joint in LIMIT_JOINTS.items():
            j = JOINT[joint]
            if self.enabled[j]:
                pairs = np.degrees(np.stack((self.low[j], self.high[j]), axis=-1))
                out[key] = tuple(float(v) for v in pairs.ravel())
        return out

    def override(self, table: Mapping[str, tuple[float, ...]]) -> JointLimits:
        """A copy with the given boxes replaced (the way the limits file overrides)."""
        merged = self.degrees()
        merged.update({k.upper(): tuple(v) for k, v in table.items()})
        return JointLimits.from_degrees(merged)

    def contains(self, rotations: np.ndarray, tol: float = 1e-6) -> np.ndarray:
        """(..., 34) bool: rotation inside its box under either Euler solution."""
        rotations = np.asarray(rotations, dtype=float)
        inside = np.ones(rotations.shape[:-1], dtype=bool)
        for order, joints in ORDER_GROUPS:
            joints = joints[self.enabled[joints]]
            if joints.size == 0:
                continue
            e1, e2 = quat.to_euler_pair(rotations[..., joints, :], order)
            lo = _in_order(self.low[joints], order)
            hi = _in_order(self.high[joints], order)
            ok1 = np.all(_within(e1, lo, hi, tol), axis=-1)
            ok2 = np.all(_within(e2, lo, hi, tol), axis=-1)
            inside[..., joints] = ok1 | ok2
        return inside

    def apply(
        self,
        rotations: np.ndarray,
        out: np.ndarray | None = None,
        *,
        memory: np.ndarray | None = None,
        locked: np.ndarray | None = None,
    ) -> np.ndarray:
        """Clamp (..., 34, 4) local rotations (frames in time order) into their boxes (spec
        3.12 steps 1-5), turning them about their bones first (``twist_limits``).

        memory (34, 4), in and out: the turned rotations of the frame before the first (NaN:
        none), replaced by those of the last, so a live caller keeps the choice of one
        frame to the next. locked (34,) bool: joints whose twist is measured.
        """
        rotations = np.asarray(rotations, dtype=float)
        if out is None:
            out = rotations.copy()
        elif out is not rotations:
            out[...] = rotations
        if self.twist_first:
            from rinions.motion.twist_limits import TwistFirst

            flat = out.reshape(-1, JOINT_COUNT, 4)
            rules = TwistFirst(self.low, self.high, self.enabled, JOINT_EULER_ORDERS)
            rules.apply(flat, memory, locked)
            out[...] = flat.reshape(out.shape)
        rotations = out.copy()
        for order, joints in ORDER_GROUPS:
            joints = joints[self.enabled[joints]]
            if joints.size == 0:
                continue
            q = rotations[..., joints, :]
            lo = _in_order(self.low[joints], order)
            hi = _in_order(self.high[joints], order)
            # each angle at its turn nearest the box's middle, as ``_within`` measures it: a
            # bound at 180 degrees is not clamped from -179 to the far end
            e1, e2 = (_near_middle(e, lo, hi) for e in quat.to_euler_pair(q, order))
            c1 = np.clip(e1, lo, hi)
            c2 = np.clip(e2, lo, hi)
            keep = np.all(np.abs(c1 - e1) <= KEEP_TOL, axis=-1)
            keep |= np.all(np.abs(c2 - e2) <= KEEP_TOL, axis=-1)
            if np.all(keep):
                continue
            cands = np.stack([quat.from_euler(c, order) for c in _clamped(e1, e2, lo, hi, order)])
            pick = np.argmin(quat.angle_between(cands, q), axis=0)  # the first nearest
            best = np.take_along_axis(cands, pick[None, ..., None], axis=0)[0]
            best = quat.align_signs(best, q)
            out[..., joints, :] = np.where(keep[..., None], q, best)
        return out


def _clamped(e1, e2, lo, hi, order: str) -> list[np.ndarray]:
    """Clamped Euler triples to choose from: each solution clamped (spec 3.12), then each
    with the clamp of its first or third angle passed on to the other, as much as they turn
    about one axis (all of it at gimbal lock, where the middle angle is +-90 degrees): near
    the lock clamping one alone turns the bone far, although a rotation in the box with
    almost the same direction is there."""
    i, j, _ = ("xyz".index(c) for c in order)
    parity = 1.0 if (j - i) % 3 == 1 else -1.0
    out = [np.clip(e1, lo, hi), np.clip(e2, lo, hi)]
    for e, c in ((e1, out[0]), (e2, out[1])):
        g = -parity * np.sin(c[..., 1])  # third + g * first stays put near the lock
        third = np.clip(e[..., 2] + g * (e[..., 0] - c[..., 0]), lo[..., 2], hi[..., 2])
        first = np.clip(e[..., 0] + g * (e[..., 2] - c[..., 2]), lo[..., 0], hi[..., 0])
        out.append(np.stack((c[..., 0], c[..., 1], third), axis=-1))
        out.append(np.stack((first, c[..., 1], c[..., 2]), axis=-1))
    return out


def _near_middle(angles: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Each angle at its turn (2 pi multiple) nearest the middle of [lo, hi]."""
    middle = 0.5 * (lo + hi)
    return angles - 2.0 * np.pi * np.round((angles - middle) / (2.0 * np.pi))


def _within(angles: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float) -> np.ndarray:
    """Angles inside [lo, hi] up to tol, as angles: -180 and +180 degrees are one angle.

    Each angle is taken at its turn nearest the box's middle, so a rotation clamped onto a
    bound at 180 degrees is inside even when its decomposition comes back as -180.
    """
    turned = _near_middle(angles, lo, hi)
    return (turned >= lo - tol) & (turned <= hi + tol)


def _in_order(xyz: np.ndarray, order: str) -> np.ndarray:
    """Reorder x y z columns into the angle order of an Euler decomposition."""
    return xyz[..., ["xyz".index(c) for c in order]]


#: (Euler order, SHM joints using it): one vectorised decomposition per order.
ORDER_GROUPS: tuple[tuple[str, np.ndarray], ...] = tuple(
    (order, np.array([j for j, o in enumerate(JOINT_EULER_ORDERS) if o == order], dtype=np.intp))
    for order in sorted(set(JOINT_EULER_ORDERS))
)

#: The built-in limits.
DEFAULT_LIMITS: JointLimits = JointLimits.from_degrees(DEFAULT_LIMITS_DEG)

KEEP_TOL = 1e-9  #: radians; rounding of the Euler round trip is not a violation

_NUMBER = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


def parse_restriction(text: str, source: str = "joint_restriction.txt") -> dict[str, tuple]:
    """Parse the original's limits file: ``NAME XMIN XMAX YMIN YMAX ZMIN ZMAX`` per line.

    Free text otherwise: comment lines, the header, the template's name-only lines and any
    line with fewer than 7 fields or an unknown name are ignored (as the original intends).
    A known name followed by 6 non-numbers, or a minimum above its maximum, is an error.
    """
    table: dict[str, tuple] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if len(fields) < 7 or fields[0].startswith("#"):
            continue
        name = fields[0].upper()
        if name not in LIMIT_JOINTS:
            continue
        values = fields[1:7]
        if not all(_NUMBER.match(v) for v in values):
            raise ConfigError(f"{source}:{lineno}: {fields[0]} needs six numbers (degrees)")
        box = tuple(float(v) for v in values)
        if box[0] > box[1] or box[2] > box[3] or box[4] > box[5]:
            raise ConfigError(f"{source}:{lineno}: {fields[0]}: a minimum exceeds its maximum")
        table[name] = box
    return table


def load_limits(path: str | Path | None = None, base: JointLimits = DEFAULT_LIMITS) -> JointLimits:
    """The built-in limits, overridden by a ``joint_restriction.txt`` file if given."""
    if path is None:
        return base
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise ConfigError(f"cannot read joint limits file {path}: {exc}") from exc
    return base.override(parse_restriction(text, str(path)))
