"""The network client's receive thread: datagrams in, keep-alive out, joining again.

Part of :class:`rinions.net.client.network_client.NetworkClient` (a mixin: it works on the
client's own state and is not used alone). The thread owns the client-port socket (spec
5.1): it accepts only datagrams from the group's relay address carrying our relay key
(5.8), writes remote frames into their channels (:mod:`rinions.net.client.channels`, or
in C by :mod:`rinions.net.client.channels_native`), sends ALIVE right after joining and
every ``keepalive`` seconds with the original's rate request (5.6), and logs in again with
backoff when the relay goes silent or removes us (:mod:`rinions.net.client.session`).
"""

from __future__ import annotations

import logging
import socket
import struct
import sys
import threading
import time
from collections import Counter
from typing import TYPE_CHECKING

from rinions.errors import ProtocolError, RelayError, RelayRefused, RelayUnreachable
from rinions.formats import (
    HDR_OFF_COM,
    HDR_OFF_KEY,
    HDR_OFF_PORT,
    HDR_OFF_UUID,
    HEADER_HEAD_STRUCT,
    HEADER_SIZE,
    HEADER_TAIL_STRUCT,
    KEY_LENGTH,
    UUID_LENGTH,
    Command,
    Reply,
)
from rinions.net.client.pacing import Backoff
from rinions.net.client.stats import RateMeter, rate_request
from rinions.net.minute_clock import minute_elapsed

if TYPE_CHECKING:
    from rinions.net.client.channels import RemoteChannels
    from rinions.net.client.channels_native import NativeRemoteChannels
    from rinions.net.client.config import ClientConfig
    from rinions.net.client.group_auth import ClientAuth
    from rinions.net.client.relays import RelayRotation
    from rinions.net.client.session import Session
    from rinions.net.codec import Codec

log = logging.getLogger("rinions.net.client.network_client")

_TRANSFER = int(Command.TRANSFER)
_DELETE = int(Command.DELETE)
_REGIST = int(Command.REGIST)
_JOINT_DATA = (int(Command.TRANSFER_LOG), int(Command.LOG))
_FRAMES = (_TRANSFER, *_JOINT_DATA)
PROBE_AFTER = 2.0  #: s of silence before a REGIST probe (a live relay answers it at once)
PROBE_TIMEOUT = 2.0  #: s without any answer after a probe: the relay is gone, join again
#: s of sending without our own echo coming back before a REGIST probe: in a plain group
#: anyone on our address can REGIST another UUID over our entry (the original's rule);
#: our REGIST from our socket takes it back
ECHO_AFTER = 2.0
ECHO_MIN_FRAMES = 10  #: ... and at least this many frames sent meanwhile
CHECK_EVERY = 0.02  #: s between the keep-alive, silence and expiry checks of the loop
TAKEN_FATAL_AFTER = 30.0  #: s our UUID stays taken before the run ends with that error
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


