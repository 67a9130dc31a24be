"""Forged-source UDP on one machine, for rehearsing what a spoofer can do.

Why: the original protocol knows a member by its source address; whether a client gets
back into its group after someone sent a datagram "from" its exact address and port can
only be shown by sending one. A raw IPv4 socket (``IP_HDRINCL``) writes the IP and UDP
headers itself; it needs root (or CAP_NET_RAW), so :meth:`ForgedSource.make` returns None
where that is not allowed. Tests and ``benchmarks/fuzz_protocol.py`` use it on loopback.
"""

from __future__ import annotations

import socket
import struct

Address = tuple[str, int]


class ForgedSource:
    """Sends UDP payloads with any source address and port (IPv4, loopback use)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)

    def send(self, payload: bytes, src: Address, dst: Address) -> None:
        udp = struct.pack("!HHHH", src[1], dst[1], 8 + len(payload), 0)  # checksum 0: none
        ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 28 + len(payload), 0, 0, 64, 17, 0,
                         socket.inet_aton(src[0]), socket.inet_aton(dst[0]))  # fmt: skip
        self.sock.sendto(ip + udp + payload, (dst[0], 0))

    def close(self) -> None:
        self.sock.close()

    @staticmethod
    def make() -> ForgedSource | None:
        """A forging socket, or None without the privilege for raw sockets."""
        try:
            return ForgedSource()
        except PermissionError:
            return None


__all__ = ["ForgedSource"]
