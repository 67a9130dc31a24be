"""The two frame types that flow through the pipeline.

``SensorFrame`` is what a driver yields (joint positions in the SDK's own coordinates and
units, or ready-made joint rotations for files that carry them). ``PoseFrame`` is what the
solver produces and what the shared-memory writer and the packet codec take directly: one
row per SHM joint (0..33, ``rinions.formats.SEGMENT_NAMES``).

Quaternions are stored (x, y, z, w) everywhere, as in shared memory and on the wire.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rinions.formats import JOINT_COUNT, PRESENCE_MASK, Flag


@dataclass
class PoseFrame:
    """One frame of avatar motion, indexed by SHM joint number.

    rotations: (34, 4) float64, x y z w, each joint relative to its parent (SL frame).
    positions: (34, 3) float64, metres in the SL frame; the root is start-relative.
    flags: (34,) uint16 mode words: POSITION/ROTATION presence bits | state bits.
    A joint is written/sent only when its flags carry a presence bit.
    """

    rotations: np.ndarray = field(default_factory=lambda: identity_rotations())
    positions: np.ndarray = field(default_factory=lambda: np.zeros((JOINT_COUNT, 3)))
    flags: np.ndarray = field(default_factory=lambda: np.zeros(JOINT_COUNT, np.uint16))
    timestamp: float = 0.0

    @property
    def valid(self) -> np.ndarray:
        """Per-joint mask: the joint carries a position or a rotation."""
        return (self.flags & PRESENCE_MASK) != 0

    @property
    def tracking(self) -> bool:
        return bool(np.any(self.flags & Flag.TRACKING))

    def copy(self) -> PoseFrame:
        return PoseFrame(
            self.rotations.copy(), self.positions.copy(), self.flags.copy(), self.timestamp
        )


def identity_rotations(n: int = JOINT_COUNT) -> np.ndarray:
    """(n, 4) identity quaternions in x y z w order."""
    q = np.zeros((n, 4))
    q[:, 3] = 1.0
    return q


@dataclass
class SensorFrame:
    """One frame from an input driver.

    positions: (N, 3) float64 in the joint set's own coordinates and units (NiTE:
    millimetres; Kinect: metres), or None for rotation-only sources.
    confidence: (N,) float64 in 0..1 per joint (tracking state mapped by the driver).
    orientations / orientation_confidence: optional SDK joint orientations, (N, 4) x y z w
    in the SDK's coordinates, and (N,).
    pose: for files that carry SL joint rotations directly (BVH): the finished PoseFrame;
    the solver then passes it through (filters and limits still apply).
    """

    timestamp: float
    joint_set: str
    positions: np.ndarray | None = None
    confidence: np.ndarray | None = None
    orientations: np.ndarray | None = None
    orientation_confidence: np.ndarray | None = None
    pose: PoseFrame | None = None
    user_id: int | None = None
    tracking: bool = True
    upper_body: bool = False
