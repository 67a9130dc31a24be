"""Effective settings of ``rinions run``: defaults < TOML file < ``RINIONS_*`` < command line.

Every setting is one field of :class:`RunConfig`; the field's metadata carries its parser
and help text, so the command-line flags, the environment variable names, the TOML keys and
``rinions config show`` all come from that one table. A value from any source goes through
the same parser, and a bad one raises a single :class:`~rinions.errors.ConfigError` that
names the key and where the value came from.

The TOML file holds the keys at top level (or under a ``[run]`` table); it is the file given
with ``--config`` (or ``$RINIONS_CONFIG``), else ``config.toml`` in the user's config folder
when it exists.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import platformdirs

from rinions import config_values as values
from rinions import formats
from rinions.config_values import parse_bool, parse_relay, parse_relays, parse_uuid  # noqa: F401 (re-exported)
from rinions.errors import ConfigError

log = logging.getLogger(__name__)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python < 3.11 only
    import tomli as tomllib

ENV_PREFIX = "RINIONS_"
CONFIG_ENV = "RINIONS_CONFIG"
CONFIG_FILE_NAME = "config.toml"
OUTPUTS = ("auto", "shm", "net", "both")
FILTERS = ("oneeuro", "sma", "wma", "ema", "none")

DEFAULT = "default"
COMMAND_LINE = "command line"

def _option(
    default: Any,
    parse: Callable[[Any], Any],
    help: str,
    *,
    metavar: str | None = None,
    flag: str | None = None,
    cli: bool = True,
) -> Any:
    meta = {"parse": parse, "help": help, "metavar": metavar, "flag": flag, "cli": cli}
    if isinstance(default, dict):
        return field(default_factory=dict, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class RunConfig:
    """Every setting of ``rinions run``; see ``rinions config show`` for the effective values."""

    driver: str = _option("auto", values.name, "input driver: auto (a sensor, else the demo), "
                          "demo, synthetic, file, vmc, openni2, kinect, a plugin, or none "
                          "(watch a group only)", metavar="NAME")
    input: str | None = _option(None, values.optional(values.existing_file),
                                "motion file for the file driver (.bvh or positions file)",
                                metavar="PATH")
    driver_option: dict = _option({}, values.driver_options,
                                  "driver option KEY=VALUE (repeatable; see 'rinions drivers "
                                  "NAME')", metavar="KEY=VALUE")
    uuid: str = _option(formats.DEFAULT_UUID, parse_uuid,
                        "UUID of your uploaded target animation (36 characters)")
    relay: str | None = _option(None, values.optional(values.relay),
                                "animation relay server to join, HOST[:PORT] (port 8200); "
                                "several, comma-separated, are tried in turn",
                                metavar="HOST[:PORT],...")
    group: str = _option("NSL_TEST", values.group, "group key shared by everyone who should see "
                         "each other (up to 16 characters)", metavar="KEY")
    group_secret: str | None = _option(None, values.optional(values.group_secret),
                                       "secret shared by an authenticated group's members: "
                                       "only they can send frames into it or control their "
                                       "membership (docs/guide.md, 'Authenticated groups')",
                                       metavar="SECRET")
    user_name: str = _option("Rinions_User", values.user_name, "your name in the group's logs",
                             metavar="NAME")
    output: str = _option("auto", values.choice(OUTPUTS),
                          "where frames go: shm (this viewer), net (relay only; the viewer "
                          "sees the echo), both; auto = net with --relay, else shm",
                          metavar="auto|shm|net|both")
    fps: float = _option(30.0, values.ranged(float, 0.0, 1000.0),
                         "output frame-rate cap, frames per second (0 = no cap)")
    mirror: bool = _option(True, parse_bool, "mirror the motion like a mirror image")
    vmc_out: tuple = _option((), values.vmc_targets, "also send the motion to a VMC receiver "
                             "(VSeeFace, Warudo, EVMC4U), HOST[:PORT] (repeatable)",
                             metavar="HOST[:PORT]")
    send_positions: bool = _option(False, parse_bool,
                                   "also send joint positions other than the root")
    filter: str = _option("oneeuro", values.choice(FILTERS),
                          "position smoothing: oneeuro, sma/wma/ema moving averages, none",
                          metavar="NAME")
    window: int = _option(3, values.ranged(int, 1, 15), "moving-average window, frames (1-15)",
                          metavar="N")
    # min_cutoff and beta: rinions.motion.filters.DEFAULT_MIN_CUTOFF / DEFAULT_BETA (tested)
    min_cutoff: float = _option(0.5, values.ranged(float, 1e-3, 100.0),
                                "One Euro minimum cut-off frequency, Hz", metavar="HZ")
    beta: float = _option(90.0, values.ranged(float, 0.0, 1000.0), "One Euro speed coefficient",
                          metavar="B")
    rotation_smoothing: str = _option("none", values.choice(("none", "ema", "sma", "wma")),
                                      "quaternion smoothing over 'window' frames: none, "
                                      "ema, sma, wma", metavar="NAME")
    bone_lengths: bool = _option(True, parse_bool,
                                 "drop joints at impossible bone lengths (learned per user)")
    confidence: float | None = _option(None, values.optional(values.ranged(float, 0.0, 1.0)),
                                       "joint confidence threshold 0-1 (default: the "
                                       "SDK's own, 0.7 for NiTE)", metavar="C")
    hold: float = _option(0.5, values.ranged(float, 0.0, 60.0),
                          "seconds a lost joint keeps its last value", metavar="S")
    canceller: bool = _option(True, parse_bool, "vibration canceller (joint constraints)")
    limits: str = _option("default", values.limits,
                          "joint rotation limits: default, off or a joint_restriction.txt file",
                          metavar="default|off|FILE")
    frame: str = _option("parent", values.choice(("parent", "root")),
                         "rotations relative to the parent joint (viewer) or the root (the "
                         "original's exact form)", metavar="parent|root")
    record: str | None = _option(None, values.optional(values.bvh_output),
                                 "record the motion to a BVH file (split into 60 s parts; only "
                                 "joints that move after the first frame are kept by the "
                                 "uploader)", metavar="OUT.bvh")
    record_names: str = _option("sl", values.choice(("sl", "qavimator")),
                                "joint names of --record files: sl (mPelvis..., current viewers) "
                                "or qavimator (root 'hip', for the importers of 2012-13 viewers)",
                                metavar="sl|qavimator")
    seconds: float | None = _option(None, values.optional(values.ranged(float, 0.0, 1e9)),
                                    "stop after this many seconds", metavar="N")
    quiet: bool = _option(False, parse_bool, "no status line, only errors")
    json_status: str | None = _option(None, values.optional(values.output_file),
                                      "append the status figures as JSON lines to FILE",
                                      metavar="FILE")
    engine: str = _option("auto", values.choice(("auto", "c", "python")),
                          "implementation of the solver, wire codec and receive path: auto (C "
                          "where built), c, or python (the pure-Python reference: same results, "
                          "slower)", metavar="auto|c|python")
    shm_prefix: str = _option("", values.shm_prefix,
                              "shared-memory name prefix (empty = the viewer's names)",
                              metavar="PREFIX")
    client_port: int = _option(formats.DEFAULT_CLIENT_PORT, values.ranged(int, 0, 65535),
                               "local UDP port for relay data (0 = any free port)",
                               metavar="PORT")
    keepalive: float = _option(20.0, values.ranged(float, 1.0, 600.0),
                               "seconds between keep-alives to the relay", metavar="S")
    max_kbps: int = _option(formats.DEFAULT_MAX_KBPS, values.ranged(int, 1, 2000),
                            "maximum incoming bandwidth, kbit/s", metavar="KBPS")
    playout: str | float = _option("auto", values.playout,
                                   "remote avatars: auto (a playout buffer only when the "
                                   "network's jitter needs one), off (shown on arrival), or "
                                   "a fixed playout delay in ms", metavar="auto|off|MS")

    @property
    def relay_address(self) -> tuple[str, int] | None:
        return self.relay_addresses[0] if self.relay else None

    @property
    def relay_addresses(self) -> tuple[tuple[str, int], ...]:
        """Every relay of ``relay``, in order (empty without one)."""
        return parse_relays(self.relay) if self.relay else ()

    @property
    def effective_output(self) -> str:
        """``output`` with ``auto`` resolved."""
        if self.output == "auto":
            return "net" if self.relay else "shm"
        return self.output

    @property
    def writes_shm(self) -> bool:
        return self.effective_output in ("shm", "both")

    @property
    def uses_network(self) -> bool:
        return self.effective_output in ("net", "both")


KEYS: tuple[str, ...] = tuple(f.name for f in fields(RunConfig))
#: Keys of earlier versions -> today's (every key is now its option's name); read with a warning.
RENAMED_KEYS: dict[str, str] = {"rotation_frame": "frame", "driver_options": "driver_option"}
BOOLEAN_KEYS = frozenset(f.name for f in fields(RunConfig) if f.type in ("bool", bool))


def env_name(key: str) -> str:
    return ENV_PREFIX + key.upper()


@dataclass(frozen=True)
class Effective:
    """The merged configuration and, per key, where its value came from."""

    config: RunConfig
    sources: Mapping[str, str]
    file: Path | None = None


def default_config_path() -> Path:
    """``config.toml`` in the user's config folder (platform-specific)."""
    return platformdirs.user_config_path("rinions", appauthor=False) / CONFIG_FILE_NAME


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: {exc}") from None
    run = data.pop("run", {})
    if not isinstance(run, dict):
        raise ConfigError(f"config file {path}: [run] must be a table")
    merged = {k: v for k, v in data.items() if not isinstance(v, dict) or k in _TABLE_KEYS}
    merged.update(run)
    merged = _renamed(merged, f"config file {path}", lambda key: key)
    unknown = sorted(set(merged) - set(KEYS))
    if unknown:
        raise ConfigError(
            f"config file {path}: unknown key {unknown[0]!r} (known keys: {', '.join(KEYS)})"
        )
    return merged


