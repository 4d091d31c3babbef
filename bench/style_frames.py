"""How well single planning frames separate the styles: the teacher (or any model) plans every
k-th plannable frame of the first N test-split logs in the three styles with the same noise, and
the mean planned speeds are compared (strict order aggressive > normal > conservative, spread).

    python bench/style_frames.py --model runs/default/stages/teacher/out/model \
        --data runs/default/stages/data/out [--logs 3] [--every 30]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from teacher.train import load_model
from toolchain.dataset.features import FeatureConfig, SampleExtractor
from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig
from toolchain.logformat.reader import read_log
from toolchain.planning.plan_log import plannable_frames
from toolchain.planning.planner import Planner, PlannerConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True, help="the data stage's out/ (logs/ and dataset/)")
    ap.add_argument("--logs", type=int, default=3)
    ap.add_argument("--every", type=int, default=30)
    args = ap.parse_args()
    model, meta = load_model(args.model)
    planner = Planner(model, NoiseSchedule(ScheduleConfig(**meta["schedule"])), PlannerConfig())
    manifest = json.loads((args.data / "dataset" / "manifest.json").read_text())
    test = [s["file"] for s in manifest["sources"] if s["split"] == "test"][: args.logs]
    fcfg = FeatureConfig(**meta["features"])
    rows = []
    for name in test:
        log = read_log(args.data / "logs" / name)
        ex = SampleExtractor(log, fcfg, 0)
        for fr in plannable_frames(log, fcfg)[:: args.every]:
            batch = {k: torch.from_numpy(np.asarray(v)[None]) for k, v in ex.sample(fr).items()}
            sp = []
            for s in range(3):
                p = planner.plan(batch, style=torch.tensor([s]), seed=fr).plan[0, :, :2].numpy()
                sp.append(float(np.linalg.norm(np.diff(np.vstack([[0, 0], p]), axis=0), axis=1).mean() / 0.1))
            rows.append({"log": name, "frame": fr, "speeds": [round(v, 2) for v in sp], "logged_speed": round(float(log.ego[fr, 3]), 2)})
    ordered = sum(r["speeds"][0] > r["speeds"][1] > r["speeds"][2] for r in rows)
    spread = [max(r["speeds"]) - min(r["speeds"]) for r in rows]
    print(json.dumps({"bench": "style_frames", "frames": len(rows), "strictly_ordered": ordered,
                      "spread_median_mps": round(float(np.median(spread)), 3), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
