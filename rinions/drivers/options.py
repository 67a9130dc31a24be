"""Typed driver options: what ``--driver-option KEY=VALUE`` accepts, its default, its meaning.

A driver declares ``options = {"speed": Option("time scale", 1.0, positive_number), ...}``; the
base class parses what the user gave (a bad value is one
:class:`~rinions.errors.DriverOptionError` line naming the option and what it takes) and fills in
the defaults, so ``self.config[key]`` is always of the declared type. A plain string instead of
an :class:`Option` (older plugins) is help text for an option taken as given, default None.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable, Union

from rinions.config_values import parse_bool
from rinions.errors import DriverOptionError

Parse = Callable[[Any], Any]  #: raises ValueError whose text says what the option expects


def as_given(value: Any) -> Any:
    return value


@dataclass(frozen=True)
class Option:
    """One driver option: its help line, its default (None: unset) and its parser."""

    help: str
    default: Any = None
    parse: Parse = as_given

    def default_text(self) -> str:
        """The default as a user would type it (``-`` for none)."""
        if self.default is None:
            return "-"
        if isinstance(self.default, bool):
            return "true" if self.default else "false"
        return str(self.default)


OptionSpec = Union[Option, str]

#: true/false, on/off, yes/no, 1/0; anything else is an error (``loop=maybe`` is not on). The
#: run options' own parser, so both spell booleans alike.
boolean = parse_bool


def _finite(value: Any) -> float:
    if isinstance(value, bool):
        raise ValueError("expected a number")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError("expected a number") from None
    if not math.isfinite(number):
        raise ValueError("expected a finite number")
    return number


def positive_number(value: Any) -> float:
    number = _finite(value)
    if number <= 0:
        raise ValueError("expected a number above 0")
    return number


def non_negative_number(value: Any) -> float:
    number = _finite(value)
    if number < 0:
        raise ValueError("expected a number of 0 or more")
    return number


def number_in(low: float, high: float) -> Parse:
    def parse(value: Any) -> float:
        number = _finite(value)
        if not low <= number <= high:
            raise ValueError(f"expected a number from {low:g} to {high:g}")
        return number

    return parse


def udp_port(value: Any) -> int:
    """A UDP port number 0..65535 (0: any free one)."""
    text = str(value).strip()
    if not text.isdigit() or not 0 <= int(text) <= 65535:
        raise ValueError("expected a UDP port from 0 to 65535")
    return int(text)


def choice(*choices: str) -> Parse:
    def parse(value: Any) -> str:
        text = str(value).strip().lower()
        if text not in choices:
            raise ValueError(f"expected one of {', '.join(choices)}")
        return text

    return parse


def user_choice(value: Any) -> str | int:
    """'nearest' or a whole-number user id (the SDK's tracking id)."""
    text = str(value).strip().lower()
    if text == "nearest":
        return text
    try:
        return int(text)
    except ValueError:
        raise ValueError("expected 'nearest' or a user id (a whole number)") from None


def existing_file(value: Any) -> str:
    path = os.fspath(value)
    if os.path.isdir(path):
        raise ValueError(f"expected a file, and {path} is a folder")
    if not os.path.exists(path):
        raise ValueError(f"expected an existing file, and there is no {path}")
    return path


def existing_folder(value: Any) -> str:
    path = os.fspath(value)
    if not os.path.isdir(path):
        raise ValueError(f"expected an existing folder, and there is no folder {path}")
    return path


def spec(entry: OptionSpec) -> Option:
    """The :class:`Option` of a declaration (plain help text for older plugins)."""
    return entry if isinstance(entry, Option) else Option(str(entry))


def parse_options(
    driver: str, declared: Mapping[str, OptionSpec], given: Mapping[str, Any]
) -> dict[str, Any]:
    """The given options parsed, with the declared defaults filled in; DriverOptionError naming
    the option for an unknown one or a bad value."""
    unknown = sorted(set(given) - set(declared))
    if unknown:
        known = ", ".join(sorted(declared)) or "none"
        raise DriverOptionError(
            f"driver {driver!r}: unknown option(s) {', '.join(unknown)} (known: {known}; "
            f"see 'rinions drivers {driver}')"
        )
    out: dict[str, Any] = {}
    for key, entry in declared.items():
        option = spec(entry)
        if key not in given or given[key] is None:
            if option.default is not None:
                out[key] = option.default
            continue
        try:
            out[key] = option.parse(given[key])
        except ValueError as exc:
            raise DriverOptionError(
                f"driver {driver!r}: option {key}={given[key]!r}: {exc} "
                f"(default {option.default_text()}; see 'rinions drivers {driver}')"
            ) from None
    return out
