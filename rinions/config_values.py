"""The values ``rinions run`` settings take: one parser per kind, each raising ValueError with
a text that says what the setting expects (``config`` names the key and where it came from)."""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Callable

from rinions import formats
from rinions.errors import ConfigError

_UUID_RE = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$", re.I)
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]*$")
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


# -- value parsers: each takes a str (env, command line) or a TOML value -----------------


def _text(value: Any) -> str:
    if not isinstance(value, str):
        raise ValueError(f"expected text, got {type(value).__name__}")
    return value


def _optional_text(value: Any) -> str | None:
    text = _text(value).strip()
    return text or None


def parse_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    text = _text(value).strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    raise ValueError("expected true or false")


def _number(value: Any, kind: type) -> float:
    if isinstance(value, bool):
        raise ValueError("expected a number, got a boolean")
    try:
        number = kind(value)
    except (TypeError, ValueError):
        raise ValueError(f"expected {'an integer' if kind is int else 'a number'}") from None
    if kind is float and number != number:  # NaN
        raise ValueError("expected a number")
    return number


def ranged(kind: type, low: float, high: float) -> Callable[[Any], Any]:
    def parse(value: Any) -> Any:
        number = _number(value, kind)
        if not low <= number <= high:
            raise ValueError(f"must be between {low:g} and {high:g}")
        return number

    return parse


def optional(parse: Callable[[Any], Any]) -> Callable[[Any], Any]:
    def parse_optional(value: Any) -> Any:
        if value is None or (isinstance(value, str) and value.strip().lower() in {"", "none"}):
            return None
        return parse(value)

    return parse_optional


def playout(value: Any) -> str | float:
    from rinions.net.client.playout import parse_playout

    try:
        return parse_playout(value)
    except ConfigError as exc:
        raise ValueError("must be auto, off or a delay in ms 0..5000") from exc


def choice(choices: tuple[str, ...]) -> Callable[[Any], str]:
    def parse(value: Any) -> str:
        text = _text(value).strip().lower()
        if text not in choices:
            raise ValueError(f"must be one of {', '.join(choices)}")
        return text

    return parse


def parse_uuid(value: Any) -> str:
    """An animation asset UUID: 36 characters, 8-4-4-4-12 hex digits."""
    text = _text(value).strip()
    if len(text) != formats.UUID_LENGTH or not _UUID_RE.match(text):
        raise ValueError(
            "must be the 36-character animation UUID, e.g. " + formats.DEFAULT_UUID
        )
    return text.lower()


def group(value: Any) -> str:
    text = _text(value).strip()
    if not 1 <= len(text) <= formats.KEY_LENGTH or not text.isascii() or not text.isprintable():
        raise ValueError(f"must be 1 to {formats.KEY_LENGTH} printable ASCII characters")
    return text


def group_secret(value: Any) -> str:
    from rinions.net.group_auth import MIN_SECRET_LENGTH

    text = _text(value)
    if len(text) < MIN_SECRET_LENGTH:
        raise ValueError(f"must be at least {MIN_SECRET_LENGTH} characters (a long random phrase)")
    return text


def user_name(value: Any) -> str:
    text = _text(value).strip()
    if not 1 <= len(text) <= formats.MAX_USER_NAME or not text.isascii():
        raise ValueError(f"must be 1 to {formats.MAX_USER_NAME} ASCII characters")
    return text


def name(value: Any) -> str:
    text = _text(value).strip()
    if not text or not _NAME_RE.match(text):
        raise ValueError("must be a name of letters, digits, '_', '.' or '-'")
    return text


def shm_prefix(value: Any) -> str:
    text = _text(value).strip()
    if len(text) > 64 or not _NAME_RE.match(text):
        raise ValueError("must be at most 64 letters, digits, '_', '.' or '-'")
    return text


