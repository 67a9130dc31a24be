"""The C receive path (``csrc/net/net_rx.c``) behind the :class:`RemoteChannels` interface.

Why: on a machine where 20 clients share two cores, every microsecond of Python per
received datagram is paid 20 times over in wake-up order, and it was most of the
end-to-end delay. Here the receive thread waits in ``rn_rx_poll`` without the GIL; a
TRANSFER (nearly all traffic) is checked (relay address, key), decoded, sanitised, ordered
by the minute clock, taken into its channel's playout buffer (``csrc/net/playout.c``) and
published into shared memory in C, on arrival or on the playout clock, which also runs in
``rn_rx_poll``. Other commands come back to the client as bytes. The rules are those of
:mod:`rinions.net.client.channels`, which stays the reference and the fallback; tests check
that both leave the same shared memory.
"""

from __future__ import annotations

import socket
import struct
from collections import Counter
from typing import Any

import numpy as np

from rinions import _native
from rinions.errors import ShmError
from rinions.formats import JOINT_COUNT, UUID_LENGTH
from rinions.frame import PoseFrame
from rinions.net import codec_native
from rinions.net.client.channels import (
    DEFAULT_RELEASE_AFTER,
    DEFAULT_RESYNC_AFTER,
    DEFAULT_RESYNC_MS,
    DEFAULT_RETRY_FULL_AFTER,
    FrameObserver,
)
from rinions.net.client.playout import ChannelFigures
from rinions.net.client.playout_native import figures_of, kind_code
from rinions.net.codec import DecodedJoints
from rinions.shm.segments import SegmentSet

#: rn_rx_counters fields that are drops, by the client's drop reason names
DROP_COUNTERS = {
    "foreign_address": "foreign_address",
    "wrong_key": "wrong_key",
    "runt": "malformed:runt",
    "too_long": "malformed:too_long",
    "num_too_large": "malformed:num_too_large",
    "record_past_end": "malformed:record_past_end",
    "bad_mode": "malformed:bad_mode",
    "bad_joint": "malformed:bad_joint",
    "non_finite": "malformed:non_finite",
    "empty": "empty",
    "stale": "stale",
    "channels_full": "channels_full",
    "bad_uuid": "bad_uuid",
    "shm_error": "shm_error",
    "absurd_rotation": "absurd_rotation",
    "absurd_position": "absurd_position",
    "idle_released": "idle_released",
}
_NATIVE_U32 = struct.Struct("=I")


def available(store: object) -> bool:
    """Whether the C path can serve ``store`` (a real SegmentSet and the built core)."""
    return _native.lib is not None and isinstance(store, SegmentSet)