class ReceiveLoop:
    """The receive-thread half of the client; the attributes are the client's own."""

    config: ClientConfig
    _codec: Codec
    _channels: RemoteChannels | NativeRemoteChannels
    _native: NativeRemoteChannels | None
    _native_seen: tuple[int, int]
    _drops: Counter
    _in: RateMeter
    _out: RateMeter
    _backoff: Backoff
    _relays: RelayRotation
    _session: Session | None
    _previous: Session | None
    _state: str
    _sock: socket.socket | None
    _stopping: threading.Event
    _recv_buf: bytearray
    _recv_view: memoryview
    _last_rx: float
    _last_alive: float
    _last_probe: float
    _last_echo: float
    _sent_at_echo: int
    _echoes_seen: int
    _last_expire: float
    _next_check: float
    _alive_requested: bool
    _next_join_at: float
    _max_kbps: int
    _rtt_ms: int | None
    _alives_sent: int
    _malformed: int
    _last_error: str | None
    _silence: float
    _tick: float
    _tick_ms: int
    _uuid_b: bytes
    _own_key: bytes
    _key_field: bytes
    _key_field_lower: bytes
    _auth: ClientAuth | None
    _taken_since: float
    _deleted_at: float  #: when an unproven DELETE for our UUID came (monotonic)
    failure: RelayError | None  #: set when an error persists: the run ends with it

    def _control(self, message: bytes) -> bytes:
        raise NotImplementedError

    def _join(self, previous: Session | None) -> Session:
        raise NotImplementedError

    def _on_joined(self, session: Session) -> None:
        raise NotImplementedError

    @staticmethod
    def _send_quietly(sock: socket.socket, message: bytes, to: tuple[str, int]) -> bool:
        raise NotImplementedError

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
            if now >= self._next_check:  # not per datagram: 20 clients on two cores add up
                self._next_check = now + CHECK_EVERY
                if self._native is not None:
                    self._absorb_native_counters(self._native, now)
                self._keep_alive(session, now)
                if self._session is not session:
                    continue
                self._expire_quietly(now)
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

    def _expire_quietly(self, now: float) -> None:
        """Free the channels of senders gone silent (a closed SHM set must not end us);
        looked at once per tick, not per datagram."""
        if now - self._last_expire < self._tick:
            return
        self._last_expire = now
        try:
            self._channels.expire(now)
        except Exception:
            self._count_internal_error()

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
            if data is not None:
                self._absorb_native_counters(native, now)  # it counted this one
                self._dispatch(memoryview(data), now)
        except OSError:
            raise
        except Exception:  # an observer's bug or a closed SHM set must not end reception
            self._count_internal_error()

    def _absorb_native_counters(self, native: NativeRemoteChannels, now: float) -> None:
        """Fold what the C path received since the last look into the rate meter."""
        counters = native.counters()
        packets, nbytes = self._native_seen
        if counters.datagrams != packets:
            self._in.add(counters.bytes - nbytes, now, packets=counters.datagrams - packets)
            self._native_seen = (counters.datagrams, counters.bytes)
            self._last_rx = now
        if counters.rtt_ms >= 0:
            self._rtt_ms = int(counters.rtt_ms)
        if counters.own_echoes != self._echoes_seen:
            self._echoes_seen = int(counters.own_echoes)
            self._note_echo(now)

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
        auth = self._auth
        if auth is not None and command in _FRAMES and not auth.admit(data, self._drops):
            return  # an authenticated group: no proof of the secret, or a replay
        try:
            if command == _TRANSFER:
                uuid = bytes(data[HDR_OFF_UUID:_UUID_END]).split(b"\0", 1)[0]
                msec = HEADER_HEAD_STRUCT.unpack_from(data)[2]
                num = HEADER_TAIL_STRUCT.unpack_from(data, HDR_OFF_PORT)[1]
                joints = self._codec.decode_joints(data, num)
            else:
                header = self._codec.decode_header(data)
                uuid, msec = header.uuid, header.msec
                if command in _JOINT_DATA:
                    _, joints, _ = self._codec.decode_packet(data)
                elif command == _DELETE:
                    self._on_delete(uuid, now, proven=auth is not None and auth.proves(data))
                    return
                elif command == _REGIST:  # a probe's answer, or a retransmitted REGIST's
                    if header.reply in (Reply.OK, Reply.REGIST_ALRDY):  # data reach us after
                        self._alive_requested = True  # an ALIVE from here (or again)
                    elif header.reply == Reply.REGIST_DUPLI and (
                        now - self._deleted_at < 2.0 or self._out.rates(now)[0] > 0
                    ):  # after a DELETE, or no echo of what we send: our old entry or a
                        # squatter holds our UUID; join() tells which
                        self._lose_session("REGIST_DUPLI while not receiving", now)
                    return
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
            self._note_echo(now)
        self._channels.write(uuid, msec, joints, now)

    def _note_echo(self, now: float) -> None:
        self._last_echo = now
        self._sent_at_echo = self._out.total_packets

    def _echo_missing(self, session: Session, now: float) -> bool:
        """We keep sending, and our own frames stopped coming back: our registration is
        gone or was replaced (a REGIST from our address in a plain group)."""
        return (
            now - max(self._last_echo, session.joined_at) > ECHO_AFTER
            and self._out.total_packets - self._sent_at_echo >= ECHO_MIN_FRAMES
            and now - self._last_probe > ECHO_AFTER
        )

    def _count_malformed(self, reason: str) -> None:
        self._malformed += 1
        self._drops[f"malformed:{reason}"] += 1

    def _on_delete(self, uuid: bytes, now: float, *, proven: bool = False) -> None:
        """A DELETE clears that UUID's channel. For our own UUID only a proven one (signed
        by a member of our authenticated group) leaves the group (and joins again, with
        ``rejoin_on_delete``); an unproven one (the relay's expiry DELETE, or anyone's
        forgery) means REGIST again at once, keeping the session: a relay that still has us
        answers REGIST_ALRDY, one that forgot us OK (and an ALIVE follows), a dead one
        nothing, which the probe rule turns into joining again."""
        channel = self._channels.delete(uuid)
        if uuid.lower() != self._own_key:
            log.debug("DELETE for %r cleared channel %s", uuid, channel)
            return
        session = self._session
        if not proven and session is not None:
            log.info("DELETE for our UUID without proof; registering again")
            self._deleted_at = now
            self._probe(session, now)
        elif self.config.rejoin_on_delete:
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
        if quiet > self._silence or self._probe_unanswered(session, now):
            log.warning("relay %s silent for %.1f s; joining again", session.data_addr, quiet)
            self._lose_session(f"relay silent for {quiet:.1f} s", now)
            self._relays.failed()  # the next join goes to the next relay, at once
            return
        probe_after = min(self._silence / 3, PROBE_AFTER)
        if self._echo_missing(session, now):
            self._probe(session, now)
        elif quiet > probe_after and now - self._last_probe > probe_after:
            # nothing heard (a watcher has no echo of its own): REGIST again, which a live
            # relay answers (REGIST_ALRDY, or the original's REGIST_DUPLI), so only a dead
            # relay stays silent
            self._probe(session, now)

    def _probe(self, session: Session, now: float) -> None:
        """A REGIST from our socket, which a live relay always answers."""
        self._last_probe = now
        if self._sock is not None:
            probe = self._control(self._codec.regist(session.key, self._uuid_b))
            self._send_quietly(self._sock, probe, session.data_addr)

    def _probe_unanswered(self, session: Session, now: float) -> bool:
        """A REGIST probe went out and nothing at all came back within ``PROBE_TIMEOUT``: a
        live relay answers every REGIST, so it died or forgot its groups (restart)."""
        probe = self._last_probe
        return (
            probe > max(self._last_rx, session.joined_at)
            and now - probe > min(self._silence / 3, PROBE_TIMEOUT)
        )

    def _send_alive(self, session: Session, now: float) -> None:
        fps = rate_request(self._max_kbps, self._in.kbpf)
        message = self._control(self._codec.alive(session.key, self._uuid_b, session.nat_port, fps))
        if self._sock is not None and self._send_quietly(self._sock, message, session.data_addr):
            self._alives_sent += 1
        self._last_alive = now

    def _note_refusal(self, exc: RelayError, now: float) -> None:
        """Our UUID taken (REGIST_DUPLI after logging our old entry out): the state says so,
        and after ``TAKEN_FATAL_AFTER`` s of it :attr:`failure` holds the error to exit with."""
        if isinstance(exc, RelayRefused) and exc.reply == Reply.REGIST_DUPLI:
            if self._state != "taken":
                self._taken_since = now
            self._state = "taken"
            if now - self._taken_since >= TAKEN_FATAL_AFTER:
                self.failure = exc
        else:
            self._state = "rejoining"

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
            round_failed = not isinstance(exc, RelayUnreachable) or self._relays.failed()
            delay = self._backoff.next_delay() if round_failed else 0.0
            self._note_refusal(exc, now)
            self._last_error = str(exc)
            self._next_join_at = time.monotonic() + delay
            log.warning("%s; next attempt in %.1f s", exc, delay)
            return
        log.info("joined group %r again at %s", self.config.group, session.data_addr)
        self._on_joined(session)
