"""The binary formats other programs read: shared-memory layout and UDP wire constants.

This is the one place the numbers are written on the Python side. In C, the public header
``csrc/shm_joint.h`` states the shared-memory numbers and the private ``csrc/net/_wire.h``
the UDP ones (for every C unit that reads datagrams). Both are compared with these values
as the compiled library reports them (``tests/test_formats.py``; for the wire,
:func:`rinions.net.codec_native.check_constants`, which also runs before the C codec is
first used). Facts: ``RINIONS_SPEC.md`` sections 1, 5 and Appendix A.

Shared-memory extension (ours, ignored by the patched viewer and every original reader):
bytes 4-7 of the ``mPelvis`` record of channel *n* hold a little-endian u32 sequence
counter (a seqlock) for the whole channel *n*: odd while a frame is being written, even
when it is whole. The original always leaves these bytes 0, the viewer never reads them.
Bytes 4-7 of every other record stay 0.
"""

from __future__ import annotations

import struct
from enum import IntEnum, IntFlag

# --------------------------------------------------------------------------------------
# Shared memory (spec section 1)
# --------------------------------------------------------------------------------------

#: The 34 joint segment names, indexed by SHM joint number (spec 1.1).
SEGMENT_NAMES: tuple[str, ...] = (
    "mPelvis", "mTorso", "mChest", "mNeck", "mHead", "mSkull", "mEyeLeft", "mEyeRight",
    "mBustLeft", "mBustRight", "mCollarLeft", "mShoulderLeft", "mElbowLeft", "mWristLeft",
    "mFingertipLeft", "mCollarRight", "mShoulderRight", "mElbowRight", "mWristRight",
    "mFingertipRight", "mHipLeft", "mKneeLeft", "mAnkleLeft", "mFootLeft", "mToeLeft",
    "mHipRight", "mKneeRight", "mAnkleRight", "mFootRight", "mToeRight",
    "L_Hand", "R_Hand", "Expression", "Avatar",
)  # fmt: skip
JOINT_COUNT = 34
INDEX_SEGMENT_NAME = "AnimationIndex"

#: SHM joint numbers by name, e.g. ``JOINT["mHead"] == 4``.
JOINT: dict[str, int] = {name: i for i, name in enumerate(SEGMENT_NAMES)}

CHANNEL_COUNT = 22  #: channels Rinions creates (0 local, 1..21 network)
VIEWER_CHANNEL_COUNT = 21  #: channels the patched viewer maps (0..20)
LOCAL_CHANNEL = 0
FIRST_NETWORK_CHANNEL = 1
LAST_NETWORK_CHANNEL = 21

RECORD_SIZE = 64  #: joint record: <HHHH7d
INDEX_RECORD_SIZE = 40  #: index record: 36s4x
UUID_LENGTH = 36

SEGMENT_SIZE = RECORD_SIZE * CHANNEL_COUNT  #: 1408
INDEX_SEGMENT_SIZE = INDEX_RECORD_SIZE * CHANNEL_COUNT  #: 880
VIEWER_SEGMENT_SIZE = RECORD_SIZE * VIEWER_CHANNEL_COUNT  #: 1344
VIEWER_INDEX_SEGMENT_SIZE = INDEX_RECORD_SIZE * VIEWER_CHANNEL_COUNT  #: 840

#: The joints the patched viewer reads (spec 1.7); all others it treats as "no segment".
VIEWER_JOINTS: tuple[str, ...] = (
    "mPelvis", "mTorso", "mChest", "mNeck", "mHead", "mCollarLeft", "mShoulderLeft",
    "mElbowLeft", "mWristLeft", "mCollarRight", "mShoulderRight", "mElbowRight",
    "mWristRight", "mHipLeft", "mKneeLeft", "mAnkleLeft", "mHipRight", "mKneeRight",
    "mAnkleRight",
)  # fmt: skip
VIEWER_JOINT_NUMBERS: tuple[int, ...] = tuple(JOINT[n] for n in VIEWER_JOINTS)

# Byte offsets inside a 64-byte joint record.
REC_OFF_FLAGS = 0  #: u16 mode/flags word
REC_OFF_NUMBER = 2  #: u16 joint number (network) / joint count (original channel 0)
REC_OFF_SEQ = 4  #: u32 seqlock counter (our extension, mPelvis record only)
REC_OFF_POSITION = 8  #: 3 x f64
REC_OFF_ROTATION = 32  #: 4 x f64 x, y, z, w

RECORD_STRUCT = struct.Struct("<HHHH7d")
INDEX_RECORD_STRUCT = struct.Struct("36s4x")

DEFAULT_UUID = "f9073e22-6148-ea6f-8906-8378bfe6d44b"
NULL_UUID = "00000000-0000-0000-0000-000000000000"

#: The joint count the original writes into the second u16 of channel-0 records.
ORIGINAL_COMMON_JOINT_COUNT = 37


class Flag(IntFlag):
    """The u16 mode/flags word of SHM records and network joint records (spec 1.4, 5.3)."""

    POSITION = 0x0001
    ROTATION = 0x0002
    ANGLE = 0x0004
    NAME = 0x0010
    IPADDR = 0x0040
    LAPTIME = 0x0080
    TRACKING = 0x0100
    PROFILE_UPPER = 0x1000
    AVATAR_TRAILER = 0x2000


