"""The playout clock of the Python receive engine: buffered channels written every tick.

Why a thread here and none for C: the rule lives once, in
:mod:`rinions.net.client.playout`, and each receive engine keeps one buffer per remote
channel (:class:`rinions.net.client.channels.RemoteChannels`, or ``net_rx.c`` through
:mod:`rinions.net.client.channels_native`). The C engine runs the playout clock inside
``rn_rx_poll``, without the GIL and only while a channel is buffered; the Python engine's
receive thread blocks in ``recvfrom`` for up to a tenth of a second, so this thread calls
its :meth:`~rinions.net.client.channels.RemoteChannels.tick` every ``TICK`` seconds.
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Protocol

from rinions.net.client.playout import TICK


class Ticking(Protocol):
    def tick(self, now: float) -> int: ...


class PlayoutClock:
    """A thread calling ``engine.tick(now)`` every ``tick`` seconds on a steady grid."""

    def __init__(
        self,
        engine: Ticking,
        *,
        clock: Callable[[], float] = time.monotonic,
        tick: float = TICK,
    ) -> None:
        self._engine = engine
        self._clock = clock
        self._tick = tick
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="rinions-playout", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            thread.join()

    def _run(self) -> None:
        next_at = self._clock()
        while not self._stop.is_set():
            try:
                self._engine.tick(self._clock())
            except Exception:  # a closed SHM set at shutdown must not kill the thread loudly
                if self._stop.is_set():
                    return
            next_at += self._tick
            wait = next_at - self._clock()
            if wait < -self._tick:  # fell behind (a loaded machine): no burst to catch up
                next_at = self._clock()
                wait = 0.0
            self._stop.wait(max(0.0, wait))


__all__ = ["TICK", "PlayoutClock"]
