"""Joining a relay group: LOGIN then REGIST on the client's own socket (spec 5.6).

Both requests go out from the receive socket, bound to the client port, so the NAT mapping
they create is the one relayed data come back to. Each request is retransmitted a few
times within ``reply_timeout`` (the original sends once); every refusal becomes a
:class:`~rinions.errors.RelayRefused` whose message says what to do, and silence a
:class:`~rinions.errors.RelayUnreachable`.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from rinions.errors import ProtocolError, RelayRefused, RelayUnreachable
from rinions.formats import HEADER_SIZE, KEY_LENGTH, Command, Reply
from rinions.net import codec as protocol

if TYPE_CHECKING:
    from rinions.net.client.group_auth import ClientAuth

log = logging.getLogger(__name__)

#: Sends of each request within one reply timeout (the first plus retransmissions).
SENDS_PER_REQUEST = 3
_RECV_BYTES = 2048
_REGIST_ANSWERS = frozenset({Reply.OK, Reply.NG, Reply.FORBIDDEN, Reply.REGIST_ALRDY,
                             Reply.REGIST_DUPLI})  # fmt: skip
#: reply codes each request can get from a relay (anything else is not its answer)
_ANSWERS = {Command.LOGIN: frozenset(Reply) - {Reply.TIMEOUT}, Command.REGIST: _REGIST_ANSWERS}
_CANCEL_CHECK = 0.1  #: s between looks at the cancel event while waiting for a reply

Address = tuple[str, int]


@dataclass(frozen=True)
class Session:
    """What a successful join leaves: where data go and how to sign them."""

    login_addr: Address
    data_addr: Address  #: the group's relay process (LOGIN reply port)
    key: bytes  #: 16-character relay key
    nat_port: int  #: our port as the relay sees it (REGIST reply)
    joined_at: float  #: monotonic time of the REGIST answer


def resolve(host: str, port: int) -> Address:
    """IPv4 address of the relay (the protocol is IPv4 only, spec 5.1)."""
    try:
        info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise RelayUnreachable(f"cannot resolve relay host {host!r}: {exc}") from exc
    return info[0][4][0], port


def refusal_message(code: int, *, stage: str, group: str, uuid: str, where: str) -> str:
    """A sentence for a reply code that says what went wrong and what to check."""
    if code == Reply.FORBIDDEN:
        return (
            f"relay {where} refused group {group!r} (FORBIDDEN): this address is not in its "
            "allow list, or the group name lacks the prefix the relay requires"
        )
    if code == Reply.NG:
        return f"relay {where} has no free data port for a new group (NG); try again later"
    if code == Reply.REGIST_DUPLI:
        return (
            f"animation UUID {uuid} is taken in group {group!r} (REGIST_DUPLI even after "
            "logging our old registration out): another client uses it; choose another UUID"
        )
    if code == Reply.ERROR:
        return f"relay {where} answered {stage} with ERROR: is this its login port?"
    return f"relay {where} refused {stage} with reply code {code:#04x}"


def join(
    sock: socket.socket,
    host: str,
    port: int,
    group: str,
    uuid: str,
    *,
    reply_timeout: float,
    regist_wait: float,
    previous: Session | None = None,
    cancel: threading.Event | None = None,
    auth: ClientAuth | None = None,
) -> Session:
    """LOGIN to ``host:port`` for ``group``, then REGIST ``uuid``; returns the session.

    A REGIST_DUPLI answer may be our own stale registration (``previous``, the session
    being resumed, or a REGIST whose answer was lost) or a squatter: we LOGOUT our old
    registration and REGIST once more; a second DUPLI is a RelayRefused ("taken"), never
    "joined", so a squatter cannot leave us silently unregistered.
    Raises RelayRefused or RelayUnreachable; setting ``cancel`` ends the wait early
    (RelayUnreachable). With ``auth`` (an authenticated group) the LOGIN carries the group's
    verify key and every REGIST and LOGOUT is signed, each send with a fresh counter.
    """
    login_message = protocol.login(group) if auth is None else auth.login(protocol.login(group))

    def signed(make: Callable[[], bytes]) -> Callable[[], bytes]:
        return make if auth is None else lambda: auth.control(make())

    cancel = cancel or threading.Event()
    login_addr = resolve(host, port)
    where = f"{host}:{port}"
    answer = _request(sock, login_message, login_addr, Command.LOGIN, None, reply_timeout, cancel)
    if answer is None:
        raise RelayUnreachable(
            f"relay {where} did not answer LOGIN within {reply_timeout:g} s "
            "(server down, wrong host or port, or UDP blocked)"
        )
    header, _ = answer
    if header.reply != Reply.OK:
        message = refusal_message(header.reply, stage="LOGIN", group=group, uuid=uuid, where=where)
        raise RelayRefused(message, header.reply)
    key = header.key[:KEY_LENGTH]
    data_addr = (login_addr[0], header.port)
    if regist_wait > 0:
        cancel.wait(regist_wait)  # the original relay forks the group's process meanwhile
    regist = signed(lambda: protocol.regist(key, uuid))
    answer = _request(sock, regist, data_addr, Command.REGIST, key, reply_timeout, cancel)
    if answer is None:
        raise RelayUnreachable(
            f"relay {where} gave data port {header.port} but did not answer REGIST "
            f"within {reply_timeout:g} s"
        )
    reg, _ = answer
    resumed = previous is not None and previous.key == key and previous.data_addr == data_addr
    if reg.reply == Reply.REGIST_DUPLI:
        # ambiguous: our own stale entry (an old socket, a lost answer) or a squatter. Log
        # our previous registration out and ask once more; DUPLI then means "taken".
        stale_ports = {reg.port, sock.getsockname()[1]}
        if resumed and previous is not None:
            stale_ports.add(previous.nat_port)
        for stale in sorted(p for p in stale_ports if p):
            _send(sock, signed(lambda p=stale: protocol.logout(key, uuid, p))(), data_addr)
        log.info("relay %s answered REGIST_DUPLI for %s; logged out, asking again", where, uuid)
        answer = _request(sock, regist, data_addr, Command.REGIST, key, reply_timeout, cancel)
        if answer is None:
            raise RelayUnreachable(
                f"relay {where} did not answer the second REGIST within {reply_timeout:g} s"
            )
        reg, _ = answer
    if reg.reply not in (Reply.OK, Reply.REGIST_ALRDY):
        message = refusal_message(reg.reply, stage="REGIST", group=group, uuid=uuid, where=where)
        raise RelayRefused(message, reg.reply)
    nat_port = reg.port or (previous.nat_port if resumed and previous else sock.getsockname()[1])
    return Session(login_addr, data_addr, key, nat_port, time.monotonic())


def _send(sock: socket.socket, datagram: bytes, to: Address) -> None:
    try:
        sock.sendto(datagram, to)
    except OSError as exc:
        log.debug("sending to %s failed: %s", to, exc)


def _request(
    sock: socket.socket,
    datagram: bytes | Callable[[], bytes],
    to: Address,
    command: int,
    key: bytes | None,
    timeout: float,
    cancel: threading.Event,
) -> tuple[protocol.Header, bool] | None:
    """Send ``datagram`` to ``to`` until a ``command`` reply comes from there.

    Returns (reply header, whether the request had been retransmitted) or None on
    timeout or cancel. Other datagrams (old relayed data, strangers) are ignored.
    """
    deadline = time.monotonic() + timeout
    interval = timeout / SENDS_PER_REQUEST
    sends = 0
    next_send = time.monotonic()
    buf = bytearray(_RECV_BYTES)
    while True:
        now = time.monotonic()
        if now >= deadline or cancel.is_set():
            return None
        if now >= next_send:
            try:
                sock.sendto(datagram() if callable(datagram) else datagram, to)
            except OSError as exc:  # e.g. no route; keep trying until the deadline
                log.debug("sending to %s failed: %s", to, exc)
            sends += 1
            next_send = now + interval
        sock.settimeout(max(0.001, min(next_send, deadline, now + _CANCEL_CHECK) - now))
        try:
            n, source = sock.recvfrom_into(buf)
        except (socket.timeout, BlockingIOError, InterruptedError):
            continue
        except ConnectionRefusedError:  # ICMP port unreachable from an earlier send
            continue
        if source != to or n < HEADER_SIZE:
            continue
        try:
            header = protocol.decode_header(memoryview(buf)[:n])
        except ProtocolError:
            continue
        if header.command != command or header.reply not in _ANSWERS[command]:
            continue  # e.g. a REGIST "answered" ERROR: the data port never says that
        if key is not None and header.key[:KEY_LENGTH].lower() != key.lower():
            continue
        return header, sends > 1
