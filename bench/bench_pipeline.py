"""Wall time of `sddt pipeline` for a preset on this machine, from scratch into a fresh run
directory, then the second (all-cached) call.

    python bench/bench_pipeline.py --preset smoke        (budget: 3 minutes on the 2-core CPU)
    python bench/bench_pipeline.py --preset default      (budget: 45 minutes)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run(preset: str, out: Path) -> tuple[float, dict, int]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "toolchain.cli", "pipeline", "--preset", preset, "--out", str(out), "--json"],
                       cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode not in (0, 1):
        sys.exit(f"pipeline failed ({r.returncode}): {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ''}")
    return wall, json.loads(r.stdout), r.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="smoke", choices=("smoke", "default", "paper"))
    ap.add_argument("--out", type=Path, default=None, help="run directory (default: a fresh temporary one, removed after)")
    args = ap.parse_args()
    tmp = None
    out = args.out
    if out is None:
        tmp = Path(tempfile.mkdtemp(prefix=f"bench-pipeline-{args.preset}-"))
        out = tmp / "run"
    try:
        cold, s, rc = run(args.preset, out)
        warm, s2, _ = run(args.preset, out)
        print(json.dumps({"bench": "pipeline", "preset": args.preset, "cold_s": round(cold, 1), "cached_s": round(warm, 1),
                          "exit_code": rc, "gates_failed": (s.get("gate") or {}).get("failed"),
                          "stages_s": {r["stage"]: r["seconds"] for r in s["stages"]},
                          "second_call": {r["stage"]: r["status"] for r in s2["stages"]},
                          "machine": f"{platform.machine()}, {os.cpu_count()} cores", "python": platform.python_version()},
                         indent=2))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