PRESENCE_MASK = int(Flag.POSITION | Flag.ROTATION)
STATE_MASK = 0xFF00

# --------------------------------------------------------------------------------------
# UDP protocol (spec section 5, Appendix A)
# --------------------------------------------------------------------------------------

HEADER_SIZE = 64
#: The original relay reads datagrams into a 2048-byte buffer: larger ones are forwarded cut
#: to this size (C: RN_FANOUT_SLOT).
RELAY_DATAGRAM_MAX = 2048
KEY_FIELD_SIZE = 17  #: 16 characters + NUL
KEY_LENGTH = 16
UUID_FIELD_SIZE = 37  #: 36 characters + NUL

HDR_OFF_COM = 0
HDR_OFF_REPLY = 1
HDR_OFF_MSEC = 2  #: network order
HDR_OFF_KEY = 4
HDR_OFF_UUID = 21
HDR_OFF_PORT = 58  #: network order
HDR_OFF_NUM = 60  #: network order
HDR_OFF_TSZ = 62  #: network order, except ALIVE: host (little-endian) order

HEADER_HEAD_STRUCT = struct.Struct("!BBH")
HEADER_NAMES_STRUCT = struct.Struct("17s37s")
HEADER_TAIL_STRUCT = struct.Struct("!HHH")
ALIVE_TSZ_STRUCT = struct.Struct("<H")

JOINT_HEAD_STRUCT = struct.Struct("<HH")
JOINT_POSITION_STRUCT = struct.Struct("<3f")
JOINT_ROTATION_STRUCT = struct.Struct("<4f")
NAME_RECORD_STRUCT = struct.Struct("<HH16s")
LAPTIME_RECORD_STRUCT = struct.Struct("<HHI")
ANGLE_RECORD_STRUCT = struct.Struct("<HHf")

# Authenticated groups (our extension; docs/compatibility.md, "Authenticated groups"): a
# trailer at the very end of a datagram, after everything an original peer reads.
AUTH_MAGIC = b"RnA1"  #: first 4 bytes of every trailer (the 1 is the trailer version)
AUTH_KIND_LOGIN = 0x01  #: LOGIN: the group's Ed25519 verify key
AUTH_KIND_CONTROL = 0x02  #: REGIST / ALIVE / DELETE / LOGOUT: counter + Ed25519 signature
AUTH_KIND_FRAME = 0x03  #: TRANSFER: counter + BLAKE2b MAC
AUTH_VERIFY_KEY_SIZE = 32
AUTH_SIGNATURE_SIZE = 64
AUTH_MAC_SIZE = 16
AUTH_COUNTER_STRUCT = struct.Struct("!Q")  #: sender's counter: max(last + 1, unix time in us)
AUTH_LOGIN_TRAILER = len(AUTH_MAGIC) + 1 + AUTH_VERIFY_KEY_SIZE  #: 37 bytes
AUTH_CONTROL_TRAILER = len(AUTH_MAGIC) + 1 + AUTH_COUNTER_STRUCT.size + AUTH_SIGNATURE_SIZE  #: 77
AUTH_FRAME_TRAILER = len(AUTH_MAGIC) + 1 + AUTH_COUNTER_STRUCT.size + AUTH_MAC_SIZE  #: 29

NAME_RECORD_SIZE = 20
LAPTIME_RECORD_SIZE = 8
ANGLE_RECORD_SIZE = 8
RESERVED_RECORD_SIZE = 32  #: fingers L/R, expression, other: both position and rotation
MAX_USER_NAME = 15

DEFAULT_LOGIN_PORT = 8200
DEFAULT_DATA_PORT_MIN = 8201
DEFAULT_DATA_PORT_MAX = 8299
DEFAULT_CLIENT_PORT = 8100
DEFAULT_MAX_IDLE_TIME = 300  #: seconds
DEFAULT_MAX_KBPS = 300
DEFAULT_KBPF = 3
MINUTE_CLOCK_MODULO = 60000


class Command(IntEnum):
    """com[0] of the UDP header (spec 5.3)."""

    LOGIN = 0x01
    LOGOUT = 0x02
    REGIST = 0x03
    TRANSFER = 0x04
    DELETE = 0x05
    ALIVE = 0x06
    TRANSFER_LOG = 0x07
    LOG = 0x11
    LOG_START = 0x12
    LOG_STOP = 0x13


class Reply(IntEnum):
    """com[1] of the UDP header (spec 5.3); requests send 0."""

    ERROR = 0x00
    OK = 0x01
    NG = 0x02
    FORBIDDEN = 0x03
    REGIST_ALRDY = 0x10
    REGIST_DUPLI = 0x11
    TIMEOUT = 0xFF


def joint_record_size(mode: int) -> int:
    """Byte size of a network joint record with this mode word (16, 20, 32 or 4)."""
    size = JOINT_HEAD_STRUCT.size
    if mode & Flag.POSITION:
        size += JOINT_POSITION_STRUCT.size
    if mode & Flag.ROTATION:
        size += JOINT_ROTATION_STRUCT.size
    return size
