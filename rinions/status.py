"""The live status of ``rinions run``: one figure set, shown three ways.

:class:`Status` holds the figures (driver, tracked user, input fps, solve time, output fps,
network kbit/s, round-trip delay, channels in use, drops). The pipeline refreshes it a few
times a second, never per frame, and hands it to every sink: a rich status line when
stderr is a terminal, a plain line every few seconds otherwise, and JSON lines for scripts
(``--json-status FILE``).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import IO, Protocol

LINE_WIDTH = 79  #: an 80-column terminal, less the cursor's column


@dataclass
class Status:
    """One snapshot of the pipeline's figures."""

    driver: str = ""
    tracking: bool = False
    user: int | None = None
    elapsed_s: float = 0.0
    frames_in: int = 0
    frames_out: int = 0
    input_fps: float = 0.0
    output_fps: float = 0.0
    solve_ms: float = 0.0
    output: str = "shm"
    net_state: str = ""
    net_out_kbps: float = 0.0
    net_in_kbps: float = 0.0
    rtt_ms: float | None = None
    channels_in_use: int = 0
    drops: dict[str, int] = field(default_factory=dict)
    #: the driver's own counters, for drivers that keep them (vmc: malformed, ignored, ...)
    source: dict[str, int] = field(default_factory=dict)
    #: per remote channel: delay, jitter, loss, playout delay, histogram (the client's
    #: status file records, rinions.net.client.status_file)
    remotes: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)

    def line(self, width: int = LINE_WIDTH) -> str:
        """The figures as one plain-text line of at most ``width`` characters: when they do
        not all fit, the least telling ones are left out (solve time first, drops last)."""
        user = "-" if not self.tracking else ("yes" if self.user is None else str(self.user))
        parts: list[tuple[float, str]] = [  # (rank: lower is kept longer, text), display order
            (0, self.driver[:14]),
            (6, f"user {user}"),
            (1, f"in {self.input_fps:.1f} out {self.output_fps:.1f} fps"),
            (7, f"solve {self.solve_ms:.2f} ms"),
        ]
        if self.net_state:
            parts.append((2, f"{self.net_state} up {self.net_out_kbps:.0f} "
                             f"down {self.net_in_kbps:.0f} kbit/s"))  # fmt: skip
            rtt = "-" if self.rtt_ms is None else f"{self.rtt_ms:.1f} ms"
            parts.append((5, f"rtt {rtt}"))
            remote = _slowest(self.remotes)
            if remote is not None:
                parts.append((1.5, _remote_text(remote)))  # before kbit/s: what users feel
        parts.append((4, f"ch {self.channels_in_use}"))
        parts.append((3, f"drops {sum(self.drops.values())}"))
        if self.source.get("malformed"):  # the driver's count of bad input (vmc)
            parts.append((3, f"bad {self.source['malformed']}"))
        for rank in range(8, 0, -1):
            text = " | ".join(p for _, p in parts)
            if len(text) <= width:
                return text
            parts = [part for part in parts if part[0] < rank]
        return " | ".join(p for _, p in parts)[:width]


def _slowest(remotes: list[dict]) -> dict | None:
    """The remote channel with the largest delay + playout delay (what users notice)."""
    if not remotes:
        return None
    return max(remotes, key=lambda r: (r.get("delay_ms") or 0.0) + r.get("playout_ms", 0.0))


def _remote_text(r: dict) -> str:
    """``dly 150 jit 30 po 45 ms loss 1%`` (dly: minute-clock delay, one-way only
    between synchronised clocks)."""
    delay = "-" if r.get("delay_ms") is None else f"{r['delay_ms']:.0f}"
    return (f"dly {delay} jit {r.get('jitter_ms', 0):.0f} po {r.get('playout_ms', 0):.0f} ms "
            f"loss {100 * r.get('loss', 0):.0f}%")  # fmt: skip


class StatusSink(Protocol):
    def show(self, status: Status) -> None: ...

    def close(self) -> None: ...


class PlainSink:
    """A plain line at most every ``interval`` seconds (logs, pipes, CI)."""

    def __init__(self, stream: IO[str] | None = None, interval: float = 5.0) -> None:
        self._stream = stream
        self._interval = interval
        self._next = 0.0
        self._pending: Status | None = None

    def show(self, status: Status) -> None:
        now = time.monotonic()
        if now < self._next:
            self._pending = status
            return
        self._next = now + self._interval
        self._pending = None
        print(status.line(), file=self._stream or sys.stderr, flush=True)

    def close(self) -> None:
        """Print the last figures if the rate limit held them back."""
        if self._pending is not None:
            print(self._pending.line(), file=self._stream or sys.stderr, flush=True)
            self._pending = None


class RichSink:
    """A single self-updating status line on a terminal."""

    def __init__(self, stream: IO[str] | None = None) -> None:
        from rich.console import Console
        from rich.live import Live

        self._console = Console(file=stream or sys.stderr)
        self._live = Live("", console=self._console, auto_refresh=False, transient=False)
        self._live.start()

    def show(self, status: Status) -> None:
        from rich.text import Text

        self._live.update(Text(status.line(), style="bold cyan"), refresh=True)

    def close(self) -> None:
        self._live.stop()


class JsonLinesSink:
    """Appends one JSON object per update to a file (for scripts and tests)."""

    def __init__(self, path: str) -> None:
        self._file = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()

    def show(self, status: Status) -> None:
        record = status.as_dict()
        record["time"] = time.time()
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class StatusBoard:
    """Fans one Status out to the sinks chosen by the user's options."""

    def __init__(self, sinks: list[StatusSink]) -> None:
        self.sinks = sinks

    @classmethod
    def for_options(
        cls, *, quiet: bool, json_path: str | None, stream: IO[str] | None = None
    ) -> StatusBoard:
        stream = stream or sys.stderr
        sinks: list[StatusSink] = []
        if not quiet:
            is_tty = hasattr(stream, "isatty") and stream.isatty()
            sinks.append(RichSink(stream) if is_tty else PlainSink(stream))
        if json_path:
            sinks.append(JsonLinesSink(json_path))
        return cls(sinks)

    def show(self, status: Status) -> None:
        for sink in self.sinks:
            sink.show(status)

    def close(self) -> None:
        for sink in self.sinks:
            sink.close()
