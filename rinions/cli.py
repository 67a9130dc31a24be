"""The ``rinions`` command: parses the command line and hands the work to library modules.

``rinions`` with no subcommand (or starting with an option) means ``rinions run``. The run
options are generated from :class:`rinions.config.RunConfig`, so every flag also exists as a
TOML key and a ``RINIONS_*`` variable, and ``rinions config show`` prints the merged result.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import fields
from typing import NoReturn

from rinions import __version__, config
from rinions.errors import ConfigError, RinionsError

PROG = "rinions"
SUBCOMMANDS = (
    "run", "relay", "monitor", "view", "drivers", "devices", "target-bvh", "config", "netem",
    "convert",
)
OWN_LOGGING = ("relay",)  #: commands that set up logging themselves (log files, -d)

DESCRIPTION = """\
Live body motion onto Second Life / OpenSim avatars. Rinions reads a depth sensor
(Kinect, ASUS Xtion, PrimeSense) or a motion file, turns the body into joint rotations,
and hands them to a patched viewer through shared memory and to friends through an
animation relay server.
"""

EPILOG = """\
first steps:
  rinions                         play the bundled demo motion into shared memory
  rinions monitor                 watch what the viewer would read (in another terminal)
  rinions view --open             see every channel as a 3D skeleton in the browser
  rinions devices                 which sensors and SDKs this machine has
  rinions --driver openni2 --uuid YOUR-ANIMATION-UUID
                                  drive your avatar from an Xtion / Kinect via OpenNI2
  rinions --relay HOST --group KEY
                                  also join a group on an animation relay server
  rinions relay                   run a relay server (UDP 8200 and 8201-8299)

