"""The network client: join a relay group, stream our frames, write everyone's into SHM.

Two threads touch it. The capture loop calls :meth:`NetworkClient.send_frame`, which never
waits on the network: frames over the ``fps`` cap are dropped, the datagram is encoded
into a reusable buffer and handed to a non-blocking socket. A receive thread
(:mod:`rinions.net.client.receive`) owns the client-port socket, writes remote frames into
their channels, keeps the membership alive and joins again when it is lost. The session the
sender uses is one immutable object swapped atomically, so no lock is taken per frame.

One engine for the whole client, chosen at construction (``"auto" | "c" | "python"``): the
receive path (:mod:`~rinions.net.client.channels_native` or
:mod:`~rinions.net.client.channels`) and the codec (:class:`rinions.net.codec.Codec`) of
the same engine, so ``engine="python"`` runs no C in the client (shared memory aside).

Differences from the original, on purpose: keep-alive every 20 s instead of 3 minutes;
every datagram length-checked and only TRANSFER/TRANSFER_LOG/LOG decoded as joint data;
reordered or duplicated datagrams never move a channel backwards; a DELETE for our own
UUID (the relay forgot us) leaves the group and, unless ``rejoin_on_delete`` is off, joins
again instead of staying out.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections import Counter

import numpy as np

from rinions._native import ENGINES, choose_engine
from rinions.errors import ConfigError, RelayError, RelayUnreachable
from rinions.formats import JOINT_COUNT, KEY_LENGTH, PRESENCE_MASK, Flag
from rinions.frame import PoseFrame
from rinions.net import codec as wire_codec
from rinions.net.client import channels_native as client_native
from rinions.net.client.channels import ChannelStore, FrameObserver, RemoteChannels
from rinions.net.client.config import ClientConfig
from rinions.net.client.group_auth import ClientAuth
from rinions.net.client.pacing import Backoff, FrameRateCap
from rinions.net.client.playout_publisher import PlayoutClock
from rinions.net.client.receive import ReceiveLoop
from rinions.net.client.relays import RelayRotation
from rinions.net.client.session import Session, join
from rinions.net.client.stats import ClientStats, RateMeter, rate_request
from rinions.net.client.status_file import StatusWriter, channel_record, status_path
from rinions.net.minute_clock import minute_clock

log = logging.getLogger(__name__)

__all__ = ["ENGINES", "ClientConfig", "ClientStats", "NetworkClient"]

_RECV_BYTES = 65536
_SOCKET_BUFFER = 1 << 20
_POSITION = int(Flag.POSITION)
_PRESENCE = int(PRESENCE_MASK)
_ALL_BITS = 0xFFFF
_NO_POSITION = _ALL_BITS & ~_POSITION


def client_engine(engine: str, shm: object) -> str:
    """Resolve ``"auto" | "c" | "python"`` for a client writing into ``shm``.

    The C receive path needs the built core and a real SegmentSet; ``"auto"`` falls back to
    Python for any other store, ``"c"`` refuses it.
    """
    name = choose_engine(engine, "client")
    if name == "c" and not client_native.available(shm):
        if engine == "c":
            raise ConfigError(
                "engine 'c' needs a rinions.shm SegmentSet to write into; "
                "use engine 'python' for another channel store"
            )
        return "python"
    return name


class NetworkClient(ReceiveLoop):
    """One membership of a relay group, for the lifetime of ``start()`` .. ``stop()``.

    ``shm`` is the writable :class:`rinions.shm.segments.SegmentSet` the viewer reads; the client
    owns its network slots and channels 1..21 (and, in ``"net"`` output mode, clears
    local slot 0 while joined). ``on_frame`` is called in the receive thread after each
    remote frame is published (tests and the end-to-end benchmark use it). ``engine``
    (``"auto" | "c" | "python"``) chooses the receive path and the codec together; "auto"
    is C when the core is built and ``shm`` is a real
    :class:`rinions.shm.segments.SegmentSet`.
    """

    def __init__(
        self,
        config: ClientConfig,
        shm: ChannelStore,
        *,
        on_frame: FrameObserver | None = None,
        engine: str = "auto",
    ) -> None:
        self.config = config
        self._shm = shm
        self._uuid_b = config.uuid.encode("ascii")
        self._own_key = self._uuid_b.lower()
        self._drops: Counter = Counter()
        self.engine = engine = client_engine(engine, shm)
        self._codec = wire_codec.for_engine(engine)
        self._native: client_native.NativeRemoteChannels | None = None
        self._auth = (
            None if config.group_secret is None else ClientAuth(config.group_secret, config.group)
        )
        prefix = getattr(shm, "prefix", None)
        self._status_file = (
            None
            if not isinstance(prefix, str)
            else StatusWriter(status_path(prefix), self.status_record)
        )
        # every engine measures (status) also under "off", where it never buffers
        rules = dict(on_frame=on_frame, playout=config.playout, release_after=config.release_after)
        self._playout_clock: PlayoutClock | None = None
        if engine == "c":
            self._native = client_native.NativeRemoteChannels(shm, self._drops, **rules)
            self._channels: RemoteChannels | client_native.NativeRemoteChannels = self._native
        else:
            self._channels = RemoteChannels(shm, self._drops, **rules)
            if config.playout != "off":  # the C engine's clock runs in rn_rx_poll
                self._playout_clock = PlayoutClock(self._channels)
        self._native_seen = (0, 0)  # C counters (datagrams, bytes) already in self._in
        self._cap = FrameRateCap(config.fps)
        self._backoff = Backoff(config.backoff_initial, config.backoff_max)
        self._relays = RelayRotation(config.relay_list)
        self._encoder = self._codec.encoder()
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
        self._last_echo = 0.0
        self._sent_at_echo = 0
        self._echoes_seen = 0
        self._last_expire = 0.0
        self._next_check = 0.0
        self._alive_requested = False
        self._next_join_at = 0.0
        self._max_kbps = config.max_kbps
        self._rtt_ms: int | None = None
        self._joins = 0
        self._alives_sent = 0
        self._malformed = 0
        self._last_error: str | None = None
        self._taken_since = 0.0
        self._deleted_at = float("-inf")
        self.failure: RelayError | None = None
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
            session = self._join_any()
        except BaseException:
            self._close_sockets()
            self._state = "stopped"
            raise
        self._on_joined(session)
        if self._playout_clock is not None:
            self._playout_clock.start()
        if self._status_file is not None:
            self._status_file.start()
        self._thread = threading.Thread(target=self._receive_loop, name="rinions-net", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Leave: DELETE then LOGOUT, clear network slots and channels, close sockets."""
        thread, self._thread = self._thread, None
        self._stopping.set()
        if thread is not None:
            thread.join()
        if self._status_file is not None:
            self._status_file.stop()
        if self._playout_clock is not None:
            self._playout_clock.stop()
        session, self._session = self._session, None
        leave_from = self._send_sock if self._auth is None else self._sock  # the bound one
        if session is not None and leave_from is not None:
            for message in (
                self._codec.delete(session.key, self._uuid_b, session.nat_port),
                self._codec.logout(session.key, self._uuid_b, session.nat_port),
            ):
                self._send_quietly(leave_from, self._control(message), session.data_addr)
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
        if self._auth is not None:  # sealed, and from the socket the relay bound us to
            datagram, sock = self._auth.seal(datagram), self._sock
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
            remotes=self.remote_figures(),
        )

    def remote_figures(self) -> tuple[dict, ...]:
        """Per remote channel (our own echo included): delay, jitter, loss, playout delay,
        latency histogram, as in the status file."""
        figures = self._channels.figures()
        return tuple(
            channel_record(ch, uuid, fig, buffering)
            for ch, (uuid, fig, buffering) in sorted(figures.items())
        )

    def status_record(self) -> dict:
        """What the status file holds (docs/guide.md, "Playing across the world")."""
        return {
            "uuid": self.config.uuid, "group": self.config.group, "state": self._state,
            "error": self._last_error,
            "playout": self.config.playout, "rtt_ms": self._rtt_ms,
            "channels": list(self.remote_figures()),
        }  # fmt: skip

    # -- helpers -------------------------------------------------------------------------
    def _join(self, previous: Session | None) -> Session:
        cfg = self.config
        assert self._sock is not None
        host, port = self._relays.current
        return join(
            self._sock,
            host,
            port,
            cfg.group,
            cfg.uuid,
            reply_timeout=cfg.reply_timeout,
            regist_wait=cfg.regist_wait,
            previous=previous,
            cancel=self._stopping,
            auth=self._auth,
        )

    def _join_any(self) -> Session:
        """Join the first relay that answers, in the order given."""
        while True:
            try:
                return self._join(None)
            except RelayUnreachable:
                if self._relays.failed():
                    raise

    def _on_joined(self, session: Session) -> None:
        self._joins += 1
        self._backoff.reset()
        self._relays.joined()
        self._previous = session
        self._key_field = session.key.ljust(KEY_LENGTH, b"\0")
        self._key_field_lower = self._key_field.lower()
        self._last_rx = session.joined_at
        if self._native is not None:
            self._native.set_session(session.data_addr, session.key, self._uuid_b)
            self._native.hand_over(self._auth is not None)  # frames checked in Python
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

    def _control(self, message: bytes) -> bytes:
        """A control message as this group sends it: signed in an authenticated group."""
        return message if self._auth is None else self._auth.control(message)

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
