"""The live pipeline of ``rinions run``: driver -> solver -> shared memory / relay / recording.

The capture loop pulls one :class:`~rinions.frame.SensorFrame` at a time from the driver,
solves it into a reused :class:`~rinions.frame.PoseFrame` (no per-frame allocation here) and
hands that to the outputs: channel 0 of the viewer's shared memory, the network client
(whose ``send_frame`` never blocks: the capture loop never waits on the network) and the
BVH recorder. Figures for the status line are gathered with a few clock reads per frame
and shown a few times a second.

Shared-memory life cycle as the original's (spec 1.6): index slot 0 is set to the
animation UUID when the driver is up, channel 0 is zero-filled when the tracked user is
lost, and slot 0 and channel 0 are cleared at the end. Ctrl-C and SIGTERM end the loop
cleanly: the recording is finished, the client says DELETE + LOGOUT and clears the network
channels, and the segments are cleared and closed.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import IO, Any, Callable

import numpy as np

from rinions.config import DEFAULT, Effective, RunConfig
from rinions.drivers.base import FILE, Driver
from rinions.errors import DriverError
from rinions.frame import PoseFrame, SensorFrame
from rinions.net.client.pacing import FrameRateCap
from rinions.stage_setup import (  # noqa: F401 (pipeline.make_solver etc. stay importable)
    client_config,
    joint_limits,
    make_solver,
    solver_config,
)
from rinions.status import Status, StatusBoard
from rinions.watch import WATCH_DRIVER, WatchOnly, watcher_identity

DEMO_DRIVER = "demo"
STATUS_INTERVAL = 0.5  #: seconds between status updates
STAGES = ("driver", "solve", "shm", "net", "vmc", "record")
FILE_OPTIONS = ("path", "input")  #: names a driver may give its motion-file option


def notice(text: str, stream: IO[str] | None = None) -> None:
    """One line for the user on stderr (never mixed into stdout data)."""
    print(f"rinions: {text}", file=stream or sys.stderr, flush=True)


# -- building the parts ----------------------------------------------------------------------


def choose_driver(
    name: str, *, say: Callable[[str], None] = notice, options: Mapping[str, Any] | None = None
) -> type[Driver]:
    """The driver class for ``name``; ``auto`` falls back to the demo with a notice.

    A named driver that cannot run here with these ``options`` (an SDK folder given as an
    option counts) raises DriverError with its reason (one line).
    """
    from rinions.drivers import registry

    if name == WATCH_DRIVER:
        return WatchOnly
    if name == "auto":
        cls = registry.auto_driver()
        if cls is not None:
            say(f"using the {cls.name} driver")
            return cls
        tried = [i.name for i in registry.list_drivers() if i.name in registry.AUTO_ORDER]
        why = f" ({', '.join(tried)}: see 'rinions drivers')" if tried else ""
        say(f"no depth sensor can run here{why}; playing the bundled demo motion instead")
        name = DEMO_DRIVER
    cls = registry.load_driver(name)
    ok, reason = cls.check(options or {})
    if not ok:
        raise DriverError(f"driver {name!r} cannot run here: {reason}")
    return cls


def driver_options(
    cls: type[Driver], cfg: RunConfig, *, mirror_given: bool = False
) -> dict[str, Any]:
    """``--driver-option`` values plus ``--input`` as the driver's file option.

    The file option is called ``path`` by the built-in file driver; ``input`` is accepted
    for plugins that name it so. A live run loops a file unless ``loop=false`` is given.
    A ``--mirror``/``--no-mirror`` the user gave reaches the driver's own mirror switch too
    (one setting for the SDK and the solver); without it each driver keeps its own default
    (on for depth sensors, off for rotation files and streams such as VMC).
    """
    options = dict(cfg.driver_option)
    if mirror_given and "mirror" in cls.options:
        options.setdefault("mirror", cfg.mirror)
    if cls.kind == FILE and "loop" in cls.options:
        options.setdefault("loop", True)
    if cfg.input is not None:
        key = next((k for k in FILE_OPTIONS if k in cls.options), None)
        if key is None:
            raise DriverError(
                f"driver {cls.name!r} does not read files; --input needs --driver file"
            )
        options.setdefault(key, cfg.input)
    return options


# -- the loop ---------------------------------------------------------------------------------


@dataclass
class Counters:
    """Running totals the status line is computed from (plain floats: cheap to bump)."""

    frames_in: int = 0
    frames_out: int = 0
    stage_s: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))


class Outputs:
    """Where solved frames go: shared-memory channel 0, the network client, VMC receivers,
    a recorder."""

    def __init__(
        self, shm: Any, client: Any = None, recorder: Any = None, *, local: bool = True,
        vmc: Any = None,
    ) -> None:
        self.shm = shm
        self.client = client
        self.recorder = recorder
        self.local = local
        self.vmc = vmc  #: a rinions.vmc.sender.VmcSender (every --vmc-out target) or None
        self._cleared = True
        # the recorder keeps the previous frame to resample: hand it two alternating copies
        # rather than the pipeline's reused buffer (and rather than a new frame each time)
        self._record_buffers = (PoseFrame(), PoseFrame())
        self._record_turn = 0

    def emit(
        self, pose: PoseFrame, stage_s: dict[str, float], clock: Callable[[], float]
    ) -> None:
        t0 = clock()
        if self.local:
            self.shm.publish(0, pose)
            self._cleared = False
        t1 = clock()
        if self.client is not None:
            self.client.send_frame(pose)
        t2 = clock()
        if self.vmc is not None:
            self.vmc.send(pose)
        t3 = clock()
        if self.recorder is not None:
            self.recorder.add(self._record_copy(pose))
        t4 = clock()
        stage_s["shm"] += t1 - t0
        stage_s["net"] += t2 - t1
        stage_s["vmc"] += t3 - t2
        stage_s["record"] += t4 - t3

    def _record_copy(self, pose: PoseFrame) -> PoseFrame:
        self._record_turn ^= 1
        copy = self._record_buffers[self._record_turn]
        np.copyto(copy.rotations, pose.rotations)
        np.copyto(copy.positions, pose.positions)
        np.copyto(copy.flags, pose.flags)
        copy.timestamp = pose.timestamp
        return copy

    def lost(self) -> None:
        """The tracked user is gone: channel 0 zero-filled, once (spec 1.6)."""
        if self.local and not self._cleared:
            self.shm.clear_channel(0)
            self._cleared = True
        if self.vmc is not None:
            self.vmc.lost()


class Pipeline:
    """One run: owns nothing it did not get; :func:`run` builds and tears down the parts."""

    def __init__(
        self,
        driver: Driver,
        solver_factory: Callable[[str], Any],
        outputs: Outputs,
        *,
        fps: float = 0.0,
        seconds: float | None = None,
        board: StatusBoard | None = None,
        output_name: str = "shm",
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.driver = driver
        self.solver_factory = solver_factory
        self.outputs = outputs
        self.cap = FrameRateCap(fps) if fps > 0 else None
        self.seconds = seconds
        self.board = board
        self.output_name = output_name
        self.clock = clock
        self.counters = Counters()
        self.stop_requested = threading.Event()
        self._solvers: dict[str, Any] = {}
        self._pose = PoseFrame()
        self._last_sensor: SensorFrame | None = None
        self._started = 0.0
        self.elapsed = 0.0  #: seconds the last run() took
        self._shown = (0.0, 0, 0, 0.0)  # time, frames in, frames out, solve seconds

    def _solver_for(self, joint_set: str) -> Any:
        solver = self._solvers.get(joint_set)
        if solver is None:
            solver = self._solvers[joint_set] = self.solver_factory(joint_set)
        return solver

    def _reset_solvers(self) -> None:
        for solver in self._solvers.values():
            solver.reset()

    def run(self) -> int:
        """Pull frames until the source ends, ``seconds`` pass or a stop is requested."""
        clock = self.clock
        counters = self.counters
        stage_s = counters.stage_s
        outputs = self.outputs
        cap = self.cap
        pose = self._pose
        self._started = start = clock()
        self._shown = (start, 0, 0, 0.0)
        deadline = None if self.seconds is None else start + self.seconds
        next_status = start + STATUS_INTERVAL
        frames: Iterator[SensorFrame] = iter(self.driver.frames())
        t_prev = clock()
        tracked, user = False, None
        for sensor in frames:
            t_in = clock()
            stage_s["driver"] += t_in - t_prev
            counters.frames_in += 1
            self._last_sensor = sensor
            if sensor.tracking:
                if not tracked or sensor.user_id != user:  # (new) user: new origin, filters
                    tracked, user = True, sensor.user_id
                    self._reset_solvers()
                self._solver_for(sensor.joint_set).solve(sensor, out=pose)
                t_solved = clock()
                stage_s["solve"] += t_solved - t_in
                if cap is None or cap.allow(t_solved):
                    outputs.emit(pose, stage_s, clock)
                    counters.frames_out += 1
            else:
                tracked = False
                outputs.lost()
            t_prev = clock()
            if t_prev >= next_status:
                next_status = t_prev + STATUS_INTERVAL
                self.show_status(t_prev)
                self.check_client()
            if (deadline is not None and t_prev >= deadline) or self.stop_requested.is_set():
                break
        self.elapsed = clock() - start
        return 0

    def watch(self) -> int:
        """No motion of our own: show the figures until ``seconds`` pass or a stop."""
        self._started = start = self.clock()
        self._shown = (start, 0, 0, 0.0)
        deadline = None if self.seconds is None else start + self.seconds
        while not self.stop_requested.wait(STATUS_INTERVAL):
            now = self.clock()
            self.show_status(now)
            self.check_client()
            if deadline is not None and now >= deadline:
                break
        self.elapsed = self.clock() - start
        return 0

    def status(self, now: float | None = None, *, whole_run: bool = False) -> Status:
        """The current figures: rates since the last call, or over the whole run."""
        now = self.clock() if now is None else now
        c = self.counters
        t0, in0, out0, solve0 = (self._started, 0, 0, 0.0) if whole_run else self._shown
        dt = max(now - t0, 1e-9)
        frames = c.frames_in - in0
        solve_s = c.stage_s["solve"]
        sensor = self._last_sensor
        status = Status(
            driver=self.driver.name,
            tracking=bool(sensor is not None and sensor.tracking),
            user=None if sensor is None else sensor.user_id,
            elapsed_s=round(now - self._started, 3),
            frames_in=c.frames_in,
            frames_out=c.frames_out,
            input_fps=round(frames / dt, 2),
            output_fps=round((c.frames_out - out0) / dt, 2),
            solve_ms=round(1000.0 * (solve_s - solve0) / frames, 4) if frames else 0.0,
            output=self.output_name,
        )
        self._shown = (now, c.frames_in, c.frames_out, solve_s)
        counts = getattr(self.driver, "counts", None)
        if counts is not None:
            status.source = dict(vars(counts))
        client = self.outputs.client
        if client is not None:
            stats = client.stats()
            status.net_state = stats.state
            status.net_out_kbps = round(stats.kbps_out, 2)
            status.net_in_kbps = round(stats.kbps_in, 2)
            status.rtt_ms = stats.rtt_ms
            status.channels_in_use = stats.channels_in_use + (1 if self.outputs.local else 0)
            status.drops = dict(stats.drops)
            status.remotes = list(stats.remotes)
        else:
            status.channels_in_use = 1 if self.outputs.local else 0
        return status

    def show_status(self, now: float | None = None, *, whole_run: bool = False) -> None:
        """Hand the figures to the status board (if any)."""
        if self.board is not None:
            self.board.show(self.status(now, whole_run=whole_run))

    def check_client(self) -> None:
        """End the run with the network client's error once it persists (our UUID taken)."""
        failure = getattr(self.outputs.client, "failure", None)
        if failure is not None:
            raise failure

    def stage_times(self) -> dict[str, float]:
        """Mean seconds per frame spent in each stage."""
        n = max(self.counters.frames_in, 1)
        return {k: v / n for k, v in self.counters.stage_s.items()}


