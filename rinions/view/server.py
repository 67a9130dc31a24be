"""``rinions view``'s web server: the page, its static files and one WebSocket of frames.

Built on the ``websockets`` package alone (pure Python, no dependencies of its own): the page and
its few static files are answered from ``process_request`` during the HTTP handshake and ``/ws``
becomes the WebSocket. Only GET is answered, and the page cannot send anything that changes
state: it is read-only. One task samples shared memory at ``rate`` Hz and sends the poses as one
small binary message (float32, :data:`rinions.view.sampler.POSE_FLOATS`) and the table (UUIDs,
ages, rates, status) as JSON a few times a second; each page gets the newest messages when it is
ready for them, so a slow page skips frames instead of queueing them.

Bound to loopback, the server answers only requests whose Host is a loopback name (no DNS
rebinding), and a WebSocket only from its own page's origin (no other site can read the motion).
"""

from __future__ import annotations

import asyncio
import contextlib
import email.utils
import ipaddress
import mimetypes
import signal
import sys
import webbrowser
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

from rinions.view.sampler import Sampler, encode, hello_message

THREE_VERSION = "0.187.0"  #: the vendored three.js (static/vendor/three/README.md)
IDLE_RATE_HZ = 2.0  #: sampling rate while no page is connected (ages and rates stay current)
META_PERIOD_S = 0.25  #: UUIDs, ages, rates, status: sent this often (and when channels change)
_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".md": "text/plain",
          ".svg": "image/svg+xml"}
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


def static_files() -> dict[str, tuple[bytes, str]]:
    """URL path -> (body, content type) of every file under ``static/``; ``/`` is the page."""
    root = resources.files("rinions.view") / "static"
    files: dict[str, tuple[bytes, str]] = {}

    def walk(node: Any, rel: str) -> None:
        for child in node.iterdir():
            path = f"{rel}/{child.name}"
            if child.is_dir():
                walk(child, path)
                continue
            suffix = "." + child.name.rsplit(".", 1)[-1] if "." in child.name else ""
            kind = _TYPES.get(suffix) or mimetypes.guess_type(child.name)[0] or "text/plain"
            if kind.startswith("text/"):
                kind += "; charset=utf-8"
            files[path] = (child.read_bytes(), kind)

    walk(root, "/static")
    files["/"] = files["/static/index.html"]
    return files


