"""How closely students follow their teacher under the same noise, against the teacher under other
noise: on val scenes, each planner with the teacher's planner config (K candidates, DDIM-15,
guidance, selection) and the same seeds as the teacher; per scene the mean distance between the
teacher's and the student's raw candidates (candidate k against candidate k: the same x_T), the
ADE between the selected plans, and how often both select the same candidate. The row
`teacher, other noise` is the teacher against itself with other seeds: a student no closer than
that is coupled to its teacher by the scene only, and a paired delta between them has the variance
of two independent draws.

    python bench/noise_coupling.py --teacher runs/default/stages/teacher/out/model \\
        --student runs/default/stages/distill/out/model --data runs/default/stages/data/out/dataset --scenes 256
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teacher", type=Path, required=True)
    ap.add_argument("--student", type=Path, action="append", default=[], help="a student model directory (repeatable)")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--scenes", type=int, default=256, help="val scenes, evenly spaced")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))

    import torch

    from teacher.train import load_model
    from toolchain.dataset.loader import DriveDataset, evenly_spaced
    from toolchain.diffusion.samplers import SamplerSpec
    from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig
    from toolchain.planning.planner import Planner, PlannerConfig

    torch.set_num_threads(a.threads)
    teacher, meta = load_model(a.teacher, kinds=("sdd-teacher",))
    schedule = NoiseSchedule(ScheduleConfig(**meta["schedule"]))
    ds = DriveDataset(a.data, "val")
    idx = evenly_spaced(len(ds), a.scenes)
    pcfg = PlannerConfig(sampler=SamplerSpec("ddim", 15))
    ref = Planner(teacher, schedule, pcfg)
    others = [("teacher, other noise", ref, 7_777_777)]
    others += [(str(p), Planner(load_model(p, kinds=("sdd-student",))[0], schedule, pcfg), 0) for p in a.student]
    rows = []
    with torch.no_grad():
        base = [ref.plan(ds.gather(idx[s:s + 16]), seed=1000 + s) for s in range(0, len(idx), 16)]
        for name, planner, offset in others:
            raw, sel, same = [], [], 0
            for k, s in enumerate(range(0, len(idx), 16)):
                a_out = base[k]
                b_out = planner.plan(ds.gather(idx[s:s + 16]), seed=1000 + s + offset)
                raw.append((a_out.raw - b_out.raw).norm(dim=-1).mean(-1).reshape(-1))
                sel.append((a_out.plan[..., :2] - b_out.plan[..., :2]).norm(dim=-1).mean(-1))
                same += int((a_out.choice == b_out.choice).sum())
            r, q = torch.cat(raw).double(), torch.cat(sel).double()
            rows.append({"planner": name, "scenes": len(idx), "raw_candidate_distance_m": round(float(r.mean()), 3),
                         "raw_candidate_distance_median_m": round(float(r.median()), 3),
                         "selected_ade_m": round(float(q.mean()), 3), "selected_ade_ci95_m": round(float(1.96 * q.std() / len(q) ** 0.5), 3),
                         "same_choice": round(same / len(idx), 3)})
    if a.json:
        print(json.dumps({"threads": a.threads, "torch": torch.__version__, "rows": rows}, indent=2))
        return
    print(f"{len(idx)} val scenes, K = {pcfg.num_candidates}, DDIM-15, one thread per process\n")
    print("| against the teacher | raw candidates, mean (median) m | selected-plan ADE m | same candidate selected |\n|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['planner']} | {r['raw_candidate_distance_m']} ({r['raw_candidate_distance_median_m']}) | "
              f"{r['selected_ade_m']} +- {r['selected_ade_ci95_m']} | {r['same_choice']:.1%} |")


if __name__ == "__main__":
    main()
