"""The client's status channel: per-remote-channel delay figures in a small JSON file.

Why a file: ``rinions monitor`` and the browser view read shared memory only, which holds
no time stamps; what the client measures (minute-clock delay, jitter, loss, playout delay,
a latency histogram) reaches them here. The file is rewritten atomically (write a
temporary file in the same directory, then ``os.replace``) a few times a second, so a
reader always sees one whole JSON object. Its path derives from the shm prefix
(:func:`status_path`); the schema is in docs/guide.md ("Playing across the world").
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

from rinions.net.client.playout import HISTOGRAM_EDGES_MS, ChannelFigures

SCHEMA_VERSION = 1
INTERVAL = 1.0  #: s between rewrites while someone reads
#: s a reader's last ask keeps the client writing: each write holds the client's GIL for a
#: few tenths of a millisecond, which 20 clients on two cores showed in their e2e p99
WANTED_FOR = 10.0
DELAY_NOTE = (
    "delay_ms is the minute-clock difference (receiver's clock minus the sender's stamp): "
    "the one-way delay only when both hosts' clocks are synchronised (NTP); rtt_ms is our "
    "own echo's round trip and needs no synchronisation"
)


STATUS_DIR_ENV = "RINIONS_STATUS_DIR"


def status_dir() -> Path:
    """``$RINIONS_STATUS_DIR``, else ``$XDG_RUNTIME_DIR`` when set, else the temp directory."""
    if os.environ.get(STATUS_DIR_ENV):
        return Path(os.environ[STATUS_DIR_ENV])
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    return Path(runtime) if runtime and os.path.isdir(runtime) else Path(tempfile.gettempdir())


def status_path(prefix: str) -> Path:
    """Where the client of shm prefix ``prefix`` writes its status ('' = 'default'); the one
    definition, which ``rinions monitor`` and ``rinions view`` read too."""
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in prefix) or "default"
    return status_dir() / f"rinions-status-{name}.json"


def channel_record(channel: int, uuid: str, fig: ChannelFigures, buffering: bool) -> dict:
    return {
        "channel": channel, "uuid": uuid,
        "delay_ms": None if fig.delay_ms is None else round(fig.delay_ms, 1),
        "jitter_ms": round(fig.jitter_ms, 2), "loss": round(fig.loss, 4),
        "playout_ms": round(fig.playout_ms, 2), "buffering": buffering,
        "period_ms": round(fig.period_ms, 2), "frames": fig.frames,
        "histogram": {"edges_ms": list(HISTOGRAM_EDGES_MS), "counts": list(fig.histogram)},
    }  # fmt: skip


def write_atomically(path: Path, record: dict) -> None:
    """Replace ``path`` by ``record`` as JSON in one step (a reader sees old or new)."""
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            json.dump(record, out)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def want_path(path: Path) -> Path:
    """The file a reader touches to ask the client writing ``path`` to keep it current."""
    return path.with_suffix(".want")


def ask_for(path: Path) -> None:
    """Say that someone reads the status file ``path`` (its client writes it once a second
    until ``WANTED_FOR`` s after the last ask)."""
    with contextlib.suppress(OSError):
        want_path(path).touch()


def read_status(prefix: str) -> dict | None:
    """The status a client of ``prefix`` last wrote, or None (no client, or unreadable);
    asks the client to keep it current."""
    ask_for(status_path(prefix))
    try:
        return json.loads(status_path(prefix).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


class StatusWriter:
    """A thread rewriting the status file every ``interval`` s from ``snapshot()``."""

    def __init__(
        self, path: Path, snapshot: Callable[[], dict[str, Any]], interval: float = INTERVAL
    ) -> None:
        self.path = path
        self._snapshot = snapshot
        self._interval = interval
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="rinions-status", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop and remove the file: no client, no status."""
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            thread.join()
        self.path.unlink(missing_ok=True)

    def write_once(self) -> None:
        record = self._snapshot()
        record.update(version=SCHEMA_VERSION, time=time.time(), pid=os.getpid(), note=DELAY_NOTE)
        write_atomically(self.path, record)

    def wanted(self) -> bool:
        """Whether a reader asked within ``WANTED_FOR`` s (:func:`ask_for`)."""
        try:
            return time.time() - want_path(self.path).stat().st_mtime <= WANTED_FOR
        except OSError:
            return False

    def _run(self) -> None:
        first = True  # once at the start: a reader finds the client at once
        while not self._stop.is_set():
            if first or self.wanted():
                with contextlib.suppress(OSError):  # a full temp dir must not stop the client
                    self.write_once()
            first = False
            self._stop.wait(self._interval)


__all__ = [
    "StatusWriter", "ask_for", "channel_record", "read_status", "status_path", "want_path",
    "write_atomically",
]  # fmt: skip
