"""Joint sets: every input's joint names, coordinates and mapping to the SL skeleton, as tables.

A joint set lists the SDK's joints in the SDK's own order (a driver fills positions by
index), the linear map from SDK coordinates to the SL frame, the unit, and for each joint
the SL joint it measures *anatomically* (the user's left hand -> ``mWristLeft``). Mirror
mode (spec 3.2) makes the avatar the user's reflection; without a ``--mirror``/``--no-mirror``
each set's ``mirror_default`` holds (on for the depth sensors, off for ``generic``, which is
already in the avatar's frame and plays as written). In mirror mode the SL targets swap
Left/Right, and unless the SDK already reflects its output (OpenNI/NiTE's global mirror
switch) the SL y axis is negated too. With mirror on this reproduces the original's tables
(spec 4.2: NiTE ``LEFT_HAND`` feeds ``mWristRight``; Kinect swaps slots, keeps x); with it off
the skeleton stays left/right consistent for every SDK (the original's OpenNI tables did not,
spec 10.3; our drivers set the SDK mirror switch from the same option).

Each joint also has a *definition* on the SL skeleton (its SL joint, or a point between two
SL joints for SDK joints the avatar lacks) so that synthetic input can be produced from
forward kinematics (``from_sl``). Adding a joint set means adding one table to ``_TABLES``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from rinions.errors import ConfigError
from rinions.formats import JOINT, JOINT_COUNT, SEGMENT_NAMES
from rinions.motion import quat
from rinions.motion.skeleton import SL_SKELETON

NITE_TO_SL = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # (-Z, X, Y)
KINECT_TO_SL = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # (-z, -x, y)
REFLECT_Y = np.diag([1.0, -1.0, 1.0])


def mirror_name(name: str) -> str:
    """The SL joint on the other side (``mWristLeft`` <-> ``mWristRight``; centre unchanged)."""
    for a, b in (("Left", "Right"), ("L_", "R_")):
        if a in name:
            return name.replace(a, b)
        if b in name:
            return name.replace(b, a)
    return name


@dataclass(frozen=True, eq=False)
class JointSet:
    """One input's joints. See the module docstring for the conventions."""

    name: str
    names: tuple[str, ...]  #: SDK joint names in SDK order
    targets: tuple[str | None, ...]  #: SL joint each SDK joint measures (anatomical), or None
    #: geometry on the SL skeleton (for ``from_sl``): an SL joint, or (a, b, t) = a + t (b - a)
    definitions: tuple[object, ...]
    to_sl_axes: np.ndarray  #: 3x3: SL (unmirrored) = axes @ SDK * scale
    scale: float  #: SDK unit in metres (NiTE: 0.001)
    sdk_mirrors: bool  #: the SDK reflects its own output in mirror mode (OpenNI/NiTE)
    orientations: bool = False  #: the SDK delivers joint orientations with a confidence
    orientation_axis: str = "identity"  #: rest convention: "identity" (T-pose) or "bone_y"
    #: mirror setting when the user gives none: on for sensors facing the user (spec 3.2),
    #: off for positions already in the avatar's frame (``generic``), which play as written
    mirror_default: bool = True
    description: str = ""
    _index: dict[str, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (len(self.names) == len(self.targets) == len(self.definitions)):
            raise ValueError(f"joint set {self.name}: table columns differ in length")
        for target in self.targets:
            if target is not None and target not in JOINT:
                raise ValueError(f"joint set {self.name}: unknown SL joint {target!r}")
        object.__setattr__(self, "_index", {n.upper(): i for i, n in enumerate(self.names)})
        for mirror in (False, True):
            src, dst = self.scatter_indices(mirror)
            object.__setattr__(self, f"_src_{mirror}", src)
            object.__setattr__(self, f"_dst_{mirror}", dst)
            object.__setattr__(self, f"_matrix_{mirror}", self._matrix(mirror))
            object.__setattr__(self, f"_defs_{mirror}", self._definition_arrays(mirror))
        object.__setattr__(self, "_rest_orient", self._rest_orientations())

    # ------------------------------------------------------------------ tables
    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """SDK index of a joint name (case-insensitive)."""
        try:
            return self._index[name.upper()]
        except KeyError:
            raise KeyError(f"joint set {self.name} has no joint {name!r}") from None

    def target(self, k: int, mirror: bool) -> str | None:
        """SL joint fed by SDK joint k in this mirror mode."""
        t = self.targets[k]
        return mirror_name(t) if (t is not None and mirror) else t

    def sl_joints(self, mirror: bool) -> np.ndarray:
        """(N,) SHM joint number fed by each SDK joint, -1 for none."""
        out = np.full(len(self), -1, dtype=np.intp)
        src, dst = self.scatter_indices(mirror)
        out[src] = dst
        return out

    def measured_mask(self) -> np.ndarray:
        """(34,) bool: SL joints this set measures (the same in both mirror modes)."""
        mask = np.zeros(JOINT_COUNT, dtype=bool)
        mask[self.scatter_indices(False)[1]] = True
        return mask

    def scatter_indices(self, mirror: bool) -> tuple[np.ndarray, np.ndarray]:
        """(SDK indices, SHM joints) of the joints fed in this mirror mode."""
        pairs = [(k, JOINT[self.target(k, mirror)]) for k in range(len(self)) if self.targets[k]]
        src = np.array([p[0] for p in pairs], dtype=np.intp)
        dst = np.array([p[1] for p in pairs], dtype=np.intp)
        return src, dst

    def _matrix(self, mirror: bool) -> np.ndarray:
        m = self.to_sl_axes * self.scale
        return REFLECT_Y @ m if (mirror and not self.sdk_mirrors) else m

    def _definition_arrays(self, mirror: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, b, t = [], [], []
        for d in self.definitions:
            ja, jb, tt = (d, d, 0.0) if isinstance(d, str) else d
            if mirror:
                ja, jb = mirror_name(ja), mirror_name(jb)
            a.append(JOINT[ja])
            b.append(JOINT[jb])
            t.append(tt)
        return np.array(a), np.array(b), np.array(t, dtype=float)

    def _rest_orientations(self) -> np.ndarray:
        """(34, 4) SDK orientation of each SL joint in the rest pose, canonical SL frame."""
        rest = quat.identity(JOINT_COUNT)
        if self.orientation_axis == "bone_y":
            # Kinect v2: a joint's y axis points along its bone (parent -> joint).
            y_sl = self.to_sl_axes @ np.array([0.0, 1.0, 0.0])
            pos = SL_SKELETON.rest_positions
            for j, p in enumerate(SL_SKELETON.parents):
                if p >= 0:
                    rest[j] = quat.from_two_vectors(y_sl, pos[j] - pos[p])
        return rest

    # ------------------------------------------------------------- conversions
    def to_sl(self, positions: np.ndarray, mirror: bool = True) -> np.ndarray:
        """SDK positions (..., N, 3) -> SL-frame metres (..., N, 3), reflected when mirroring.

        Rows stay in SDK order; ``scatter`` puts them onto the 34 SL joints.
        """
        m = getattr(self, f"_matrix_{mirror}")
        return np.asarray(positions, dtype=float) @ m.T

    def scatter(
        self,
        sl_positions: np.ndarray,
        confidence: np.ndarray | None,
        mirror: bool = True,
        out_positions: np.ndarray | None = None,
        out_confidence: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """SL-frame rows (..., N, 3) -> (..., 34, 3) positions and (..., 34) confidence.

        SL joints nobody feeds get confidence -1 (invalid).
        """
        src = getattr(self, f"_src_{mirror}")
        dst = getattr(self, f"_dst_{mirror}")
        lead = sl_positions.shape[:-2]
        if out_positions is None:
            out_positions = np.zeros(lead + (JOINT_COUNT, 3))
        if out_confidence is None:
            out_confidence = np.empty(lead + (JOINT_COUNT,))
        out_confidence[...] = -1.0
        out_positions[..., dst, :] = sl_positions[..., src, :]
        if confidence is None:
            out_confidence[..., dst] = 1.0
        else:
            out_confidence[..., dst] = np.asarray(confidence)[..., src]
        return out_positions, out_confidence

    def from_sl(self, sl_positions: np.ndarray, mirror: bool = True) -> np.ndarray:
        """Inverse for synthetic input: SL joint positions (..., 34, 3) -> SDK coordinates.

        ``to_sl`` + ``scatter`` of the result gives back the SL positions of the joints fed.
        """
        sl_positions = np.asarray(sl_positions, dtype=float)
        a, b, t = getattr(self, f"_defs_{mirror}")
        pa, pb = sl_positions[..., a, :], sl_positions[..., b, :]
        points = pa + t[:, None] * (pb - pa)
        return points @ np.linalg.inv(getattr(self, f"_matrix_{mirror}")).T

    def orientations_to_sl(self, orientations: np.ndarray, mirror: bool = True) -> np.ndarray:
        """SDK joint orientations (..., N, 4) -> world rotations of the fed SL joints.

        Returns (..., N, 4) in SDK order: the rotation of the SL joint each SDK joint feeds,
        relative to the SL rest pose, in the SL frame.
        """
        m = getattr(self, f"_matrix_{mirror}") / self.scale
        r = quat.to_matrix(quat.normalize(orientations))
        world = quat.from_matrix(m @ r @ m.T)
        targets = self.sl_joints(mirror)
        rest = self._rest_orient[np.where(targets >= 0, targets, 0)]
        return quat.multiply(world, quat.conjugate(rest))

    def orientations_from_sl(self, world_rotations: np.ndarray, mirror: bool = True) -> np.ndarray:
        """Inverse of ``orientations_to_sl`` for synthetic input: (..., 34, 4) -> (..., N, 4)."""
        targets = self.sl_joints(mirror)
        safe = np.where(targets >= 0, targets, 0)
        world = quat.multiply(world_rotations[..., safe, :], self._rest_orient[safe])
        m = getattr(self, f"_matrix_{mirror}") / self.scale
        sdk = quat.from_matrix(m.T @ quat.to_matrix(world) @ m)
        return np.where((targets >= 0)[:, None], sdk, quat.identity(len(self)))


def _table(rows: list[tuple[str, object]]) -> tuple[tuple[str, ...], tuple, tuple]:
    """(names, targets, definitions) from rows (sdk name, SL joint | None | (a, b, t))."""
    names, targets, defs = [], [], []
    for sdk, spec in rows:
        names.append(sdk)
        if isinstance(spec, str):
            targets.append(spec)
            defs.append(spec)
        else:
            targets.append(None)
            defs.append(spec)
    return tuple(names), tuple(targets), tuple(defs)


def _side(sl: str, side: str) -> str:
    return sl.replace("{L}", side)


def _nite2_rows() -> list[tuple[str, object]]:
    rows: list[tuple[str, object]] = [("HEAD", "mHead"), ("NECK", "mNeck")]
    for kind, sl in (("SHOULDER", "mShoulder"), ("ELBOW", "mElbow"), ("HAND", "mWrist")):
        rows += [(f"LEFT_{kind}", f"{sl}Left"), (f"RIGHT_{kind}", f"{sl}Right")]
    rows.append(("TORSO", "mTorso"))
    for kind, sl in (("HIP", "mHip"), ("KNEE", "mKnee"), ("FOOT", "mAnkle")):
        rows += [(f"LEFT_{kind}", f"{sl}Left"), (f"RIGHT_{kind}", f"{sl}Right")]
    return rows


def _openni1_rows() -> list[tuple[str, object]]:
    rows: list[tuple[str, object]] = [
        ("HEAD", "mHead"), ("NECK", "mNeck"), ("TORSO", "mTorso"),
        ("WAIST", ("mTorso", "mChest", 0.3)),
    ]  # fmt: skip
    for side in ("LEFT", "RIGHT"):
        s = "Left" if side == "LEFT" else "Right"
        rows += [
            (f"{side}_COLLAR", (f"mCollar{s}", f"mCollar{s}", 0.0)),
            (f"{side}_SHOULDER", f"mShoulder{s}"),
            (f"{side}_ELBOW", f"mElbow{s}"),
            (f"{side}_WRIST", (f"mElbow{s}", f"mWrist{s}", 0.9)),
            (f"{side}_HAND", f"mWrist{s}"),
            (f"{side}_FINGERTIP", (f"mFingertip{s}", f"mFingertip{s}", 0.0)),
        ]
    for side in ("LEFT", "RIGHT"):
        s = "Left" if side == "LEFT" else "Right"
        rows += [
            (f"{side}_HIP", f"mHip{s}"),
            (f"{side}_KNEE", f"mKnee{s}"),
            (f"{side}_ANKLE", (f"mKnee{s}", f"mAnkle{s}", 0.9)),
            (f"{side}_FOOT", f"mAnkle{s}"),
        ]
    return rows


def _kinect_limb_rows() -> list[tuple[str, object]]:
    """Arms then legs, left before right: the same 16 joints in Kinect v1 and v2 order."""
    rows: list[tuple[str, object]] = []
    for side in ("LEFT", "RIGHT"):
        s = "Left" if side == "LEFT" else "Right"
        rows += [
            (f"SHOULDER_{side}", f"mShoulder{s}"), (f"ELBOW_{side}", f"mElbow{s}"),
            (f"WRIST_{side}", f"mWrist{s}"), (f"HAND_{side}", f"mFingertip{s}"),
        ]  # fmt: skip
    for side in ("LEFT", "RIGHT"):
        s = "Left" if side == "LEFT" else "Right"
        rows += [
            (f"HIP_{side}", f"mHip{s}"), (f"KNEE_{side}", f"mKnee{s}"),
            (f"ANKLE_{side}", f"mAnkle{s}"), (f"FOOT_{side}", f"mFoot{s}"),
        ]  # fmt: skip
    return rows


def _kinect_v1_rows() -> list[tuple[str, object]]:
    rows: list[tuple[str, object]] = [
        ("HIP_CENTER", "mPelvis"), ("SPINE", "mTorso"),
        ("SHOULDER_CENTER", "mNeck"), ("HEAD", "mHead"),
    ]  # fmt: skip
    rows += _kinect_limb_rows()
    return rows


def _kinect_v2_rows() -> list[tuple[str, object]]:
    rows: list[tuple[str, object]] = [
        ("SPINE_BASE", "mPelvis"), ("SPINE_MID", "mChest"),
        ("NECK", ("mNeck", "mHead", 0.5)), ("HEAD", "mHead"),
    ]  # fmt: skip
    rows += _kinect_limb_rows()
    rows.append(("SPINE_SHOULDER", "mNeck"))
    for side in ("LEFT", "RIGHT"):
        s = "Left" if side == "LEFT" else "Right"
        rows += [
            (f"HAND_TIP_{side}", (f"mWrist{s}", f"mFingertip{s}", 1.15)),
            (f"THUMB_{side}", (f"mWrist{s}", f"mFingertip{s}", 0.5)),
        ]
    return rows


#: The joints the generic set accepts: every SL joint that has a bone.
GENERIC_JOINTS: tuple[str, ...] = SEGMENT_NAMES[:30]


def _make(name: str, rows: list[tuple[str, object]], **kw: object) -> JointSet:
    names, targets, defs = _table(rows)
    return JointSet(name, names, targets, defs, **kw)  # type: ignore[arg-type]


_TABLES: dict[str, JointSet] = {
    "nite2": _make(
        "nite2",
        _nite2_rows(),
        to_sl_axes=NITE_TO_SL,
        scale=0.001,
        sdk_mirrors=True,
        orientations=True,
        orientation_axis="identity",
        description="OpenNI 2 + NiTE 2: 15 joints (nite::JointType order), millimetres; "
        "the pelvis is synthesised",
    ),
    "openni1": _make(
        "openni1",
        _openni1_rows(),
        to_sl_axes=NITE_TO_SL,
        scale=0.001,
        sdk_mirrors=True,
        description="OpenNI 1 + NITE: XnSkeletonJoint 1..24 in order, millimetres; "
        "the pelvis is synthesised",
    ),
    "kinect_v1": _make(
        "kinect_v1",
        _kinect_v1_rows(),
        to_sl_axes=KINECT_TO_SL,
        scale=1.0,
        sdk_mirrors=False,
        description="Kinect for Windows SDK 1.x: NUI_SKELETON_POSITION_* order, metres",
    ),
    "kinect_v2": _make(
        "kinect_v2",
        _kinect_v2_rows(),
        to_sl_axes=KINECT_TO_SL,
        scale=1.0,
        sdk_mirrors=False,
        orientations=True,
        orientation_axis="bone_y",
        description="Kinect for Windows SDK 2.0: JointType order (25), metres",
    ),
    "generic": _make(
        "generic",
        [(n, n) for n in GENERIC_JOINTS],
        to_sl_axes=np.eye(3),
        scale=1.0,
        sdk_mirrors=False,
        mirror_default=False,
        description="SL joint names, SL frame (+x forward, +y left, +z up), metres",
    ),
}

#: Every joint set by name (read-only).
JOINT_SETS: Mapping[str, JointSet] = MappingProxyType(_TABLES)


def get_joint_set(name: str) -> JointSet:
    """The joint set of that name (case-insensitive)."""
    try:
        return JOINT_SETS[name.lower()]
    except KeyError:
        raise ConfigError(
            f"unknown joint set {name!r}; choose one of {', '.join(JOINT_SETS)}"
        ) from None
