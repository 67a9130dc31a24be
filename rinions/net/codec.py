"""The one UDP codec of the animation relay protocol, shared by the relay and the client.

Facts: ``RINIONS_SPEC.md`` section 5 and Appendix A; every number comes from
``rinions.formats``. The rules live in this module and its parts: the header and control
messages (:mod:`~rinions.net.codec_header`), joint records (:mod:`~rinions.net.codec_joints`,
the pure-Python reference) and log records (:mod:`~rinions.net.codec_log`). Only joint
records have a C engine, :mod:`rinions.net.codec_native`, with the same interface.

The engine is chosen once, at construction: ``Codec(engine="auto" | "c" | "python")`` (or
:func:`for_engine`), and whoever decodes or encodes (the client, the relay's Python path,
:class:`TransferEncoder`) is handed that object. ``"python"`` runs no C at all. The
module-level functions use :data:`default`, the ``"auto"`` codec.

Decoding is strict: every way a datagram can be wrong raises
:class:`~rinions.errors.ProtocolError` with a short, countable ``reason`` (see
:data:`REASONS`), never another exception and never an out-of-range write.
"""

from __future__ import annotations

import struct
import threading

from rinions._native import ENGINES, choose_engine
from rinions.errors import ProtocolError
from rinions.formats import HEADER_SIZE, JOINT_COUNT, KEY_LENGTH, RESERVED_RECORD_SIZE, UUID_LENGTH
from rinions.formats import Command as _Command
from rinions.frame import PoseFrame
from rinions.net import codec_joints, codec_native
from rinions.net.codec_header import (
    HEADER,
    REASONS,
    BytesLike,
    Header,
    alive,
    as_field,
    decode_header,
    delete,
    encode_header,
    login,
    logout,
    pack_header,
    patch_reply,
    regist,
    reply,
    server_delete,
)
from rinions.net.codec_joints import RESERVED_JOINTS, DecodedJoints
from rinions.net.codec_log import (
    LogRecords,
    append_ipaddr,
    decode_log_records,
    encode_log_records,
)

__all__ = [
    "ENGINES",
    "REASONS",
    "RESERVED_JOINTS",
    "Codec",
    "DecodedJoints",
    "Header",
    "LogRecords",
    "TransferEncoder",
    "alive",
    "append_ipaddr",
    "decode_header",
    "decode_joints",
    "decode_log_records",
    "decode_packet",
    "default",
    "delete",
    "encode_header",
    "encode_log_records",
    "encode_transfer",
    "for_engine",
    "login",
    "logout",
    "patch_reply",
    "regist",
    "reply",
    "server_delete",
]

_ALIVE = int(_Command.ALIVE)
_TRANSFER = int(_Command.TRANSFER)
_JOINT_PART_COMMANDS = (int(_Command.TRANSFER_LOG), int(_Command.LOG))
_LOG_ONLY_COMMANDS = (int(_Command.LOG_START), int(_Command.LOG_STOP))
_IMMUTABLE = (bytes, str)


