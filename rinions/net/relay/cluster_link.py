"""The NATS side of relay nodes (:mod:`rinions.net.relay.cluster`): the client package, the
checks of ``--cluster`` (and ``--cluster-file``), the key-value bucket and its salt, and the
tap read in Python."""

from __future__ import annotations

import asyncio
import logging
import os
import socket
from typing import Any

from rinions.errors import ConfigError
from rinions.net.relay import cluster_rules as rules

log = logging.getLogger("rinions.relay")


def nats_client() -> Any:
    """The nats-py package, or a one-line ConfigError saying how to install it."""
    try:
        import nats
    except ImportError:
        raise ConfigError("--cluster needs nats-py: pip install 'rinions[cluster]'") from None
    return nats


async def reachable(url: str, timeout: float = 3.0) -> None:
    """OSError unless a TCP connection to the URL's server opens within ``timeout``."""
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    _, writer = await asyncio.wait_for(
        asyncio.open_connection(parts.hostname, parts.port or 4222), timeout
    )
    writer.close()


async def admitted(url: str, timeout: float = 3.0) -> None:
    """PermissionError (the server's words) when the NATS server refuses the URL's
    credentials; one connection without reconnects, closed again."""
    nats = nats_client()

    async def quiet(exc: Exception) -> None:  # nats-py prints a traceback by default
        pass

    try:
        nc = await nats.connect(url, allow_reconnect=False, max_reconnect_attempts=0,
                                connect_timeout=timeout, error_cb=quiet)  # fmt: skip
    except Exception as exc:
        if "authori" in str(exc).lower() or "auth" in type(exc).__name__.lower():
            raise PermissionError(str(exc).removeprefix("nats: ").strip("'")) from None
        raise
    await nc.close()


def redacted(url: str) -> str:
    """The URL without its password, for messages and logs."""
    from urllib.parse import urlsplit, urlunsplit

    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    netloc = f"{parts.username}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


async def bucket(nc: Any) -> Any:
    """The claims bucket, created when missing (memory storage: claims are soft state that
    the nodes write again after a NATS restart)."""
    from nats.js.api import KeyValueConfig, StorageType

    js = nc.jetstream(timeout=2.0)
    config = KeyValueConfig(bucket=rules.BUCKET, history=1, storage=StorageType.MEMORY)
    return await js.create_key_value(config)


async def salt_of(kv: Any, proposal: bytes) -> bytes:
    """The cluster's salt: the one stored, or ``proposal`` when there is none yet."""
    errors = nats_client().js.errors
    try:
        await kv.create(rules.SALT_KEY, proposal)
        return proposal
    except errors.KeyWrongLastSequenceError:
        return bytes((await kv.get(rules.SALT_KEY)).value)


#: the tap's receive size: the C link hands over whole batches (no longer ones: it refuses them)
_TAP_READ = rules.MAX_BATCH_BYTES


def python_drain(sock: socket.socket, limit: int) -> list[tuple[int, bytes]]:
    """Up to ``limit`` waiting datagrams as (source port, bytes): copies of what a group
    forwarded, bells, and the batches the C link hands to the relay logic."""
    out = []
    for _ in range(limit):
        try:
            data, (_, port) = sock.recvfrom(_TAP_READ)
        except (BlockingIOError, InterruptedError):
            break
        out.append((port, data))
    return out


def url_from_file(path: str) -> str:
    """The NATS URL on the first line of ``path`` (``--cluster-file``: a password there is not
    in the process list, as one in ``--cluster`` is); a one-line ConfigError when it cannot be
    read or its first line is empty, a warning when other users may read it."""
    try:
        with open(path, encoding="utf-8") as file:
            url = file.readline().strip()
        mode = os.stat(path).st_mode
    except OSError as exc:
        why = exc.strerror or exc
        raise ConfigError(f"--cluster-file {path}: cannot read it ({why})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"--cluster-file {path}: not text: write the NATS URL on its first "
                          "line (nats://USER:PASSWORD@HOST:4222)") from None  # fmt: skip
    if not url:
        raise ConfigError(f"--cluster-file {path}: its first line is empty: write the NATS URL "
                          "there (nats://USER:PASSWORD@HOST:4222)")  # fmt: skip
    if os.name == "posix" and mode & 0o077:
        log.warning("--cluster-file %s: other users may read it: chmod 600 %s", path, path)
    return url


def check_url(url: str, option: str = "--cluster") -> None:
    """A one-line ConfigError for a ``--cluster`` value that is not a NATS URL (``option``
    names where it came from), or when nats-py is missing."""
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError:
        parts, port = None, None
    if parts is None or parts.scheme not in ("nats", "tls") or not parts.hostname:
        shown = url if parts is None else redacted(url)
        raise ConfigError(f"{option} {shown!r}: give the NATS server as nats://HOST:4222")
    del port
    nats_client()


def default_node_name() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


__all__ = ["admitted", "bucket", "check_url", "default_node_name", "nats_client",
           "python_drain", "reachable", "redacted", "salt_of", "url_from_file"]  # fmt: skip
