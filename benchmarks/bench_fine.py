"""bench_multiple on a camera that resolves the bulb: 128×128 pixels (issue 7).

At bench_multiple's 64×64 the bulb (radius 0.55 px) covers no pixel wholly, and where a
medium mostly absorbs, its σt rests on the camera's noise at those few pixels: `dilumen
plan`'s Cramér–Rao std of σt for apple juice's camera alone is 3.4 / 2.0 / 0.9 % (R / G / B)
at 64×64, so a 3 % target is 0.9–3.3 std there; at 128×128 it is 1.8 / 1.0 / 0.5 %. The
same five materials, the same published dilutions, seeds and 8192 paths per pixel (4× the
paths per photograph), the same `dilumen fit` defaults; the targets as bench_multiple's,
5 minutes per image among them.

Run: ``python benchmarks/bench_fine.py [WORKDIR] [NAME ...]`` (a WORKDIR keeps the
photographs, in WORKDIR/fine).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import bench_multiple

RESOLUTION = (128, 128)


def run(work: Path | None = None, names: list[str] | None = None) -> str:
    if work is None and os.environ.get("DILUMEN_BENCH_WORK"):
        work = Path(os.environ["DILUMEN_BENCH_WORK"])
    return bench_multiple.run(None if work is None else work / "fine", names, resolution=RESOLUTION)


if __name__ == "__main__":
    print(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None, sys.argv[2:] or None))
