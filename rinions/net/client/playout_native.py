"""The C copy of the playout rule (``csrc/net/playout.c``) behind :class:`ChannelPlayout`'s
interface.

Why: the C receive path (``net_rx.c``) keeps one ``rn_playout`` per remote channel and
writes buffered channels on its own clock without the GIL, so no remote frame costs Python
time. This wrapper is the only caller of ``rn_playout_*``; it exists so tests can drive the C
rule with the same inputs as :class:`rinions.net.client.playout.ChannelPlayout` and compare
every figure and every frame shown, and so the C constants are checked against Python's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rinions import _native
from rinions.formats import JOINT_COUNT
from rinions.frame import PoseFrame
from rinions.net.client import playout as rules
from rinions.net.client.playout import ChannelFigures, mode_code


def kind_code(lib: Any, mode: str | float) -> tuple[int, float]:
    """The C ``(kind, fixed_ms)`` of a parsed playout mode."""
    kind, fixed_ms = mode_code(mode)
    codes = {"off": lib.RN_PO_OFF, "auto": lib.RN_PO_AUTO, "fixed": lib.RN_PO_FIXED}
    return int(codes[kind]), fixed_ms


def figures_of(c: Any) -> ChannelFigures:
    """A ``rn_playout_figures`` as :class:`ChannelFigures`."""
    return ChannelFigures(
        delay_ms=float(c.delay_ms) if c.has_delay else None, jitter_ms=float(c.jitter_ms),
        loss=float(c.loss), playout_ms=float(c.playout_ms), period_ms=float(c.period_ms),
        frames=int(c.frames), histogram=tuple(int(n) for n in c.histogram),
    )  # fmt: skip


def constants() -> dict[str, Any]:
    """The C rule's tuning, by the names :mod:`rinions.net.client.playout` uses."""
    ffi, lib = _native.require("playout")
    c = ffi.new("rn_playout_constants *")
    lib.rn_playout_get_constants(c)
    return {
        "BUFFER": c.buffer, "WINDOW": c.window, "MAX_EXTRAPOLATE": c.max_extrapolate,
        "SLEW": c.slew, "HOLD_ABSORB": c.hold_absorb, "ENTER": c.enter, "LEAVE": c.leave,
        "RESET_MS": c.reset_ms, "DEFAULT_PERIOD_MS": c.default_period_ms, "TICK": c.tick_s,
        "HISTOGRAM_EDGES_MS": tuple(c.edges_ms), "BINS": c.bins,
    }  # fmt: skip


class NativeChannelPlayout:
    """:class:`rinions.net.client.playout.ChannelPlayout`, computed in C."""

    def __init__(self, mode: str | float = "auto") -> None:
        ffi, lib = _native.require("playout")
        self._ffi, self._lib = ffi, lib
        self.mode = mode
        kind, fixed_ms = kind_code(lib, mode)
        handle = lib.rn_playout_new(kind, fixed_ms)
        if handle == ffi.NULL:
            raise MemoryError("rn_playout_new")
        self._p = ffi.gc(handle, lib.rn_playout_free)
        self._figures = ffi.new("rn_playout_figures *")
        self._flags = np.zeros(JOINT_COUNT, np.uint16)
        self._positions = np.zeros((JOINT_COUNT, 3))
        self._rotations = np.zeros((JOINT_COUNT, 4))

    def reset(self) -> None:
        self._lib.rn_playout_reset(self._p)

    def push(
        self, arrival: float, msec: int, frame: PoseFrame, delay_ms: float | None = None
    ) -> None:
        ffi = self._ffi
        flags = np.ascontiguousarray(frame.flags, np.uint16)
        positions = np.ascontiguousarray(frame.positions, np.float64)
        rotations = np.ascontiguousarray(frame.rotations, np.float64)
        self._lib.rn_playout_push(
            self._p, float(arrival), int(msec), ffi.from_buffer("uint16_t[]", flags),
            ffi.from_buffer("double[]", positions), ffi.from_buffer("double[]", rotations),
            0 if delay_ms is None else 1, 0.0 if delay_ms is None else float(delay_ms),
        )  # fmt: skip

    def update(self, t: float) -> bool:
        return bool(self._lib.rn_playout_update(self._p, float(t)))

    @property
    def buffering(self) -> bool:
        return bool(self._lib.rn_playout_buffering(self._p))

    def frame_at(self, t: float, out: PoseFrame) -> bool:
        ffi = self._ffi
        shown = self._lib.rn_playout_frame_at(
            self._p, float(t), ffi.from_buffer("uint16_t[]", self._flags),
            ffi.from_buffer("double[]", self._positions),
            ffi.from_buffer("double[]", self._rotations),
        )  # fmt: skip
        if not shown:
            return False
        out.flags[:] = self._flags
        out.positions[:] = self._positions
        out.rotations[:] = self._rotations
        return True

    def figures(self) -> ChannelFigures:
        self._lib.rn_playout_get_figures(self._p, self._figures)
        return figures_of(self._figures)

    @property
    def playout_ms(self) -> float:
        return self.figures().playout_ms

    def jitter_p95(self) -> float:
        return self.figures().jitter_ms / 1000.0

    def loss(self) -> float:
        return self.figures().loss


#: the Python names whose values the C rule must share (tests compare them)
SHARED_CONSTANTS = {
    name: getattr(rules, name)
    for name in ("BUFFER", "WINDOW", "MAX_EXTRAPOLATE", "SLEW", "HOLD_ABSORB", "ENTER", "LEAVE",
                 "RESET_MS", "DEFAULT_PERIOD_MS", "TICK", "HISTOGRAM_EDGES_MS")
}  # fmt: skip

__all__ = ["SHARED_CONSTANTS", "NativeChannelPlayout", "constants", "figures_of", "kind_code"]
