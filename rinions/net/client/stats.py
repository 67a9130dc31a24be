"""What the network client measures, and the snapshot the CLI's status line shows.

Rates are measured over windows of about one second, as the original does (spec 5.8); the
same window gives ``kbpf``, the average received packet size in whole kbit that the ALIVE
rate request divides by (spec 5.6). Each meter has a single writer thread; readers only
take snapshots, so no lock is needed on the per-packet path.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field

from rinions.formats import DEFAULT_KBPF

#: Largest value the u16 ``tsz`` field of ALIVE can carry.
_MAX_RATE_REQUEST = 0xFFFF


class RateMeter:
    """Packets and bytes per window; closes a window at the first packet after ``window`` s."""

    def __init__(self, window: float = 1.0) -> None:
        self.window = window
        self.total_packets = 0
        self.total_bytes = 0
        self._start: float | None = None
        self._packets = 0
        self._bytes = 0
        self.packets_per_s = 0.0
        self.kbps = 0.0
        #: average packet size of the last closed window in whole kbit; None before one closed
        self.kbpf: int | None = None

    def add(self, nbytes: int, now: float, packets: int = 1) -> None:
        """Count ``packets`` packets of ``nbytes`` in all, seen at monotonic time ``now``."""
        self.total_packets += packets
        self.total_bytes += nbytes
        if self._start is None:
            self._start = now
        self._packets += packets
        self._bytes += nbytes
        elapsed = now - self._start
        if elapsed >= self.window:
            self.packets_per_s = self._packets / elapsed
            self.kbps = self._bytes * 8 / 1000.0 / elapsed
            self.kbpf = int(self._bytes * 8 / 1000.0 / self._packets)
            self._start = now
            self._packets = 0
            self._bytes = 0

    def rates(self, now: float) -> tuple[float, float]:
        """(packets/s, kbit/s) now; falls towards 0 when packets stop arriving."""
        if self._start is None:
            return 0.0, 0.0
        elapsed = now - self._start
        if elapsed > self.window or (self.kbpf is None and elapsed > 0):
            # no packet closed a window lately (or none yet): rate of what came since
            return self._packets / elapsed, self._bytes * 8 / 1000.0 / elapsed
        return self.packets_per_s, self.kbps


def rate_request(max_kbps: int, kbpf: int | None) -> int:
    """ALIVE ``tsz``: frames per second asked of the relay, ⌊max_kbps / kbpf⌋ (spec 5.6).

    ``kbpf`` of 0 or None falls back to the original's default of 3 kbit per frame.
    """
    per_frame = kbpf if kbpf else DEFAULT_KBPF
    return max(0, min(_MAX_RATE_REQUEST, max_kbps // per_frame))


class DropCounter(Counter):
    """Dropped datagrams or frames by short reason name (``"fps_cap"``, ``"stale"``...)."""


@dataclass(frozen=True)
class ClientStats:
    """One consistent-enough picture of the client for a status line or a test."""

    state: str
    group: str
    frames_out_per_s: float
    kbps_out: float
    frames_in_per_s: float
    kbps_in: float
    #: round trip relay and back, from our own echoed minute clock; None before an echo
    rtt_ms: int | None
    channels_in_use: int
    own_channel: int | None
    rate_request: int
    frames_sent: int
    datagrams_received: int
    joins: int
    alives_sent: int = 0
    malformed: int = 0
    drops: Mapping[str, int] = field(default_factory=dict)
    last_error: str | None = None
    #: per remote channel: the status file's records (rinions.net.client.status_file)
    remotes: tuple[dict, ...] = ()

    def status_line(self) -> str:
        """Short human summary, e.g. for the CLI: rates, delay, channels, drops."""
        rtt = "-" if self.rtt_ms is None else f"{self.rtt_ms} ms"
        dropped = sum(self.drops.values())
        text = (
            f"net {self.state} [{self.group}] out {self.frames_out_per_s:.1f} fps "
            f"{self.kbps_out:.0f} kbps | in {self.frames_in_per_s:.1f} fps "
            f"{self.kbps_in:.0f} kbps | rtt {rtt} | ch {self.channels_in_use} | drops {dropped}"
        )
        if self.last_error:
            text += f" | {self.last_error}"
        return text
