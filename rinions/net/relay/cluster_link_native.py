"""Relay nodes' NATS data link in C (the only caller of ``csrc/net/nats_link.c``).

With the C engine a group's datagrams cross NATS without Python: the data-port thread
publishes one batch per receive batch and writes it out itself, and the link's loop thread
(``rn_nats_run``, started here: the client runs on it as on an event loop) reads the
client's socket and sends the other nodes' batches to this node's members
(``rn_fanout_packed``) with no hand-over to a delivery thread. nats-py, one event-loop
hop per message at each end, stays the reference and the control link (claims, heartbeats).
The NATS C client (libnats, the NATS project's "cnats") is loaded at run time: without it the
relay carries the data through nats-py (``--cluster-engine auto``) or says what to install.
"""

from __future__ import annotations

import ctypes.util
import logging
import os
import threading
from typing import TYPE_CHECKING, Any

from rinions import _native
from rinions.errors import ConfigError, NativeUnavailable, RelayError

if TYPE_CHECKING:
    from rinions.net.relay.relay_native import NativeDataPort

#: what to do when libnats is missing
INSTALL = ("apt install libnats3.4 (Debian, Ubuntu), or build github.com/nats-io/nats.c; "
           "or set RINIONS_NATS_LIBRARY to its library file")  # fmt: skip
#: file names tried after ``ctypes.util.find_library("nats")``
LIBRARIES = ("libnats.so.3.4", "libnats.so.3", "libnats.so", "libnats.dylib", "nats.dll")
#: the counters a route keeps (csrc/net/nats_link.h), as named in Cluster.counts
COUNTS = ("messages_out", "bytes_out", "datagrams_out", "dropped_offline", "messages_in",
          "bytes_in", "datagrams_in", "bad_batches", "handed_over")  # fmt: skip
_ERR = 256
log = logging.getLogger("rinions.relay")
_LOADING = threading.Lock()  # rn_nats_load runs without the GIL


def _candidates() -> list[str]:
    chosen = os.environ.get("RINIONS_NATS_LIBRARY")
    if chosen:
        return [chosen]
    found = ctypes.util.find_library("nats")
    return list(dict.fromkeys([*([found] if found else []), *LIBRARIES]))


def load() -> tuple[Any, Any]:
    """(ffi, lib) with the NATS C client loaded; NativeUnavailable saying what to install."""
    ffi, lib = _native.require("nats")
    err = ffi.new("char[]", _ERR)
    tried = []
    with _LOADING:
        for name in _candidates():
            if lib.rn_nats_load(name.encode(), err, _ERR) == 0:
                return ffi, lib
            tried.append(ffi.string(err).decode(errors="replace"))
    raise NativeUnavailable(f"the NATS C client is not installed ({tried[-1]}): {INSTALL}")


def available() -> bool:
    try:
        load()
    except NativeUnavailable:
        return False
    return True


def data_engine(cluster_engine: str, relay_engine: str) -> str:
    """What carries the datagrams between nodes, chosen once: "c" (the NATS C client; it
    needs the relay's C engine) or "python" (nats-py). One-line errors for "c" when it
    cannot be had."""
    if cluster_engine not in _native.ENGINES:
        raise ConfigError(f"--cluster-engine {cluster_engine!r}: give one of "
                          f"{', '.join(_native.ENGINES)}")  # fmt: skip
    if cluster_engine == "python":
        return "python"
    if cluster_engine == "c":
        if relay_engine != "c":
            raise ConfigError("--cluster-engine c needs the relay's C engine: give --engine c "
                              "(or --cluster-engine python)")  # fmt: skip
        try:
            load()
        except NativeUnavailable as exc:
            raise RelayError(f"--cluster-engine c: {exc}") from None
        return "c"
    if relay_engine != "c":
        return "python"
    try:
        load()
    except NativeUnavailable as exc:
        log.info("cluster: datagrams between nodes go through nats-py: %s", exc)
        return "python"
    return "c"


class NativeRoute:
    """One group's subject on the link: both directions, until :meth:`close`."""

    def __init__(self, link: NativeLink, port: NativeDataPort, subject: str, magic: bytes,
                 tap_port: int) -> None:  # fmt: skip
        ffi, lib = link.ffi, link.lib
        self._lib, self.port = lib, port
        g, lock, fd = port.cluster_handles()
        out, err = ffi.new("rn_nats_route **"), ffi.new("char[]", _ERR)
        if lib.rn_nats_route_open(link.handle, subject.encode(), magic, len(magic), g, lock, fd,
                                  tap_port, out, err, _ERR) != 0:  # fmt: skip
            raise OSError(f"NATS subject {subject}: {ffi.string(err).decode(errors='replace')}")
        self._route: Any = out[0]
        self._counts = ffi.new("rn_nats_counts *")

    def take(self, counts: dict[str, int]) -> None:
        """Add what the route did since last time to ``counts``."""
        if self._route is None:
            return
        c = self._counts
        with self.port.hold():
            self._lib.rn_nats_route_take(self._route, c)
        for name in COUNTS:
            counts[name] = counts.get(name, 0) + getattr(c, name)
            setattr(c, name, 0)

    def close(self, counts: dict[str, int]) -> None:
        """Its last counts into ``counts``; no delivery uses the group once this returns."""
        if self._route is None:
            return
        self.take(counts)
        route, self._route = self._route, None
        self._lib.rn_nats_route_close(route)


class NativeLink:
    """A connection of the NATS C client (blocking while it connects: call it off the
    event loop). OSError, one line, when it cannot connect; NativeUnavailable without the
    client."""

    def __init__(self, url: str, name: str) -> None:
        self.ffi, self.lib = ffi, lib = load()
        out, err = ffi.new("rn_nats_link **"), ffi.new("char[]", _ERR)
        if lib.rn_nats_connect(url.encode(), name.encode(), out, err, _ERR) != 0:
            raise OSError(ffi.string(err).decode(errors="replace"))
        self.handle: Any = out[0]
        self._loop = threading.Thread(target=lib.rn_nats_run, args=(self.handle,),
                                      name="rinions-nats-link", daemon=True)
        self._loop.start()

    @property
    def connected(self) -> bool:
        return self.handle is not None and bool(self.lib.rn_nats_connected(self.handle))

    @property
    def reconnects(self) -> int:
        """Times the connection was lost and made again (each loses the copies meanwhile)."""
        return int(self.lib.rn_nats_reconnects(self.handle)) if self.handle is not None else 0

    def route(self, port: NativeDataPort, subject: str, magic: bytes, tap_port: int) -> NativeRoute:
        return NativeRoute(self, port, subject, magic, tap_port)

    def close(self) -> None:
        """After every route is closed (flushes, then lets go of the connection)."""
        handle, self.handle = self.handle, None
        if handle is not None:
            self.lib.rn_nats_close(handle)
            self._loop.join()
            self.lib.rn_nats_free(handle)


__all__ = ["COUNTS", "INSTALL", "NativeLink", "NativeRoute", "available", "data_engine", "load"]
