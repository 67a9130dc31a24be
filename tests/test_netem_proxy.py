"""The ``rinions netem`` proxy on loopback: both directions, one path per client, the relay's
LOGIN reply rewritten to a data port of the proxy's own, and the command's one-line errors."""

from __future__ import annotations

import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from rinions import cli
from rinions.formats import Command, Reply
from rinions.net import codec
from rinions.net.netem import LinkConfig, NetemProxy

ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = ("127.0.0.1", 0)


def udp(timeout: float = 2.0) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(LOOPBACK)
    sock.settimeout(timeout)
    return sock


@contextmanager
def proxy_to(target: socket.socket, up: LinkConfig, down: LinkConfig, **kw) -> Iterator[NetemProxy]:
    proxy = NetemProxy(LOOPBACK, target.getsockname(), up, down, seed=5, **kw)
    with proxy:
        yield proxy


def test_both_directions_are_delayed_and_replies_come_from_the_address_used():
    server, client = udp(), udp()
    with server, client, proxy_to(server, LinkConfig(delay_ms=30), LinkConfig(delay_ms=10)) as p:
        ups, rounds = [], []
        for i in range(20):
            sent = time.monotonic()
            client.sendto(b"ping %d" % i, p.address)
            data, source = server.recvfrom(100)
            ups.append(time.monotonic() - sent)
            assert data == b"ping %d" % i and source[0] == "127.0.0.1"
            server.sendto(b"pong %d" % i, source)
            data, source = client.recvfrom(100)
            rounds.append(time.monotonic() - sent)
            assert data == b"pong %d" % i and source == p.address
        assert min(ups) >= 0.030 and min(rounds) >= 0.040
        assert statistics.median(ups) < 0.030 + 0.005  # a loaded CI machine may add a little
        assert statistics.median(rounds) < 0.040 + 0.008
        stats = p.stats()
        assert stats["up"]["sent"] == stats["down"]["sent"] == 20
        assert stats["clients"] == 1 and stats["send_errors"] == 0


def test_each_client_gets_its_own_upstream_address_and_path():
    server, first, second = udp(), udp(), udp()
    with server, first, second, proxy_to(server, LinkConfig(), LinkConfig()) as p:
        sources = {}
        for name, sock in (("first", first), ("second", second)):
            sock.sendto(name.encode(), p.address)
            data, source = server.recvfrom(100)
            sources[data.decode()] = source
        assert sources["first"] != sources["second"]
        for name, sock in (("first", first), ("second", second)):
            server.sendto(b"back to " + name.encode(), sources[name])
            assert sock.recvfrom(100)[0] == b"back to " + name.encode()
        sock_again = first
        sock_again.sendto(b"first", p.address)
        assert server.recvfrom(100)[1] == sources["first"]  # the mapping holds, like a NAT
        assert p.stats()["clients"] == 2


def test_loss_and_duplication_count_per_direction():
    server, client = udp(0.5), udp()
    with server, client, proxy_to(server, LinkConfig(loss=1.0), LinkConfig()) as p:
        client.sendto(b"lost", p.address)
        with pytest.raises(socket.timeout):
            server.recvfrom(100)
        assert p.stats()["up"]["lost"] == 1
    server, client = udp(), udp()
    with server, client, proxy_to(server, LinkConfig(duplicate=1.0), LinkConfig()) as p:
        client.sendto(b"twice", p.address)
        assert [server.recvfrom(100)[0] for _ in range(2)] == [b"twice", b"twice"]


def test_a_datagram_held_for_reordering_leaves_when_nobody_overtakes_it():
    server, client = udp(), udp()
    up = LinkConfig(reorder=0.3, reorder_hold_ms=30)  # holds 3 in 7 of the lone ones
    with server, client, proxy_to(server, up, LinkConfig()) as p:
        waits = []
        for i in range(12):  # one at a time: nothing can overtake a held one
            sent = time.monotonic()
            client.sendto(b"%d" % i, p.address)
            assert server.recvfrom(100)[0] == b"%d" % i
            waits.append(time.monotonic() - sent)
        held = [w for w in waits if w >= 0.030]
        assert held and len(held) < len(waits)  # the seed holds some, not all
        assert p.stats()["up"]["reordered"] == 0  # released on time, still in order


