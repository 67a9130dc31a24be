"""The relay's protocol logic without sockets: a recording transport and a fake clock."""

from __future__ import annotations

import contextlib
import random
import re

import numpy as np
import pytest

from rinions.formats import HDR_OFF_UUID, Command, Reply
from rinions.net import codec as p
from rinions.net.relay.config import AllowList, RelayConfig, ip_to_int
from rinions.net.relay.state import Group, RelayCore, new_relay_key

A = ip_to_int("10.0.0.1")
B = ip_to_int("10.0.0.2")
UA, UB, UC = (c * 36 for c in (b"a", b"b", b"c"))


class Recorder:
    """A Transport that records every datagram it is asked to send."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.sent: list[tuple[bytes, tuple[str, int]]] = []
        self.closed = False
        self.held = 0

    def fanout(self, data, dests, idx):
        targets = dests.addresses if idx is None else [dests.addresses[i] for i in idx]
        self.sent += [(bytes(data), t) for t in targets]
        return len(targets)

    def sendto(self, data, ip, port):
        self.sent.append(
            (bytes(data), (f"{ip >> 24}.{(ip >> 16) & 255}.{(ip >> 8) & 255}.{ip & 255}", port))
        )

    def hold(self):
        self.held += 1
        return contextlib.nullcontext()

    def close(self):
        self.closed = True

    def take(self):
        out, self.sent = self.sent, []
        return out


class World:
    def __init__(self, taken=(), datalog=None, **config):
        self.config = RelayConfig(**{"min_data_port": 9001, "max_data_port": 9003, **config})
        self.ports: dict[int, Recorder] = {}
        self.taken = set(taken)  #: ports another program holds
        self.core = RelayCore(self.config, self.open_port, datalog=datalog, rng=random.Random(1))
        self.now = 100.0

    def open_port(self, port):
        if port in self.taken:
            return None
        self.ports[port] = Recorder(port)
        return self.ports[port]

    def login(self, name=b"NSL_TEST", ip=A):
        out = self.core.login(p.login(name), ip, self.now)
        return None if out is None else p.decode_header(out)

    def group(self, name=b"NSL_TEST") -> Group:
        return self.core.groups[name]


def joined(**config):
    """A world with one group and registrants UA (10.0.0.1:5001) and UB (10.0.0.2:5002)."""
    w = World(**config)
    h = w.login()
    g = w.group()
    for uuid, ip, port in ((UA, A, 5001), (UB, B, 5002)):
        g.handle(p.regist(h.key, uuid), ip, port, w.now)
        g.handle(p.alive(h.key, uuid, port, 0), ip, port, w.now)  # proves it receives
    g.transport.take()
    return w, g


def transfer(g, uuid=UA, port=5001, msec=0, size=504):
    frame_bytes = bytes(size - 64)
    head = p.encode_header(p.Header(Command.TRANSFER, msec=msec, key=g.key, uuid=uuid, port=port,
                                    num=0, tsz=size))  # fmt: skip
    return head + frame_bytes


def test_relay_key_is_16_chars_of_the_original_alphabet():
    keys = {new_relay_key() for _ in range(50)}
    assert len(keys) == 50
    assert all(re.fullmatch(r"[A-Za-z0-9xX]{16}", k) for k in keys)


def test_login_new_and_same_group():
    w = World()
    first = w.login()
    assert first.reply == Reply.OK and 9001 <= first.port <= 9003 and len(first.key) == 16
    again = w.login(ip=B)
    assert (again.key, again.port) == (first.key, first.port)
    other = w.login(b"OTHER")
    assert other.port != first.port and other.key != first.key


def test_login_refusals():
    w = World(group_key_prefix=b"NSL_", allow=AllowList.parse("10.0.0.0/24"))
    assert w.login(b"BAD_NAME").reply == Reply.FORBIDDEN
    assert w.login(ip=ip_to_int("10.0.1.1")).reply == Reply.FORBIDDEN
    assert w.core.login(p.regist(b"NSL_" + b"k" * 12, UA), A, w.now)[1] == Reply.ERROR
    assert w.core.login(b"\x01" * 40, A, w.now) is None  # runt: no answer
    assert w.core.stats.drops == {"bad_prefix": 1, "forbidden": 1, "not_login": 1, "runt": 1}


def test_login_ng_when_range_exhausted_and_bind_failures_skipped():
    w = World(taken={9002})
    assert w.login(b"G1").reply == Reply.OK
    assert w.login(b"G2").reply == Reply.OK
    assert {g.port for g in w.core.groups.values()} == {9001, 9003}
    assert w.login(b"G3").reply == Reply.NG


def test_error_replies_are_rate_limited():
    w = World(group_key_prefix=b"NSL_", reply_rate=5)
    replies = [w.core.login(p.login(b"XX"), A, w.now) for _ in range(20)]
    assert sum(r is not None for r in replies) == 5
    assert w.core.stats.replies_suppressed == 15 and w.core.stats.drops["bad_prefix"] == 20


def test_regist_ok_dupli_alrdy():
    w = World()
    h = w.login()
    g = w.group()
    raw = p.regist(h.key, UA)
    g.handle(raw, A, 5001, w.now)
    (reply, addr), = g.transport.take()  # fmt: skip
    assert addr == ("10.0.0.1", 5001)
    assert reply == p.patch_reply(raw, Reply.OK, port=5001)
    g.handle(p.alive(h.key, UA, 5001, 0), A, 5001, w.now)  # it receives there
    g.handle(p.regist(h.key, UA.upper()), B, 6000, w.now)  # same UUID elsewhere
    assert p.decode_header(g.transport.take()[0][0]).reply == Reply.REGIST_DUPLI
    g.handle(raw, A, 5001, w.now)  # a repeated REGIST from the same socket
    assert p.decode_header(g.transport.take()[0][0]).reply == Reply.REGIST_ALRDY
    assert len(g.members) == 1


def test_a_member_that_never_proved_it_receives_loses_its_uuid_and_socket():
    """A REGIST nobody followed with an ALIVE from there (a blind squatter, a forged source)
    gives way to a REGIST of the UUID from elsewhere, and a socket registering another UUID
    replaces its old entry (a fuzzed REGIST from a member's socket cannot lock it out)."""
    w = World()
    h = w.login()
    g = w.group()
    g.handle(p.regist(h.key, UA), B, 6000, w.now)  # a squatter on A's UUID, never proven
    g.handle(p.regist(h.key, UA), A, 5001, w.now)
    assert [m.ip for m in g.members] == [A]
    g.handle(p.regist(h.key, UB), A, 5001, w.now)  # the same socket, another UUID
    assert [m.uuid_field for m in g.members] == [UB]
    replies = [p.decode_header(d).reply for d, _ in g.transport.take()]
    assert replies == [Reply.OK, Reply.OK, Reply.OK]


def test_transfer_forwarded_unchanged_to_all_including_sender():
    w, g = joined()
    data = transfer(g)
    out, size = g.stats.datagrams_out, g.stats.bytes_out
    g.handle(data, A, 40000, w.now)  # from another source port: identity is the header port
    sent = g.transport.take()
    assert sent == [(data, ("10.0.0.1", 5001)), (data, ("10.0.0.2", 5002))]
    assert g.stats.datagrams_out == out + 2 and g.stats.bytes_out == size + 2 * len(data)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda g: transfer(g)[:63], "runt"),
        (lambda g: b"\x04\x00\x00\x00" + b"Z" * 16 + transfer(g)[20:], "bad_key"),
        (lambda g: transfer(g, port=5999), "not_registered"),
        (lambda g: transfer(g, uuid=UC), "uuid_mismatch"),
        (lambda g: bytes([0x55]) + transfer(g)[1:], "unknown_command"),
        (lambda g: bytes([Command.LOG]) + transfer(g)[1:], "no_data_log"),
    ],
)
def test_bad_datagrams_dropped_and_counted(mutate, reason):
    w, g = joined()
    g.handle(mutate(g), A, 40000, w.now)
    assert g.transport.take() == []
    assert g.stats.drops == {reason: 1}


