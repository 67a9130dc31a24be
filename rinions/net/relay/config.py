"""The relay's settings: the original ``anm_server.conf`` file and the hosts allow list.

Config file (the original's six keys): ``Key value`` per line, ``#`` comments, a last line
without a newline still counts; an unknown key or a bad value is an error naming the line.
Allow list: full address, truncated address (``192.168.27`` = /24), address with a dotted mask
(possibly truncated, ``255.255.`` = /16), address with a prefix length, or a host name
(resolved once, optionally with a mask or prefix length).
"""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

from rinions.errors import ConfigError
from rinions.formats import (
    DEFAULT_DATA_PORT_MAX,
    DEFAULT_DATA_PORT_MIN,
    DEFAULT_LOGIN_PORT,
    DEFAULT_MAX_IDLE_TIME,
    KEY_LENGTH,
)

#: Registrants expire after this many seconds without TRANSFER or ALIVE: well above the
#: original client's 3-minute keep-alive.
DEFAULT_REGISTRANT_TIMEOUT = 600.0
DEFAULT_CONFIG_FILE = "/usr/local/etc/anm_server/anm_server.conf"
DEFAULT_TEMP_DIR = "/var/anm_server/"
DEFAULT_ALLOW_FILE = "/usr/local/etc/anm_server/hosts_access.allow"

_FULL_MASK = 0xFFFFFFFF


@dataclass(frozen=True)
class RelayConfig:
    """Everything the relay needs; ``from_file`` + ``replace`` for command-line overrides."""

    bind: str = "0.0.0.0"
    login_port: int = DEFAULT_LOGIN_PORT
    min_data_port: int = DEFAULT_DATA_PORT_MIN
    max_data_port: int = DEFAULT_DATA_PORT_MAX
    max_idle_time: float = float(DEFAULT_MAX_IDLE_TIME)  #: seconds an empty group lives
    registrant_timeout: float = DEFAULT_REGISTRANT_TIMEOUT
    group_key_prefix: bytes = b""
    hosts_allow_file: str | None = None
    temp_file_dir: str = DEFAULT_TEMP_DIR
    allow: AllowList | None = None  #: None: no access control
    max_registrants: int = 64  #: per group; bounds the fan-out amplification (9.3.7)
    datalog_dir: str | None = None  #: the original's ``-ld``
    housekeeping_interval: float = 1.0  #: seconds between expiry/idle checks
    reply_rate: float = 200.0  #: FORBIDDEN/ERROR/NG replies per second at most (9.3.7)
    #: Login budgets (issue 13): a group nobody has REGISTered into is "pending"; it is
    #: closed after ``pending_timeout`` s (original clients REGIST 0.5 s after LOGIN), at
    #: most ``max_pending_groups`` exist (None: as many as data ports), at most
    #: ``max_pending_per_prefix`` come from one /24, and one source address keeps at most
    #: ``max_groups_per_source`` groups it opened (pending or not) alive.
    pending_timeout: float = 4.0
    max_pending_groups: int | None = None
    max_pending_per_prefix: int = 16
    max_groups_per_source: int = 8
    #: Members of one group behind one source address (plain groups; carrier-grade NAT puts
    #: 21 or more behind one): bounds what forged REGISTs can point at one victim (finding 4).
    max_members_per_source: int = 24
    #: Data-log budgets per run (``-ld``): files, folders, bytes; see relay/datalog.py
    datalog_max_files: int = 1000
    datalog_max_folders: int = 200
    datalog_max_bytes: int = 1 << 30

    def __post_init__(self) -> None:
        if not 0 <= self.login_port <= 0xFFFF:
            raise ConfigError(
                f"--port {self.login_port}: give a UDP port from 1 to 65535 (0: any free one)"
            )
        if not 0 < self.min_data_port <= self.max_data_port <= 0xFFFF:
            raise ConfigError(
                f"MinUdpDataPort/MaxUdpDataPort (--min-port/--max-port): bad range "
                f"{self.min_data_port}-{self.max_data_port}: give 1 <= min <= max <= 65535"
            )
        if self.login_port and self.min_data_port <= self.login_port <= self.max_data_port:
            raise ConfigError(
                f"--port {self.login_port} lies inside the data-port range "
                f"{self.min_data_port}-{self.max_data_port}: move one of them"
            )
        if len(self.group_key_prefix) > KEY_LENGTH:
            raise ConfigError("GroupKeyPrefix (--prefix): longer than 16 characters")
        if self.max_idle_time <= 0:
            raise ConfigError(f"MaxIdleTime (--max-idle-time) {self.max_idle_time:g}: give "
                              "a number of seconds above 0")  # fmt: skip
        if self.registrant_timeout <= 0:
            raise ConfigError(f"--registrant-timeout {self.registrant_timeout:g}: give a number "
                              "of seconds above 0")  # fmt: skip
        if self.max_registrants < 1:
            raise ConfigError(f"--max-registrants {self.max_registrants}: a group needs room "
                              "for at least 1 member")  # fmt: skip
        if self.pending_timeout <= 0:
            raise ConfigError(f"--pending-timeout {self.pending_timeout:g}: give seconds above 0")
        budgets = (
            self.max_pending_per_prefix, self.max_groups_per_source, self.max_members_per_source
        )  # fmt: skip
        if min(budgets) < 1 or (self.max_pending_groups or 1) < 1:
            raise ConfigError(
                "max_pending_groups / max_pending_per_prefix / max_groups_per_source "
                "(--max-groups-per-source) / --max-members-per-source: give at least 1"
            )

    @property
    def pending_cap(self) -> int:
        """Pending groups allowed at once: the setting, or every data port."""
        if self.max_pending_groups is not None:
            return self.max_pending_groups
        return self.max_data_port - self.min_data_port + 1

    @classmethod
    def from_file(cls, path: str | Path, **overrides: object) -> RelayConfig:
        """Read an original config file; ``overrides`` (command line) win over it."""
        values = parse_config_text(Path(path).read_text(encoding="latin-1"), str(path))
        return replace(cls(), **{**values, **overrides})

    def with_allow_file(self, resolve: Callable[[str], str] = socket.gethostbyname) -> RelayConfig:
        """Load ``hosts_allow_file``; an unreadable file means no access control (5.10)."""
        if not self.hosts_allow_file:
            return self
        try:
            text = Path(self.hosts_allow_file).read_text(encoding="latin-1")
        except OSError:
            return replace(self, allow=None)
        return replace(self, allow=AllowList.parse(text, resolve))


