"""A VMC snapshot -> the SL PoseFrame the solver passes through (rotations, not positions).

mPelvis = Root · Hips; the pelvis position is the hips' world position (Root/Pos
position + Root rotation · Hips local position) in SL metres, relative to the first frame
(spec 1.3), so the avatar starts where it stands. Optional: the sender's T-pose as rest
(:class:`~rinions.vmc.bones.Calibration`) and a mirror image (off by default: a VMC sender
already shows the user as the avatar, not as a mirror).
"""

from __future__ import annotations

import numpy as np

from rinions.formats import JOINT, SEGMENT_NAMES
from rinions.frame import PoseFrame
from rinions.motion.jointsets import mirror_name
from rinions.vmc.bones import FRAME_FLAGS, Calibration, humanoid_to_sl, unity_to_sl_vector

_PELVIS = JOINT["mPelvis"]
_MIRROR = np.array([JOINT[mirror_name(n)] for n in SEGMENT_NAMES], dtype=np.intp)
_MIRROR_SIGNS = np.array([-1.0, 1.0, -1.0, 1.0])  #: reflection across the SL x-z plane


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """One vector by one unit quaternion (q v q*), without numpy's per-call overhead."""
    x, y, z, w = (float(c) for c in q)
    vx, vy, vz = (float(c) for c in v)
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return np.array((vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz,
                     vz + w * tz + x * ty - y * tx))  # fmt: skip


class PoseMapper:
    """Turns snapshots from :meth:`VmcState.take` into PoseFrames; one per sender."""

    def __init__(self, *, mirror: bool = False, calibrate: bool = False) -> None:
        self.mirror = bool(mirror)
        self.calibrate = bool(calibrate)
        self.calibration: Calibration | None = None
        self.origin: np.ndarray | None = None

    def reset(self) -> None:
        """The user left (sender silent or lost): next frame sets a new origin."""
        self.origin = None

    def to_pose(
        self,
        local: np.ndarray,
        root_rotation: np.ndarray,
        root_position: np.ndarray,
        hips_position: np.ndarray,
        timestamp: float,
    ) -> PoseFrame:
        if self.calibrate:
            if self.calibration is None:
                self.calibration = Calibration(local)  # the first frame is the T-pose
            local = self.calibration.normalise(local)
        pose = PoseFrame(flags=FRAME_FLAGS.copy(), timestamp=timestamp)
        humanoid_to_sl(local, root_rotation, out=pose.rotations)
        world = root_position + _rotate(root_rotation, hips_position)
        pelvis = unity_to_sl_vector(world)
        if self.origin is None:
            self.origin = pelvis
        pose.positions[_PELVIS] = pelvis - self.origin
        if self.mirror:
            pose.rotations[...] = pose.rotations[_MIRROR] * _MIRROR_SIGNS
            pose.positions[...] = pose.positions[_MIRROR] * np.array([1.0, -1.0, 1.0])
            pose.flags[...] = pose.flags[_MIRROR]
        return pose