class NativeRemoteChannels:
    """Remote UUIDs' channels kept by ``rn_rx``; also the GIL-free receive of TRANSFERs."""

    def __init__(
        self,
        store: Any,
        drops: Counter,
        *,
        on_frame: FrameObserver | None = None,
        resync_ms: int = DEFAULT_RESYNC_MS,
        resync_after: float = DEFAULT_RESYNC_AFTER,
        retry_full_after: float = DEFAULT_RETRY_FULL_AFTER,
        playout: str | float = "off",
        release_after: float = DEFAULT_RELEASE_AFTER,
    ) -> None:
        ffi, lib = _native.require("client")
        codec_native.require()  # net_rx.c reads datagrams by _wire.h: its numbers checked
        self._ffi, self._lib = ffi, lib
        self._store = store
        self._drops = drops
        self._on_frame = on_frame
        self._write_drops = {
            lib.RN_RX_STALE: "stale", lib.RN_RX_CHANNELS_FULL: "channels_full",
            lib.RN_RX_BAD_UUID: "bad_uuid", lib.RN_RX_SHM_ERROR: "shm_error",
            lib.RN_RX_EMPTY: "empty",
        }  # fmt: skip
        out = ffi.new("rn_rx **")
        rc = lib.rn_rx_create(
            out, store._handle, int(resync_ms), _ns(resync_after), _ns(retry_full_after)
        )
        if rc != 0:
            raise ShmError(f"cannot create the native receive path ({rc})")
        self._rx = ffi.gc(out[0], lib.rn_rx_destroy)
        lib.rn_rx_observe(self._rx, 1 if on_frame is not None else 0)
        self.playout_mode = playout
        lib.rn_rx_configure(self._rx, *kind_code(lib, playout), _ns(release_after))
        self._figures = ffi.new("rn_playout_figures *")
        self._figure_uuid = ffi.new("char[]", UUID_LENGTH + 1)
        self._out = ffi.new("unsigned char[]", lib.RN_RX_SLOT)
        self._out_len = ffi.new("int32_t *")
        self._counters = ffi.new("rn_rx_counters *")
        self._uuid_out = ffi.new("char[]", UUID_LENGTH + 1)
        self._msec_out = ffi.new("int *")
        rx = self._rx
        self._frame = PoseFrame(  # views of the C scratch frame: what was last published
            rotations=_array(ffi, lib.rn_rx_scratch_rotations(rx), np.float64, (JOINT_COUNT, 4)),
            positions=_array(ffi, lib.rn_rx_scratch_positions(rx), np.float64, (JOINT_COUNT, 3)),
            flags=_array(ffi, lib.rn_rx_scratch_flags(rx), np.uint16, (JOINT_COUNT,)),
        )

    # -- the RemoteChannels interface ------------------------------------------------
    @property
    def channels_in_use(self) -> int:
        return int(self._lib.rn_rx_channels_in_use(self._rx))

    def channel_of(self, uuid: bytes | str) -> int | None:
        raw = _raw(uuid)
        channel = self._lib.rn_rx_channel_of(self._rx, raw, len(raw))
        return channel or None

    def write(
        self,
        uuid: bytes,
        msec: int,
        joints: DecodedJoints,
        now: float,
        minute_now: int | None = None,
    ) -> int | None:
        """Take one decoded datagram (TRANSFER_LOG, LOG, tests); the channel or None."""
        ffi = self._ffi
        self._require_open()
        numbers = np.ascontiguousarray(joints.numbers, np.uint16)
        modes = np.ascontiguousarray(joints.modes, np.uint16)
        positions = np.ascontiguousarray(joints.positions, np.float64)
        rotations = np.ascontiguousarray(joints.rotations, np.float64)
        rc = self._lib.rn_rx_write(
            self._rx, uuid, len(uuid), int(msec),
            ffi.from_buffer("uint16_t[]", numbers), ffi.from_buffer("uint16_t[]", modes),
            ffi.from_buffer("double[]", positions), ffi.from_buffer("double[]", rotations),
            len(numbers), _ns(now), -1 if minute_now is None else int(minute_now),
        )  # fmt: skip
        if rc < 0:
            self._drops[self._write_drops.get(rc, "shm_error")] += 1
            return None
        self._notify()
        return int(rc)

    def tick(self, now: float) -> int:
        """As :meth:`RemoteChannels.tick` (``rn_rx_tick``; ``rn_rx_poll`` runs it itself)."""
        self._require_open()
        written = int(self._lib.rn_rx_tick(self._rx, _ns(now)))
        if written < 0:
            self._drops["shm_error"] += 1
            return 0
        return written

    def expire(self, now: float) -> int:
        """As :meth:`RemoteChannels.expire` (``rn_rx_expire``)."""
        self._require_open()
        return int(self._lib.rn_rx_expire(self._rx, _ns(now)))

    def figures(self) -> dict[int, tuple[str, ChannelFigures, bool]]:
        """As :meth:`RemoteChannels.figures` (a snapshot read while C may be writing)."""
        lib, out, uuid = self._lib, self._figures, self._figure_uuid
        result = {}
        for i in range(lib.RN_RX_REMOTES):
            channel = lib.rn_rx_remote_figures(self._rx, i, uuid, out)
            if channel:
                text = self._ffi.string(uuid).decode("ascii")
                result[int(channel)] = (text, figures_of(out), bool(out.buffering))
        return result

    def delete(self, uuid: bytes) -> int | None:
        """A DELETE for ``uuid``: clear its slot and channel; returns the channel cleared."""
        self._require_open()
        rc = self._lib.rn_rx_delete(self._rx, uuid, len(uuid))
        return int(rc) if rc > 0 else None

    def clear(self) -> None:
        """Forget every remote and clear network slots and channels 1..21."""
        self._require_open()
        self._lib.rn_rx_clear(self._rx)

    # -- receiving -------------------------------------------------------------------
    def set_session(self, relay: tuple[str, int], key: bytes, own_uuid: bytes) -> None:
        """Accept only datagrams from ``relay`` carrying ``key`` (a new session)."""
        (ip,) = _NATIVE_U32.unpack(socket.inet_aton(relay[0]))  # as a sockaddr_in holds it
        port = socket.htons(relay[1])
        self._lib.rn_rx_set_session(self._rx, ip, port, key, len(key), own_uuid, len(own_uuid))

    def hand_over(self, on: bool) -> None:
        """TRANSFERs come back from :meth:`poll` too, unwritten (authenticated groups: Python
        checks each frame's proof, then calls :meth:`write`)."""
        self._require_open()
        self._lib.rn_rx_hand_over(self._rx, 1 if on else 0)

    def poll(self, fd: int, timeout_ms: int) -> bytes | None:
        """Receive for up to ``timeout_ms``; a non-TRANSFER datagram for the caller, or None.

        None also after a frame was handed to the observer, so the caller's keep-alive
        checks run between frames. A socket error raises OSError.
        """
        self._require_open()
        out, out_len = self._out, self._out_len
        rc = self._lib.rn_rx_poll(self._rx, fd, timeout_ms, out, len(out), out_len)
        if rc == self._lib.RN_RX_OTHER:
            return bytes(self._ffi.buffer(out, out_len[0]))
        if rc == self._lib.RN_RX_PUBLISHED:
            self._notify()
        elif rc < 0:
            raise OSError(-rc, f"receive failed: {-rc}")
        return None

    def counters(self) -> Any:
        """A snapshot of the C counters (``rn_rx_counters``)."""
        self._lib.rn_rx_get_counters(self._rx, self._counters)
        return self._counters

    def drop_counts(self) -> Counter:
        """The C path's drops under the client's reason names (non-zero only)."""
        c = self.counters()
        counts = {name: getattr(c, field) for field, name in DROP_COUNTERS.items()}
        return Counter({name: n for name, n in counts.items() if n})

    def _require_open(self) -> None:
        """Raise ShmError once the segment set is closed: rn_rx keeps its pointer."""
        self._store._handle  # noqa: B018 - the property raises

    def _notify(self) -> None:
        if self._on_frame is None:
            return
        channel = self._lib.rn_rx_last(self._rx, self._uuid_out, self._msec_out)
        uuid = self._ffi.string(self._uuid_out).decode("ascii")
        self._on_frame(uuid, int(channel), int(self._msec_out[0]), self._frame)


def limits() -> tuple[float, float, float]:
    """The C path's (rotation length min, max, position limit): checked against
    :mod:`rinions.net.client.channels` by the tests."""
    ffi, lib = _native.require("client")
    out = ffi.new("rn_rx_limits *")
    lib.rn_rx_get_limits(out)
    return float(out.rot_min), float(out.rot_max), float(out.pos_limit)


def malformed_count(drops: Counter) -> int:
    """How many of ``drops`` are malformed datagrams."""
    return sum(n for name, n in drops.items() if name.startswith("malformed:"))


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def _raw(uuid: bytes | str) -> bytes:
    return uuid.encode("latin-1") if isinstance(uuid, str) else uuid


def _array(ffi: Any, pointer: Any, dtype: Any, shape: tuple[int, ...]) -> np.ndarray:
    size = int(np.prod(shape)) * np.dtype(dtype).itemsize
    return np.frombuffer(ffi.buffer(pointer, size), dtype).reshape(shape)


__all__ = ["NativeRemoteChannels", "available", "limits", "malformed_count"]
