"""Helpers for the cluster tests: a real nats-server and relay nodes as real processes."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tool_support import need

from rinions.formats import HEADER_SIZE, Command, Reply
from rinions.net import codec as protocol


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class NatsServer:
    """``nats-server -js`` on a free loopback port, with its store in ``folder``; stop() and
    start() again keep the port (a NATS restart)."""

    def __init__(self, folder: Path, credentials: tuple[str, str] | None = None) -> None:
        found = shutil.which("nats-server") or shutil.which("nats-server", path="/usr/sbin")
        self.binary = need(found, "nats-server (Debian package nats-server)")
        self.folder = folder
        self.port = free_port()
        self.monitor_port = free_port()
        self.url = f"nats://127.0.0.1:{self.port}"
        self.credentials = credentials  #: (user, password) the server asks for, if any
        self.proc: subprocess.Popen | None = None

    def start(self) -> NatsServer:
        command = [self.binary, "-a", "127.0.0.1", "-p", str(self.port), "-js",
                   "-sd", str(self.folder), "-m", str(self.monitor_port)]  # fmt: skip
        if self.credentials:
            command += ["--user", self.credentials[0], "--pass", self.credentials[1]]
        log = open(self.folder / "nats.log", "ab")  # noqa: SIM115 (the server keeps it)
        self.proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return self
            except OSError:
                if self.proc.poll() is not None:
                    break
                time.sleep(0.05)
        raise RuntimeError(f"nats-server did not start: {(self.folder / 'nats.log').read_text()}")

    def varz(self) -> dict:
        import json
        from urllib.request import urlopen

        with urlopen(f"http://127.0.0.1:{self.monitor_port}/varz", timeout=2) as answer:
            return json.load(answer)

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)
            self.proc = None


class RelayNode:
    """``rinions relay --cluster URL`` as a real process (killed for real by :meth:`kill`)."""

    def __init__(self, url: str, name: str, data_ports: tuple[int, int], folder: Path,
                 engine: str = "auto", cluster_engine: str = "auto") -> None:  # fmt: skip
        self.name = name
        self.port = free_port(socket.SOCK_DGRAM)
        self.log_path = folder / f"relay-{name}.log"
        command = [sys.executable, "-m", "rinions.relay", "--bind", "127.0.0.1", "-p",
                   str(self.port), "--min-port", str(data_ports[0]), "--max-port",
                   str(data_ports[1]), "--cluster", url, "--node-name", name, "--engine",
                   engine, "--cluster-engine", cluster_engine, "-d"]  # fmt: skip
        log = open(self.log_path, "ab")  # noqa: SIM115 (the relay keeps it)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()

    @property
    def address(self) -> tuple[str, int]:
        return ("127.0.0.1", self.port)

    def wait_ready(self, timeout: float = 20.0) -> RelayNode:
        """Until the login port answers (ERROR to a non-LOGIN probe: no group is opened)."""
        probe = bytes([int(Command.LOGOUT)]) + bytes(HEADER_SIZE - 1)
        deadline = time.monotonic() + timeout
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(0.2)
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    break
                sock.sendto(probe, self.address)
                try:
                    sock.recvfrom(2048)
                    return self
                except (TimeoutError, ConnectionRefusedError):
                    continue
        raise RuntimeError(f"relay {self.name} did not start: {self.log_path.read_text()}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def require_nats_c() -> None:
    """Skip a test of the NATS C client's data link where libnats is missing (.ci/run
    installs it; in CI the conftest fails the skip)."""
    from conftest import require_c

    require_c("relay")
    require_c("nats")
    from rinions.net.relay import cluster_link_native

    if not cluster_link_native.available():
        need(None, "the NATS C client (Debian: libnats3.4)")


class Member:
    """A raw client socket: LOGIN and REGIST at one node, then datagrams by hand."""

    def __init__(self, node: Any, group: str = "NODES") -> None:
        """``node``: a RelayThread, a RelayNode, or a relay's (host, login port)."""
        address = node if isinstance(node, tuple) else ("127.0.0.1", node.login_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.port = self.sock.getsockname()[1]
        self.sock.sendto(protocol.login(group), address)
        reply = protocol.decode_header(self.sock.recv(2048))
        assert reply.reply == Reply.OK
        self.key = reply.key[:16]
        self.data = ("127.0.0.1", reply.port)

    def regist(self, uuid: str) -> int:
        self.uuid = uuid
        self.sock.sendto(protocol.regist(self.key, uuid), self.data)
        reply = self.receive(Command.REGIST).reply
        if reply == Reply.OK:  # as an original client: an ALIVE proves it receives
            self.send(protocol.alive(self.key, uuid, self.port, 0))
        return reply

    def receive(self, command: int, timeout: float = 2.0) -> protocol.Header:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                header = protocol.decode_header(self.sock.recv(2048))
            except (TimeoutError, socket.timeout):
                break
            if header.command == command:
                return header
        raise TimeoutError(f"no {command!r}")

    def send(self, datagram: bytes) -> None:
        self.sock.sendto(datagram, self.data)

    def close(self) -> None:
        self.sock.close()
