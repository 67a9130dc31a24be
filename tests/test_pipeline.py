"""The capture loop: frames flow driver -> solver -> outputs; lost user, caps, stop, cleanup."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from rinions import config, pipeline
from rinions.drivers.base import SYNTHETIC, Driver
from rinions.errors import DriverError
from rinions.formats import DEFAULT_UUID, JOINT, Flag
from rinions.frame import PoseFrame, SensorFrame
from rinions.shm import segments as shm_mod


class ScriptedDriver(Driver):
    """Yields ``frames`` SensorFrames; ``lost`` lists frame numbers without a tracked user."""

    name = "scripted"
    kind = SYNTHETIC
    options = {"frames": "how many (None = forever)", "lost": "untracked frame numbers",
               "check": "callable(i) run before frame i is yielded"}

    def open(self) -> None:
        self.opened = True

    def frames(self):
        lost = set(self.config.get("lost", ()))
        check = self.config.get("check")
        count = self.config.get("frames")
        for i in itertools.count() if count is None else range(count):
            if check is not None:
                check(i)
            yield SensorFrame(float(i), "test", np.full((3, 3), float(i)), np.ones(3),
                              user_id=7, tracking=i not in lost)

    def close(self) -> None:
        self.closed = True


class AngleSolver:
    """Head rotation = frame number degrees about z; writes into ``out`` like the real one."""

    def __init__(self, joint_set: str) -> None:
        self.joint_set = joint_set
        self.calls = 0
        self.resets: list[int] = []

    def reset(self) -> None:
        self.resets.append(self.calls)

    def solve(self, sensor: SensorFrame, out: PoseFrame | None = None) -> PoseFrame:
        out = PoseFrame() if out is None else out
        self.calls += 1
        half = np.radians(sensor.timestamp) / 2
        out.rotations[JOINT["mHead"]] = (0, 0, np.sin(half), np.cos(half))
        out.flags[:] = Flag.ROTATION | Flag.TRACKING
        out.timestamp = sensor.timestamp
        return out


class RecordingOutputs(pipeline.Outputs):
    def __init__(self) -> None:
        super().__init__(shm=None, local=False)
        self.published: list[float] = []
        self.poses: list[PoseFrame] = []  #: the frame objects handed over
        self.lost_calls = 0

    def emit(self, pose, stage_s, clock):
        self.published.append(pose.timestamp)
        self.poses.append(pose)

    def lost(self):
        self.lost_calls += 1


def stepping_clock(step: float):
    ticks = itertools.count()
    return lambda: next(ticks) * step


def make(driver_options, **kwargs):
    driver = ScriptedDriver(**driver_options)
    outputs = kwargs.pop("outputs", None) or RecordingOutputs()
    return pipeline.Pipeline(driver, AngleSolver, outputs, **kwargs), outputs


def test_every_tracked_frame_is_solved_and_emitted():
    pipe, outputs = make({"frames": 20, "lost": [5, 6]})
    assert pipe.run() == 0
    assert outputs.published == [float(i) for i in range(20) if i not in (5, 6)]
    assert outputs.lost_calls == 2
    assert pipe.counters.frames_in == 20 and pipe.counters.frames_out == 18
    assert set(pipe.stage_times()) == set(pipeline.STAGES)


def made_solvers(driver_options):
    """A pipeline whose solver factory keeps what it made: (pipeline, outputs, made)."""
    made: list[tuple[str, AngleSolver]] = []

    def factory(joint_set):
        made.append((joint_set, AngleSolver(joint_set)))
        return made[-1][1]

    driver = ScriptedDriver(**driver_options)
    outputs = RecordingOutputs()
    return pipeline.Pipeline(driver, factory, outputs), outputs, made


def test_solver_reset_when_the_user_comes_back():
    pipe, _, made = made_solvers({"frames": 12, "lost": [5, 6]})
    pipe.run()
    assert made[0][1].resets == [5]  # after 5 solved frames, before frame 7


def test_one_solver_per_joint_set_and_pose_buffer_reused():
    pipe, outputs, made = made_solvers({"frames": 5})
    pipe.run()
    assert [name for name, _ in made] == ["test"] and made[0][1].calls == 5
    pipe.run()
    assert len(made) == 1  # the second run keeps the solver
    assert len({id(pose) for pose in outputs.poses}) == 1  # every frame in the one buffer


def test_fps_cap_drops_frames_not_queues():
    # each frame costs a few clock reads of 2 ms: about 100+ fps in, capped at 20
    pipe, outputs = make({"frames": 300}, fps=20.0, clock=stepping_clock(0.002))
    pipe.run()
    elapsed = pipe.clock()
    assert 0 < len(outputs.published) < 300
    assert len(outputs.published) == pytest.approx(elapsed * 20, rel=0.15)


def test_seconds_stops_an_endless_source():
    pipe, outputs = make({"frames": None}, seconds=1.0, clock=stepping_clock(0.001))
    assert pipe.run() == 0
    assert 100 < pipe.counters.frames_in < 400


def test_stop_request_ends_the_loop():
    holder = {}

    def check(i):
        if i == 10:
            holder["pipe"].stop_requested.set()

    pipe, outputs = make({"frames": None, "check": check})
    holder["pipe"] = pipe
    pipe.run()
    assert pipe.counters.frames_in == 11


def test_status_figures():
    pipe, _ = make({"frames": 50}, clock=stepping_clock(0.001))
    pipe.run()
    status = pipe.status()
    assert status.driver == "scripted" and status.tracking and status.user == 7
    assert status.frames_in == 50 and status.input_fps > 0 and status.solve_ms > 0
    assert status.channels_in_use == 0  # no local output, no client
    assert pipe.status().input_fps == 0.0  # nothing new since the last call
    summary = pipe.status(whole_run=True)
    assert summary.input_fps == pytest.approx(50 / summary.elapsed_s, rel=0.01)


def test_input_option_only_for_file_drivers():
    cfg = config.load({"input": __file__}, environ={}).config
    with pytest.raises(DriverError, match="does not read files"):
        pipeline.driver_options(ScriptedDriver, cfg)


def test_auto_without_sensor_falls_back_to_demo_with_one_notice(monkeypatch):
    from rinions.drivers import registry

    class Demo(ScriptedDriver):
        name = "demo"

    monkeypatch.setattr(registry, "auto_driver", lambda: None)
    monkeypatch.setattr(registry, "load_driver", lambda name: {"demo": Demo}[name])
    monkeypatch.setattr(registry, "list_drivers", lambda: [
        registry.DriverInfo("openni2", registry.BUILTIN, False, "no openni"),
    ])
    said = []
    assert pipeline.choose_driver("auto", say=said.append) is Demo
    assert len(said) == 1 and "demo" in said[0] and "openni2" in said[0]
    assert "rinions drivers" in said[0]


def test_unavailable_named_driver_raises_its_reason(monkeypatch):
    from rinions.drivers import registry

    class Missing(ScriptedDriver):
        @classmethod
        def availability(cls):
            return False, "install the SDK"

    monkeypatch.setattr(registry, "load_driver", lambda name: Missing)
    with pytest.raises(DriverError, match="cannot run here: install the SDK"):
        pipeline.choose_driver("missing")


# -- with real shared memory -----------------------------------------------------------------


@pytest.fixture
def prefix(shm_prefix):
    return shm_prefix


def run_with(monkeypatch, prefix, driver_options, cli=None):
    """pipeline.run with the scripted driver and solver on a private prefix."""
    monkeypatch.setattr(pipeline, "choose_driver", lambda name, **kw: ScriptedDriver)
    monkeypatch.setattr(pipeline, "driver_options", lambda cls, cfg, **_: driver_options)
    monkeypatch.setattr(pipeline, "make_solver", lambda cfg, joint_set: AngleSolver(joint_set))
    values = {"shm_prefix": prefix, "quiet": "true", "fps": "0", **(cli or {})}
    return pipeline.run(config.load(values, environ={}))


def test_run_writes_channel_zero_and_clears_it_at_the_end(monkeypatch, prefix):
    seen = []

    def check(i):
        if i in (3, 8):
            with shm_mod.SegmentSet(prefix, writable=False, clear=False) as reader:
                seen.append((reader.uuid_at(0), reader.read_channel(0).rotations[JOINT["mHead"]]))

    assert run_with(monkeypatch, prefix, {"frames": 10, "check": check}) == 0
    uuid3, head3 = seen[0]
    assert uuid3 == DEFAULT_UUID
    expected = np.radians(2.0) / 2  # frame 2 was the last one published before frame 3
    np.testing.assert_allclose(head3, (0, 0, np.sin(expected), np.cos(expected)), atol=1e-12)
    assert not np.allclose(seen[1][1], head3)  # rotations change while it runs
    with shm_mod.SegmentSet(prefix, writable=False, clear=False) as reader:
        assert reader.uuid_at(0) is None
        assert not reader.read_channel(0).flags.any()


def test_lost_user_zero_fills_channel_zero(monkeypatch, prefix):
    seen = {}

    def check(i):
        if i == 6:
            with shm_mod.SegmentSet(prefix, writable=False, clear=False) as reader:
                frame = reader.read_channel(0)
                seen["flags"], seen["rot"] = frame.flags.copy(), frame.rotations.copy()
                seen["uuid"] = reader.uuid_at(0)

    run_with(monkeypatch, prefix, {"frames": 8, "lost": [4, 5], "check": check})
    assert not seen["flags"].any() and not seen["rot"].any()
    assert seen["uuid"] == DEFAULT_UUID  # the slot stays, as in the original


def test_keyboard_interrupt_is_a_clean_exit(monkeypatch, prefix):
    def check(i):
        if i == 5:
            raise KeyboardInterrupt

    assert run_with(monkeypatch, prefix, {"frames": None, "check": check}) == 0
    with shm_mod.SegmentSet(prefix, writable=False, clear=False) as reader:
        assert reader.uuid_at(0) is None


def test_json_status_lines(monkeypatch, prefix, tmp_path):
    path = tmp_path / "status.jsonl"
    monkeypatch.setattr(pipeline, "STATUS_INTERVAL", 0.0)
    run_with(monkeypatch, prefix, {"frames": 5}, {"json_status": str(path)})
    records = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(records) >= 5
    last = records[-1]
    for key in ("driver", "user", "input_fps", "solve_ms", "output_fps", "net_in_kbps",
                "net_out_kbps", "rtt_ms", "channels_in_use", "drops"):
        assert key in last
    assert last["driver"] == "scripted" and last["frames_in"] == 5
    assert last["channels_in_use"] == 1


def test_record_resamples_and_is_finished(monkeypatch, prefix, tmp_path, capsys):
    from rinions.files import bvh
    path = tmp_path / "take.bvh"
    # scripted frames are 1 s apart: the recorder must see distinct frames to resample
    run_with(monkeypatch, prefix, {"frames": 4}, {"record": str(path)})
    data = bvh.read_bvh(path)
    assert data.frame_count == 1 + 3 * 30 + 1  # reference frame + 3 s at 30 fps (both ends)
    said = capsys.readouterr().err
    assert f"recorded 91 frames (3.0 s at 30 fps) to {path}" in said


def test_a_split_recording_names_its_files(tmp_path):
    from rinions.files.bvh_writer import BvhRecorder
    from rinions.frame import PoseFrame

    with BvhRecorder(tmp_path / "long.bvh", fps=1) as recorder:
        for i in range(70):
            recorder.add(PoseFrame(timestamp=float(i)))
    summary = pipeline.recording_summary(recorder)
    assert summary.startswith("recorded 70 frames (70.0 s at 1 fps), split")
    assert str(tmp_path / "long.bvh") in summary and str(tmp_path / "long_02.bvh") in summary
