"""Hypothesis, short enough for every run (issue 13, "a fuzz run in CI"): proofs and trailers,
the relay's logic (plain and authenticated groups, datagrams also from the members' own
addresses) and the client's receive path (both engines) against random and mutated datagrams.
The long run is ``benchmarks/fuzz_protocol.py``."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from client_support import FakeRelay, pose, quick_config, running_client, wait_for
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rinions.formats import HEADER_SIZE, Command
from rinions.net import codec as p
from rinions.net.group_auth import ControlVerifier, GroupKeys, frame_counter, login_verify_key
from rinions.net.relay.auth_group import AuthGroup
from rinions.net.relay.config import ip_to_int
from rinions.net.relay.state import RelayCore

SECRET = "fuzzing the authenticated group"
KEYS = GroupKeys(SECRET, "NSL_FUZZ")
A, B = ip_to_int("10.0.0.1"), ip_to_int("10.0.0.2")
UA, UB = b"a" * 36, b"b" * 36
ATTACKERS = [(A, 5001), (A, 6001), (B, 5002), (ip_to_int("10.9.9.9"), 5001)]  # own ones too


@st.composite
def mutated(draw, seeds: list[bytes]) -> bytes:
    """A seed datagram with bytes flipped, cut, or extended."""
    data = bytearray(draw(st.sampled_from(seeds)))
    for _ in range(draw(st.integers(0, 4))):
        if data:
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    return bytes(data + draw(st.binary(max_size=40)))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_prove_anything(data):
    assert KEYS.open(data) is not None
    assert ControlVerifier(KEYS.verify_key).counter(data) is None
    assert login_verify_key(data) is None or len(data) == HEADER_SIZE + 37
    frame_counter(data)  # parses or says None, never raises


class Sink:
    def __init__(self) -> None:
        self.sent: list[tuple[bytes, tuple[str, int]]] = []

    def fanout(self, data, dests, idx):
        targets = dests.addresses if idx is None else [dests.addresses[i] for i in idx]
        self.sent += [(bytes(data), t) for t in targets]
        return len(targets)

    def sendto(self, data, ip, port):
        self.sent.append((bytes(data), (str(ip), port)))

    def hold(self):
        import contextlib

        return contextlib.nullcontext()

    def close(self):
        pass


def _group(authenticated: bool):
    from rinions.net.relay.config import RelayConfig

    core = RelayCore(RelayConfig(min_data_port=9001, max_data_port=9002), lambda port: Sink())
    login = p.login(b"NSL_FUZZ") + (KEYS.login_trailer() if authenticated else b"")
    h = p.decode_header(core.login(login, A, 0.0))
    g = next(iter(core.groups.values()))
    sign = KEYS.sign if authenticated else (lambda m: m)
    proofs = []  # what the members sent: an attacker may have captured them
    for uuid, ip, port in ((UA, A, 5001), (UB, B, 5002)):
        proofs += [sign(p.regist(h.key, uuid)), sign(p.alive(h.key, uuid, port, 0))]
        g.handle(proofs[-2], ip, port, 0.0)
        g.handle(proofs[-1], ip, port, 0.0)
    g.transport.sent.clear()
    return g, h.key, proofs


def _seeds(key: bytes, proofs: list[bytes]) -> list[bytes]:
    frame = p.encode_transfer(key, UA, 5001, 7, pose(0.4))
    return [frame, KEYS.seal(frame), *proofs, p.delete(key, UA, 5001), p.regist(key, UB),
            p.logout(key, UA, 5001), p.alive(key, UB, 5002, 1)]  # fmt: skip


@pytest.mark.parametrize("authenticated", [False, True], ids=["plain", "secret"])
def test_relay_logic_survives_fuzz_and_never_amplifies(authenticated):
    g, key, proofs = _group(authenticated)
    seeds = _seeds(key, proofs)

    @settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.lists(st.tuples(st.one_of(mutated(seeds), st.binary(max_size=200)),
                              st.sampled_from(ATTACKERS)), max_size=20))  # fmt: skip
    def run(batch):
        for data, (ip, port) in batch:
            before = len(g.transport.sent)
            g.handle(data, ip, port, 1.0)
            out = g.transport.sent[before:]
            # at most one reply, or one copy to each member, never larger than what came in
            assert len(out) <= max(1, len(g.members))
            assert all(len(d) <= max(len(data), HEADER_SIZE) for d, _ in out)
        if authenticated:  # no one without the secret moves, throttles or removes a member
            assert sorted((m.uuid_field, m.ip, m.nat_port) for m in g.members) == [
                (UA, A, 5001), (UB, B, 5002)]  # fmt: skip
            assert not g.period.any() and not g.unproven

    run()
    assert isinstance(g, AuthGroup) == authenticated


@pytest.mark.usefixtures("client_engine")
def test_the_receive_path_survives_fuzz_from_the_relays_address(shm_prefix):
    fake = FakeRelay()
    config = quick_config(fake.port, silence_timeout=30.0, group_secret=SECRET, group="NSL_FUZZ")
    try:
        with running_client(config, shm_prefix) as (client, shm):
            assert wait_for(lambda: fake.client_addr is not None)
            key = client.session.key
            other = b"c0ffee00-0000-4000-8000-000000000001"
            plain = p.encode_transfer(key, other, 5555, 9, pose(0.2))
            seeds = [plain, KEYS.seal(plain), p.delete(key, other, 1), p.server_delete(key, UA)]

            @settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
            @given(st.lists(st.one_of(mutated(seeds), st.binary(max_size=120)), max_size=30))
            def run(batch):
                for data in batch:
                    fake.inject(data)

            run()
            late = "c0ffee00-0000-4000-8000-000000000002"
            fake.inject(KEYS.seal(p.encode_transfer(key, late, 5555, 11, pose(0.7))))
            assert wait_for(lambda: shm.find_channel(late) is not None)  # still receiving
            assert client.joined and client.stats().state == "joined"
            assert set(shm.index_uuids()[1:]) <= {None, other.decode(), late}  # proven only
            frame = shm.read_channel(shm.find_channel(late))
            assert np.isfinite(frame.rotations).all() and np.isfinite(frame.positions).all()
            assert Counter(client.stats().drops)["internal_error"] == 0
            assert len(fake.of(Command.LOGIN)) == 1  # never thrown out of the group
    finally:
        fake.close()
