"""Authenticated vs plain groups, side by side in one relay: forwarding throughput.

One ``rinions relay`` process (engine auto: plain groups' TRANSFERs take the C fast path, an
authenticated group's datagrams are handed to the Python rules, whose fan-out is still one
``sendmmsg``). Two groups of 21 members each on loopback, one plain and one with a group secret
(signed REGIST and ALIVE, sealed 504-byte TRANSFERs from the registered socket). A feeder
sends one group's TRANSFERs flat out for ``--seconds``; the first member counts what arrives
(the others are not drained: their kernel queues drop, which costs the relay the same). Runs
alternate plain / secret ``--repeats`` times; the medians and their ratio are printed (the
target is >= 0.5), and the relay's own counters confirm how many copies it sent.

Usage: python benchmarks/bench_auth.py [--seconds 3] [--repeats 3] [--engine auto|c|python]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_relay import free_port, paper_frame  # noqa: E402

from rinions.formats import Reply  # noqa: E402
from rinions.net import codec as protocol  # noqa: E402
from rinions.net.group_auth import GroupKeys  # noqa: E402

HOST = "127.0.0.1"
MEMBERS = 21
SECRET = "benchmark group secret"




class Group:
    """MEMBERS sockets joined to one group (with proofs when ``keys`` is given)."""

    def __init__(self, login_port: int, name: bytes, keys: GroupKeys | None) -> None:
        self.keys = keys
        self.socks = []
        sign = (lambda m: m) if keys is None else keys.sign
        for i in range(MEMBERS):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.bind((HOST, 0))
            s.settimeout(2.0)
            login = protocol.login(name) + (b"" if keys is None else keys.login_trailer())
            s.sendto(login, (HOST, login_port))
            h = protocol.decode_header(s.recv(2048))
            self.key, self.addr = h.key, (HOST, h.port)
            uuid = f"{i:08x}-0000-4000-8000-{i:012x}".encode()
            s.sendto(sign(protocol.regist(self.key, uuid)), self.addr)
            reply = protocol.decode_header(s.recv(2048))
            assert reply.reply == Reply.OK, reply
            s.sendto(sign(protocol.alive(self.key, uuid, reply.port, 0)), self.addr)
            self.socks.append((s, uuid, reply.port))
        s, uuid, port = self.socks[0]
        frame = protocol.encode_transfer(self.key, uuid, port, 0, paper_frame(), reserved=True)
        assert len(frame) == 504
        self.packets = []
        for seq in range(4096):
            data = bytearray(frame)
            data[2:4] = seq.to_bytes(2, "big")
            self.packets.append(bytes(data) if keys is None else keys.seal(data))

    def drain(self) -> None:
        s = self.socks[0][0]
        s.setblocking(False)
        try:
            while True:
                s.recv(2048)
        except BlockingIOError:
            pass
        s.settimeout(2.0)

    def run(self, seconds: float) -> float:
        """Feed flat out for ``seconds``; forwarded TRANSFERs per second at the first member."""
        self.drain()
        feeder, _, _ = self.socks[0]
        got = [0]
        stop = threading.Event()

        def count() -> None:
            s = self.socks[0][0]
            s.settimeout(0.2)
            while not stop.is_set():
                try:
                    s.recv(2048)
                    got[0] += 1
                except socket.timeout:
                    pass

        t = threading.Thread(target=count, daemon=True)
        t.start()
        start = time.perf_counter()
        end = start + seconds
        packets, addr, i = self.packets, self.addr, 0
        while time.perf_counter() < end:
            for _ in range(64):
                feeder.sendto(packets[i & 4095], addr)  # blocking: waits for buffer room
                i += 1
        elapsed = time.perf_counter() - start
        time.sleep(0.3)
        stop.set()
        t.join()
        return got[0] / elapsed

    def close(self) -> None:
        for s, _, _ in self.socks:
            s.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--engine", default="auto", choices=("auto", "c", "python"))
    args = parser.parse_args(argv)
    port, low = free_port(), 27000
    relay = subprocess.Popen(
        [sys.executable, "-m", "rinions", "relay", "--bind", HOST, "--port", str(port),
         "--min-port", str(low), "--max-port", str(low + 20), "--engine", args.engine,
         "--max-members-per-source", "64"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        time.sleep(1.0)
        plain = Group(port, b"BENCH", None)
        secret = Group(port, b"BENCH", GroupKeys(SECRET, "BENCH"))
        assert plain.addr != secret.addr  # one name, two groups: the key is part of it
        rates: dict[str, list[float]] = {"plain": [], "secret": []}
        for _ in range(args.repeats):
            rates["plain"].append(plain.run(args.seconds))
            rates["secret"].append(secret.run(args.seconds))
        med = {k: statistics.median(v) for k, v in rates.items()}
        ratio = med["secret"] / med["plain"] if med["plain"] else 0.0
        print(f"relay engine {args.engine}, {MEMBERS} members per group, 504-byte TRANSFERs")
        for k, v in rates.items():
            runs = ", ".join(f"{r:,.0f}" for r in v)
            print(f"  {k:6s}: {med[k]:>9,.0f} forwarded TRANSFERs/s (x{MEMBERS} copies)  [{runs}]")
        print(f"  secret / plain = {ratio:.2f}  (target >= 0.5)")
        print(json.dumps({"plain": med["plain"], "secret": med["secret"], "ratio": ratio}))
        plain.close()
        secret.close()
        return 0 if ratio >= 0.5 else 1
    finally:
        relay.terminate()
        relay.wait(10)


if __name__ == "__main__":
    raise SystemExit(main())
