"""The VMC protocol (OSC over UDP) in and out: bone table and frames, receiver, performer.

``rinions --driver vmc`` receives from a VMC performer (XR Animator, VirtualMotionCapture,
mocopi, SlimeVR ...) and ``--vmc-out HOST:PORT`` sends our frames to VMC receivers. The
facts relied on are written down in ``docs/vmc.md``.
"""

from __future__ import annotations

DEFAULT_PORT = 39539  #: the port marionettes (receivers) listen on by convention


def parse_target(text: str) -> tuple[str, int]:
    """``HOST[:PORT]`` -> (host, port); the port defaults to 39539. ValueError if bad."""
    host, sep, port_text = text.strip().rpartition(":")
    if not sep:
        host, port_text = port_text, ""
    if not host or any(c.isspace() for c in host) or ":" in host:
        raise ValueError("expected HOST[:PORT] (IPv4 or a name)")
    if not port_text:
        return host, DEFAULT_PORT
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ValueError("port must be 1..65535")
    return host, int(port_text)