_TABLE_KEYS = frozenset({"driver_option", "driver_options"})


def _renamed(layer: Mapping[str, Any], where: str, spell: Callable[[str], str]) -> dict[str, Any]:
    """``layer`` with the keys of earlier versions under today's names, each with a warning."""
    out = dict(layer)
    for old, new in RENAMED_KEYS.items():
        if old in out:
            log.warning("%s: %s is now called %s; the old name is read for one more release",
                        where, spell(old), spell(new))
            value = out.pop(old)
            out.setdefault(new, value)
    return out


def _config_file(explicit: str | os.PathLike | None, environ: Mapping[str, str]) -> Path | None:
    if explicit:
        path = Path(explicit).expanduser()
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        return path
    if environ.get(CONFIG_ENV):
        path = Path(environ[CONFIG_ENV]).expanduser()
        if not path.is_file():
            raise ConfigError(f"config file not found: {path} (from {CONFIG_ENV})")
        return path
    path = default_config_path()
    return path if path.is_file() else None


def _parse(key: str, value: Any, source: str) -> Any:
    parse = RunConfig.__dataclass_fields__[key].metadata["parse"]
    try:
        return parse(value)
    except ValueError as exc:
        shown = "(not shown)" if key in SECRET_KEYS else repr(value)
        raise ConfigError(f"bad value for {key!r} from {source}: {shown}: {exc}") from None


