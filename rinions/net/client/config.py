"""Options of the network client, checked once so the session code can trust them.

The protocol fields are fixed-size (spec 5.2): the group name travels in the 16-character
key field and the animation UUID in the 36-character uuid field, so longer values would be
cut (the original even over-reads them, 9.1.6). They are refused here with a message that
names the option instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rinions.errors import ConfigError
from rinions.formats import (
    DEFAULT_CLIENT_PORT,
    DEFAULT_LOGIN_PORT,
    DEFAULT_MAX_KBPS,
    DEFAULT_UUID,
    KEY_LENGTH,
    UUID_LENGTH,
)
from rinions.net.client.relays import FAILOVER_SILENCE

SEND_POSITIONS = ("root", "all")
OUTPUT_MODES = ("net", "both")

DEFAULT_GROUP = "NSL_TEST"
DEFAULT_FPS = 30.0
DEFAULT_KEEPALIVE = 20.0  #: s; home routers forget UDP mappings after 30-120 s
REPLY_TIMEOUT = 5.0  #: s, LOGIN and REGIST (spec 5.11)
REGIST_WAIT = 0.5  #: s between LOGIN reply and REGIST (spec 5.6)


def _check_text(name: str, value: str, *, max_len: int, exact: bool) -> None:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{name} must be a non-empty string")
    if not value.isascii() or "\0" in value or not value.isprintable():
        raise ConfigError(f"{name} must be printable ASCII: {value!r}")
    if exact and len(value) != max_len:
        raise ConfigError(f"{name} must be exactly {max_len} characters, got {len(value)}")
    if len(value) > max_len:
        raise ConfigError(f"{name} must be at most {max_len} characters, got {len(value)}")


def _check_port(name: str, value: int, *, allow_zero: bool) -> None:
    low = 0 if allow_zero else 1
    if not isinstance(value, int) or not low <= value <= 0xFFFF:
        raise ConfigError(f"{name} must be a UDP port {low}..65535, got {value!r}")


@dataclass(frozen=True)
class ClientConfig:
    """Everything ``rinions run`` passes to the network client.

    Times are seconds. ``silence_timeout`` None means three keep-alive periods; the
    ``backoff_*`` pair bounds the delay between re-login attempts. Tests shrink these.
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_LOGIN_PORT
    group: str = DEFAULT_GROUP
    uuid: str = DEFAULT_UUID
    client_port: int = DEFAULT_CLIENT_PORT  #: 0 = any free port
    fps: float = DEFAULT_FPS
    keepalive: float = DEFAULT_KEEPALIVE
    max_kbps: int = DEFAULT_MAX_KBPS
    send_positions: str = "root"  #: "root": pelvis only (the original's default); "all"
    output: str = "net"  #: "net": local slot 0 cleared while joined (spec 1.6); "both"
    reply_timeout: float = REPLY_TIMEOUT
    regist_wait: float = REGIST_WAIT
    silence_timeout: float | None = None
    backoff_initial: float = 0.5
    backoff_max: float = 10.0
    #: a DELETE for our own UUID (the relay forgot us): join again (True) or stay out as
    #: the original does (False)
    rejoin_on_delete: bool = True
    #: remote channels: "auto" (a playout buffer when the jitter needs one), "off" (each
    #: frame written on arrival, as before), or a fixed playout delay in ms
    playout: str | float = "auto"
    #: s of silence after which a remote sender's channel is freed (0: kept until DELETE)
    release_after: float = 10.0
    #: shared by an authenticated group's members (``--group-secret``): frames and control
    #: messages carry proofs (rinions.net.group_auth); None: the original protocol
    group_secret: str | None = field(default=None, repr=False)
    #: every relay to try in turn, (host, port) each; empty: (host, port) alone
    relays: tuple[tuple[str, int], ...] = ()

    def __post_init__(self) -> None:
        _check_text("host", self.host, max_len=253, exact=False)
        _check_port("port", self.port, allow_zero=False)
        object.__setattr__(self, "relays", tuple(tuple(r) for r in self.relays))
        for host, port in self.relays:
            _check_text("relay host", host, max_len=253, exact=False)
            _check_port("relay port", port, allow_zero=False)
        _check_text("group", self.group, max_len=KEY_LENGTH, exact=False)
        _check_text("uuid", self.uuid, max_len=UUID_LENGTH, exact=True)
        _check_port("client_port", self.client_port, allow_zero=True)
        if not self.fps > 0:
            raise ConfigError(f"fps must be positive, got {self.fps!r}")
        if not self.keepalive > 0:
            raise ConfigError(f"keepalive must be positive, got {self.keepalive!r}")
        if not isinstance(self.max_kbps, int) or not 1 <= self.max_kbps <= 0xFFFF:
            raise ConfigError(f"max_kbps must be an integer 1..65535, got {self.max_kbps!r}")
        if self.send_positions not in SEND_POSITIONS:
            raise ConfigError(f"send_positions must be one of {SEND_POSITIONS}")
        if self.output not in OUTPUT_MODES:
            raise ConfigError(f"output must be one of {OUTPUT_MODES}")
        for name in (
            "reply_timeout", "regist_wait", "backoff_initial", "backoff_max", "release_after"
        ):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name} must not be negative")
        from rinions.net.client.playout import parse_playout

        object.__setattr__(self, "playout", parse_playout(self.playout))
        if self.group_secret is not None:
            from rinions.net.group_auth import check_secret

            check_secret(self.group_secret)
        if self.silence_timeout is not None and not self.silence_timeout > 0:
            raise ConfigError("silence_timeout must be positive")

    @property
    def relay_list(self) -> tuple[tuple[str, int], ...]:
        """The relays to join, in order of preference."""
        return self.relays or ((self.host, self.port),)

    @property
    def effective_silence_timeout(self) -> float:
        """Seconds without any datagram after which the relay counts as lost (with other
        relays to move to: at most FAILOVER_SILENCE)."""
        if self.silence_timeout is not None:
            return self.silence_timeout
        if len(self.relay_list) > 1:
            return min(3.0 * self.keepalive, FAILOVER_SILENCE)
        return 3.0 * self.keepalive
