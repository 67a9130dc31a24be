"""The relay's optional data log (the original's ``-ld``): logged frames as JText files.

Facts: ``RINIONS_SPEC.md`` 5.7 (data-log process), 5.9, 6.1. LOG_START opens
``<dir>/<group>/<user>/<timestamp>.txt`` and writes ``NI_JOINTS_TEXT_FILE`` and
``<user>, <ip>``; LOG / TRANSFER_LOG append a block (the LAPTIME line, then one joint line
per SHM joint with a position or rotation); LOG_STOP closes the file.

Unlike the original (9.3.9-9.3.12) the file name is a real, created path, group and user
names are sanitised so that no path can leave the log directory, record walking is the
strict codec's, and a broken datagram is counted instead of hanging or crashing.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from pathlib import Path
from typing import TextIO

import numpy as np

from rinions.errors import ProtocolError
from rinions.formats import JOINT_COUNT, Command, Flag
from rinions.net import codec as protocol

log = logging.getLogger("rinions.relay.datalog")

#: The data log's joint names for SHM joints 0..33 (spec 5.7).
DATALOG_JOINT_NAMES: tuple[str, ...] = (
    "PELVIS", "TORSO", "CHEST", "NECK", "HEAD", "SKULL", "L_EYE", "R_EYE", "L_BUST",
    "R_BUST", "L_COLLAR", "L_SHLDR", "L_ELBOW", "L_WRIST", "L_FNGRTIP", "R_COLLAR",
    "R_SHLDR", "R_ELBOW", "R_WRIST", "R_FNGRTIP", "L_HIP", "L_KNEE", "L_ANKLE", "L_FOOT",
    "L_TOE", "R_HIP", "R_KNEE", "R_ANKLE", "R_FOOT", "R_TOE", "L_HAND", "R_HAND", "FACE",
    "AVATAR",
)  # fmt: skip
assert len(DATALOG_JOINT_NAMES) == JOINT_COUNT
JTEXT_MAGIC = "NI_JOINTS_TEXT_FILE"
MAX_OPEN_FILES = 256
#: Budgets of one relay run (issue 13: one member made 1,739 files in 13 s); files and
#: folders already on disk from earlier runs are not counted.
DEFAULT_MAX_FILES = 1000
DEFAULT_MAX_FOLDERS = 200
DEFAULT_MAX_BYTES = 1 << 30

_UNSAFE = re.compile(r"[^A-Za-z0-9_.@-]")


def safe_component(raw: bytes, fallback: str = "_") -> str:
    """A network name as one harmless path component: no separators, no '..', no
    leading dot, printable ASCII only, at most 64 characters."""
    text = _UNSAFE.sub("_", raw.decode("latin-1"))[:64].lstrip(".")
    return text or fallback


class DataLog:
    """Per-user JText files under ``directory``; ``handle`` takes datagrams as received
    (LOG_START, LOG, TRANSFER_LOG, LOG_STOP) with the sender's address. Files, folders
    and bytes written are bounded per run; beyond a budget nothing more is written and
    ``refused`` counts what was left out."""

    def __init__(
        self,
        directory: str | Path,
        *,
        max_files: int = DEFAULT_MAX_FILES,
        max_folders: int = DEFAULT_MAX_FOLDERS,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> None:
        self.directory = Path(directory).resolve()
        self.files: dict[tuple[bytes, bytes, str], TextIO] = {}
        self.errors = 0
        self.refused = 0  #: datagrams not logged because a budget was spent
        self.max_files, self.max_folders, self.max_bytes = max_files, max_folders, max_bytes
        self.files_made = 0
        self.folders_made: set[Path] = set()
        self.bytes_written = 0
        self._warned = False
        self._lock = threading.Lock()  # groups may run on their own threads

    def handle(self, group: bytes, data: bytes, ip: str) -> None:
        with self._lock:
            self._handle(group, data, ip)

    def _handle(self, group: bytes, data: bytes, ip: str) -> None:
        try:
            header, joints, records = protocol.decode_packet(data)
        except ProtocolError as exc:
            self.errors += 1
            log.debug("data log: bad datagram from %s: %s", ip, exc.reason)
            return
        name = records.name if records is not None else None
        if name is None:
            self.errors += 1
            return
        key = (group, name, ip)
        if header.command == Command.LOG_START:
            self._open(key)
        elif header.command == Command.LOG_STOP:
            out = self.files.pop(key, None)
            if out is not None:
                out.close()
        elif joints is not None:
            out = self.files.get(key)
            if out is not None:
                self._write(out, format_block(joints, records))

    def _write(self, out: TextIO, text: str) -> None:
        if self.bytes_written + len(text) > self.max_bytes:
            return self._refuse("max_bytes")
        out.write(text)
        self.bytes_written += len(text)
        return None

    def _refuse(self, budget: str) -> None:
        self.refused += 1
        if not self._warned:
            self._warned = True
            log.warning("data log: %s reached; logging less until the relay restarts", budget)

    def _open(self, key: tuple[bytes, bytes, str]) -> None:
        group, name, ip = key
        old = self.files.pop(key, None)
        if old is not None:
            old.close()
        if len(self.files) >= MAX_OPEN_FILES:
            self.errors += 1
            return
        folder = self.directory / safe_component(group) / safe_component(name)
        if not folder.resolve().is_relative_to(self.directory):
            self.errors += 1
            return
        if self.files_made >= self.max_files:
            return self._refuse("max_files")
        new_folders = [f for f in (folder.parent, folder) if not f.is_dir()]
        if len(self.folders_made) + len(new_folders) > self.max_folders:
            return self._refuse("max_folders")
        folder.mkdir(parents=True, exist_ok=True)
        self.folders_made.update(new_folders)
        self.files_made += 1
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = folder / f"{stamp}.txt"
        serial = 1
        while path.exists():
            serial += 1
            path = folder / f"{stamp}-{serial}.txt"
        out = path.open("w", encoding="ascii", errors="replace", newline="\n")
        printable = "".join(chr(b) if 32 <= b < 127 else "?" for b in name)
        self.files[key] = out
        self._write(out, f"{JTEXT_MAGIC}\n{printable}, {ip}\n")
        log.info("data log open %s", path)

    def close(self) -> None:
        with self._lock:
            for out in self.files.values():
                out.close()
            self.files.clear()


def format_block(joints: protocol.DecodedJoints, records: protocol.LogRecords | None) -> str:
    """One JText frame: the LAPTIME line and a joint line per joint (missing values 0)."""
    laptime = records.laptime if records is not None and records.laptime is not None else 0
    degrees = np.zeros(JOINT_COUNT)
    if records is not None and len(records.angle_joints):
        degrees[records.angle_joints] = np.degrees(records.angles)
    has_pos = (joints.modes & Flag.POSITION) != 0
    has_rot = (joints.modes & Flag.ROTATION) != 0
    pos = np.where(has_pos[:, None], joints.positions, 0.0)
    rot = np.where(has_rot[:, None], joints.rotations, 0.0)
    lines = [f"{laptime}"]
    for j, p, q in zip(joints.numbers.tolist(), pos.tolist(), rot.tolist()):
        lines.append(
            f" {DATALOG_JOINT_NAMES[j]:<10}{p[0]:11.6f}{p[1]:11.6f}{p[2]:11.6f}"
            f"{q[0]:11.8f}{q[1]:11.8f}{q[2]:11.8f}{q[3]:11.8f} {degrees[j]:.6f}"
        )
    return "\n".join(lines) + "\n"
