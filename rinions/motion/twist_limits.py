"""Twist first (issue 12): before a joint is clamped, turn it about its own bone.

A rotation splits into swing (where the bone points) and twist (about the bone). Positions
only measure the swing, so a rotation outside its limit box is first turned about its bone
(the children take the opposite turn, so no bone below moves); the box clamp (``limits``)
only acts when no turn brings the joint inside, i.e. when the direction itself is out of
reach. Candidate turns, in order: none; the two turns that put a hinge child's bone into
its hinge plane (knees, elbows: the hinge a pure flexion needs); the two that bring the first
Euler angle (the one about the bone) into range; the pure swing; then 5-degree steps by size.
A candidate is inside when the joint is in its box and its primary child is in its box as
given, as a pure swing or with its first angle in range.

Temporal coherence: when the joint's previous frame is known (the frame before in a batch,
``memory`` for the first), the candidates are taken in order of their distance from the turn
that would keep the previous twist, so of several answers the one closest to the previous
frame wins. The first inside is taken; with none inside, the first within ``TOL`` of the
least violation. ``locked`` joints measure their twist (a chest whose collars are measured):
they are not turned, and as a child they count only as given.

Pure-Python reference; ``rn_twist_limits`` in csrc/motion/solver_core.c runs the same rules.
"""

from __future__ import annotations

import numpy as np

from rinions.formats import JOINT, JOINT_COUNT
from rinions.motion import quat
from rinions.motion.plan import HINGES, PRIMARY_CHILD
from rinions.motion.skeleton import SL_SKELETON

STEPS = 36  #: grid turns: +-5, +-10 ... +-175 and 180 degrees
#: Radians of violation within which two candidates are equally good, so the one closest to
#: the previous frame's twist wins: near gimbal lock (a hip flexed about 90 degrees at the
#: edge of its box) sensor noise reorders candidates whose violations differ by less, and
#: taking the least each frame flipped the shin by up to 74 degrees in a held pose.
TOL = 0.25
#: Radians of violation that still count as inside: the search stops there and the box
#: clamp after it removes the rest (a hinge axis is not quite square to its rest bone).
INSIDE = 1e-2
DIST_SCALE = 1e9  #: candidates are ordered by distance in units of 1 / DIST_SCALE radians


def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bone axes (34, 3), primary child (34,) or -1, hinge axes (34, 3) (0: none), parent."""
    rest = SL_SKELETON.rest_positions
    axes = np.zeros((JOINT_COUNT, 3))
    child = np.full(JOINT_COUNT, -1, dtype=np.intp)
    hinge = np.zeros((JOINT_COUNT, 3))
    for name, sub in PRIMARY_CHILD.items():
        j, c = JOINT[name], JOINT[sub]
        v = rest[c] - rest[j]
        axes[j] = v / max(float(np.linalg.norm(v)), 1e-12)
        child[j] = c
    for name, h in HINGES.items():
        hinge[JOINT[name]] = h
    return axes, child, hinge, np.asarray(SL_SKELETON.parents, dtype=np.intp)


AXES, PRIMARY, HINGE_AXES, PARENTS = _tables()


def grid_turns() -> np.ndarray:
    """The grid candidates in order of size: 5, -5, 10, -10 ... 175, -175, 180 degrees."""
    k = np.repeat(np.arange(1, STEPS), 2) * np.tile([1.0, -1.0], STEPS - 1)
    return np.append(k, STEPS) * (np.pi / STEPS)


def violation(q: np.ndarray, order: str, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(...) radians outside the box (lo, hi in Euler order), the better Euler solution."""
    middle = 0.5 * (lo + hi)
    best = None
    for e in quat.to_euler_pair(q, order):
        turned = e - 2.0 * np.pi * np.round((e - middle) / (2.0 * np.pi))
        v = np.sum(np.maximum(lo - turned, 0.0) + np.maximum(turned - hi, 0.0), axis=-1)
        best = v if best is None else np.minimum(best, v)
    return best


def _twist_angle(q: np.ndarray, axis: np.ndarray) -> np.ndarray:
    return quat.wrap_angle(2.0 * np.arctan2(np.sum(q[..., :3] * axis, axis=-1), q[..., 3]))


def _hinge_turns(qc: np.ndarray, a: np.ndarray, ac: np.ndarray, h: np.ndarray) -> np.ndarray:
    """(F, 2) turns phi of the parent about a with h . R(a, -phi) d = 0, d the child bone."""
    d = quat.rotate(qc, ac)
    ad = d @ a
    big_a = d @ h - ad * (h @ a)
    big_b = -(np.cross(a, d) @ h)
    c = ad * (h @ a)
    r = np.hypot(big_a, big_b)
    base = np.arctan2(big_b, big_a)
    off = np.arccos(np.clip(-c / np.maximum(r, 1e-12), -1.0, 1.0))
    return np.stack((quat.wrap_angle(base + off), quat.wrap_angle(base - off)), axis=-1)


def _euler_turns(q: np.ndarray, order: str, lo, hi, axis: np.ndarray) -> np.ndarray:
    """(F, 2) turns that bring the first Euler angle (of either solution) into its range."""
    sign = 1.0 if axis["xyz".index(order[0])] >= 0 else -1.0
    out = []
    for e in quat.to_euler_pair(q, order):
        middle = 0.5 * (lo[0] + hi[0])
        first = e[..., 0] - 2.0 * np.pi * np.round((e[..., 0] - middle) / (2.0 * np.pi))
        out.append(sign * (np.clip(first, lo[0], hi[0]) - first))
    return np.stack(out, axis=-1)