# -- process-level running --------------------------------------------------------------------


@contextmanager
def stop_on_sigterm() -> Iterator[None]:
    """SIGTERM behaves like Ctrl-C (KeyboardInterrupt) in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run(effective: Effective) -> int:
    """``rinions run``: build the parts from the configuration, run, always clean up."""
    from rinions.shm.segments import SegmentSet

    effective = watcher_identity(effective)
    cfg = effective.config
    watching = cfg.driver == WATCH_DRIVER
    say = (lambda text: None) if cfg.quiet else notice  # -q: errors only
    name = "file" if cfg.driver == "auto" and cfg.input else cfg.driver
    cls = choose_driver(name, say=say, options=cfg.driver_option)
    mirror_given = effective.sources.get("mirror", DEFAULT) != DEFAULT
    driver = cls(**driver_options(cls, cfg, mirror_given=mirror_given))
    if cfg.relay and cfg.effective_output == "shm":
        say("--output shm: not joining the relay (use --output both to do both)")
    board = StatusBoard.for_options(quiet=cfg.quiet, json_path=cfg.json_status)
    shm = client = recorder = vmc = None
    with stop_on_sigterm():
        try:
            shm = SegmentSet(cfg.shm_prefix)
            driver.open()
            # spec 1.6: set when the device is initialised; a watcher has no local motion
            shm.set_local_uuid(None if watching else cfg.uuid)
            if cfg.uses_network:
                client = _network_client(cfg, shm)
                client.start()  # joins before capture starts; sending never blocks later
            if cfg.vmc_out:
                from rinions.vmc import parse_target
                from rinions.vmc.sender import VmcSender

                vmc = VmcSender([parse_target(t) for t in cfg.vmc_out])
            if cfg.record:
                from rinions.files.bvh_writer import BvhRecorder

                recorder = BvhRecorder(cfg.record, cfg.fps or 30.0, names=cfg.record_names)
            outputs = Outputs(shm, client, recorder, local=cfg.writes_shm, vmc=vmc)
            pipeline = Pipeline(
                driver,
                lambda js: make_solver(solver_config(cfg, js, mirror_given=mirror_given), js),
                outputs,
                fps=cfg.fps,
                seconds=cfg.seconds,
                board=board,
                output_name=cfg.effective_output,
            )
            try:
                return pipeline.watch() if watching else pipeline.run()
            except KeyboardInterrupt:
                return 0
            finally:
                pipeline.show_status(whole_run=True)  # the last line sums up the run
        except KeyboardInterrupt:
            return 0
        finally:
            _shutdown(driver, shm, client, recorder, board, vmc)


def _network_client(cfg: RunConfig, shm: Any) -> Any:
    from rinions.net.client.network_client import NetworkClient

    return NetworkClient(client_config(cfg), shm, engine=cfg.engine)


def recording_summary(recorder: Any) -> str:
    """Where ``--record`` saved what: frames, seconds and the files of a split recording."""
    frames, fps, paths = recorder.frames_written, recorder.fps, recorder.paths
    what = f"recorded {frames} frames ({frames / fps:.1f} s at {fps:g} fps)"
    if len(paths) == 1:
        return f"{what} to {paths[0]}"
    return (f"{what}, split at SL's 60 s upload limit into {len(paths)} files: "
            f"{', '.join(paths)}")  # fmt: skip


def _shutdown(
    driver: Driver, shm: Any, client: Any, recorder: Any, board: StatusBoard, vmc: Any = None
) -> None:
    """Undo everything in reverse order; one failing step must not skip the others."""
    steps: list[Callable[[], Any]] = []
    if recorder is not None:
        steps += [recorder.close, lambda: notice(recording_summary(recorder))]
    if vmc is not None:
        steps.append(vmc.close)
    if client is not None:
        steps.append(client.stop)
    steps.append(driver.close)
    if shm is not None:
        steps += [lambda: shm.clear_channel(0), lambda: shm.set_local_uuid(None), shm.close]
    steps.append(board.close)
    # a second Ctrl-C or SIGTERM while cleaning up must not leave the segments half cleared
    signals = (signal.SIGINT, signal.SIGTERM) if _main_thread() else ()
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in signals}
    try:
        for step in steps:
            try:
                step()
            except Exception as exc:  # report and carry on cleaning
                notice(f"while shutting down: {type(exc).__name__}: {exc}")
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()
