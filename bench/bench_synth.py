"""Benchmark: simulate and write an hour of driving (36,000 frames at 10 Hz).

    python bench/bench_synth.py [--minutes 60] [--workers N]

Prints one JSON line with the wall time, frames per second and the machine. Results go on
docs/results.md; the target is an hour of driving in under 2 minutes on the 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

from toolchain.synth.config import SynthConfig
from toolchain.synth.generate import synth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        m = synth(SynthConfig(minutes=args.minutes), d, workers=args.workers, quiet=True)
        wall = time.perf_counter() - t
        size = sum(os.path.getsize(os.path.join(d, f)) for f in os.listdir(d))
    print(json.dumps({
        "bench": "synth", "minutes": args.minutes, "frames": m["frames"], "logs": len(m["logs"]),
        "wall_s": round(wall, 1), "frames_per_s": round(m["frames"] / wall, 1), "workers": args.workers,
        "bytes": size, "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
    }))


if __name__ == "__main__":
    main()