def _whole_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{text!r} is not a whole number") from None


def _seconds(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{text!r} is not a number of seconds") from None


_KEYS: dict[str, tuple[str, Callable[[str], object]]] = {
    "minudpdataport": ("min_data_port", _whole_number),
    "maxudpdataport": ("max_data_port", _whole_number),
    "maxidletime": ("max_idle_time", _seconds),
    "groupkeyprefix": ("group_key_prefix", lambda v: v.encode("latin-1")),
    "hosts_allow_file": ("hosts_allow_file", str),
    "temp_file_dir": ("temp_file_dir", str),
}


KNOWN_KEYS = ("MinUdpDataPort, MaxUdpDataPort, MaxIdleTime, GroupKeyPrefix, Hosts_Allow_File, "
              "Temp_File_Dir")


def parse_config_text(text: str, where: str = "config") -> dict[str, object]:
    """``Key value`` lines -> RelayConfig field values; ConfigError naming the line for an
    unknown key or a bad value."""
    values: dict[str, object] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 1)
        spec = _KEYS.get(parts[0].lower())
        if spec is None:
            raise ConfigError(
                f"{where}:{lineno}: unknown key {parts[0]!r} (known: {KNOWN_KEYS})"
            )
        name, convert = spec
        if len(parts) < 2:
            raise ConfigError(f"{where}:{lineno}: {parts[0]} has no value")
        try:
            values[name] = convert(parts[1].strip())
        except ValueError as exc:
            raise ConfigError(f"{where}:{lineno}: {parts[0]}: {exc}") from exc
    return values


# --------------------------------------------------------------------------------------
# Allow list
# --------------------------------------------------------------------------------------


def _is_numeric(text: str) -> bool:
    return all(c.isdigit() or c == "." for c in text)


def _octets(text: str, what: str) -> tuple[int, int]:
    """(value, number of octets given) of a possibly truncated dotted quad."""
    parts = [p for p in text.strip(".").split(".") if p != ""] if text.strip(".") else []
    if not 1 <= len(parts) <= 4 or any(not p.isdigit() or int(p) > 255 for p in parts):
        raise ConfigError(f"allow list: bad {what} {text!r}")
    value = 0
    for i in range(4):
        value = (value << 8) | (int(parts[i]) if i < len(parts) else 0)
    return value, len(parts)


def _prefix_mask(bits: int) -> int:
    return (_FULL_MASK << (32 - bits)) & _FULL_MASK if bits else 0


@dataclass(frozen=True)
class AllowEntry:
    network: int  #: host-order IPv4
    mask: int  #: host-order mask (dotted masks are applied bit for bit)

    def matches(self, address: int) -> bool:
        return (address & self.mask) == (self.network & self.mask)


def parse_allow_entry(
    text: str, resolve: Callable[[str], str] = socket.gethostbyname
) -> AllowEntry:
    """One allow-list line (already stripped) -> network and mask."""
    address, _, mask_text = text.partition("/")
    address = address.strip()
    mask_text = mask_text.strip()
    if _is_numeric(address):
        network, given = _octets(address, "address")
        default_mask = _prefix_mask(8 * given)
    else:
        try:
            network, _ = _octets(resolve(address), "resolved address")
        except OSError as exc:
            raise ConfigError(f"allow list: cannot resolve {address!r}: {exc}") from exc
        default_mask = _FULL_MASK
    if not mask_text:
        mask = default_mask
    elif "." in mask_text:
        mask, _ = _octets(mask_text, "mask")
    elif mask_text.isdigit() and int(mask_text) <= 32:
        mask = _prefix_mask(int(mask_text))
    else:
        raise ConfigError(f"allow list: bad mask {mask_text!r}")
    return AllowEntry(network & mask, mask)


@dataclass(frozen=True)
class AllowList:
    """The hosts allow list; ``allows`` takes a dotted quad or a host-order integer."""

    entries: tuple[AllowEntry, ...] = field(default_factory=tuple)

    @classmethod
    def parse(cls, text: str, resolve: Callable[[str], str] = socket.gethostbyname) -> AllowList:
        return cls(tuple(parse_allow_entry(line, resolve) for line in _allow_lines(text)))

    def allows(self, address: str | int) -> bool:
        value = address if isinstance(address, int) else ip_to_int(address)
        return any(e.matches(value) for e in self.entries)


def _allow_lines(text: str) -> Iterable[str]:
    for raw in text.splitlines():
        line = raw.strip(" \t\r\n")
        if line and not line.startswith("#"):
            yield line


def ip_to_int(address: str) -> int:
    """Dotted quad -> host-order integer."""
    return int.from_bytes(socket.inet_aton(address), "big")