def parse_relay(value: Any) -> tuple[str, int]:
    """``HOST[:PORT]`` (IPv6 as ``[::1]:8200``) -> (host, port); port defaults to 8200."""
    text = _text(value).strip()
    port_text = ""
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        if not sep or (rest and not rest.startswith(":")):
            raise ValueError("expected HOST[:PORT], IPv6 as [ADDR]:PORT")
        port_text = rest[1:]
    elif text.count(":") == 1:
        host, port_text = text.split(":")
    else:
        host = text
    if not host or any(c.isspace() for c in host):
        raise ValueError("expected HOST[:PORT]")
    port = formats.DEFAULT_LOGIN_PORT
    if port_text:
        if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
            raise ValueError("port must be 1..65535")
        port = int(port_text)
    return host, port


def parse_relays(value: Any) -> tuple[tuple[str, int], ...]:
    """``HOST[:PORT],HOST[:PORT],...`` -> the (host, port) pairs, in order (relay nodes
    joined through NATS: the client moves to the next when one goes silent)."""
    parts = [part.strip() for part in _text(value).split(",")]
    if not all(parts):
        raise ValueError("expected HOST[:PORT],HOST[:PORT],... without empty entries")
    relays = tuple(parse_relay(part) for part in parts)
    if len(set(relays)) != len(relays):
        raise ValueError("a relay is listed twice")
    return relays


def relay(value: Any) -> str:
    pairs = parse_relays(value)
    return ",".join(f"[{host}]:{port}" if ":" in host else f"{host}:{port}" for host, port in pairs)


def existing_file(value: Any) -> str:
    text = _text(value).strip()
    if Path(text).expanduser().is_dir():
        raise ValueError(f"{text} is a folder: give a motion file in it")
    if not Path(text).expanduser().is_file():
        raise ValueError(f"no such file: {text}")
    return str(Path(text).expanduser())


def bvh_output(value: Any) -> str:
    text = _text(value).strip()
    path = Path(text).expanduser()
    if path.suffix.lower() != ".bvh":
        raise ValueError("must be a file name ending in .bvh")
    if not path.parent.is_dir():
        raise ValueError(f"folder does not exist: {path.parent}")
    return str(path)


def output_file(value: Any) -> str:
    path = Path(_text(value).strip()).expanduser()
    if not path.parent.is_dir():
        raise ValueError(f"folder does not exist: {path.parent}")
    return str(path)


def vmc_targets(value: Any) -> tuple[str, ...]:
    """``HOST[:PORT]`` targets (port 39539): a TOML list, repeated flags or commas."""
    from rinions.vmc import parse_target

    parts = value if isinstance(value, (list, tuple)) else _text(value).split(",")
    targets = (parse_target(_text(p)) for p in parts if _text(p).strip())
    return tuple(f"{host}:{port}" for host, port in targets)


def limits(value: Any) -> str:
    text = _text(value).strip()
    if text.lower() in {"default", "off"}:
        return text.lower()
    return existing_file(text)


def driver_options(value: Any) -> dict[str, str]:
    """``{"k": "v"}`` (TOML table) or ``"k=v,k2=v2"`` / a list of ``"k=v"`` strings."""
    if isinstance(value, Mapping):
        items = [(str(k), v) for k, v in value.items()]
    else:
        parts = value if isinstance(value, (list, tuple)) else _text(value).split(",")
        items = []
        for part in parts:
            key, sep, val = _text(part).partition("=")
            if not sep or not key.strip():
                raise ValueError(f"expected KEY=VALUE, got {part!r}")
            items.append((key.strip(), _literal(val.strip())))
    return {k: v if isinstance(v, (bool, int, float)) else str(v) for k, v in items}


def _literal(text: str) -> bool | int | float | str:
    """``on``/``off``/``true``/``3``/``2.5`` typed as TOML would; anything else stays text."""
    lowered = text.lower()
    if lowered in _TRUE - {"1"}:
        return True
    if lowered in _FALSE - {"0"}:
        return False
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


# -- the table -----------------------------------------------------------------------------
