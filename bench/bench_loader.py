"""Benchmark: dataset build throughput and loader batches per second.

    python bench/bench_loader.py [--minutes 10] [--batch 64]

Synthesises a small log set, builds the dataset (samples/s), then times a full epoch of seeded,
shuffled batches from the loader (samples/s), to show training never waits on it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

from toolchain.dataset.build import build
from toolchain.dataset.loader import DriveDataset
from toolchain.synth.config import SynthConfig
from toolchain.synth.generate import synth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        synth(SynthConfig(minutes=args.minutes), os.path.join(d, "logs"), workers=args.workers, quiet=True)
        t = time.perf_counter()
        m = build(os.path.join(d, "logs"), os.path.join(d, "ds"), workers=args.workers, quiet=True)
        build_s = time.perf_counter() - t
        n = sum(s["samples"] for s in m["splits"].values())
        t = time.perf_counter()
        ds = DriveDataset(os.path.join(d, "ds"), "train")
        load_s = time.perf_counter() - t
        t = time.perf_counter()
        seen = 0
        for epoch in range(3):
            for b in ds.batches(args.batch, shuffle=True, seed=0, epoch=epoch):
                seen += b["style"].shape[0]
        loop_s = time.perf_counter() - t
    print(json.dumps({
        "bench": "dataset", "logs": len(m["sources"]), "samples": n, "build_s": round(build_s, 2),
        "build_samples_per_s": round(n / build_s, 1), "load_train_s": round(load_s, 2),
        "loader_samples_per_s": round(seen / loop_s, 1), "batch": args.batch, "workers": args.workers,
        "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
    }))


if __name__ == "__main__":
    main()