def test_a_datagram_from_a_stranger_to_an_upstream_socket_is_dropped():
    server, client, stranger = udp(), udp(0.3), udp()
    with server, client, stranger, proxy_to(server, LinkConfig(), LinkConfig()) as p:
        client.sendto(b"hello", p.address)
        _, upstream = server.recvfrom(100)
        stranger.sendto(b"intruder", upstream)
        with pytest.raises(socket.timeout):
            client.recvfrom(100)
        deadline = time.monotonic() + 2
        while p.stats()["unsolicited"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert p.stats()["unsolicited"] == 1


def test_a_relays_login_reply_names_a_data_port_of_the_proxy():
    """A fake relay: LOGIN on one socket, the group's data port on another (spec 5.5)."""
    login_sock, data_sock, client = udp(), udp(), udp()
    with login_sock, data_sock, client, proxy_to(
        login_sock, LinkConfig(delay_ms=5), LinkConfig(delay_ms=5)
    ) as p:
        relay_data_port = data_sock.getsockname()[1]
        client.sendto(codec.login("NETEM_GROUP"), p.address)
        request, upstream = login_sock.recvfrom(100)
        assert codec.decode_header(request).key == b"NETEM_GROUP"
        login_sock.sendto(
            codec.patch_reply(request, Reply.OK, key=b"K" * 16, port=relay_data_port), upstream
        )
        answer, source = client.recvfrom(100)
        header = codec.decode_header(answer)
        assert source == p.address and header.reply == Reply.OK and header.key == b"K" * 16
        proxy_data_port = header.port
        assert proxy_data_port not in (relay_data_port, p.address[1])
        assert p.data_ports() == {relay_data_port: proxy_data_port}
        assert answer[:58] == codec.patch_reply(request, Reply.OK, key=b"K" * 16)[:58]

        # the client talks to the proxy's data port and reaches the relay's, same socket
        client.sendto(codec.regist(b"K" * 16, "u" * 36), ("127.0.0.1", proxy_data_port))
        regist, data_source = data_sock.recvfrom(100)
        assert codec.decode_header(regist).command == Command.REGIST
        assert data_source == upstream  # one upstream socket per client, whatever it talks to
        data_sock.sendto(codec.patch_reply(regist, Reply.OK, port=data_source[1]), data_source)
        reply, source = client.recvfrom(100)
        assert source == ("127.0.0.1", proxy_data_port)  # from the address the client used
        assert codec.decode_header(reply).port == upstream[1]  # the NAT port: not rewritten

        # the relay forwards frames to the NAT port; they reach the client from the data port
        frame = codec.alive(b"K" * 16, "u" * 36, upstream[1], 30)
        data_sock.sendto(frame, upstream)
        assert client.recvfrom(100) == (frame, ("127.0.0.1", proxy_data_port))

        # a second LOGIN of the same group reuses the data port
        client.sendto(codec.login("NETEM_GROUP"), p.address)
        request, upstream = login_sock.recvfrom(100)
        login_sock.sendto(codec.patch_reply(request, Reply.OK, port=relay_data_port), upstream)
        assert codec.decode_header(client.recvfrom(100)[0]).port == proxy_data_port
        assert p.stats()["rewritten_logins"] == 2


def test_without_rewriting_the_login_reply_passes_unchanged():
    login_sock, client = udp(), udp()
    with login_sock, client, proxy_to(
        login_sock, LinkConfig(), LinkConfig(), rewrite_login=False
    ) as p:
        client.sendto(codec.login("G"), p.address)
        request, upstream = login_sock.recvfrom(100)
        reply = codec.patch_reply(request, Reply.OK, port=8201)
        login_sock.sendto(reply, upstream)
        assert client.recvfrom(100)[0] == reply


# -- the command ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "status", "text"),
    [
        (["--listen", "0", "--to", "127.0.0.1:9", "--loss", "1.5"], 2, "--loss must be a fraction"),
        (["--listen", "0", "--to", "127.0.0.1:9", "--down-jitter-ms", "x"], 2, "--down-jitter-ms"),
        (["--listen", "0", "--to", "127.0.0.1:9", "--up-loss", "0.5", "--loss-burst", "1.1"], 2,
         "--loss-burst must be at least"),
        (["--to", "127.0.0.1:9"], 2, "--listen is required"),
        (["--listen", "0", "--to", "127.0.0.1:99999"], 2, "port must be a number"),
        (["--listen", "0", "--to", "no-such-host.invalid:9"], 1, "does not resolve"),
    ],
)  # fmt: skip
def test_user_errors_are_one_line(argv, status, text, capsys):
    assert cli.main(["netem", *argv]) == status
    err = capsys.readouterr().err
    assert text in err and err.count("\n") == 1 and "Traceback" not in err


def test_a_port_in_use_is_one_line(capsys):
    with udp() as busy:
        port = busy.getsockname()[1]
        assert cli.main(["netem", "--listen", str(port), "--to", "127.0.0.1:9"]) == 1
    err = capsys.readouterr().err
    assert "cannot bind" in err and err.count("\n") == 1


def test_per_direction_values_override_the_shared_ones():
    from rinions.net.netem.command import link_configs

    parser = cli.build_parser()
    args = parser.parse_args(["netem", "--delay-ms", "40", "--down-delay-ms", "60",
                              "--loss", "0.01", "--up-jitter-reorders"])  # fmt: skip
    up, down = link_configs(args)
    assert (up.delay_ms, down.delay_ms) == (40, 60)
    assert up.loss == down.loss == 0.01
    assert up.jitter_reorders and not down.jitter_reorders


@pytest.mark.slow
def test_the_command_runs_and_stops_on_sigterm(tmp_path):
    server = udp()
    with server:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rinions", "netem", "--listen", "127.0.0.1:0", "--to",
             f"127.0.0.1:{server.getsockname()[1]}", "--delay-ms", "20", "--seed", "3"],
            cwd=ROOT, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            first = proc.stderr.readline()
            assert "seed 3" in first, first
            port = int(first.split(" -> ")[0].rsplit(":", 1)[1])
            with udp() as client:
                client.sendto(b"through", ("127.0.0.1", port))
                assert server.recvfrom(100)[0] == b"through"
        finally:
            proc.terminate()
            _, rest = proc.communicate(timeout=15)
        assert proc.returncode == 0, rest
        assert "stopped" in rest and '"received": 1' in rest and "Traceback" not in rest


def test_help_defines_the_models(capsys):
    with pytest.raises(SystemExit):
        cli.main(["netem", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for fact in ("STANDARD DEVIATION", "KEEPS ORDER", "--jitter-reorders", "Gilbert-Elliott",
                 "mean B", "tail drop", "--up-X and --down-X", "--seed"):
        assert fact in text, fact