def _pick(phi: np.ndarray, score: np.ndarray, keep: float | None) -> int:
    """Index of the chosen candidate: first inside, else first within TOL of the least; with
    keep (the turn that keeps the previous twist) the order is by distance from it."""
    if keep is not None:
        # distances in nanoradians: equal ones (+-45 degrees from 0) keep the list's order
        dist = np.rint(np.abs(quat.wrap_angle(phi - keep)) * DIST_SCALE)
        order = np.argsort(dist, kind="stable")
        phi, score = phi[order], score[order]
    inside = np.flatnonzero(score <= INSIDE)
    k = int(inside[0]) if inside.size else int(np.argmax(score <= score.min() + TOL))
    return k if keep is None else int(order[k])


class TwistFirst:
    """Turns rotations (F, 34, 4) about their bones into the boxes of a ``JointLimits``."""

    def __init__(self, low: np.ndarray, high: np.ndarray, enabled: np.ndarray, orders) -> None:
        self.low, self.high, self.enabled, self.orders = low, high, enabled, orders
        self.joints = [int(j) for j in SL_SKELETON.order if enabled[j] and PRIMARY[j] >= 0]
        self.grid = grid_turns()

    def _box(self, j: int) -> tuple[str, np.ndarray, np.ndarray]:
        order = self.orders[j]
        idx = ["xyz".index(c) for c in order]
        return order, self.low[j, idx], self.high[j, idx]

    def _child_violation(self, qc: np.ndarray, c: int, free: bool = True) -> np.ndarray:
        """Child c in its box as given, or (free) as its pure swing or first angle clamped."""
        order, lo, hi = self._box(c)
        given = violation(qc, order, lo, hi)
        if not free:
            return given
        turns = np.concatenate(
            (-_twist_angle(qc, AXES[c])[..., None], _euler_turns(qc, order, lo, hi, AXES[c])),
            axis=-1,
        )
        cand = quat.multiply(qc[..., None, :], quat.from_axis_angle(AXES[c], turns))
        return np.minimum(given, violation(cand, order, lo, hi).min(-1))

    def _score(self, q, qc, j, c, child, free, turn):
        """Violation of j turned by ``turn`` (quaternions) plus its child's, counter-turned."""
        order, lo, hi = self._box(j)
        cand = quat.multiply(q, turn)
        score = violation(cand, order, lo, hi)
        if child:
            score = score + self._child_violation(quat.multiply(quat.conjugate(turn), qc), c, free)
        return cand, score

    def apply(
        self,
        rot: np.ndarray,
        memory: np.ndarray | None = None,
        locked: np.ndarray | None = None,
    ) -> None:
        """In place on (F, 34, 4). memory (34, 4): in, the turned rotations of the frame
        before (NaN: none); out, those of the last frame. locked (34,) bool."""
        for j in self.joints:
            if locked is not None and locked[j]:
                continue
            c = int(PRIMARY[j])
            child = c >= 0 and bool(self.enabled[c])
            free = not (locked is not None and locked[c])
            order, lo, hi = self._box(j)
            score0 = violation(rot[:, j], order, lo, hi)
            if child:
                score0 = score0 + self._child_violation(rot[:, c], c, free)
            todo = np.flatnonzero(score0 > INSIDE)
            if todo.size:
                self._turn(rot, j, c, child, free, todo, memory)
        if memory is not None and len(rot):
            memory[self.joints] = rot[-1, self.joints]

    def _turn(self, rot, j, c, child, free, todo, memory) -> None:
        """Turn joint j of the frames ``todo`` (increasing), each after the frame before."""
        a = AXES[j]
        order, lo, hi = self._box(j)
        q = rot[todo, j]
        cols = [np.zeros((todo.size, 1))]
        if child and np.any(HINGE_AXES[c]):
            cols.append(_hinge_turns(rot[todo, c], a, AXES[c], HINGE_AXES[c]))
        cols.append(_euler_turns(q, order, lo, hi, a))
        cols.append(-_twist_angle(q, a)[:, None])
        cols.append(np.broadcast_to(self.grid, (todo.size, self.grid.size)))
        phi = np.concatenate(cols, axis=1)  # (T, C)
        turn = quat.from_axis_angle(a, phi)
        cand, score = self._score(q[:, None], rot[todo, c][:, None], j, c, child, free, turn)
        chosen = np.zeros(todo.size)
        for i, f in enumerate(todo.tolist()):
            prev = rot[f - 1, j] if f > 0 else (None if memory is None else memory[j])
            keep = None  # the turn that would keep the previous twist: the centre of the order
            if prev is not None and np.all(np.isfinite(prev)):
                keep = float(_twist_angle(quat.multiply(quat.conjugate(rot[f, j]), prev), a))
            k = _pick(phi[i], score[i], keep)
            chosen[i], rot[f, j] = phi[i, k], cand[i, k]
        back = quat.from_axis_angle(a, -chosen)
        for k in np.flatnonzero((j == PARENTS) & self.enabled):
            rot[todo, k] = quat.multiply(back, rot[todo, k])
