"""A plain group's registration replaced from our own address is taken back.

Issue 13's fuzz found it: in a plain group the relay knows a member by its source address
(the original rule, which original clients need), so a REGIST of another UUID sent "from"
our exact address and port replaces our entry, and every frame we send is then dropped.
Our relay then announces a DELETE of our UUID, and the client REGISTers again from its
socket, which takes the entry back (first test). A relay that says nothing (the original
server's replacement, a lost DELETE) is caught by the echo watch: the client notices that
its own frames stopped coming back while it keeps sending and hears others, and probes
with a REGIST (second test, against a fake relay that stops echoing). On the old main it
stayed out until it happened to rejoin for another reason.
"""

from __future__ import annotations

import socket
import threading
import time

import pytest
from client_support import (
    FakeRelay,
    make_uuid,
    pose,
    quick_config,
    running_client,
    transfer,
    wait_for,
)

from rinions.formats import Command
from rinions.net import codec as protocol
from rinions.net.client.config import DEFAULT_KEEPALIVE
from rinions.net.client.receive import ECHO_AFTER
from rinions.net.netem.forge import ForgedSource
from rinions.relay import RelayThread


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def forge():
    raw = ForgedSource.make()
    if raw is None:
        pytest.skip("platform: raw sockets need root (CAP_NET_RAW)")
    yield raw
    raw.close()


def test_a_replaced_registration_is_taken_back_within_seconds(forge, shm_prefix) -> None:
    relay = RelayThread("127.0.0.1", 0).start()
    port = _free_port()
    a_cfg = quick_config(relay.login_port, group="NSL_ECHO", client_port=port,
                         keepalive=DEFAULT_KEEPALIVE, silence_timeout=30.0)  # fmt: skip
    b_cfg = quick_config(relay.login_port, group="NSL_ECHO", silence_timeout=30.0)
    seen = {"a": 0.0}

    def observe(uuid: str, channel: int, msec: int, frame) -> None:
        if uuid == a_cfg.uuid:
            seen["a"] = time.monotonic()

    stop = threading.Event()
    try:
        with running_client(a_cfg, shm_prefix + "a") as (a, _), \
                running_client(b_cfg, shm_prefix + "b", on_frame=observe) as (b, _):  # fmt: skip

            def stream() -> None:
                while not stop.wait(1 / 30):  # both: A keeps hearing B, never silence
                    a.send_frame(pose(0.3))
                    b.send_frame(pose(0.6))

            threading.Thread(target=stream, daemon=True).start()
            assert wait_for(lambda: seen["a"] > 0)
            session = a.session
            assert session is not None
            squat = protocol.regist(session.key, make_uuid(4242))
            forge.send(squat, ("127.0.0.1", port), session.data_addr)
            forged_at = time.monotonic()
            assert wait_for(lambda: time.monotonic() - seen["a"] > 0.5, timeout=3), (
                "the forged REGIST replaced A's entry (A's frames dropped)"
            )
            assert wait_for(lambda: seen["a"] > forged_at + 0.6, timeout=8)
            assert seen["a"] - forged_at < 6.0  # 2 s without an echo, then a REGIST
            assert a.stats().joins == 1  # taken back in place, not by joining again
    finally:
        stop.set()
        relay.stop()


def test_own_frames_no_longer_echoed_means_a_regist_probe(shm_prefix) -> None:
    fake = FakeRelay()
    cfg = quick_config(fake.port, keepalive=DEFAULT_KEEPALIVE, silence_timeout=30.0)
    other = make_uuid(77)
    echo = {"on": True}
    stop = threading.Event()
    try:
        with running_client(cfg, shm_prefix) as (client, _):

            def play() -> None:
                n = 0
                while not stop.wait(1 / 30):
                    n += 1
                    client.send_frame(pose(0.2))
                    fake.inject(transfer(other, (100 + 33 * n) % 60000, 0.4))  # never silent
                    if echo["on"]:
                        fake.inject(transfer(cfg.uuid, (100 + 33 * n) % 60000, 0.2))

            threading.Thread(target=play, daemon=True).start()
            time.sleep(ECHO_AFTER + 1.0)
            assert len(fake.of(Command.REGIST)) == 1  # the join's: no probe while echoed
            echo["on"] = False
            stopped = time.monotonic()
            assert wait_for(lambda: len(fake.of(Command.REGIST)) >= 2, timeout=ECHO_AFTER + 3)
            probe_at = fake.of(Command.REGIST)[1][0]
            assert ECHO_AFTER - 0.2 < probe_at - stopped < ECHO_AFTER + 1.5
            assert client.stats().joins == 1
    finally:
        stop.set()
        fake.close()
