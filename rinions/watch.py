"""``--driver none``: watch a group without motion of one's own.

The run joins the group and the network client writes everyone's frames into shared
memory; no frame is solved or sent (the pipeline only shows its status, see
:meth:`rinions.pipeline.Pipeline.watch`). Without ``--uuid`` a watcher registers a random
UUID, so any number of watchers can be in one group.
"""

from __future__ import annotations

import sys
import uuid
from collections.abc import Iterator

from rinions.config import DEFAULT, Effective, replace
from rinions.drivers.base import SYNTHETIC, Driver
from rinions.frame import SensorFrame

WATCH_DRIVER = "none"  #: no motion of our own: join the group and show everyone else


class WatchOnly(Driver):
    """No frames at all; the network client fills the other channels."""

    name = WATCH_DRIVER
    kind = SYNTHETIC

    def open(self) -> None:
        self._opened = True

    def frames(self) -> Iterator[SensorFrame]:
        return iter(())

    def close(self) -> None:
        self._opened = False


def watcher_identity(effective: Effective) -> Effective:
    """A watcher without ``--uuid`` registers a random UUID, so watchers never clash on the
    default one (REGIST_DUPLI); it shows nothing of its own, so it need not be an upload."""
    if effective.config.driver != WATCH_DRIVER or effective.sources.get("uuid") != DEFAULT:
        return effective
    chosen = str(uuid.uuid4())
    if not effective.config.quiet:  # -q: errors only
        print(f"rinions: watching group {effective.config.group!r} as {chosen}",
              file=sys.stderr, flush=True)  # fmt: skip
    return replace(effective, uuid=chosen)