"rinions COMMAND --help" explains each command.
"""

#: Help sections of ``rinions run`` (every RunConfig key belongs to one).
RUN_SECTIONS: dict[str, tuple[str, ...]] = {
    "input": ("driver", "input", "driver_option", "mirror"),
    "avatar and group": ("uuid", "relay", "group", "group_secret", "user_name", "output",
                         "send_positions", "vmc_out"),
    "motion processing": ("filter", "window", "min_cutoff", "beta", "rotation_smoothing",
                          "bone_lengths", "confidence", "hold", "canceller", "limits",
                          "frame", "fps"),
    "running": ("record", "record_names", "seconds", "quiet", "json_status", "engine", "playout",
                "shm_prefix", "client_port", "keepalive", "max_kbps"),
}  # fmt: skip


def _flag(name: str) -> str:
    meta = config.RunConfig.__dataclass_fields__[name].metadata
    return meta["flag"] or "--" + name.replace("_", "-")


def add_run_options(parser: argparse.ArgumentParser, keys: Sequence[str] | None = None) -> None:
    """One flag per RunConfig key (or per one of ``keys``); absent flags stay absent so lower
    layers show through."""
    defaults = config.RunConfig()
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=argparse.SUPPRESS,
        help=f"TOML settings file (default: {config.default_config_path()} if it exists)",
    )
    by_name = {f.name: f for f in fields(config.RunConfig)}
    for title, section in RUN_SECTIONS.items():
        chosen = [k for k in section if keys is None or k in keys]
        group = parser.add_argument_group(title) if chosen else None
        for key in chosen:
            meta = by_name[key].metadata
            default = getattr(defaults, key)
            shown = "" if default in (None, {}, "", ()) else f" (default: {default})"
            kwargs: dict = {"dest": key, "default": argparse.SUPPRESS,
                            "help": meta["help"] + shown}
            if key in config.BOOLEAN_KEYS:
                kwargs["action"] = argparse.BooleanOptionalAction
            else:
                kwargs["metavar"] = meta["metavar"] or key.upper()
                if key in ("driver_option", "vmc_out"):
                    kwargs["action"] = "append"
            flags = [_flag(key)]
            if key == "quiet":
                flags.insert(0, "-q")
            group.add_argument(*flags, **kwargs)  # type: ignore[union-attr]


def _cli_values(args: argparse.Namespace) -> dict:
    return {k: v for k, v in vars(args).items() if k in config.KEYS}


def load_effective(args: argparse.Namespace) -> config.Effective:
    return config.load(_cli_values(args), config_file=getattr(args, "config", None))


# -- subcommand handlers -------------------------------------------------------------------


def _cmd_run(args: argparse.Namespace) -> int:
    from rinions import pipeline

    return pipeline.run(load_effective(args))


def _cmd_config(args: argparse.Namespace) -> int:
    effective = load_effective(args)
    if args.json:
        print(json.dumps(config.as_dict(effective), indent=2))
    else:
        print(config.render(effective), end="")
    return 0


def _cmd_drivers(args: argparse.Namespace) -> int:
    from rinions.drivers import registry

    infos = registry.list_drivers()
    if args.name:
        infos = [info for info in infos if info.name == args.name]
        if not infos:
            known = ", ".join(info.name for info in registry.list_drivers())
            raise ConfigError(f"no driver named {args.name!r} (drivers here: {known})")
    if args.json:
        print(json.dumps([info.__dict__ for info in infos], indent=2))
        return 0
    verbose = args.verbose or bool(args.name)
    for info in infos:
        state = "ready" if info.available else "cannot run"
        why = info.error or info.reason
        kind = f" {info.kind}" if info.kind else ""
        line = f"{info.name:<12} {info.origin:<8}{kind:<10} {state}"
        print(line + (f": {why}" if why else ""))
        if verbose:
            for key, default, meaning in info.options:
                print(f"    {key + '=' + default:<22} {meaning}")
            if not info.options:
                print("    (no options)")
    if verbose:
        print("Set an option with --driver-option KEY=VALUE (repeatable) or in the config file's "
              "driver_option table.")  # fmt: skip
    return 0


def _cmd_devices(args: argparse.Namespace) -> int:
    from rinions import devices

    data = devices.report()
    print(json.dumps(data, indent=2) if args.json else devices.format_report(data))
    return 0


def _cmd_monitor(args: argparse.Namespace) -> int:
    from rinions import monitor

    return monitor.run(
        prefix=args.prefix, once=args.once, as_json=args.json, interval=args.interval,
        window=args.window,
    )


def _delegate(module_name: str) -> tuple:
    """(add_arguments, run) of a module that owns its subcommand, imported lazily."""
    import importlib

    module = importlib.import_module(module_name)
    return module.add_arguments, module.run


# -- parser --------------------------------------------------------------------------------


class OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line that says where to look (not the whole usage text)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")

    run = sub.add_parser(
        "run",
        help="capture motion and drive the avatar (the default command)",
        description="Read motion from a driver, turn it into joint rotations and write them "
        "to the viewer's shared memory and/or stream them to a relay. Every option can also "
        "be set in the config file (key = option name with '_') or as RINIONS_<KEY>.",
    )
    add_run_options(run)
    run.set_defaults(handler=_cmd_run)

    relay = sub.add_parser(
        "relay",
        help="run an animation relay server that keeps a group's avatars in sync",
        description="Relay server compatible with the original anm_server: clients log in "
        "on the login port (UDP 8200) and stream on a data port of the group (8201-8299).",
    )
    _attach_delegate(relay, "rinions.relay")

    monitor = sub.add_parser(
        "monitor",
        help="show what the viewer reads from shared memory, live",
        description="Read the shared memory exactly as the patched viewer does and show "
        "every channel in use: UUID, live joints, root position, head and arm angles, age.",
    )
    monitor.add_argument("--prefix", default=None,
                         help="shared-memory name prefix (default: $RINIONS_SHM_PREFIX or '')")
    monitor.add_argument("--once", action="store_true", help="print one snapshot and exit")
    monitor.add_argument("--json", action="store_true", help="JSON output (for scripts)")
    monitor.add_argument("--interval", type=float, default=0.5, metavar="S",
                         help="refresh interval in seconds (default: 0.5)")
    monitor.add_argument("--window", type=float, default=0.3, metavar="S",
                         help="with --once: how long to watch for updates (default: 0.3)")
    monitor.set_defaults(handler=_cmd_monitor)

    view = sub.add_parser(
        "view",
        help="a live 3D view of every channel in the browser",
        description="Serve a page on this machine that draws every shared-memory channel as a "
        "3D skeleton, live, with UUID, age, rate and (when a client publishes them) delay and "
        "drops. Read-only; listens on 127.0.0.1 unless --host says otherwise.",
    )
    _attach_delegate(view, "rinions.view")

    drivers = sub.add_parser(
        "drivers", help="list input drivers (built-in and plugins) and whether each can run",
        description="List the input drivers found (built-in and installed plugins) and "
        "whether each can run on this machine, with the reason when not.",
    )
    drivers.add_argument("name", nargs="?", help="show only this driver, with its options")
    drivers.add_argument("-v", "--verbose", action="store_true",
                         help="also list every driver's options (KEY=default  meaning)")
    drivers.add_argument("--json", action="store_true", help="JSON output")
    drivers.set_defaults(handler=_cmd_drivers)

    devices = sub.add_parser(
        "devices", help="list attached depth sensors and which SDK bindings import",
        description="List attached Kinect v1/v2 and PrimeSense/ASUS Xtion sensors by USB "
        "vendor and product id, and which SDK bindings import here.",
    )
    devices.add_argument("--json", action="store_true", help="JSON output")
    devices.set_defaults(handler=_cmd_devices)

    target = sub.add_parser(
        "target-bvh",
        help="write the dummy target animation (BVH) to upload to Second Life / OpenSim",
        description="Write the looping dummy animation whose curves the patched viewer "
        "replaces with live data. Upload it, play it, and give its UUID to --uuid.",
    )
    _attach_delegate(target, "rinions.files.target")

    netem = sub.add_parser(
        "netem", help="rehearse a distant connection: delay, jitter and loss in front of a relay",
    )
    _attach_delegate(netem, "rinions.net.netem.command")

    convert = sub.add_parser(
        "convert", help="turn a motion file into an SL animation (.bvh) or numbers (.jsonl)",
        description="Apply the motion chain of 'rinions run' (the same motion options) to a "
        "motion file offline and write an uploadable BVH or JSON Lines of the viewer joints.",
    )
    _attach_delegate(convert, "rinions.convert")

    cfg = sub.add_parser("config", help="show the effective configuration",
                         description="Configuration commands.")
    cfg_sub = cfg.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = cfg_sub.add_parser(
        "show",
        help="print the effective settings and where each comes from",
        description="Print the effective settings (defaults < config file < RINIONS_* "
        "environment < command line) as TOML, with the source of each value. Accepts "
        "the options of 'rinions run' to show their effect.",
    )
    show.add_argument("--json", action="store_true", help="JSON output")
    add_run_options(show)
    show.set_defaults(handler=_cmd_config)
    return parser


def _attach_delegate(parser: argparse.ArgumentParser, module_name: str) -> None:
    try:
        add_arguments, run = _delegate(module_name)
    except Exception as exc:  # a missing or broken part must not take the other commands down
        message = f"this command is not available: {type(exc).__name__}: {exc}"
        parser.set_defaults(handler=lambda args: _unavailable(message))
        return
    add_arguments(parser)
    parser.set_defaults(handler=run)


def _unavailable(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 1


def _with_default_command(argv: list[str]) -> list[str]:
    if not argv:
        return ["run"]
    first = argv[0]
    if first in SUBCOMMANDS or first in ("-h", "--help", "--version"):
        return argv
    if first == "--config" and len(argv) > 2 and argv[2] in SUBCOMMANDS:
        # "rinions --config FILE config show": the file belongs to the command after it
        command, rest = argv[2], argv[3:]
        head = [command, rest.pop(0)] if command == "config" and rest else [command]
        return [*head, *rest, *argv[:2]]
    return ["run", *argv]


class _BriefFormatter(logging.Formatter):
    """``rinions: message`` without tracebacks: users get one line, developers RINIONS_LOG."""

    def format(self, record: logging.LogRecord) -> str:
        return f"{PROG}: {record.getMessage()}"


def setup_logging(environ: Mapping[str, str] = os.environ) -> None:
    """Warnings as single lines on stderr; ``RINIONS_LOG=debug`` (or info) shows everything."""
    level_name = environ.get("RINIONS_LOG", "").upper()
    root = logging.getLogger()
    if root.handlers:  # embedded use or tests: leave the host's logging alone
        return
    handler = logging.StreamHandler()
    if level_name in ("DEBUG", "INFO"):
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root.setLevel(level_name)
    else:
        handler.setFormatter(_BriefFormatter())
        root.setLevel(logging.WARNING)
    root.addHandler(handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rinions`` command; returns the exit status."""
    args_list = _with_default_command(list(sys.argv[1:] if argv is None else argv))
    if args_list[0] not in OWN_LOGGING:
        setup_logging()
    parser = build_parser()
    args = parser.parse_args(args_list)
    try:
        return int(args.handler(args) or 0)
    except ConfigError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except RinionsError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into `head` and friends: not an error
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - swallow the final flush
        return 0
