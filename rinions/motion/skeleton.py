"""The Second Life avatar skeleton, indexed by SHM joint number (0..33), and its kinematics.

One model serves the solver, the tests, BVH export and previews. Offsets are the ``pos``
values of the default avatar's ``avatar_skeleton.xml`` (SL viewer, metres, SL frame: +x
forward, +y left, +z up). The SHM set has a few joints the viewer's classic skeleton lacks:
the busts sit where the bento skeleton's PEC collision volumes are, the fingertips at the
end of the bento middle finger. ``L_Hand``, ``R_Hand``, ``Expression`` and ``Avatar`` carry
no bone and are unattached (parent -1).

Forward kinematics composes child after parent as the viewer does: a joint's world
rotation is ``W_parent · local`` and its position is ``P_parent + W_parent · offset``.
In the rest pose (all local rotations identity) the avatar stands in a T-pose facing +x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rinions.formats import JOINT, JOINT_COUNT, SEGMENT_NAMES
from rinions.motion import quat

#: (joint, parent, offset from the parent in metres)
_BONES: tuple[tuple[str, str | None, tuple[float, float, float]], ...] = (
    ("mPelvis", None, (0.000, 0.000, 1.067)),
    ("mTorso", "mPelvis", (0.000, 0.000, 0.084)),
    ("mChest", "mTorso", (-0.015, 0.000, 0.205)),
    ("mNeck", "mChest", (-0.010, 0.000, 0.251)),
    ("mHead", "mNeck", (0.000, 0.000, 0.076)),
    ("mSkull", "mHead", (0.000, 0.000, 0.079)),
    ("mEyeLeft", "mHead", (0.098, 0.036, 0.079)),
    ("mEyeRight", "mHead", (0.098, -0.036, 0.079)),
    ("mBustLeft", "mChest", (0.119, 0.082, 0.042)),
    ("mBustRight", "mChest", (0.119, -0.082, 0.042)),
    ("mCollarLeft", "mChest", (-0.021, 0.085, 0.165)),
    ("mShoulderLeft", "mCollarLeft", (0.000, 0.079, 0.000)),
    ("mElbowLeft", "mShoulderLeft", (0.000, 0.248, 0.000)),
    ("mWristLeft", "mElbowLeft", (0.000, 0.205, 0.000)),
    ("mFingertipLeft", "mWristLeft", (0.011, 0.207, -0.003)),
    ("mCollarRight", "mChest", (-0.021, -0.085, 0.165)),
    ("mShoulderRight", "mCollarRight", (0.000, -0.079, 0.000)),
    ("mElbowRight", "mShoulderRight", (0.000, -0.248, 0.000)),
    ("mWristRight", "mElbowRight", (0.000, -0.205, 0.000)),
    ("mFingertipRight", "mWristRight", (0.011, -0.207, -0.003)),
    ("mHipLeft", "mPelvis", (0.034, 0.127, -0.041)),
    ("mKneeLeft", "mHipLeft", (-0.001, -0.046, -0.491)),
    ("mAnkleLeft", "mKneeLeft", (-0.029, 0.001, -0.468)),
    ("mFootLeft", "mAnkleLeft", (0.112, 0.000, -0.061)),
    ("mToeLeft", "mFootLeft", (0.109, 0.000, 0.000)),
    ("mHipRight", "mPelvis", (0.034, -0.129, -0.041)),
    ("mKneeRight", "mHipRight", (-0.001, 0.049, -0.491)),
    ("mAnkleRight", "mKneeRight", (-0.029, 0.000, -0.468)),
    ("mFootRight", "mAnkleRight", (0.112, 0.000, -0.061)),
    ("mToeRight", "mFootRight", (0.109, 0.000, 0.000)),
    ("L_Hand", None, (0.0, 0.0, 0.0)),
    ("R_Hand", None, (0.0, 0.0, 0.0)),
    ("Expression", None, (0.0, 0.0, 0.0)),
    ("Avatar", None, (0.0, 0.0, 0.0)),
)

ROOT = JOINT["mPelvis"]


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A joint tree: names, parent indices (-1: none), rest offsets from the parent."""

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    root: int = 0
    order: np.ndarray = field(init=False)
    depth: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        n = len(self.names)
        if self.parents.shape != (n,) or self.offsets.shape != (n, 3):
            raise ValueError(
                f"parents must be ({n},) and offsets ({n}, 3), got "
                f"{self.parents.shape} and {self.offsets.shape}"
            )
        depth = np.full(n, -1)
        for _ in range(n):
            for j in range(n):
                p = self.parents[j]
                if depth[j] < 0 and (p < 0 or depth[p] >= 0):
                    depth[j] = 0 if p < 0 else depth[p] + 1
        if np.any(depth < 0):
            raise ValueError("the parent table has a cycle")
        object.__setattr__(self, "depth", depth)
        object.__setattr__(self, "order", np.argsort(depth, kind="stable"))
        # Joints grouped by depth, with their parents: one vectorised FK step per level.
        levels = [np.flatnonzero(depth == d) for d in range(1, int(depth.max()) + 1)]
        object.__setattr__(self, "_levels", [(lv, self.parents[lv]) for lv in levels])
        self.parents.setflags(write=False)
        self.offsets.setflags(write=False)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Joint number of a name."""
        return self.names.index(name)

    def children(self, j: int) -> list[int]:
        """Direct children of joint j."""
        return [int(c) for c in np.flatnonzero(self.parents == j)]

    def is_ancestor(self, a: int, j: int) -> bool:
        """True if a is j or one of j's ancestors."""
        while j >= 0:
            if j == a:
                return True
            j = int(self.parents[j])
        return False

    def rest_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(local_rotations (n,4) identity, world_positions (n,3)) of the rest T-pose."""
        rotations = quat.identity(len(self))
        positions, _ = self.forward_kinematics(rotations, self.offsets[self.root])
        return rotations, positions

    @property
    def rest_positions(self) -> np.ndarray:
        """World joint positions in the rest pose (pelvis at its rest height)."""
        return self.rest_pose()[1]

    def forward_kinematics(
        self, local_rotations: np.ndarray, root_position: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """World positions (..., n, 3) and rotations (..., n, 4) from local rotations.

        local_rotations: (..., n, 4) x y z w, each relative to the parent joint.
        root_position: (..., 3) world position of the root; default its rest offset.
        Parentless joints other than the root sit at the root position with their own
        local rotation as world rotation.
        """
        local = np.asarray(local_rotations, dtype=float)
        lead = local.shape[:-2]
        if root_position is None:
            root_position = self.offsets[self.root]
        root_position = np.broadcast_to(np.asarray(root_position, dtype=float), lead + (3,))
        world_rot = local.copy()
        world_pos = np.empty(lead + (len(self), 3))
        world_pos[...] = root_position[..., None, :]
        for joints, parents in self._levels:
            parent_rot = world_rot[..., parents, :]
            world_rot[..., joints, :] = quat.multiply(parent_rot, local[..., joints, :])
            world_pos[..., joints, :] = world_pos[..., parents, :] + quat.rotate(
                parent_rot, self.offsets[joints]
            )
        return world_pos, world_rot

    def local_from_world(self, world_rotations: np.ndarray) -> np.ndarray:
        """Inverse of the rotation part of FK: local = ~W_parent · W (root: W)."""
        world = np.asarray(world_rotations, dtype=float)
        local = world.copy()
        has_parent = self.parents >= 0
        kids = np.flatnonzero(has_parent)
        local[..., kids, :] = quat.multiply(
            quat.conjugate(world[..., self.parents[kids], :]), world[..., kids, :]
        )
        return local


def _build_sl_skeleton() -> Skeleton:
    names = tuple(b[0] for b in _BONES)
    if names != SEGMENT_NAMES or len(names) != JOINT_COUNT:
        raise AssertionError("skeleton table out of step with formats.SEGMENT_NAMES")
    parents = np.array([-1 if p is None else JOINT[p] for _, p, _ in _BONES], dtype=np.intp)
    offsets = np.array([o for _, _, o in _BONES], dtype=float)
    return Skeleton(names, parents, offsets, root=ROOT)


#: The default Second Life avatar, indexed like ``formats.SEGMENT_NAMES``.
SL_SKELETON: Skeleton = _build_sl_skeleton()


def forward_kinematics(
    local_rotations: np.ndarray, root_position: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``SL_SKELETON.forward_kinematics``: world positions and rotations of the SL avatar."""
    return SL_SKELETON.forward_kinematics(local_rotations, root_position)
