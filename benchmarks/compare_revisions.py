"""Two revisions side by side, in alternating turns, under the same machine noise.

Each benchmark script runs in the old checkout (with its own Python, e.g. a virtual environment
with that checkout installed) and in this one, turn about, ``--rounds`` times; the key figures of
each run are pulled from its output and the medians are printed with the ratio new/old.

    python -m venv --system-site-packages /tmp/venv-old
    git worktree add /tmp/old-main <revision>
    (cd /tmp/old-main && /tmp/venv-old/bin/pip install --no-build-isolation -e .)
    python benchmarks/compare_revisions.py --old /tmp/old-main --old-python /tmp/venv-old/bin/python

A figure is "unchanged within noise" when the ratio is near 1 compared with the spread of its
rounds (printed as min..max per side).
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

NUMBER = r"([\d,]+(?:\.\d+)?)"


def first(groups: list[float]) -> float:
    return groups[0]


@dataclass(frozen=True)
class Figure:
    name: str
    pattern: str  #: a regular expression whose groups are numbers
    better: str  #: "lower" or "higher"
    value: Callable[[list[float]], float] = first  #: the figure from the groups


@dataclass(frozen=True)
class Bench:
    script: str
    args: tuple[str, ...]
    figures: tuple[Figure, ...]
    timeout: float = 600.0


BENCHES = (
    Bench("bench_shm.py", ("--calls", "20000", "--repeats", "3"), (
        Figure("shm publish 19 joints, us", rf"publish 19-joint frame\s+{NUMBER} us", "lower"),
        Figure("shm consistent read, us", rf"consistent channel read\s+{NUMBER} us", "lower"),
    )),
    Bench("bench_solver.py", ("--quick",), (
        Figure("solver frame, default chain, us",
               rf"default \(bone lengths, One Euro, limits\)\s*\|\s*{NUMBER}", "lower"),
        Figure("solver batch, default chain, frames/s",
               rf"default \(bone lengths, One Euro, limits\)\s*\|.*\|\s*{NUMBER}", "higher"),
    )),
    Bench("bench_pipeline.py", ("--seconds", "3"), (
        Figure("pipeline frames/s", rf"->\s+{NUMBER} frames/s", "higher"),
    )),
    Bench("bench_e2e.py", ("--clients", "20", "--seconds", "8", "--no-baseline"), (
        Figure("e2e p99 ms (300 kbit/s)", rf"^\s+client 300kbit/s\s+{NUMBER}\s+{NUMBER}",
               "lower", lambda g: g[1]),
        Figure("e2e p99 ms (forward all)", rf"^\s+client all\s+{NUMBER}\s+{NUMBER}", "lower",
               lambda g: g[1]),
    ), timeout=900.0),
    Bench("bench_relay.py", ("--quick",), (
        Figure("relay forwarded/s", rf"forwarded datagrams/s \(lossless\)\s+{NUMBER}", "higher"),
        Figure("relay / C ceiling", rf"forwarded datagrams/s \(lossless\)\s+{NUMBER}\s+{NUMBER}",
               "higher", lambda g: g[0] / g[1]),
    ), timeout=1200.0),
)  # fmt: skip


def run(python: str, checkout: Path, bench: Bench) -> str:
    """One run of one benchmark in one checkout; its whole output."""
    result = subprocess.run(
        [python, str(checkout / "benchmarks" / bench.script), *bench.args],
        cwd=checkout, capture_output=True, text=True, timeout=bench.timeout,
    )  # fmt: skip
    if result.returncode != 0:
        raise SystemExit(f"{bench.script} failed in {checkout}:\n{result.stdout}{result.stderr}")
    return result.stdout


def extract(figure: Figure, output: str) -> float | None:
    match = re.search(figure.pattern, output, re.M)
    if match is None:
        return None
    return figure.value([float(g.replace(",", "")) for g in match.groups()])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--old", type=Path, required=True, help="the old revision's checkout")
    parser.add_argument("--old-python", required=True, help="a Python with --old installed")
    parser.add_argument("--new-python", default=sys.executable)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--only", nargs="*", help="benchmark scripts to run (default: all)")
    args = parser.parse_args(argv)
    sides = {"old": (args.old_python, args.old.resolve()), "new": (args.new_python, ROOT)}
    rows: list[tuple[str, list[float], list[float], str]] = []
    for bench in BENCHES:
        if args.only and bench.script not in args.only:
            continue
        values: dict[str, dict[str, list[float]]] = {s: {} for s in sides}
        for turn in range(args.rounds):
            order = ("old", "new") if turn % 2 == 0 else ("new", "old")
            for side in order:
                output = run(*sides[side], bench)
                for figure in bench.figures:
                    value = extract(figure, output)
                    if value is not None:
                        values[side].setdefault(figure.name, []).append(value)
        for figure in bench.figures:
            old, new = values["old"].get(figure.name, []), values["new"].get(figure.name, [])
            rows.append((figure.name, old, new, figure.better))
    print(f"{'figure':40} {'old median':>12} {'new median':>12} {'new/old':>8}   spread old | new")
    for name, old, new, better in rows:
        if not old or not new:
            print(f"{name:40} {'(not found in the output)':>34}")
            continue
        o, n = statistics.median(old), statistics.median(new)
        spread = f"{min(old):.4g}..{max(old):.4g} | {min(new):.4g}..{max(new):.4g}"
        print(f"{name:40} {o:12.4g} {n:12.4g} {n / o:8.2f}   {spread}  ({better} is better)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
