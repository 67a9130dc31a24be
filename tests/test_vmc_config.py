"""The run settings for VMC and watching: --vmc-out, --driver none, the watcher's UUID."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from rinions import config, pipeline, watch
from rinions.errors import ConfigError
from rinions.formats import DEFAULT_UUID
from rinions.frame import PoseFrame
from rinions.vmc import parse_target
from rinions.vmc.receiver import VmcState
from rinions.vmc.sender import MAX_DATAGRAM, VmcSender


def test_vmc_out_from_every_layer():
    assert config.load({"vmc_out": ["127.0.0.1", "studio:40000"]}, environ={}).config.vmc_out \
        == ("127.0.0.1:39539", "studio:40000")  # fmt: skip
    env = {"RINIONS_VMC_OUT": "a:1, b"}
    assert config.load(environ=env).config.vmc_out == ("a:1", "b:39539")
    with pytest.raises(ConfigError, match="vmc_out"):
        config.load({"vmc_out": ["host:99999"]}, environ={})
    rendered = config.render(config.load({"vmc_out": ["h:5"]}, environ={}))
    assert 'vmc_out = ["h:5"]' in rendered


@pytest.mark.parametrize("bad", ["", ":5", "a b", "h:x", "[::1]:5"])
def test_bad_targets(bad):
    with pytest.raises(ValueError):
        parse_target(bad)


def test_watching_needs_a_relay():
    with pytest.raises(ConfigError, match="relay"):
        config.load({"driver": "none"}, environ={})
    cfg = config.load({"driver": "none", "relay": "h"}, environ={}).config
    assert cfg.uses_network


def test_a_watcher_without_uuid_gets_a_random_one(capsys):
    plain = config.load({"driver": "none", "relay": "h"}, environ={})
    first = watch.watcher_identity(plain).config.uuid
    second = watch.watcher_identity(plain).config.uuid
    assert first != second and DEFAULT_UUID not in (first, second)
    config.parse_uuid(first)  # a well-formed UUID
    given = config.load({"driver": "none", "relay": "h", "uuid": "a" * 8 + "-0000-4000-8000-"
                         + "b" * 12}, environ={})  # fmt: skip
    assert watch.watcher_identity(given) is given
    sender = config.load({"driver": "demo", "relay": "h"}, environ={})
    assert watch.watcher_identity(sender) is sender
    assert "watching group" in capsys.readouterr().err


def test_watch_only_pipeline_runs_for_its_seconds_without_frames():
    run = pipeline.Pipeline(watch.WatchOnly(), lambda js: None, pipeline.Outputs(None),
                            seconds=0.6)  # fmt: skip
    assert run.watch() == 0
    assert 0.5 <= run.elapsed < 3.0
    assert run.counters.frames_in == 0 and run.status().driver == "none"


def test_vmc_out_output_sends_each_emitted_frame():
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(2.0)
    sender = VmcSender([sink.getsockname()])
    outputs = pipeline.Outputs(None, local=False, vmc=sender)
    pose = PoseFrame()
    pose.flags[:] = 0x102
    stages = dict.fromkeys(pipeline.STAGES, 0.0)
    state = VmcState()
    try:
        for _ in range(3):
            outputs.emit(pose, stages, lambda: 0.0)
        marks = 0
        while marks < 3:
            datagram = sink.recv(65536)
            assert len(datagram) <= MAX_DATAGRAM
            marks += state.feed(datagram, 0.0)
        assert state.counts.malformed == 0 and state.loaded == 1 and state.tracking_status == 1
        np.testing.assert_allclose(state.take()[0], np.tile([0, 0, 0, 1.0], (24, 1)))
        outputs.lost()  # the user is gone: receivers hear "tracking lost"
        assert state.feed(sink.recv(65536), 0.0) == 1 and state.lost
    finally:
        sender.close()
        sink.close()