def is_loopback(host: str) -> bool:
    """True for a loopback address or the name ``localhost``."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def host_name(header: str) -> str:
    """The host part of a Host header (``[::1]:8765`` -> ``::1``, ``a:80`` -> ``a``)."""
    if header.startswith("["):
        return header[1:].split("]", 1)[0]
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


def check_request(method: str, path: str, headers: Any, loopback: bool) -> tuple[int, str] | None:
    """None when the request may be answered, else (HTTP status, reason)."""
    if method not in ("GET", "HEAD"):
        return 405, "the view is read-only: only GET"
    host = headers.get("Host", "")
    if loopback and not is_loopback(host_name(host)):
        return 403, f"this server answers only loopback names, not Host {host!r}"
    origin = headers.get("Origin")
    if path == "/ws" and origin is not None and origin != f"http://{host}":
        return 403, f"WebSocket from another origin ({origin}) refused"
    return None


@dataclass
class Hub:
    """The newest meta (JSON) and pose (binary) messages, and a condition the pages wait on."""

    hello: str
    meta: str | None = None
    poses: bytes | None = None
    meta_seq: int = 0
    pose_seq: int = 0
    changed: asyncio.Condition = field(default_factory=asyncio.Condition)

    async def publish(self, poses: bytes, meta: str | None) -> None:
        async with self.changed:
            if meta is not None:
                self.meta, self.meta_seq = meta, self.meta_seq + 1
            self.poses, self.pose_seq = poses, self.pose_seq + 1
            self.changed.notify_all()

    async def stream(self, websocket: Any) -> None:
        """Send the hello, then the newest messages whenever the page has taken the last ones;
        end as soon as the page goes (a handler must not wait for a frame that may never come)."""
        from websockets.exceptions import ConnectionClosed

        seen = (0, 0)  # (meta, pose) sequence numbers sent; 0: nothing yet
        closed = asyncio.ensure_future(websocket.wait_closed())
        try:
            await websocket.send(self.hello)
            while True:
                nxt = asyncio.ensure_future(self._after(seen))
                await asyncio.wait((nxt, closed), return_when=asyncio.FIRST_COMPLETED)
                if not nxt.done():
                    nxt.cancel()
                    return
                now_seen, meta, poses = nxt.result()
                if now_seen[0] != seen[0]:
                    await websocket.send(meta)
                await websocket.send(poses)
                seen = now_seen
        except ConnectionClosed:
            return
        finally:
            closed.cancel()

    async def _after(self, seen: tuple[int, int]) -> tuple[tuple[int, int], str, bytes]:
        async with self.changed:
            await self.changed.wait_for(lambda: self.pose_seq != seen[1])
            return (self.meta_seq, self.pose_seq), self.meta, self.poses


def _respond(connection: Any, status: int, body: bytes, kind: str, head: bool) -> Any:
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    response = connection.respond(status, "")
    headers = Headers([
        ("Date", email.utils.formatdate(usegmt=True)),
        ("Connection", "close"),
        ("Content-Length", str(len(body))),
        ("Content-Type", kind),
        ("Cache-Control", "no-cache"),
        ("X-Content-Type-Options", "nosniff"),
        ("Referrer-Policy", "no-referrer"),
    ])
    return Response(status, response.reason_phrase, headers, b"" if head else body)


async def serve(
    *,
    prefix: str,
    host: str = "127.0.0.1",
    port: int = 8765,
    rate: float = 60.0,
    status_file: Any = None,
    open_browser: bool = False,
    ready: Any = None,
) -> None:
    """Serve until cancelled. ``ready(url)`` is called once the socket listens."""
    from websockets.asyncio.server import serve as ws_serve

    files = static_files()
    loopback = is_loopback(host)
    sampler = Sampler(prefix, status_file)
    hub = Hub(encode(hello_message(prefix)))

    def process_request(connection: Any, request: Any) -> Any:
        method = getattr(request, "method", "GET")
        path = request.path.split("?", 1)[0]
        refused = check_request(method, path, request.headers, loopback)
        if refused is not None:
            status, reason = refused
            return _respond(connection, status, (reason + "\n").encode(), "text/plain", False)
        if path == "/ws":
            return None  # go on with the WebSocket handshake
        if path not in files:
            return _respond(connection, 404, b"not found\n", "text/plain", False)
        body, kind = files[path]
        return _respond(connection, 200, body, kind, method == "HEAD")

    async with ws_serve(
        hub.stream, host, port, process_request=process_request, compression=None,
        max_size=4096, server_header=None,
    ) as server:
        bound = server.sockets[0].getsockname()
        shown = f"[{bound[0]}]" if ":" in bound[0] else bound[0]
        url = f"http://{shown}:{bound[1]}/"
        if ready is not None:
            ready(url)
        if open_browser:
            webbrowser.open(url)
        try:
            await _sample_loop(sampler, hub, server, rate)
        finally:
            sampler.close()


async def _sample_loop(sampler: Sampler, hub: Hub, server: Any, rate: float) -> None:
    loop = asyncio.get_running_loop()
    due = loop.time()
    meta_due, channels = 0.0, None
    while True:
        connected = bool(server.connections)
        in_use = sampler.sample()
        now = loop.time()
        if connected:
            meta = None
            if in_use != channels or now >= meta_due:  # the table: on change, else 4 times/s
                meta, channels, meta_due = encode(sampler.meta()), in_use, now + META_PERIOD_S
            await hub.publish(sampler.poses(), meta)
        due += 1.0 / (rate if connected else IDLE_RATE_HZ)
        if due < now - 1.0:  # fell far behind (suspended, overloaded): do not catch up in a burst
            due = now
        await asyncio.sleep(max(0.0, due - now))


def run_server(**options: Any) -> int:
    """Run :func:`serve` until Ctrl-C or SIGTERM; print the URL once listening."""
    host, port = options.get("host", "127.0.0.1"), options.get("port", 8765)

    def ready(url: str) -> None:
        note = "" if is_loopback(host) else " (not loopback: anyone who can reach it sees the view)"
        print(f"rinions view: {url} (shared-memory prefix {options['prefix']!r}){note}",
              flush=True)

    async def main() -> None:
        task = asyncio.current_task()
        if sys.platform != "win32" and task is not None:
            asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, task.cancel)
        with contextlib.suppress(asyncio.CancelledError):
            await serve(ready=ready, **options)

    try:
        asyncio.run(main())
    except OSError as exc:
        reason = exc.strerror or str(exc)
        print(f"rinions: error: cannot listen on {host}:{port} ({reason}): choose another "
              "--port (0 = any free port) or --host", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    return 0
