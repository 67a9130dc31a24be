"""The playout buffer at work: remote channels written into shared memory on a steady clock.

Why one publisher for both receive engines: the rule lives once, in
:mod:`rinions.net.client.playout` (pure Python, sans-I/O). Each engine keeps its own
checks, ordering and decoding (C in ``net_rx.c``, or :mod:`~rinions.net.client.channels`)
and hands every accepted frame to :meth:`PlayoutPublisher.observe` (the engines'
``on_frame``). While a channel's jitter needs no buffer (LAN under ``auto``), the engine
keeps publishing it on arrival, in C without the GIL for the C engine, so nothing is
added. Once it does, the channel is *deferred* in the engine (``set_deferred``,
``rn_rx_defer``) and the playout thread publishes it every ``tick`` seconds.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Protocol

from rinions.frame import PoseFrame
from rinions.net.client.channels import FrameObserver
from rinions.net.client.playout import ChannelFigures, ChannelPlayout
from rinions.net.minute_clock import minute_elapsed

TICK = 0.008  #: s between writes of a buffered channel (125 Hz, over any sender's rate)


class Deferring(Protocol):
    def set_deferred(self, channel: int, on: bool) -> None: ...


class PlayoutPublisher:
    """Per remote channel: a :class:`ChannelPlayout`, and the thread that publishes it."""

    def __init__(
        self,
        mode: str | float,
        store: Any,
        *,
        chain: FrameObserver | None = None,
        clock: Callable[[], float] = time.monotonic,
        minute_now: Callable[[], int] | None = None,
        tick: float = TICK,
    ) -> None:
        self.mode = mode
        self._store = store
        self._chain = chain
        self._clock = clock
        self._minute_now = minute_now
        self._tick = tick
        self._engine: Deferring | None = None
        self._lock = threading.Lock()
        self._channels: dict[int, tuple[str, ChannelPlayout]] = {}
        self._out = PoseFrame()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def attach(self, engine: Deferring) -> None:
        """The receive engine whose channels this publisher defers."""
        self._engine = engine

    # -- the receive thread ------------------------------------------------------------
    def observe(self, uuid: str, channel: int, msec: int, frame: PoseFrame) -> None:
        """An engine's ``on_frame``: a frame accepted for ``channel`` (already published
        on arrival unless the channel is deferred)."""
        now = self._clock()
        delay = minute_elapsed(msec, None if self._minute_now is None else self._minute_now())
        with self._lock:
            entry = self._channels.get(channel)
            if entry is None or entry[0] != uuid:
                entry = (uuid, ChannelPlayout(self.mode))
                self._channels[channel] = entry
            playout = entry[1]
            was = playout.buffering
            playout.push(now, msec, frame, float(delay))
            buffering = playout.update(now)
            if buffering != was and self._engine is not None:
                self._engine.set_deferred(channel, buffering)
        if self._chain is not None:
            self._chain(uuid, channel, msec, frame)

    def forget(self, channel: int | None) -> None:
        """The channel was released (DELETE) or is about to be: stop publishing it."""
        if channel is None:
            return
        with self._lock:
            self._channels.pop(channel, None)
            if self._engine is not None:
                self._engine.set_deferred(channel, False)

    def forget_all(self) -> None:
        with self._lock:
            for channel in list(self._channels):
                if self._engine is not None:
                    self._engine.set_deferred(channel, False)
            self._channels.clear()

    # -- the playout thread --------------------------------------------------------------
    def tick(self, now: float | None = None) -> int:
        """Publish every buffered channel as shown at ``now``; how many were written."""
        now = self._clock() if now is None else now
        written = 0
        with self._lock:
            for channel, (_, playout) in self._channels.items():
                was = playout.buffering
                if not playout.update(now):
                    if was and self._engine is not None:
                        self._engine.set_deferred(channel, False)
                    continue
                if playout.frame_at(now, self._out):
                    self._store.publish(channel, self._out)
                    written += 1
        return written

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
                self.tick()
            except Exception:  # a closed SHM set at shutdown must not kill the thread loudly
                if self._stop.is_set():
                    return
            next_at += self._tick
            wait = next_at - self._clock()
            if wait < -self._tick:  # fell behind (a loaded machine): no burst to catch up
                next_at = self._clock()
                wait = 0.0
            self._stop.wait(max(0.0, wait))

    # -- figures -------------------------------------------------------------------------
    def figures(self) -> dict[int, tuple[str, ChannelFigures, bool]]:
        """Per channel: (uuid, figures, buffering), a snapshot."""
        with self._lock:
            return {
                ch: (uuid, p.figures(), p.buffering) for ch, (uuid, p) in self._channels.items()
            }


__all__ = ["TICK", "PlayoutPublisher"]
