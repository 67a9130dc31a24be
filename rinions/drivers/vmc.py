"""``--driver vmc``: motion from any VMC performer (XR Animator, VirtualMotionCapture,
mocopi, SlimeVR, Rokoko-style suits ...) over OSC/UDP.

Frames carry finished SL rotations (:mod:`rinions.vmc.pose`), so the solver passes them
through: rotation smoothing and joint limits apply, the position solve is skipped. A
frame is complete at each ``/VMC/Ext/T``; a sender that never sends it gets the latest
pose at ``rate`` frames per second. A silent sender, or one that says it has no avatar
or no tracking, means "no tracked user" (channel 0 cleared) and one line on the log;
malformed datagrams never stop the driver and are counted (:attr:`VmcDriver.counts`).
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Iterator
from typing import Any

from rinions.drivers.base import DEVICE, Driver
from rinions.drivers.options import Option, boolean, choice, positive_number, udp_port
from rinions.errors import DriverError
from rinions.frame import SensorFrame
from rinions.vmc import DEFAULT_PORT
from rinions.vmc.pose import PoseMapper
from rinions.vmc.receiver import Counts, VmcState

log = logging.getLogger(__name__)

POSE_JOINT_SET = "generic"  #: as the file driver's rotation frames
_RECV_BYTES = 65536
_SOCKET_BUFFER = 1 << 20
_CALIBRATE = ("off", "tpose")
#: Seconds of data without /VMC/Ext/T before frames come at the driver's own rate (a
#: performer that sends it does so every frame, so its first mark comes well before).
RATE_MODE_AFTER = 0.25
IDLE_TICK = 0.5  #: seconds between "no user" frames while nothing is tracked


class VmcDriver(Driver):
    """Receive a VMC performer's bones and turn them into SL joint rotations."""

    name = "vmc"
    kind = DEVICE
    options = {
        "port": Option("UDP port to listen on (39539 is the VMC convention)", DEFAULT_PORT,
                       udp_port),
        "bind": Option("address to listen on (0.0.0.0: any; 127.0.0.1: this machine only)",
                       "0.0.0.0"),
        "rate": Option("frames per second for senders without /VMC/Ext/T", 60.0,
                       positive_number),
        "silence": Option("seconds without data before the sender counts as gone", 2.0,
                          positive_number),
        "mirror": Option("mirror the motion left <-> right", False, boolean),
        "calibrate": Option("off (normalised rigs: VRM) or tpose: the first frame is the T-pose",
                            "off", choice(*_CALIBRATE)),
    }  # fmt: skip

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self.port = int(self.config["port"])
        self.bind = str(self.config["bind"])
        self.rate = float(self.config["rate"])
        self.silence = float(self.config["silence"])
        self.mapper = PoseMapper(mirror=self.config["mirror"],
                                 calibrate=self.config["calibrate"] == "tpose")  # fmt: skip
        self.state = VmcState()
        self.silent = False  #: the sender went quiet (reported once)
        self._sock: socket.socket | None = None
        self._first_rx: float | None = None  # of this stretch of data: rate mode waits
        self._last_rx: float | None = None
        self._next_emit = 0.0
        self._lost_reported = False

    @property
    def counts(self) -> Counts:
        return self.state.counts

    @property
    def address(self) -> tuple[str, int]:
        """Where the driver listens (the real port after binding port 0)."""
        if self._sock is None:
            return self.bind, self.port
        return self._sock.getsockname()[:2]

    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _SOCKET_BUFFER)
            sock.bind((self.bind, self.port))
        except OSError as exc:
            sock.close()
            raise DriverError(
                f"driver 'vmc': cannot listen on {self.bind}:{self.port}: {exc.strerror or exc} "
                "(another VMC receiver running? choose one with --driver-option port=N)"
            ) from None
        sock.settimeout(min(1.0 / self.rate, 0.1))
        self._sock = sock
        self._opened = True
        log.info("listening for VMC on %s:%d", *self.address)

    def frames(self) -> Iterator[SensorFrame]:
        if not self._opened or self._sock is None:
            raise DriverError("VmcDriver.frames() before open()")
        sock = self._sock
        buf = bytearray(_RECV_BYTES)
        view = memoryview(buf)
        self._first_rx = self._last_rx = None
        self._next_emit = 0.0
        self._lost_reported = False
        tracking, last_yield = False, time.monotonic()
        while self._opened:
            try:
                n = sock.recv_into(buf)
            except (socket.timeout, BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                if not self._opened:  # closed under us by close()
                    return
                raise
            now = time.monotonic()
            frame = self._step(view[:n] if n else None, now)
            if frame is None and not tracking and now - last_yield >= IDLE_TICK:
                # nobody tracked and nothing new: still a frame now and then, so the
                # pipeline shows its status and sees --seconds and stop requests
                frame = SensorFrame(now, POSE_JOINT_SET, tracking=False)
            if frame is not None:
                tracking, last_yield = frame.tracking, now
                yield frame

    def _step(self, data: memoryview | None, now: float) -> SensorFrame | None:
        """One datagram (or a receive timeout): the frame to yield, if any."""
        state = self.state
        complete = False
        if data is not None:
            complete = state.feed(data, now) > 0
            self._first_rx = now if self._first_rx is None else self._first_rx
            self._last_rx = now
            if self.silent:
                self.silent = False
                log.warning("VMC sender is back")
        elif self._last_rx is not None and not self.silent and now - self._last_rx > self.silence:
            self.silent = True
            log.warning("VMC sender silent for %g s: no tracked user", self.silence)
            self.mapper.reset()
            self._first_rx = None
            return SensorFrame(now, POSE_JOINT_SET, tracking=False)
        if state.state_note is not None:
            log.warning("VMC sender reports an unknown model state: %s", state.state_note)
            state.state_note = None
        if not complete:
            first = self._first_rx
            unmarked = first is not None and now - first > RATE_MODE_AFTER
            if not (unmarked and state.fresh) or state.time_marked(now) or now < self._next_emit:
                return None
            self._next_emit = now + 1.0 / self.rate
        if state.lost:
            if not self._lost_reported:
                log.warning("VMC sender has no avatar loaded or lost tracking")
                self._lost_reported = True
                self.mapper.reset()
            state.fresh = False
            return SensorFrame(now, POSE_JOINT_SET, tracking=False)
        self._lost_reported = False
        return SensorFrame(now, POSE_JOINT_SET, pose=self.mapper.to_pose(*state.take(), now))

    def close(self) -> None:
        self._opened = False
        if self._sock is not None:
            self._sock.close()
            self._sock = None
