"""The relay in-process: :func:`serve` on the running loop, :class:`RelayThread` on a thread
of its own (tests, embedding); ``rinions relay`` (:mod:`rinions.relay`) runs the former."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from dataclasses import replace
from typing import Any

from rinions import _native
from rinions.errors import RinionsError
from rinions.net.relay.config import RelayConfig
from rinions.net.relay.server import DEFAULT_SPIN_US, RelayServer, legacy_engine


def install_uvloop() -> bool:
    try:
        import uvloop  # type: ignore[import-not-found]
    except ImportError:
        return False
    asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    return True


def new_loop() -> asyncio.AbstractEventLoop:
    try:
        import uvloop  # type: ignore[import-not-found]
    except ImportError:
        return asyncio.new_event_loop()
    return uvloop.new_event_loop()


async def serve(
    host: str = "127.0.0.1",
    login_port: int = 0,
    *,
    config: RelayConfig | None = None,
    engine: str = "auto",
    native: bool | None = None,
    spin_us: int = DEFAULT_SPIN_US,
    split_min: int | None = None,
    cluster: str | None = None,
    node_name: str | None = None,
    cluster_engine: str = "auto",
    cluster_batch_us: int = 0,
) -> RelayServer:
    """Start a relay on the running loop; ``host``/``login_port`` override ``config``.

    ``engine``: ``"c"`` (C data ports; :class:`rinions.errors.NativeUnavailable` when the C
    core is not built), ``"python"``, or ``"auto"`` (C when built). ``native`` is its
    deprecated spelling (True: "c", False: "python").
    ``spin_us`` lets data-port threads busy-poll that long after traffic before sleeping.
    ``split_min``: sends of one receive batch from which they are split between two
    threads (0: never; default ``SPLIT_MIN_SENDS``).
    ``cluster``: a NATS URL; this relay is then one node of those joined there
    (:mod:`rinions.net.relay.cluster`), named ``node_name`` (default host name and pid).
    ``cluster_engine``: what carries the datagrams between nodes: ``"c"`` (the NATS C
    client, with the C engine), ``"python"`` (nats-py), ``"auto"`` (C when both are there).
    ``cluster_batch_us``: with the C client, how long a group's copies for the other nodes
    may wait for more (0: each receive batch goes at once).
    """
    cfg = replace(config or RelayConfig(), bind=host, login_port=login_port)
    engine, peers = legacy_engine(engine, native), None
    if cluster:
        from rinions.net.relay.cluster import Cluster, data_engine

        link = data_engine(cluster_engine, _native.choose_engine(engine, "relay"))
        peers = await Cluster.connect(cluster, node_name, engine=link,
                                      batch_window=cluster_batch_us / 1e6)  # fmt: skip
    try:
        server = RelayServer(cfg, engine=engine, spin_us=spin_us, split_min=split_min,
                             cluster=peers)  # fmt: skip
    except BaseException:
        if peers is not None:
            peers.close()
        raise
    try:
        await server.start()
    except BaseException:
        server.close()
        raise
    return server


class RelayThread:
    """A relay on its own thread and event loop, for tests and embedding.

    ``start()`` returns once the login port is bound (``login_port`` then holds it);
    ``stop()`` closes every socket before returning, so a new ``RelayThread`` can bind
    the same ports straight away.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        login_port: int = 0,
        *,
        config: RelayConfig | None = None,
        engine: str = "auto",
        native: bool | None = None,
        spin_us: int = DEFAULT_SPIN_US,
        split_min: int | None = None,
        cluster: str | None = None,
        node_name: str | None = None,
        cluster_engine: str = "auto",
        cluster_batch_us: int = 0,
    ) -> None:
        self.host = host
        self.requested_port = login_port
        self.config = config
        self.engine = legacy_engine(engine, native)
        self._options = {"spin_us": spin_us, "split_min": split_min, "cluster": cluster,
                         "node_name": node_name, "cluster_engine": cluster_engine,
                         "cluster_batch_us": cluster_batch_us}  # fmt: skip
        self.server: RelayServer | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def login_port(self) -> int:
        return self.server.login_port if self.server else 0

    def start(self, timeout: float = 10.0) -> RelayThread:
        self._ready.clear()
        self._thread = threading.Thread(target=self._run, name="rinions-relay", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RinionsError("relay thread did not start")
        if self._error is not None:
            raise self._error
        return self

    def _run(self) -> None:
        loop = self.loop = new_loop()
        asyncio.set_event_loop(loop)
        try:
            self.server = loop.run_until_complete(
                serve(
                    self.host,
                    self.requested_port,
                    config=self.config,
                    engine=self.engine,
                    **self._options,
                )
            )
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_until_complete(self.server.wait_closed())
            loop.run_until_complete(asyncio.sleep(0.01))  # let closed transports drop sockets
        finally:
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    def call(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` on the relay's loop and return its result."""
        if self.loop is None:
            raise RinionsError("relay thread is not running")

        async def invoke() -> Any:
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(invoke(), self.loop).result(10)

    def stats(self) -> dict[str, Any]:
        assert self.server is not None
        return self.call(self.server.stats)

    def stop(self) -> None:
        if self.loop is not None and self.server is not None and self._thread is not None:
            with contextlib.suppress(RuntimeError):
                self.loop.call_soon_threadsafe(self.server.close)
            self._thread.join(10)
        self._thread = None

    def __enter__(self) -> RelayThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


__all__ = ["RelayThread", "install_uvloop", "serve"]