def load(
    cli: Mapping[str, Any] | None = None,
    *,
    config_file: str | os.PathLike | None = None,
    environ: Mapping[str, str] | None = None,
) -> Effective:
    """Merge defaults, the TOML file, ``RINIONS_*`` variables and ``cli`` (in that order).

    ``cli`` holds only the options the user actually gave. Raises ConfigError naming the
    key on the first bad value.
    """
    environ = os.environ if environ is None else environ
    values = {f.name: getattr(RunConfig(), f.name) for f in fields(RunConfig)}
    sources = dict.fromkeys(KEYS, DEFAULT)
    path = _config_file(config_file, environ)
    layers: list[tuple[str, Mapping[str, Any]]] = []
    if path is not None:
        layers.append((f"config file {path}", _read_toml(path)))
    env_keys = (*KEYS, *RENAMED_KEYS)
    env_layer = {k: environ[env_name(k)] for k in env_keys if env_name(k) in environ}
    env_layer = _renamed(env_layer, "environment", env_name)
    layers.append(("environment", env_layer))
    layers.append((COMMAND_LINE, {k: v for k, v in (cli or {}).items() if k in values}))
    for origin, layer in layers:
        for key, raw in layer.items():
            source = f"{env_name(key)}" if origin == "environment" else origin
            values[key] = _parse(key, raw, source)
            sources[key] = source
    config = RunConfig(**values)
    _check_combination(config, sources)
    return Effective(config, sources, path)


def _check_combination(config: RunConfig, sources: Mapping[str, str]) -> None:
    if config.output in ("net", "both") and not config.relay:
        raise ConfigError(
            f"bad value for 'output' from {sources['output']}: {config.output!r} needs a "
            "relay (set 'relay', e.g. --relay HOST[:PORT])"
        )
    if config.driver == "none" and not config.uses_network:
        raise ConfigError("driver 'none' only watches a group: set 'relay' (--relay HOST[:PORT])")
    if config.driver == "file" and not config.input and "path" not in config.driver_option:
        raise ConfigError("the file driver needs 'input' (--input PATH)")


def replace(effective: Effective, **changes: Any) -> Effective:
    """A copy with some values changed (by the program, not the user)."""
    sources = dict(effective.sources)
    sources.update(dict.fromkeys(changes, "program"))
    return Effective(dataclasses.replace(effective.config, **changes), sources, effective.file)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        inner = ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items())
        return "{ " + inner + " }" if inner else "{}"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


SECRET_KEYS = frozenset({"group_secret"})  #: settings `config show` never prints


def render(effective: Effective) -> str:
    """The effective configuration as TOML (a valid config file), each key's source noted."""
    lines = [f"# config file: {effective.file or f'none (default place: {default_config_path()})'}"]
    for key in KEYS:
        value = getattr(effective.config, key)
        source = effective.sources[key]
        if value is None:
            lines.append(f"# {key} is not set ({source})")
        elif key in SECRET_KEYS:  # never printed
            lines.append(f"# {key} is set ({source}; not shown)")
        else:
            lines.append(f"{key} = {_toml_value(value)}  # {source}")
    return "\n".join(lines) + "\n"


def as_dict(effective: Effective) -> dict[str, Any]:
    """JSON-friendly view: values and sources."""
    return {
        "file": str(effective.file) if effective.file else None,
        "values": {
            k: "<set>" if k in SECRET_KEYS and getattr(effective.config, k) else
            getattr(effective.config, k)
            for k in KEYS
        },
        "sources": dict(effective.sources),
    }
