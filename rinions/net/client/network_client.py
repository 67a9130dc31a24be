"""The network client: join a relay group, stream our frames, write everyone's into SHM.

Two threads touch it. The capture loop calls :meth:`NetworkClient.send_frame`, which never
waits on the network: frames over the ``fps`` cap are dropped, the datagram is encoded
into a reusable buffer and handed to a non-blocking socket. A receive thread owns the
client-port socket (spec 5.1): it accepts only datagrams from the group's relay address
carrying our relay key (5.8), writes remote frames into their channels
(:mod:`rinions.net.client.channels`), sends ALIVE right after joining and every ``keepalive``
seconds with the original's rate request (5.6), and logs in again with backoff when the
relay goes silent or removes us (:mod:`rinions.net.client.session`). The session the sender
uses is one immutable object swapped atomically, so no lock is taken per frame.

Differences from the original, on purpose: keep-alive every 20 s instead of 3 minutes;
every datagram length-checked and only TRANSFER/TRANSFER_LOG/LOG decoded as joint data;
reordered or duplicated datagrams never move a channel backwards; a DELETE for our own
UUID (the relay forgot us) leaves the group and, unless ``rejoin_on_delete`` is off, joins
again instead of staying out.
"""

from __future__ import annotations

import logging
import socket
import struct
import sys
import threading
import time
from collections import Counter

import numpy as np

from rinions.errors import ProtocolError, RelayError
from rinions.formats import (
    HDR_OFF_COM,
    HDR_OFF_KEY,
    HDR_OFF_PORT,
    HDR_OFF_UUID,
    HEADER_HEAD_STRUCT,
    HEADER_SIZE,
    HEADER_TAIL_STRUCT,
    JOINT_COUNT,
    KEY_LENGTH,
    PRESENCE_MASK,
    UUID_LENGTH,
    Command,
    Flag,
)
from rinions.frame import PoseFrame
from rinions.net import codec as protocol
from rinions.net.client import channels_native as client_native
from rinions.net.client.channels import ChannelStore, FrameObserver, RemoteChannels
from rinions.net.client.config import ClientConfig
from rinions.net.client.pacing import Backoff, FrameRateCap
from rinions.net.client.session import Session, join
from rinions.net.client.stats import ClientStats, RateMeter, rate_request
from rinions.net.minute_clock import minute_clock, minute_elapsed

log = logging.getLogger(__name__)

__all__ = ["ENGINES", "ClientConfig", "ClientStats", "NetworkClient"]

#: Receive paths: "c" (csrc/net_rx.c, GIL-free) and "python" (the reference).
ENGINES = ("c", "python")

_RECV_BYTES = 65536
_SOCKET_BUFFER = 1 << 20
_TRANSFER = int(Command.TRANSFER)
_DELETE = int(Command.DELETE)
_REGIST = int(Command.REGIST)
_JOINT_DATA = (int(Command.TRANSFER_LOG), int(Command.LOG))
_POSITION = int(Flag.POSITION)
_PRESENCE = int(PRESENCE_MASK)
_ALL_BITS = 0xFFFF
_NO_POSITION = _ALL_BITS & ~_POSITION
_KEY_END = HDR_OFF_KEY + KEY_LENGTH
_UUID_END = HDR_OFF_UUID + UUID_LENGTH


def _block_with_timeout(sock: socket.socket, seconds: float) -> None:
    """Blocking receives that return after ``seconds`` (kernel SO_RCVTIMEO).

    One system call per datagram, unlike a Python-level timeout (poll, then receive).
    """
    sock.settimeout(None)
    if sys.platform == "win32":
        value = struct.pack("<L", max(1, int(seconds * 1000)))
    else:
        whole = int(seconds)
        value = struct.pack("ll", whole, int((seconds - whole) * 1_000_000))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, value)


