"""``rinions view``: a live 3D view of every shared-memory channel, in the browser.

A small local web server (:mod:`rinions.view.server`) reads shared memory as the patched viewer
does (:mod:`rinions.view.sampler`, through ``rinions monitor``'s reader) and streams every channel
over a WebSocket to one page (``static/``), which draws each as the SL default skeleton posed with
the channel's rotations and root position (three.js, vendored: no npm, no CDN). Delay, jitter
and drops come from a running client's status channel when there is one
(:mod:`rinions.view.status`).

This module stays light: the CLI imports it to build its parser, the web stack only on ``run``.
"""

from __future__ import annotations

import argparse

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


def _rate(text: str) -> float:
    value = float(text)
    if not 1.0 <= value <= 240.0:
        raise argparse.ArgumentTypeError("--rate must be between 1 and 240 frames per second")
    return value


def _port(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError("--port must be 0..65535 (0 = any free port)")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``rinions view``."""
    parser.add_argument("--host", default=DEFAULT_HOST,
                        help="address to listen on (default: 127.0.0.1, this machine only; "
                        "another address is reachable by others on the network)")
    parser.add_argument("--port", type=_port, default=DEFAULT_PORT,
                        help=f"TCP port (default: {DEFAULT_PORT}; 0 = any free port)")
    parser.add_argument("--open", action="store_true", help="open the page in the web browser")
    parser.add_argument("--prefix", default=None,
                        help="shared-memory name prefix (default: $RINIONS_SHM_PREFIX or '')")
    parser.add_argument("--rate", type=_rate, default=60.0, metavar="FPS",
                        help="frames sent to the page per second (default: 60)")
    parser.add_argument("--status-file", default=None, metavar="PATH",
                        help="a client's status channel (delay, jitter, drops); default: "
                        "status-<prefix>.json in $RINIONS_STATUS_DIR or the runtime dir")


def run(args: argparse.Namespace) -> int:
    """The ``rinions view`` command."""
    import sys
    from pathlib import Path

    from rinions.shm.segments import default_prefix

    try:
        from rinions.view.server import run_server
    except ImportError as exc:
        print(f"rinions: error: rinions view needs the 'websockets' package ({exc}): "
              "pip install websockets", file=sys.stderr)
        return 1
    prefix = default_prefix() if args.prefix is None else args.prefix
    return run_server(
        prefix=prefix, host=args.host, port=args.port, rate=args.rate,
        status_file=None if args.status_file is None else Path(args.status_file),
        open_browser=args.open,
    )