@pytest.mark.parametrize("command", [Command.TRANSFER, Command.TRANSFER_LOG, Command.ALIVE,
                                     Command.DELETE, Command.LOGOUT])  # fmt: skip
@pytest.mark.parametrize("uuid", [UB, UB.upper(), UC, b"\0" * 36], ids=["other", "OTHER",
                                                                      "unknown", "empty"])
def test_a_member_address_with_another_uuid_is_dropped(command, uuid):
    """Source IP and header port of member A, UUID of member B (or of nobody): not A."""
    w, g = joined()
    head = p.encode_header(p.Header(command, key=g.key, uuid=UA, port=5001, num=0, tsz=96))
    data = head[:HDR_OFF_UUID] + uuid + head[HDR_OFF_UUID + len(uuid) :] + bytes(32)
    g.handle(data, A, 5001, w.now + 5)
    assert g.transport.take() == []
    assert g.stats.drops == {"uuid_mismatch": 1}
    assert [m.uuid for m in g.members] == [UA, UB]
    assert g.last_seen.tolist() == [w.now, w.now] and g.last_activity == w.now


def test_transfer_log_cut_to_tsz_after_checking_it():
    w, g = joined()
    head = p.encode_header(p.Header(Command.TRANSFER_LOG, key=g.key, uuid=UA, port=5001, tsz=96))
    data = head + bytes(32) + b"LOGRECORDS"
    g.handle(data, A, 40000, w.now)
    assert [d for d, _ in g.transport.take()] == [data[:96]] * 2
    bad = head[:62] + (len(data) + 1).to_bytes(2, "big") + data[64:]
    g.handle(bad, A, 40000, w.now)
    assert g.transport.take() == [] and g.stats.drops["bad_tsz"] == 1


