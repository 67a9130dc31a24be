"""The C engine of :mod:`rinions.net.codec`: the only Python caller of ``csrc/net/wire_codec.c``.

It offers the names of the Python reference :mod:`rinions.net.codec_joints`
(:func:`decode_joints`, :func:`decode_joint_part`, :class:`JointEncoder`) with the same
results and the same ``ProtocolError`` reasons. The wire's numbers are written twice, in
``rinions/formats.py`` and in the private C header ``csrc/net/_wire.h``: before first use
:func:`check_constants` compares them with what the compiled library reports, and a library
that disagrees is refused (:class:`~rinions.errors.NativeUnavailable`), never half used.
(The client's C receive path calls the C decoder inside C; Python-side, this is the seam.)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rinions import _native, formats
from rinions.errors import NativeUnavailable, ProtocolError
from rinions.formats import HEADER_SIZE, JOINT_COUNT, Command, Flag
from rinions.frame import PoseFrame
from rinions.net import codec_joints
from rinions.net.codec_header import BytesLike
from rinions.net.codec_joints import (
    MIN_JOINT_RECORD,
    MODE_KEEP,
    RESERVED_FIRST,
    DecodedJoints,
    joint_part_length,
    joints_length,
)

__all__ = ["JointEncoder", "check_constants", "decode_joint_part", "decode_joints", "expected"]

_U16 = np.dtype(np.uint16)
_F64 = np.dtype(np.float64)
_BYTES_C = "unsigned char[]"


def expected() -> dict[str, int]:
    """The value every ``_wire.h`` constant must have, from :mod:`rinions.formats`."""
    table = {
        "RN_WIRE_HEADER_SIZE": formats.HEADER_SIZE,
        "RN_WIRE_KEY_LENGTH": formats.KEY_LENGTH,
        "RN_WIRE_UUID_LENGTH": formats.UUID_LENGTH,
        "RN_WIRE_OFF_COM": formats.HDR_OFF_COM,
        "RN_WIRE_OFF_REPLY": formats.HDR_OFF_REPLY,
        "RN_WIRE_OFF_MSEC": formats.HDR_OFF_MSEC,
        "RN_WIRE_OFF_KEY": formats.HDR_OFF_KEY,
        "RN_WIRE_OFF_UUID": formats.HDR_OFF_UUID,
        "RN_WIRE_OFF_PORT": formats.HDR_OFF_PORT,
        "RN_WIRE_OFF_NUM": formats.HDR_OFF_NUM,
        "RN_WIRE_OFF_TSZ": formats.HDR_OFF_TSZ,
        "RN_WIRE_JOINT_COUNT": formats.JOINT_COUNT,
        "RN_WIRE_POSITION": int(Flag.POSITION),
        "RN_WIRE_ROTATION": int(Flag.ROTATION),
        "RN_WIRE_RECORD_HEAD": formats.JOINT_HEAD_STRUCT.size,
        "RN_WIRE_POS_BYTES": formats.JOINT_POSITION_STRUCT.size,
        "RN_WIRE_ROT_BYTES": formats.JOINT_ROTATION_STRUCT.size,
        "RN_WIRE_MAX_RECORD": formats.RESERVED_RECORD_SIZE,
        "RN_WIRE_MINUTE": formats.MINUTE_CLOCK_MODULO,
    }
    table.update({f"RN_WIRE_CMD_{c.name}": int(c) for c in Command})
    return table


def reported(ffi: Any, lib: Any) -> dict[str, int]:
    """The constants as the compiled library has them (``rn_wire_constants``)."""
    table = lib.rn_wire_constants()
    found: dict[str, int] = {}
    i = 0
    while table[i].name != ffi.NULL:
        found[ffi.string(table[i].name).decode("ascii")] = int(table[i].value)
        i += 1
    return found


def check_constants(ffi: Any, lib: Any) -> list[str]:
    """Every disagreement between rinions/formats.py and the library, one line each."""
    want, have = expected(), reported(ffi, lib)
    faults = [
        f"{name}: formats.py says {value}, the C library {have[name]}"
        for name, value in want.items()
        if name in have and have[name] != value
    ]
    faults += [f"{name}: missing from the C library" for name in want if name not in have]
    faults += [f"{name}: unknown to rinions/formats.py" for name in have if name not in want]
    return faults


_checked: Any = None  #: the library whose constants were checked


def require() -> tuple[Any, Any]:
    """(ffi, lib) of the wire codec, its constants checked once per library; else
    NativeUnavailable. Asked of rinions._native on every call, so nothing here outlives it."""
    global _checked
    ffi, lib = _native.require("codec")
    if _checked is not lib:
        faults = check_constants(ffi, lib)
        if faults:
            raise NativeUnavailable(
                "the C wire codec was built from other wire constants than rinions/formats.py "
                f"({'; '.join(faults)}): rebuild it with 'pip install .'"
            )
        _checked = lib
    return ffi, lib


def _reasons(lib: Any) -> dict[int, tuple[str, str]]:
    """C error codes (wire_codec.h) -> ProtocolError reasons; the others are caller faults."""
    return {
        lib.RN_WIRE_E_NUM_TOO_LARGE: ("num_too_large", "the records cannot fit in the datagram"),
        lib.RN_WIRE_E_RECORD_PAST_END: ("record_past_end", "a joint record runs past the end"),
        lib.RN_WIRE_E_BAD_MODE: ("bad_mode", "a joint record's mode word is not a joint mode"),
        lib.RN_WIRE_E_BAD_JOINT: ("bad_joint", "a joint number is outside 0..33"),
        lib.RN_WIRE_E_NON_FINITE: ("non_finite", "a position or rotation is NaN or infinite"),
        lib.RN_WIRE_E_RUNT: ("runt", "datagram shorter than the header"),
    }


def decode_joints(data: BytesLike, num: int) -> DecodedJoints:
    """:func:`rinions.net.codec_joints.decode_joints` in C."""
    joints_length(data, num)
    return _decode(data, num, num)


def decode_joint_part(data: BytesLike, end: int) -> DecodedJoints:
    """:func:`rinions.net.codec_joints.decode_joint_part` in C."""
    length = joint_part_length(end)
    part = data if end == len(data) else memoryview(data)[:end]
    return _decode(part, -1, length // MIN_JOINT_RECORD)


def _decode(data: BytesLike, num: int, cap: int) -> DecodedJoints:
    """The C decoder (``num`` < 0: records fill ``data[64:]`` exactly, at most ``cap``)."""
    ffi, lib = require()
    ints = np.empty(2 * cap, _U16)
    floats = np.empty(7 * cap)
    pi = ffi.from_buffer("uint16_t[]", ints)
    pf = ffi.from_buffer("double[]", floats)
    n = lib.rn_wire_decode_joints(
        ffi.from_buffer(_BYTES_C, data), len(data), num, cap, pi, pi + cap, pf, pf + 3 * cap
    )
    if n < 0:
        fault = _reasons(lib).get(n)
        if fault is None:
            raise RuntimeError(f"rn_wire_decode_joints failed with code {n}")
        raise ProtocolError(*fault)
    if n == cap:  # TRANSFER: always all of them
        return DecodedJoints(
            ints[:n], ints[n:], floats[: 3 * n].reshape(n, 3), floats[3 * n :].reshape(n, 4)
        )
    return DecodedJoints(
        ints[:n],
        ints[cap : cap + n],
        floats[: 3 * cap].reshape(cap, 3)[:n],
        floats[3 * cap :].reshape(cap, 4)[:n],
    )


def _pointer(ffi: Any, arr: object, dtype: np.dtype, shape: tuple[int, ...], ctype: str) -> Any:
    """cffi pointer to ``arr`` when it is a C-contiguous ndarray of exactly dtype/shape,
    else None (the numpy reference then takes it, which broadcasts/casts as before)."""
    if (
        type(arr) is not np.ndarray
        or arr.dtype != dtype
        or arr.shape != shape
        or not arr.flags.c_contiguous
    ):
        return None
    return ffi.from_buffer(ctype, arr)


class JointEncoder:
    """:class:`rinions.net.codec_joints.JointEncoder` in C: records straight into the buffer.

    Frames whose arrays are not exactly (34,) uint16 / (34, 3) and (34, 4) float64,
    C-contiguous, go through the numpy reference (same bytes).
    """

    def __init__(self, buffer: bytearray) -> None:
        ffi, lib = require()
        self._ffi, self._lib = ffi, lib
        self._out = ffi.from_buffer(_BYTES_C, buffer) + HEADER_SIZE
        self._space = len(buffer) - HEADER_SIZE
        self._count = ffi.new("int *")
        self._fallback = codec_joints.JointEncoder(buffer)
        self._arrays: list[object] = [None, None, None]  #: last frame arrays seen
        self._pointers: list[Any] = [None, None, None]  #: and their cffi pointers

    def encode(self, frame: PoseFrame, reserved: bool) -> tuple[int, int]:
        """(joint bytes, record count) of ``frame``; ``reserved`` forces joints 30..33."""
        ffi, arrays, pointers = self._ffi, self._arrays, self._pointers
        flags, positions, rotations = frame.flags, frame.positions, frame.rotations
        # The pointers of the arrays seen last are kept: callers reuse their frame buffers.
        # (A pointer keeps its array alive and unresizable, so it never dangles.)
        if flags is not arrays[0]:
            pointers[0] = _pointer(ffi, flags, _U16, (JOINT_COUNT,), "uint16_t[]")
            arrays[0] = flags
        if positions is not arrays[1]:
            pointers[1] = _pointer(ffi, positions, _F64, (JOINT_COUNT, 3), "double[]")
            arrays[1] = positions
        if rotations is not arrays[2]:
            pointers[2] = _pointer(ffi, rotations, _F64, (JOINT_COUNT, 4), "double[]")
            arrays[2] = rotations
        p_flags, p_positions, p_rotations = pointers
        if p_flags is None or p_positions is None or p_rotations is None:
            return self._fallback.encode(frame, reserved)
        count = self._count
        size = self._lib.rn_wire_encode_joints(
            p_flags, p_positions, p_rotations, JOINT_COUNT, MODE_KEEP,
            RESERVED_FIRST if reserved else JOINT_COUNT, self._out, self._space, count,
        )  # fmt: skip
        if size < 0:
            raise RuntimeError(f"rn_wire_encode_joints failed with code {size}")
        return size, count[0]