class Codec:
    """The codec with one engine for joint records: ``"c"`` or ``"python"`` after ``"auto"``.

    Offers every function of this module (the engine-free ones as they are), so that code
    handed a codec uses it like the module.
    """

    # the header, control messages and log records have one implementation
    Header = Header
    LogRecords = LogRecords
    DecodedJoints = DecodedJoints
    REASONS = REASONS
    RESERVED_JOINTS = RESERVED_JOINTS
    decode_header = staticmethod(decode_header)
    encode_header = staticmethod(encode_header)
    login = staticmethod(login)
    regist = staticmethod(regist)
    alive = staticmethod(alive)
    delete = staticmethod(delete)
    logout = staticmethod(logout)
    server_delete = staticmethod(server_delete)
    reply = staticmethod(reply)
    patch_reply = staticmethod(patch_reply)
    encode_log_records = staticmethod(encode_log_records)
    decode_log_records = staticmethod(decode_log_records)
    append_ipaddr = staticmethod(append_ipaddr)

    def __init__(self, engine: str = "auto") -> None:
        self.engine = choose_engine(engine, "codec")
        self._joints = codec_joints if self.engine == "python" else codec_native
        if self.engine == "c":
            codec_native.require()  # the constants are checked before the first datagram
        #: ``decode_joints(data, num)``: ``num`` joint records after the 64-byte header of
        #: ``data`` (trailing bytes allowed); the engine's own function, no extra call.
        self.decode_joints = self._joints.decode_joints
        self._local = threading.local()

    def __repr__(self) -> str:
        return f"Codec(engine={self.engine!r})"

    def decode_packet(
        self, data: BytesLike
    ) -> tuple[Header, DecodedJoints | None, LogRecords | None]:
        """Header plus joint and log records, by command.

        TRANSFER: ``num`` joint records. TRANSFER_LOG / LOG: the joint records fill
        ``data[64:tsz]`` and the remaining ``num`` records after them are log records; a
        TRANSFER_LOG forwarded by the relay (cut to ``tsz``) decodes with no log records.
        LOG_START / LOG_STOP: ``num`` log records. Other commands: header only.
        """
        h = decode_header(data)
        if h.command == _TRANSFER:
            return h, self._joints.decode_joints(data, h.num), None
        if h.command in _JOINT_PART_COMMANDS:
            if not HEADER_SIZE <= h.tsz <= len(data):
                raise ProtocolError("bad_tsz", f"tsz {h.tsz} outside 64..{len(data)}")
            joints = self._joints.decode_joint_part(data, h.tsz)
            rest = h.num - len(joints)
            if rest < 0:
                raise ProtocolError("num_too_large", "num is smaller than the joint records")
            if h.tsz == len(data):
                return h, joints, None
            return h, joints, decode_log_records(data, h.tsz, rest)
        if h.command in _LOG_ONLY_COMMANDS:
            return h, None, decode_log_records(data, HEADER_SIZE, h.num)
        return h, None, None

    def encoder(self) -> TransferEncoder:
        """A new :class:`TransferEncoder` of this engine (one per sending thread)."""
        return TransferEncoder(self)

    def TransferEncoder(self) -> TransferEncoder:
        """Like the module's ``TransferEncoder()``, with this codec."""
        return TransferEncoder(self)

    def encode_transfer(
        self,
        key: str | bytes,
        uuid: str | bytes,
        nat_port: int,
        msec: int,
        frame: PoseFrame,
        *,
        reserved: bool = False,
        command: int = _Command.TRANSFER,
        log: LogRecords | None = None,
    ) -> bytes:
        """A TRANSFER datagram: one record per joint whose flags carry POSITION/ROTATION.

        ``reserved`` adds the 4 reserved 32-byte records (joints 30..33, both position and
        rotation) as the original always sends. ``num`` counts all records, ``tsz`` is
        header plus joint bytes, ``msec`` goes out in network order. With ``log``
        (TRANSFER_LOG / LOG) the log records follow the joint records.
        """
        encoder = getattr(self._local, "encoder", None)
        if encoder is None:
            encoder = self._local.encoder = TransferEncoder(self)
        return bytes(
            encoder.encode_into(
                key, uuid, nat_port, msec, frame, reserved=reserved, command=command, log=log
            )
        )

    def _joint_encoder(self, buffer: bytearray) -> codec_joints.JointEncoder:
        return self._joints.JointEncoder(buffer)


class TransferEncoder:
    """Builds TRANSFER / TRANSFER_LOG / LOG datagrams into one reusable buffer.

    The joint records come from the codec's engine (``codec``, default :data:`default`),
    the header is packed here; the 30 fps hot path of the client.
    """

    def __init__(self, codec: Codec | None = None) -> None:
        self.codec = default if codec is None else codec
        self._buffer = bytearray(HEADER_SIZE + JOINT_COUNT * RESERVED_RECORD_SIZE)
        self._joints = self.codec._joint_encoder(self._buffer)
        self._names: tuple[object, object, bytes, bytes] | None = None

    def encode_into(
        self,
        key: str | bytes,
        uuid: str | bytes,
        nat_port: int,
        msec: int,
        frame: PoseFrame,
        *,
        reserved: bool = False,
        command: int = _Command.TRANSFER,
        log: LogRecords | None = None,
    ) -> memoryview:
        """Encode into the internal buffer; the view is valid until the next call."""
        joint_bytes, num = self._joints.encode(frame, reserved)
        end = HEADER_SIZE + joint_bytes
        if log is not None:
            num += log.count
        names = self._names
        if names is None or names[0] is not key or names[1] is not uuid:
            names = (
                key, uuid, as_field(key, KEY_LENGTH, "key"), as_field(uuid, UUID_LENGTH, "uuid")
            )  # fmt: skip
            if type(key) in _IMMUTABLE and type(uuid) in _IMMUTABLE:  # a bytearray may change
                self._names = names
        if command == _ALIVE:  # not a joint datagram, but encode it as before
            pack_header(self._buffer, command, 0, msec, names[2], names[3], nat_port, num, end)
        else:
            try:
                HEADER.pack_into(
                    self._buffer, 0, command, 0, msec, names[2], names[3], nat_port, num, end
                )
            except struct.error as exc:
                raise ProtocolError("bad_field", f"header field out of range: {exc}") from exc
        view = memoryview(self._buffer)[:end]
        if log is None:
            return view
        return memoryview(view.tobytes() + encode_log_records(log))

    def encode(self, *args: object, **kwargs: object) -> bytes:
        """Like :meth:`encode_into` but returns an independent ``bytes``."""
        return bytes(self.encode_into(*args, **kwargs))  # type: ignore[arg-type]


_codecs: dict[str, Codec] = {}
_codecs_lock = threading.Lock()


def for_engine(engine: str = "auto") -> Codec:
    """The shared :class:`Codec` of ``engine`` ("auto", "c", "python"); made once each."""
    with _codecs_lock:
        if engine not in _codecs:
            name = choose_engine(engine, "codec")
            if name not in _codecs:
                _codecs[name] = Codec(name)
            _codecs[engine] = _codecs[name]
        return _codecs[engine]


#: The codec of the module-level functions: C when the core is built, else Python.
default: Codec = for_engine("auto")
decode_joints = default.decode_joints
decode_packet = default.decode_packet
encode_transfer = default.encode_transfer