class NetworkClient:
    """One membership of a relay group, for the lifetime of ``start()`` .. ``stop()``.

    ``shm`` is the writable :class:`rinions.shm.segments.SegmentSet` the viewer reads; the client
    owns its network slots and channels 1..21 (and, in ``"net"`` output mode, clears
    local slot 0 while joined). ``on_frame`` is called in the receive thread after each
    remote frame is published (tests and the end-to-end benchmark use it). ``engine``
    chooses the receive path; by default the C one when the core is built and ``shm`` is
    a real :class:`rinions.shm.segments.SegmentSet`.
    """

    def __init__(
        self,
        config: ClientConfig,
        shm: ChannelStore,
        *,
        on_frame: FrameObserver | None = None,
        engine: str | None = None,
    ) -> None:
        self.config = config
        self._shm = shm
        self._uuid_b = config.uuid.encode("ascii")
        self._own_key = self._uuid_b.lower()
        self._drops: Counter = Counter()
        if engine is None:
            engine = "c" if client_native.available(shm) else "python"
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, not {engine!r}")
        self.engine = engine
        self._native: client_native.NativeRemoteChannels | None = None
        if engine == "c":
            self._native = client_native.NativeRemoteChannels(shm, self._drops, on_frame=on_frame)
            self._channels: RemoteChannels | client_native.NativeRemoteChannels = self._native
        else:
            self._channels = RemoteChannels(shm, self._drops, on_frame=on_frame)
        self._native_seen = (0, 0)  # C counters (datagrams, bytes) already in self._in
        self._cap = FrameRateCap(config.fps)
        self._backoff = Backoff(config.backoff_initial, config.backoff_max)
        self._encoder = protocol.TransferEncoder()
        self._out = RateMeter()
        self._in = RateMeter()
        self._session: Session | None = None
        self._previous: Session | None = None
        self._state = "stopped"
        self._sock: socket.socket | None = None
        self._send_sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._recv_buf = bytearray(_RECV_BYTES)
        self._recv_view = memoryview(self._recv_buf)
        self._last_rx = 0.0
        self._last_alive = 0.0
        self._last_probe = 0.0
        self._alive_requested = False
        self._next_join_at = 0.0
        self._max_kbps = config.max_kbps
        self._rtt_ms: int | None = None
        self._joins = 0
        self._alives_sent = 0
        self._malformed = 0
        self._last_error: str | None = None
        self._silence = config.effective_silence_timeout
        self._tick = min(0.1, config.keepalive / 4, self._silence / 4)
        self._tick_ms = max(1, int(self._tick * 1000))
        mask = np.full(JOINT_COUNT, _ALL_BITS if config.send_positions == "all" else _NO_POSITION)
        mask[0] = _ALL_BITS
        self._send_mask = mask.astype(np.uint16)
        self._send_frame = PoseFrame()
        self._key_field = self._key_field_lower = b""

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Join the group (blocking, up to about twice ``reply_timeout``) and start receiving.

        Raises RelayRefused / RelayUnreachable with a message for the user, or RelayError
        when the client port cannot be bound.
        """
        if self._thread is not None:
            raise RelayError("network client already started")
        self._stopping.clear()
        self._sock = self._bind_receive_socket()
        self._send_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._send_sock.setblocking(False)
        self._channels.clear()
        self._state = "joining"
        try:
            session = self._join(None)
        except BaseException:
            self._close_sockets()
            self._state = "stopped"
            raise
        self._on_joined(session)
        self._thread = threading.Thread(target=self._receive_loop, name="rinions-net", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Leave: DELETE then LOGOUT, clear network slots and channels, close sockets."""
        thread, self._thread = self._thread, None
        self._stopping.set()
        if thread is not None:
            thread.join()
        session, self._session = self._session, None
        if session is not None and self._send_sock is not None:
            for message in (
                protocol.delete(session.key, self._uuid_b, session.nat_port),
                protocol.logout(session.key, self._uuid_b, session.nat_port),
            ):
                self._send_quietly(self._send_sock, message, session.data_addr)
        if self._state != "stopped":
            self._channels.clear()
            if self.config.output == "net":
                self._shm.set_local_uuid(self.config.uuid)  # spec 1.6: after leaving
        self._close_sockets()
        self._state = "stopped"

    def __enter__(self) -> NetworkClient:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- sending (capture thread) ------------------------------------------------------
    def send_frame(self, frame: PoseFrame) -> bool:
        """Send one frame as TRANSFER if joined and under the fps cap; never blocks.

        Rotations always, the root position always, other positions with
        ``send_positions="all"``. Returns whether the frame went out. Call from one thread.
        """
        session = self._session
        if session is None:
            self._drops["not_joined"] += 1
            return False
        now = time.monotonic()
        if not self._cap.allow(now):
            self._drops["fps_cap"] += 1
            return False
        out = self._send_frame
        flags = out.flags
        np.bitwise_and(frame.flags, self._send_mask, out=flags, casting="unsafe")
        if flags[0] & _PRESENCE:
            flags[0] |= _POSITION
        out.rotations = frame.rotations
        out.positions = frame.positions
        datagram = self._encoder.encode_into(
            session.key, self._uuid_b, session.nat_port, minute_clock(), out
        )
        sock = self._send_sock
        try:
            sock.sendto(datagram, session.data_addr)  # type: ignore[union-attr]
        except BlockingIOError:
            self._drops["send_buffer_full"] += 1
            return False
        except (OSError, AttributeError):  # closed under us by stop(), or no route
            self._drops["send_error"] += 1
            return False
        self._out.add(len(datagram), now)
        return True

    def set_max_kbps(self, kbps: int) -> None:
        """Change the incoming bandwidth limit; a new rate request goes out at once."""
        self._max_kbps = int(kbps)
        self._alive_requested = True

    # -- state ---------------------------------------------------------------------------
    @property
    def joined(self) -> bool:
        return self._session is not None

    @property
    def session(self) -> Session | None:
        return self._session

    def stats(self) -> ClientStats:
        """A snapshot for the status line (rates over about the last second)."""
        now = time.monotonic()
        out_pps, out_kbps = self._out.rates(now)
        in_pps, in_kbps = self._in.rates(now)
        drops, malformed = Counter(self._drops), self._malformed
        if self._native is not None:
            native = self._native.drop_counts()
            drops.update(native)
            malformed += client_native.malformed_count(native)
        return ClientStats(
            state=self._state,
            group=self.config.group,
            frames_out_per_s=out_pps,
            kbps_out=out_kbps,
            frames_in_per_s=in_pps,
            kbps_in=in_kbps,
            rtt_ms=self._rtt_ms,
            channels_in_use=self._channels.channels_in_use,
            own_channel=self._channels.channel_of(self._uuid_b),
            rate_request=rate_request(self._max_kbps, self._in.kbpf),
            frames_sent=self._out.total_packets,
            datagrams_received=self._in.total_packets,
            joins=self._joins,
            alives_sent=self._alives_sent,
            malformed=malformed,
            drops=dict(drops),
            last_error=self._last_error,
        )

    # -- receive thread ----------------------------------------------------------------
    def _receive_loop(self) -> None:
        sock = self._sock
        assert sock is not None
        receive = self._receive_native if self._native is not None else self._receive_python
        self._prepare_socket(sock)
        while not self._stopping.is_set():
            session = self._session
            now = time.monotonic()
            if session is None:
                self._rejoin_when_due(now)
                self._prepare_socket(sock)  # join() used Python timeouts
                continue
            self._keep_alive(session, now)
            if self._session is not session:
                continue
            try:
                receive(session, sock)  # returns after a datagram or after the tick
            except (BlockingIOError, TimeoutError, InterruptedError):
                continue
            except ConnectionRefusedError:  # ICMP after an ALIVE to a port that closed
                continue
            except OSError as exc:
                if not self._stopping.is_set():
                    log.warning("receive failed: %s", exc)
                    self._stopping.wait(self._tick)

    def _prepare_socket(self, sock: socket.socket) -> None:
        if self._native is not None:
            sock.setblocking(False)  # rn_rx_poll waits itself, without the GIL
        else:
            _block_with_timeout(sock, self._tick)

    def _receive_python(self, session: Session, sock: socket.socket) -> None:
        """One datagram (or the tick) through the Python reference path."""
        n, source = sock.recvfrom_into(self._recv_buf)  # one syscall; returns after the tick
        if source != session.data_addr:
            self._drops["foreign_address"] += 1
            return
        try:
            self._handle(session, self._recv_view[:n], time.monotonic())
        except Exception:  # a bug or a closed SHM set must not end reception
            self._count_internal_error()

    def _receive_native(self, session: Session, sock: socket.socket) -> None:
        """Up to one tick in C: TRANSFERs are published there; other commands come back."""
        native = self._native
        assert native is not None
        try:
            data = native.poll(sock.fileno(), self._tick_ms)
            now = time.monotonic()
            self._absorb_native_counters(native, now)
            if data is not None:
                self._dispatch(memoryview(data), now)
        except OSError:
            raise
        except Exception:  # an observer's bug or a closed SHM set must not end reception
            self._count_internal_error()

    def _absorb_native_counters(
        self, native: client_native.NativeRemoteChannels, now: float
    ) -> None:
        """Fold what the C path received since the last look into the rate meter."""
        counters = native.counters()
        packets, nbytes = self._native_seen
        if counters.datagrams != packets:
            self._in.add(counters.bytes - nbytes, now, packets=counters.datagrams - packets)
            self._native_seen = (counters.datagrams, counters.bytes)
            self._last_rx = now
        if counters.rtt_ms >= 0:
            self._rtt_ms = int(counters.rtt_ms)

    def _count_internal_error(self) -> None:
        self._drops["internal_error"] += 1
        log.exception("network client: error while handling a datagram")

    def _handle(self, session: Session, data: memoryview, now: float) -> None:
        """One datagram from the relay's address (Python path): key, then the command."""
        size = len(data)
        if size < HEADER_SIZE:
            self._count_malformed("runt")
            return
        key = data[HDR_OFF_KEY:_KEY_END]
        if key != self._key_field and bytes(key).lower() != self._key_field_lower:
            self._drops["wrong_key"] += 1
            return
        self._last_rx = now
        self._in.add(size, now)
        self._dispatch(data, now)

    def _dispatch(self, data: memoryview, now: float) -> None:
        """A datagram with our key. TRANSFER (nearly all traffic) reads its few header
        fields in place, with the formats' offsets, as the relay does; everything else goes
        through the codec."""
        command = data[HDR_OFF_COM]
        try:
            if command == _TRANSFER:
                uuid = bytes(data[HDR_OFF_UUID:_UUID_END]).split(b"\0", 1)[0]
                msec = HEADER_HEAD_STRUCT.unpack_from(data)[2]
                num = HEADER_TAIL_STRUCT.unpack_from(data, HDR_OFF_PORT)[1]
                joints = protocol.decode_joints(data, num)
            else:
                header = protocol.decode_header(data)
                uuid, msec = header.uuid, header.msec
                if command in _JOINT_DATA:
                    _, joints, _ = protocol.decode_packet(data)
                elif command == _DELETE:
                    self._on_delete(uuid, now)
                    return
                elif command == _REGIST:
                    return  # late answer to a retransmitted REGIST
                else:
                    self._drops["unexpected_command"] += 1
                    return
        except ProtocolError as exc:
            self._count_malformed(exc.reason)
            return
        if joints is None or len(joints) == 0:
            self._drops["empty"] += 1
            return
        if uuid.lower() == self._own_key:
            self._rtt_ms = minute_elapsed(msec)
        self._channels.write(uuid, msec, joints, now)

    def _count_malformed(self, reason: str) -> None:
        self._malformed += 1
        self._drops[f"malformed:{reason}"] += 1

    def _on_delete(self, uuid: bytes, now: float) -> None:
        channel = self._channels.delete(uuid)
        if uuid.lower() != self._own_key:
            log.debug("DELETE for %r cleared channel %s", uuid, channel)
            return
        if self.config.rejoin_on_delete:
            log.warning(
                "relay removed us (%s) from group %r; leaving it and joining again",
                self.config.uuid,
                self.config.group,
            )
            self._lose_session("removed by the relay (DELETE for our UUID)", now)
        else:
            log.warning("relay removed us from group %r; leaving the network", self.config.group)
            self._session = None
            self._channels.clear()
            self._state = "left"
            self._stopping.set()

    def _keep_alive(self, session: Session, now: float) -> None:
        if self._alive_requested or now - self._last_alive >= self.config.keepalive:
            self._alive_requested = False
            self._send_alive(session, now)
        quiet = now - max(self._last_rx, session.joined_at)
        if quiet > self._silence / 3 and now - self._last_probe > self._silence / 3:
            # nothing heard (a watcher has no echo of its own): REGIST again, which a live
            # relay answers (REGIST_ALRDY), so only a dead relay stays silent
            self._last_probe = now
            self._send_quietly(self._sock, protocol.regist(session.key, self._uuid_b),
                               session.data_addr)  # fmt: skip
        if quiet > self._silence:
            log.warning(
                "relay %s silent for %.1f s; joining again", session.data_addr, self._silence
            )
            self._lose_session(f"relay silent for {self._silence:g} s", now)

    def _send_alive(self, session: Session, now: float) -> None:
        fps = rate_request(self._max_kbps, self._in.kbpf)
        message = protocol.alive(session.key, self._uuid_b, session.nat_port, fps)
        if self._sock is not None and self._send_quietly(self._sock, message, session.data_addr):
            self._alives_sent += 1
        self._last_alive = now

    def _lose_session(self, reason: str, now: float) -> None:
        self._session = None
        self._state = "rejoining"
        self._last_error = reason
        self._next_join_at = now

    def _rejoin_when_due(self, now: float) -> None:
        wait = self._next_join_at - now
        if wait > 0:
            self._stopping.wait(min(wait, self._tick))
            return
        try:
            session = self._join(self._previous)
        except RelayError as exc:
            if self._stopping.is_set():
                return
            delay = self._backoff.next_delay()
            self._last_error = str(exc)
            self._next_join_at = time.monotonic() + delay
            log.warning("%s; next attempt in %.1f s", exc, delay)
            return
        log.info("joined group %r again at %s", self.config.group, session.data_addr)
        self._on_joined(session)

    # -- helpers -------------------------------------------------------------------------
    def _join(self, previous: Session | None) -> Session:
        cfg = self.config
        assert self._sock is not None
        return join(
            self._sock,
            cfg.host,
            cfg.port,
            cfg.group,
            cfg.uuid,
            reply_timeout=cfg.reply_timeout,
            regist_wait=cfg.regist_wait,
            previous=previous,
            cancel=self._stopping,
        )

    def _on_joined(self, session: Session) -> None:
        self._joins += 1
        self._backoff.reset()
        self._previous = session
        self._key_field = session.key.ljust(KEY_LENGTH, b"\0")
        self._key_field_lower = self._key_field.lower()
        self._last_rx = session.joined_at
        if self._native is not None:
            self._native.set_session(session.data_addr, session.key, self._uuid_b)
        if self.config.output == "net":
            self._shm.set_local_uuid(None)  # spec 1.6: we see ourselves through the echo
        self._last_error = None
        self._state = "joined"
        self._session = session
        self._send_alive(session, time.monotonic())

    def _bind_receive_socket(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _SOCKET_BUFFER)
            sock.bind(("0.0.0.0", self.config.client_port))
        except OSError as exc:
            sock.close()
            raise RelayError(
                f"cannot bind client port {self.config.client_port}: {exc} "
                "(another client running? use client port 0 for any free port)"
            ) from exc
        return sock

    @staticmethod
    def _send_quietly(sock: socket.socket, message: bytes, to: tuple[str, int]) -> bool:
        try:
            sock.sendto(message, to)
        except OSError as exc:
            log.debug("sending to %s failed: %s", to, exc)
            return False
        return True

    def _close_sockets(self) -> None:
        for sock in (self._sock, self._send_sock):
            if sock is not None:
                sock.close()
        self._sock = self._send_sock = None
