"""The relay's data log (-ld): JText blocks per user, names that cannot escape the dir."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from rinions.formats import Command, Flag
from rinions.frame import PoseFrame
from rinions.net import codec as p
from rinions.net.relay.datalog import DataLog, safe_component

KEY = b"K" * 16
UUID = b"u" * 36


def log_start(name: bytes) -> bytes:
    head = p.encode_header(p.Header(Command.LOG_START, key=KEY, uuid=UUID, num=1))
    return head + struct.pack("<HH16s", Flag.NAME, 20, name)


def log_stop(name: bytes) -> bytes:
    return bytes([Command.LOG_STOP]) + log_start(name)[1:]


def log_frame(name: bytes, laptime: int) -> bytes:
    f = PoseFrame()
    f.flags[[0, 4]] = Flag.ROTATION
    f.flags[0] |= Flag.POSITION
    f.positions[0] = (0.5, -0.25, 1.0)
    f.rotations[4] = (0.0, 0.0, 0.70710677, 0.70710677)
    log = p.LogRecords(name, laptime, np.array([4]), np.array([np.pi / 2]))
    return p.encode_transfer(KEY, UUID, 1, 2, f, command=Command.TRANSFER_LOG, log=log)


@pytest.mark.parametrize(
    ("raw", "safe"),
    [(b"../../etc", "_.._etc"), (b"..", "_"), (b"a/b\\c", "a_b_c"), (b"\x00\xff", "__"),
     (b".hidden", "hidden"), (b"NSL_TEST", "NSL_TEST")],
)  # fmt: skip
def test_safe_component(raw, safe):
    assert safe_component(raw) == safe


def test_log_session_writes_jtext_block(tmp_path):
    dl = DataLog(tmp_path)
    dl.handle(b"../NSL", log_start(b"../../bob"), "10.0.0.1")
    dl.handle(b"../NSL", log_frame(b"../../bob", 1500), "10.0.0.1")
    dl.handle(b"../NSL", log_frame(b"../../bob", 1533), "10.0.0.2")  # another user key
    dl.handle(b"../NSL", log_stop(b"../../bob"), "10.0.0.1")
    files = list(tmp_path.rglob("*.txt"))
    assert len(files) == 1
    path = files[0]
    assert path.parent == tmp_path / "_NSL" / "_.._bob"
    lines = path.read_text().splitlines()
    assert lines[0] == "NI_JOINTS_TEXT_FILE" and lines[1] == "../../bob, 10.0.0.1"
    assert lines[2] == "1500"
    pelvis = lines[3].split()
    assert pelvis[0] == "PELVIS" and lines[3].startswith(" ")
    assert [float(v) for v in pelvis[1:]] == [0.5, -0.25, 1.0, 0, 0, 0, 1, 0]
    head = lines[4].split()
    assert head[0] == "HEAD" and float(head[7]) == pytest.approx(0.70710677)
    assert float(head[8]) == pytest.approx(90.0)
    assert len(lines) == 5 and not dl.files


def test_broken_datagrams_counted_not_fatal(tmp_path):
    dl = DataLog(tmp_path)
    zero_len = log_start(b"bob")[:64] + struct.pack("<HH16s", Flag.NAME, 0, b"bob")
    dl.handle(b"G", zero_len, "10.0.0.1")  # the original looped forever on this
    dl.handle(b"G", b"\x12" * 10, "10.0.0.1")
    assert dl.errors == 2 and not list(tmp_path.rglob("*"))


@pytest.mark.parametrize("engine", ["c", "python"])
def test_relay_writes_data_log_for_registrants(tmp_path, engine):
    from test_relay import Client, make_config, need_engine, wait_until

    from rinions.relay import RelayThread

    need_engine(engine)
    relay = RelayThread(config=make_config(datalog_dir=str(tmp_path)), engine=engine).start()
    try:
        c = Client(relay, UUID)
        c.login()
        c.regist()

        def mine(data: bytes) -> bytes:  # our key, uuid and NAT port in the header
            h = p.decode_header(data)
            head = p.Header(h.command, 0, h.msec, c.key, UUID, c.port, h.num, h.tsz)
            return p.encode_header(head) + data[64:]

        c.send(mine(log_start(b"alice")))
        frame = mine(log_frame(b"alice", 42))
        c.send(frame)
        assert c.recv() == frame[: p.decode_header(frame).tsz]  # forwarded cut to tsz
        c.send(mine(log_stop(b"alice")))
        wait_until(lambda: relay.stats()["datagrams_in"] == 6)  # login, regist, alive, 3 log
    finally:
        relay.stop()
    (path,) = tmp_path.rglob("*.txt")
    assert path.parent == tmp_path / "NSL_TEST" / "alice"
    assert path.read_text().splitlines()[1:3] == ["alice, 127.0.0.1", "42"]


def _files_and_folders(root) -> tuple[int, int]:
    paths = list(root.rglob("*"))
    return sum(x.is_file() for x in paths), sum(x.is_dir() for x in paths)


def test_one_member_cannot_fill_the_disk_with_files_and_folders(tmp_path):
    dl = DataLog(tmp_path, max_files=50, max_folders=20)
    for i in range(2000):  # a fresh user name (and folder) per LOG_START, as the flood did
        dl.handle(b"NSL_G", log_start(b"user%04d" % i), "10.0.0.1")
        dl.handle(b"NSL_G", log_start(b"same"), "10.0.0.1")  # a new file in one folder
    dl.close()
    files, folders = _files_and_folders(tmp_path)
    assert files <= 50 and folders <= 20
    assert dl.refused >= 4000 - 50


def test_data_log_stops_writing_at_its_byte_budget(tmp_path):
    dl = DataLog(tmp_path, max_bytes=10_000)
    dl.handle(b"NSL_G", log_start(b"bob"), "10.0.0.1")
    for lap in range(1000):
        dl.handle(b"NSL_G", log_frame(b"bob", lap), "10.0.0.1")
    dl.close()
    assert sum(f.stat().st_size for f in tmp_path.rglob("*.txt")) <= 10_000
    assert dl.refused > 900


def test_data_log_defaults_are_bounded(tmp_path):
    dl = DataLog(tmp_path)
    assert (dl.max_files, dl.max_folders, dl.max_bytes) == (1000, 200, 1 << 30)
