"""Helpers for the network-client tests: frames, datagrams, a scriptable fake relay."""

from __future__ import annotations

import itertools
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from rinions.formats import HEADER_SIZE, JOINT_COUNT, Command, Flag, Reply
from rinions.frame import PoseFrame
from rinions.net import codec as protocol
from rinions.net.client.network_client import ClientConfig, NetworkClient
from rinions.shm.segments import SegmentSet

KEY = b"K3yK3yK3yK3yK3y0"
_uuids = itertools.count(1)
_engine = ["auto"]  #: the engine of the clients made here (tests/conftest.py client_engine)


@contextmanager
def engine_for_clients(engine: str) -> Iterator[None]:
    """Clients made by :func:`running_client` / :func:`new_client` use ``engine`` inside."""
    previous, _engine[0] = _engine[0], engine
    try:
        yield
    finally:
        _engine[0] = previous


def new_client(config: ClientConfig, shm, **kwargs) -> NetworkClient:
    """A NetworkClient with the engine of the running test (see engine_for_clients)."""
    kwargs.setdefault("engine", _engine[0])
    return NetworkClient(config, shm, **kwargs)


def make_uuid(n: int | None = None) -> str:
    """A distinct 36-character UUID per call (or for ``n``)."""
    n = next(_uuids) if n is None else n
    return f"{n:08x}-0000-4000-8000-{n:012x}"


def pose(seed: float, *, joints: tuple[int, ...] = (0, 1, 2, 4, 11, 16)) -> PoseFrame:
    """A frame whose values encode ``seed``: rotation on ``joints``, all with positions."""
    frame = PoseFrame()
    idx = np.array(joints)
    rot = np.stack([np.full(len(idx), seed), idx * 0.01, -idx * 0.02, np.ones(len(idx))], 1)
    frame.rotations[idx] = rot / np.linalg.norm(rot, axis=1, keepdims=True)
    frame.positions[idx] = np.stack([np.full(len(idx), seed), idx * 0.1, idx * -0.3], 1)
    frame.flags[idx] = Flag.ROTATION | Flag.TRACKING | Flag.AVATAR_TRAILER
    frame.flags[0] |= Flag.POSITION
    return frame


def transfer(uuid: str, msec: int, seed: float, key: bytes = KEY, port: int = 5555) -> bytes:
    return protocol.encode_transfer(key, uuid, port, msec, pose(seed))


def wait_for(predicate, timeout: float = 10.0, interval: float = 0.01) -> bool:
    """Poll ``predicate`` until true or ``timeout``; returns its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def quick_config(port: int, **changes) -> ClientConfig:
    """Client options with test-sized timings, talking to 127.0.0.1:port."""
    options = dict(
        host="127.0.0.1",
        port=port,
        group="TEST_GROUP",
        uuid=make_uuid(),
        client_port=0,
        keepalive=0.5,
        reply_timeout=0.6,
        regist_wait=0.0,
        silence_timeout=1.0,
        backoff_initial=0.1,
        backoff_max=0.5,
        fps=1000.0,
    )
    options.update(changes)
    return ClientConfig(**options)


@contextmanager
def running_client(config: ClientConfig, prefix: str, **kwargs) -> Iterator[tuple]:
    """A started client with its own SHM set; stopped and closed afterwards."""
    shm = SegmentSet(prefix)
    client = new_client(config, shm, **kwargs)
    try:
        client.start()
        yield client, shm
    finally:
        client.stop()
        shm.close()


class FakeRelay:
    """One socket acting as login and data port: answers LOGIN/REGIST, records the rest.

    Tests inject arbitrary datagrams to the client *from the relay's address* with
    :meth:`inject`. ``login_reply``/``regist_reply`` choose the answer codes; None means
    "do not answer".
    """

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.login_reply: int | None = Reply.OK
        self.regist_reply: int | None = Reply.OK
        self.received: list[tuple[float, protocol.Header, bytes]] = []
        self.client_addr: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(4096)
            except (socket.timeout, OSError):
                continue
            if len(data) < HEADER_SIZE:
                continue
            header = protocol.decode_header(data)
            self.received.append((time.monotonic(), header, data))
            if header.command == Command.LOGIN and self.login_reply is not None:
                self.sock.sendto(
                    protocol.patch_reply(data, self.login_reply, key=KEY, port=self.port), addr
                )
            elif header.command == Command.REGIST and self.regist_reply is not None:
                self.client_addr = addr
                self.sock.sendto(protocol.patch_reply(data, self.regist_reply, port=addr[1]), addr)

    def inject(self, datagram: bytes) -> None:
        assert self.client_addr is not None, "client has not registered"
        self.sock.sendto(datagram, self.client_addr)

    def of(self, command: int) -> list[tuple[float, protocol.Header, bytes]]:
        return [r for r in list(self.received) if r[1].command == command]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


class Streamer:
    """Calls ``send_frame`` on some clients at about 30 fps, in one thread."""

    def __init__(self, clients, frames) -> None:
        self._clients = list(zip(clients, frames))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(1 / 30):
            for client, frame in self._clients:
                client.send_frame(frame)

    def __enter__(self) -> Streamer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


__all__ = [
    "JOINT_COUNT",
    "Streamer",
    "KEY",
    "FakeRelay",
    "engine_for_clients",
    "make_uuid",
    "new_client",
    "pose",
    "quick_config",
    "running_client",
    "transfer",
    "wait_for",
]
