"""The C fan-out (csrc/fanout.c): sendmmsg/recvmmsg results, truncation, portable builds."""

from __future__ import annotations

import shutil
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest
from tool_support import need

from rinions import _native

CSRC = Path(__file__).resolve().parents[1] / "csrc"
#: the C units under test (skipped without the C core; in CI the conftest fails that skip)
needs_native = pytest.mark.skipif(not _native.available("fanout"), reason="C core not built")


def receivers(n: int) -> list[socket.socket]:
    out = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(1.0)
        out.append(s)
    return out


def tables(socks):
    ffi, _ = _native.require("fanout")
    ips = np.array([int.from_bytes(socket.inet_aton("127.0.0.1"), "little")] * len(socks),
                   np.uint32)  # fmt: skip
    ports = np.array([socket.htons(s.getsockname()[1]) for s in socks], np.uint16)
    return ips, ports, ffi.from_buffer("uint32_t[]", ips), ffi.from_buffer("uint16_t[]", ports)


@needs_native
def test_fanout_to_all_and_to_picked_destinations():
    ffi, lib = _native.require("fanout")
    socks = receivers(70)  # more than one sendmmsg chunk
    _, _, ip_c, port_c = tables(socks)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        data = b"hello relay" * 10
        assert lib.rn_fanout_send(tx.fileno(), data, len(data), ip_c, port_c, ffi.NULL, 70) == 70
        assert all(s.recv(2048) == data for s in socks)
        picks = np.array([3, 69], np.int32)
        sent = lib.rn_fanout_send(tx.fileno(), b"x", 1, ip_c, port_c,
                                  ffi.from_buffer("int32_t[]", picks), 2)  # fmt: skip
        assert sent == 2
        assert socks[3].recv(16) == b"x" and socks[69].recv(16) == b"x"
        socks[4].settimeout(0.05)
        with pytest.raises(socket.timeout):
            socks[4].recv(16)
    for s in socks:
        s.close()


@needs_native
def test_recv_batch_reports_sources_and_truncation():
    ffi, lib = _native.require("fanout")
    (rx,) = receivers(1)
    rx.setblocking(False)
    slot, batch = lib.RN_FANOUT_SLOT, lib.RN_FANOUT_BATCH
    buf = ffi.new("unsigned char[]", slot * batch)
    lens, ips = ffi.new("int32_t[]", batch), ffi.new("uint32_t[]", batch)
    ports = ffi.new("uint16_t[]", batch)
    assert lib.rn_recv_batch(rx.fileno(), buf, slot, batch, lens, ips, ports) == 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        tx.sendto(b"a" * 100, rx.getsockname())
        tx.sendto(b"b" * (slot + 1), rx.getsockname())
        n = lib.rn_recv_wait(rx.fileno(), buf, slot, batch, lens, ips, ports, 0, 1000)
        while n < 2:
            n += lib.rn_recv_wait(rx.fileno(), buf + n * slot, slot, batch - n, lens + n,
                                  ips + n, ports + n, 0, 1000)  # fmt: skip
        assert (lens[0], lens[1]) == (100, -1)
        assert bytes(ffi.buffer(buf, 100)) == b"a" * 100
        assert socket.ntohs(ports[0]) == tx.getsockname()[1]
        assert socket.inet_ntoa(int(ips[0]).to_bytes(4, "little")) == "127.0.0.1"
    assert lib.rn_recv_wait(rx.fileno(), buf, slot, batch, lens, ips, ports, 100, 10) == 0
    rx.close()


@pytest.mark.parametrize("source", ["fanout.c", "relay_path.c", "net_rx.c", "nats_link.c"])
@pytest.mark.parametrize(
    ("compiler", "flags"),
    [
        ("cc", ["-D_GNU_SOURCE"]),  # Linux: sendmmsg / recvmmsg
        ("cc", ["-U__linux__"]),  # the portable loop (macOS, BSD)
        ("x86_64-w64-mingw32-gcc", []),  # Windows
    ],
)
def test_network_c_cores_compile_cleanly_everywhere(compiler, flags, source, tmp_path):
    """The relay's fan-out and fast path and the client's receive path: no Python, and
    warning-free on every platform branch."""
    tool = shutil.which(compiler) or (shutil.which("gcc") if compiler == "cc" else None)
    if tool is None:  # .ci/run installs mingw-w64: in CI the conftest fails this skip
        pytest.skip(f"{compiler} not installed")
    cmd = [tool, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", *flags, "-I", str(CSRC),
           "-I", str(CSRC / "net"), "-c", str(CSRC / "net" / source),
           "-o", str(tmp_path / "out.o")]  # fmt: skip
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_the_nats_link_declares_the_nats_c_client_as_its_own_header_does(tmp_path):
    """csrc/net/nats_link.c loads libnats at run time with declarations of its own: compiled
    against the client's nats.h (RN_NATS_HEADER), every function pointer must take the
    client's function without a cast and every status value must match."""
    header = Path("/usr/include/nats/nats.h")
    if not header.exists():  # .ci/run installs libnats-dev
        need(None, "the NATS C client's header (Debian: libnats-dev)")
    tool = shutil.which("cc") or shutil.which("gcc")
    cmd = [tool, "-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", "-D_GNU_SOURCE",
           "-DRN_NATS_HEADER", "-I", str(CSRC), "-I", str(CSRC / "net"), "-c",
           str(CSRC / "net" / "nats_link.c"), "-o", str(tmp_path / "out.o")]  # fmt: skip
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
