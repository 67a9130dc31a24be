"""The client status channel: per-channel delay, jitter and drops that a running client publishes.

Shared memory carries poses only, so a client that receives remote channels (issue 17) publishes
its network figures beside it, in one small JSON file per shared-memory prefix:

    path:  rinions.net.client.status_file.status_path(prefix): rinions-status-<prefix>.json
           (``<prefix>`` empty -> ``default``) in $RINIONS_STATUS_DIR, else $XDG_RUNTIME_DIR,
           else the temp directory
    write: whole file, atomically (write ``<path>.tmp``, then rename), at most a few times a second
    body:  {"version": 1, "time": <unix seconds when written>, "pid": <writer's pid>,
            "channels": [{"channel": 3, "uuid": "<36 chars>",
                          "delay_ms": 41.2, "rtt_ms": 80.5, "jitter_ms": 4.9,
                          "drops": 12, "loss": 0.01, "playout_ms": 33.0}, ...]}

Every figure is optional (``null`` or absent: not known). ``delay_ms`` is the minute-clock
difference, a one-way delay only between hosts with synchronised clocks. Readers match entries by
UUID (case-insensitive), then by channel, and ignore a file older than :data:`STALE_AFTER_S` or
whose writer's pid is gone: the view then shows no delay rather than an old one.
:func:`write_status` is the reference writer.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rinions.net.client.status_file import STATUS_DIR_ENV, ask_for, status_dir, status_path

__all__ = ["STATUS_DIR_ENV", "StatusReader", "status_dir", "status_path", "write_status"]

STATUS_VERSION = 1
STALE_AFTER_S = 5.0
#: The figures a status entry may carry (anything else in an entry is ignored).
FIGURES = ("delay_ms", "rtt_ms", "jitter_ms", "drops", "loss", "playout_ms")


def write_status(path: Path, channels: list[dict[str, Any]], now: float | None = None) -> None:
    """Publish ``channels`` (entries as in the module docstring) atomically."""
    body = {
        "version": STATUS_VERSION,
        "time": time.time() if now is None else now,
        "pid": os.getpid(),
        "channels": channels,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(body), encoding="utf-8")
    os.replace(tmp, path)


def _pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return True  # no pid given: trust the time stamp alone
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _figures(entry: dict[str, Any]) -> dict[str, float | int | None]:
    out: dict[str, float | int | None] = {}
    for key in FIGURES:
        value = entry.get(key)
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        out[key] = value if ok and value == value else None  # NaN -> unknown
    return out


@dataclass
class StatusReader:
    """Reads a status file when it changed (mtime), and answers per channel."""

    path: Path
    state: str = "absent"  #: absent | ok | stale | invalid
    _mtime: float | None = None
    _asked: float = float("-inf")
    _body: dict[str, Any] = field(default_factory=dict)

    def poll(self, now: float | None = None) -> str:
        """Reload the file if it changed; return the state. Asks the client to keep it
        current (at most once a second)."""
        now = time.time() if now is None else now
        if not now - self._asked < 1.0:
            self._asked = now
            ask_for(self.path)
        try:
            mtime = self.path.stat().st_mtime
        except OSError:
            self._mtime, self._body, self.state = None, {}, "absent"
            return self.state
        if mtime != self._mtime:
            self._mtime = mtime
            try:
                body = json.loads(self.path.read_text(encoding="utf-8"))
                if not isinstance(body, dict) or not isinstance(body.get("channels"), list):
                    raise ValueError("no channel list")
                self._body = body
            except (OSError, ValueError):
                self._body, self.state = {}, "invalid"
                return self.state
        if not self._body:
            return self.state
        stamp = self._body.get("time")
        fresh = isinstance(stamp, (int, float)) and now - stamp <= STALE_AFTER_S
        self.state = "ok" if fresh and _pid_alive(self._body.get("pid")) else "stale"
        return self.state

    def figures(self, channel: int, uuid: str) -> dict[str, float | int | None] | None:
        """The figures published for this channel, or None (none, stale or unreadable)."""
        if self.state != "ok":
            return None
        entries = [e for e in self._body["channels"] if isinstance(e, dict)]
        wanted = uuid.lower()
        for entry in entries:
            if str(entry.get("uuid", "")).lower() == wanted:
                return _figures(entry)
        for entry in entries:
            if entry.get("channel") == channel and not entry.get("uuid"):
                return _figures(entry)
        return None
