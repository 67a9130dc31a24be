"""Joint-record codec benchmark: the C engine (csrc/net/wire_codec.c) vs the Python reference.

The datagram is the paper's 19-joint TRANSFER (15 rotations, the root position, the 4
reserved 32-byte records: 504 bytes), the client's and the capture loop's common case.
Printed per operation: median microseconds per datagram for each engine, side by side,
and the speed-up. "decode_joints" decodes a pool of distinct datagrams in turn (as the
receive loop does); "decode_packet" adds the header; "encode_into" is TransferEncoder
into its reusable buffer (the client's send path) with another PoseFrame every call,
"encode_into reused" with the same frame buffers refilled (includes a 34x4 copy), and
"encode_transfer" the codec's convenience function. Each engine is a ``Codec(engine)``.

Usage: python benchmarks/bench_codec.py [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rinions import _native  # noqa: E402
from rinions.formats import Flag  # noqa: E402
from rinions.frame import PoseFrame  # noqa: E402
from rinions.net import codec as protocol  # noqa: E402

KEY = b"AbCdEfGhIjKlMnOp"
UUID = b"f9073e22-6148-ea6f-8906-8378bfe6d44b"
ROT15 = [0, 1, 2, 3, 4, 10, 11, 12, 13, 15, 16, 17, 18, 20, 21]


def paper_frame(seed: float) -> PoseFrame:
    frame = PoseFrame()
    frame.flags[ROT15] = Flag.ROTATION | Flag.TRACKING | Flag.AVATAR_TRAILER
    frame.flags[0] |= Flag.POSITION
    rng = np.random.default_rng(int(seed * 1000))
    frame.positions[:] = rng.normal(size=(34, 3))
    rotations = rng.normal(size=(34, 4))
    frame.rotations[:] = rotations / np.linalg.norm(rotations, axis=1, keepdims=True)
    return frame


def per_call_us(fn, calls: int, repeats: int) -> float:
    """Median over ``repeats`` runs of the mean time of one call, in microseconds."""
    fn()  # warm up
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        runs.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(runs)


def operations(protocol: protocol.Codec) -> dict:
    frames = [paper_frame(i / 10) for i in range(64)]
    datagrams = [protocol.encode_transfer(KEY, UUID, 8100, i, f, reserved=True)
                 for i, f in enumerate(frames)]  # fmt: skip
    assert len(datagrams[0]) == 504 and protocol.decode_header(datagrams[0]).num == 19
    encoder = protocol.encoder()
    counter = iter(range(1 << 62))

    def decode_joints():
        protocol.decode_joints(datagrams[next(counter) & 63], 19)

    def decode_packet():
        protocol.decode_packet(datagrams[next(counter) & 63])

    def encode_into():
        encoder.encode_into(KEY, UUID, 8100, 1, frames[next(counter) & 63], reserved=True)

    def encode_into_reused():  # the same frame buffers every call, new values
        frame = frames[0]
        frame.rotations[:] = frames[next(counter) & 63].rotations
        encoder.encode_into(KEY, UUID, 8100, 1, frame, reserved=True)

    def encode_transfer():
        protocol.encode_transfer(KEY, UUID, 8100, 1, frames[next(counter) & 63], reserved=True)

    return {
        "decode_joints": decode_joints,
        "decode_packet": decode_packet,
        "encode_into": encode_into,
        "encode_into reused": encode_into_reused,
        "encode_transfer": encode_transfer,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer calls (smoke run)")
    args = parser.parse_args()
    calls, repeats = (300, 3) if args.quick else (3000, 7)
    engines = ["c", "python"] if _native.available("codec") else ["python"]
    results: dict[str, dict[str, float]] = {}
    for name in engines:
        for op, fn in operations(protocol.Codec(name)).items():
            results.setdefault(op, {})[name] = per_call_us(fn, calls, repeats)
    if "c" not in engines:
        print("the C codec is not built (python csrc/build_ffi.py): fallback only")
    print("19-joint TRANSFER (504 bytes), us per datagram, median")
    print(f"{'operation':20} {'C codec':>9} {'fallback':>9} {'speed-up':>9}")
    for op, row in results.items():
        c = row.get("c", float("nan"))
        py = row["python"]
        print(f"{op:20} {c:9.2f} {py:9.2f} {py / c:8.1f}x")


if __name__ == "__main__":
    main()