def test_rate_throttle_per_receiver():
    w, g = joined()
    g.handle(p.alive(g.key, UB, 5002, 10), B, 5002, w.now)  # B wants 10 fps
    assert g.period.tolist() == [0.0, 0.1]
    got = {5001: 0, 5002: 0}
    for i in range(90):  # 3 s of a 30 fps stream
        g.handle(transfer(g, msec=i), A, 40000, w.now + i / 30)
        for _, (_, port) in g.transport.take():
            got[port] += 1
    assert got[5001] == 90
    assert 29 <= got[5002] <= 31


def test_alive_rate_zero_keeps_period_and_alive_refreshes():
    w, g = joined()
    g.handle(p.alive(g.key, UA, 5001, 0), A, 5001, w.now + 50)
    assert g.period.tolist() == [0.0, 0.0] and g.last_seen[0] == w.now + 50


def test_delete_fanned_out_and_member_stays():
    w, g = joined()
    data = p.delete(g.key, UA, 5001)
    g.handle(data, A, 40001, w.now)
    assert g.transport.take() == [(data, ("10.0.0.1", 5001)), (data, ("10.0.0.2", 5002))]
    assert len(g.members) == 2


def test_logout_removes_member():
    w, g = joined()
    g.handle(p.logout(g.key, UA, 5001), A, 40001, w.now)
    assert [m.uuid for m in g.members] == [UB]
    g.handle(transfer(g, uuid=UB, port=5002), B, 40001, w.now)
    assert g.transport.take() == [(transfer(g, uuid=UB, port=5002), ("10.0.0.2", 5002))]


def test_expiry_by_time_announced_with_server_delete():
    w, g = joined(registrant_timeout=60)
    g.handle(p.alive(g.key, UB, 5002, 30), B, 5002, w.now + 50)
    w.core.housekeeping(w.now + 59)
    assert len(g.members) == 2
    held = g.transport.held
    w.core.housekeeping(w.now + 61)
    assert g.transport.held == held + 1  # the group is changed only while its port holds it
    assert [m.uuid for m in g.members] == [UB]
    announce = p.server_delete(g.key, UA)
    assert g.transport.take() == [(announce, ("10.0.0.1", 5001)), (announce, ("10.0.0.2", 5002))]
    h = p.decode_header(announce)
    assert (h.command, h.uuid, h.port, h.num, h.tsz, h.msec) == (Command.DELETE, UA, 0, 0, 0, 0)
    assert w.core.snapshot()["expired"] == 1


def test_idle_empty_group_closed_and_port_reused():
    w = World(min_data_port=9001, max_data_port=9001, max_idle_time=300, pending_timeout=1e6)
    first = w.login()
    transport = w.ports[first.port]
    w.core.housekeeping(w.now + 299)
    assert w.core.groups
    w.core.housekeeping(w.now + 301)
    assert not w.core.groups and transport.closed
    again = w.login()
    assert again.port == first.port and again.key != first.key
    snap = w.core.snapshot()
    assert snap["groups_closed"] == 1 and snap["groups"] == 1


def test_group_with_members_is_not_idle_closed():
    w, g = joined(max_idle_time=10, registrant_timeout=600)
    w.core.housekeeping(w.now + 100)
    assert w.core.groups


def test_group_full_refused():
    w, g = joined(max_registrants=2)
    g.handle(p.regist(g.key, UC), A, 5003, w.now)
    assert p.decode_header(g.transport.take()[0][0]).reply == Reply.NG
    assert g.stats.drops["group_full"] == 1


def test_counters_snapshot():
    w, g = joined()
    g.handle(transfer(g), A, 40000, w.now)
    snap = w.core.snapshot()
    assert snap["groups"] == 1 and snap["registrants"] == 2 and snap["logins"] == 1
    assert snap["datagrams_in"] == 1 + 2 + 2 + 1  # login, 2 regists, 2 alives, transfer
    assert snap["datagrams_out"] == 1 + 2 + 2


def test_data_log_sink_gets_log_family():
    class Sink:
        def __init__(self):
            self.got = []

        def handle(self, group, data, ip):
            self.got.append((group, data[0], ip))

    sink = Sink()
    w = World(datalog=sink)
    h = w.login()
    g = w.group()
    g.handle(p.regist(h.key, UA), A, 5001, w.now)
    start = p.encode_header(p.Header(Command.LOG_START, key=g.key, uuid=UA, port=5001, num=1))
    g.handle(start, A, 4000, w.now)
    g.handle(start, B, 4000, w.now)  # not a registrant
    assert sink.got == [(b"NSL_TEST", Command.LOG_START, "10.0.0.1")]
    assert np.isclose(g.last_seen[0], w.now)


def test_regist_from_outside_the_allow_list_dropped_silently():
    w = World(allow=AllowList.parse("10.0.0.1"))
    h = w.login()
    g = w.group()
    g.handle(p.regist(h.key, UB), B, 5002, w.now)
    assert g.transport.take() == [] and not g.members and g.stats.drops == {"forbidden": 1}
    g.handle(p.regist(h.key, UA), A, 5001, w.now)
    assert len(g.members) == 1
