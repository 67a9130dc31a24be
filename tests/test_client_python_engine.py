"""``engine="python"`` runs no C in the client: with the compiled library made unusable, two
clients still log in at the relay (its pure-Python path, ``native=False``), stream, and
receive each other's frames, decoded by the Python codec, into a channel store in Python."""

from __future__ import annotations

import os
from collections import Counter

import numpy as np
import pytest
from client_support import make_uuid, pose, quick_config, wait_for

from rinions import _native
from rinions.errors import ShmChannelsFull
from rinions.formats import FIRST_NETWORK_CHANNEL, LAST_NETWORK_CHANNEL, Command
from rinions.frame import PoseFrame
from rinions.net import codec as wire_codec
from rinions.net.client.network_client import NetworkClient
from rinions.net.relay.config import RelayConfig
from rinions.relay import RelayThread

_BASE = 40000 + (os.getpid() % 200) * 20  # data ports of this test process


class DictStore:
    """The client's ChannelStore in plain Python: what it would write into shared memory."""

    def __init__(self) -> None:
        self.uuids: dict[int, str] = {}
        self.frames: dict[int, PoseFrame] = {}
        self.published: Counter = Counter()
        self.local_uuid: str | None = "local"

    def publish(self, channel: int, frame: PoseFrame) -> int:
        self.frames[channel] = frame.copy()
        self.published[channel] += 1
        return self.published[channel]

    def allocate_channel(self, uuid: str, first_frame: PoseFrame | None = None) -> int:
        for channel in range(FIRST_NETWORK_CHANNEL, LAST_NETWORK_CHANNEL + 1):
            if channel not in self.uuids:
                self.uuids[channel] = uuid
                if first_frame is not None:
                    self.frames[channel] = first_frame.copy()
                return channel
        raise ShmChannelsFull("full")

    def release_uuid(self, uuid: str) -> int | None:
        for channel, known in list(self.uuids.items()):
            if known.lower() == uuid.lower():
                del self.uuids[channel]
                self.frames.pop(channel, None)
                return channel
        return None

    def clear_network(self) -> None:
        self.uuids.clear()
        self.frames.clear()

    def set_local_uuid(self, uuid: str | None) -> None:
        self.local_uuid = uuid

    def channel_of(self, uuid: str) -> int | None:
        return next((ch for ch, known in self.uuids.items() if known == uuid), None)


class NoC:
    """Stands in for the compiled library: any use of it fails the test."""

    def __getattr__(self, name: str) -> object:
        raise AssertionError(f"the Python engine used the C library ({name})")


@pytest.fixture
def no_c(monkeypatch):
    """Every later use of rinions._native's library or ffi raises AssertionError."""
    monkeypatch.setattr(_native, "lib", NoC())
    monkeypatch.setattr(_native, "ffi", NoC())
    monkeypatch.setattr(_native, "available", lambda feature: False)


def test_python_engine_logs_in_streams_and_receives_without_c(no_c):
    relay = RelayThread(
        "127.0.0.1", 0, config=RelayConfig(min_data_port=_BASE, max_data_port=_BASE + 19),
        native=False,
    ).start()  # fmt: skip
    stores = {"a": DictStore(), "b": DictStore()}
    configs = {name: quick_config(relay.login_port, uuid=make_uuid(), silence_timeout=30.0)
               for name in stores}  # fmt: skip
    seen: list[tuple[str, str, int]] = []
    clients = {
        name: NetworkClient(configs[name], stores[name], engine="python",
                            on_frame=lambda u, ch, ms, f, name=name: seen.append((name, u, ch)))
        for name in stores
    }  # fmt: skip
    try:
        for client in clients.values():
            assert client.engine == "python"
            client.start()
            assert client.joined
        frames = {"a": pose(0.25), "b": pose(0.75, joints=(0, 3, 5))}

        def both_see_each_other() -> bool:
            for name, client in clients.items():
                client.send_frame(frames[name])
            return all(
                stores[me].channel_of(configs[other].uuid) is not None
                for me, other in (("a", "b"), ("b", "a"))
            )

        assert wait_for(both_see_each_other, timeout=10.0, interval=0.02)
        for me, other in (("a", "b"), ("b", "a")):
            got = stores[me].frames[stores[me].channel_of(configs[other].uuid)]
            sent = frames[other]
            # what went over the wire: rotations everywhere, the root position only
            assert np.array_equal(got.flags[sent.valid] & 0xFF03, sent.flags[sent.valid] & 0xFF03)
            np.testing.assert_allclose(
                got.rotations[sent.valid], sent.rotations[sent.valid], atol=1e-7
            )
            np.testing.assert_allclose(got.positions[0], sent.positions[0], atol=1e-7)
        assert {(name, uuid) for name, uuid, _ in seen} >= {
            ("a", configs["b"].uuid), ("b", configs["a"].uuid)}  # fmt: skip
        for client in clients.values():
            stats = client.stats()
            assert stats.malformed == 0 and stats.frames_sent > 0
            assert stats.datagrams_received > 0 and stats.alives_sent >= 1
    finally:
        for client in clients.values():
            client.stop()
        relay.stop()


def test_the_python_codec_encodes_what_the_client_sends_without_c(no_c):
    """The client's encoder is the Python engine's: same bytes, and the C one is refused."""
    codec = wire_codec.Codec("python")
    frame = pose(0.5)
    data = codec.encode_transfer(b"K" * 16, make_uuid(), 9, 1234, frame, reserved=True)
    header, joints, log = codec.decode_packet(data)
    assert header.command == Command.TRANSFER and header.msec == 1234 and log is None
    assert list(joints.numbers) == [*np.flatnonzero(frame.valid[:30]), 30, 31, 32, 33]
    with pytest.raises(Exception, match="used the C library|not built"):
        wire_codec.Codec("c")
