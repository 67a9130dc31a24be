"""The client's relay list (``--relay a,b,c``): parsing, the rotation rule, and moving to the
next relay when the current one is unreachable or goes silent (plain relays, no NATS)."""

from __future__ import annotations

import os
import time

import pytest
from client_support import make_uuid, quick_config, running_client, wait_for
from conftest import unique_prefix
from hypothesis import given
from hypothesis import strategies as st

from rinions import config
from rinions.errors import ConfigError
from rinions.net.client.config import ClientConfig
from rinions.net.client.relays import FAILOVER_SILENCE, RelayRotation
from rinions.net.relay.config import RelayConfig
from rinions.pipeline import client_config
from rinions.relay import RelayThread

_BASE = 39000 + (os.getpid() % 100) * 20


@given(st.integers(1, 6), st.lists(st.sampled_from(["fail", "join"]), max_size=30))
def test_rotation_moves_on_and_backs_off_only_after_a_whole_round(n, events):
    relays = [(f"h{i}", 8200 + i) for i in range(n)]
    rotation = RelayRotation(relays)
    index, streak = 0, 0
    for event in events:
        if event == "join":
            rotation.joined()
            streak = 0
        else:
            streak += 1
            index = (index + 1) % n
            assert rotation.failed() == (streak >= n)
        assert rotation.current == relays[index]


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("relay.org", (("relay.org", 8200),)),
        ("a:9000,b", (("a", 9000), ("b", 8200))),
        (" a , [::1]:8201 ", (("a", 8200), ("::1", 8201))),
    ],
)
def test_relay_lists_parse(text, want):
    assert config.parse_relays(text) == want
    effective = config.load({"relay": text}, environ={})
    assert effective.config.relay_addresses == want
    assert effective.config.relay_address == want[0]
    built = client_config(effective.config)
    assert built.relay_list == want and (built.host, built.port) == want[0]


@pytest.mark.parametrize(
    ("text", "fragment"),
    [("a,,b", "empty"), ("a:0", "1..65535"), ("a,a:8200", "twice"), ("a b", "HOST[:PORT]")],
)
def test_bad_relay_lists_are_one_line_naming_the_setting(text, fragment):
    with pytest.raises(ConfigError) as err:
        config.load({"relay": text}, environ={})
    message = str(err.value)
    assert "'relay'" in message and fragment in message and "\n" not in message


def test_client_config_checks_relays_and_shortens_silence_with_several():
    with pytest.raises(ConfigError, match="relay port"):
        ClientConfig(relays=(("a", 0),))
    one = ClientConfig(keepalive=20.0)
    several = ClientConfig(keepalive=20.0, relays=(("a", 8200), ("b", 8200)))
    assert one.effective_silence_timeout == 60.0
    assert several.effective_silence_timeout == FAILOVER_SILENCE
    assert ClientConfig(keepalive=0.5, relays=several.relays).effective_silence_timeout == 1.5


def _relay(i: int) -> RelayThread:
    low = _BASE + 10 * i
    return RelayThread(config=RelayConfig(min_data_port=low, max_data_port=low + 9)).start()


def test_client_starts_at_the_first_relay_that_answers_and_moves_on_when_it_goes_silent(
    shm_prefix,
):
    dead = _relay(0)
    dead_port = dead.login_port
    dead.stop()  # nobody answers there
    first, second = _relay(1), _relay(2)
    try:
        relays = (("127.0.0.1", dead_port), ("127.0.0.1", first.login_port),
                  ("127.0.0.1", second.login_port))  # fmt: skip
        cfg = quick_config(dead_port, uuid=make_uuid(), relays=relays, reply_timeout=0.3,
                           silence_timeout=0.8, keepalive=0.2)  # fmt: skip
        with running_client(cfg, unique_prefix("fo")) as (client, _):
            assert client.session.login_addr == relays[1]
            first.stop()
            stopped = time.monotonic()
            assert wait_for(lambda: client.session is not None
                            and client.session.login_addr == relays[2], timeout=5)  # fmt: skip
            assert time.monotonic() - stopped < 3.0
            assert client.stats().joins == 2
    finally:
        first.stop()
        second.stop()
