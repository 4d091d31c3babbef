"""The sequential gates' error rates by simulation (the numbers on the results page):

    python bench/sequential_sim.py [--reps 20000] [--scenes 400] [--looks 10]

A deployable exactly at the one-shot bound (-0.5) must pass at most 2.5 % of the time; the table
also gives how often a faithful one (0.0) passes and how early a broken one (-5.0) fails, with the
gates profile's design (pass side O'Brien-Fleming, fail side Pocock, alpha 0.05)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from toolchain.evaluation.sequential import SequentialDesign, simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=20000)
    ap.add_argument("--scenes", type=int, default=400)
    ap.add_argument("--looks", type=int, default=10)
    a = ap.parse_args()
    design = SequentialDesign(looks=a.looks)
    print(f"{a.scenes} scenes x 3 rows, {a.looks} looks, {a.reps} replications")
    print("| true delta (bound -0.5) | passes | fails | mean looks |\n|---:|---:|---:|---:|")
    for delta in (-0.5, 0.0, -5.0):
        r = simulate(design, delta, -0.5, a.reps, a.scenes, seed=11)
        print(f"| {delta:+.1f} | {100 * r['pass_rate']:.2f} % | {100 * r['fail_rate']:.2f} % | {r['mean_looks']:.2f} |")


if __name__ == "__main__":
    main()
