"""Benchmarks of the teacher (results on docs/results.md):

    python bench/bench_teacher.py train   [--data DIR]           training samples/s per preset
    python bench/bench_teacher.py plan    [--model DIR] [--data DIR]  DDPM-1000 vs DDIM-15 latency, side by side
    python bench/bench_teacher.py memory                         peak encoder memory at the paper's N = 100

Each prints one JSON object per measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import numpy as np
import torch

MACHINE = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "torch": torch.__version__,
           "threads": torch.get_num_threads()}


def bench_train(data: str, steps: int) -> None:
    from teacher.model import SDDPlanner
    from teacher.train import batch_indices, diffusion_loss, load_preset, model_config_for, step_noise
    from toolchain.dataset.loader import DriveDataset, read_manifest, read_normalization
    from toolchain.diffusion.schedule import NoiseSchedule

    manifest, norm = read_manifest(data), read_normalization(data)
    ds = DriveDataset(data, "train")
    sched = NoiseSchedule()
    for preset in ("smoke", "default", "paper"):
        mo, tc = load_preset(preset)
        cfg = model_config_for(manifest, mo)
        torch.manual_seed(0)
        model = SDDPlanner(cfg, norm)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        times = []
        for s in range(steps + 2):
            t0 = time.perf_counter()
            b = ds.gather(batch_indices(s, len(ds), tc.batch_size, 0))
            t, e = step_noise(s, 0, tc.batch_size * tc.noise_per_sample, 1000, cfg.future)
            loss = diffusion_loss(model, sched, b, t, e, tc.noise_per_sample)
            opt.zero_grad()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        dt = float(np.median(times[2:]))
        print(json.dumps({"bench": "train", "preset": preset, "batch": tc.batch_size, "noise_per_sample": tc.noise_per_sample,
                          "parameters": sum(p.numel() for p in model.parameters()), "step_s": round(dt, 4),
                          "samples_per_s": round(tc.batch_size / dt, 1), **MACHINE}))


def bench_plan(model_dir: str | None, data: str, repeats: int) -> None:
    from teacher.model import SDDPlanner
    from teacher.train import load_model, load_preset, model_config_for
    from toolchain.dataset.loader import DriveDataset, read_manifest, read_normalization
    from toolchain.diffusion.samplers import SamplerSpec
    from toolchain.diffusion.schedule import NoiseSchedule
    from toolchain.planning.planner import Planner, PlannerConfig

    if model_dir:
        model, _ = load_model(model_dir)
    else:
        mo, _ = load_preset("default")
        model = SDDPlanner(model_config_for(read_manifest(data), mo), read_normalization(data)).eval()
    b = DriveDataset(data, "val").gather(np.arange(1))
    sched = NoiseSchedule()
    res = {}
    for spec in (SamplerSpec("ddim", 15), SamplerSpec("ddpm", 1000)):
        p = Planner(model, sched, PlannerConfig(num_candidates=16, sampler=spec))
        p.plan(b, seed=0)
        ts = []
        for r in range(repeats if spec.kind == "ddim" else max(repeats // 10, 2)):
            t0 = time.perf_counter()
            p.plan(b, seed=r)
            ts.append(time.perf_counter() - t0)
        res[spec.kind] = float(np.median(ts))
        print(json.dumps({"bench": "plan", "sampler": spec.kind, "steps": spec.steps, "candidates": 16, "scenes": 1,
                          "latency_ms_p50": round(1000 * res[spec.kind], 1), "runs": len(ts), **MACHINE}))
    print(json.dumps({"bench": "plan", "ddpm1000_over_ddim15": round(res["ddpm"] / res["ddim"], 1)}))


def _memory_child(n: int, d: int, h: int, stride: int, batch: int) -> None:
    from teacher.config import ModelConfig
    from teacher.encoder import StyleAwareEncoder

    cfg = ModelConfig(d_model=d, heads=h, st_layers=2 if d >= 128 else 1, agent_layers=2 if d >= 128 else 1,
                      fusion_layers=2 if d >= 128 else 1, max_agents=n, time_stride=stride)
    enc = StyleAwareEncoder(cfg).eval()
    T = cfg.encoder_steps
    g = torch.Generator().manual_seed(0)
    inp = {"ego_hist": torch.randn(batch, T, 7, generator=g), "ego_hist_mask": torch.ones(batch, T, dtype=torch.bool),
           "agents": torch.randn(batch, n, T, 8, generator=g), "agents_mask": torch.ones(batch, n, T, dtype=torch.bool),
           "agents_valid": torch.ones(batch, n, dtype=torch.bool), "agents_class": torch.zeros(batch, n, dtype=torch.long),
           "lanes": torch.randn(batch, 32, 20, 8, generator=g), "lanes_attr": torch.randn(batch, 32, 6, generator=g),
           "lanes_valid": torch.ones(batch, 32, dtype=torch.bool), "lights": torch.randn(batch, 8, 6, generator=g),
           "lights_valid": torch.ones(batch, 8, dtype=torch.bool), "speed_limit": torch.ones(batch),
           "route_path": torch.randn(batch, cfg.route_points, 2, generator=g),
           "pos_t0": torch.randn(batch, n + 1, 2, generator=g) * 30}
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with torch.no_grad():
        enc(inp, torch.zeros(batch, dtype=torch.long))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    A = n + 1
    print(json.dumps({"bench": "encoder_memory", "N": n, "T": T, "D": d, "H": h, "batch": batch,
                      "peak_rss_increase_mb": round((peak - base) / 1024, 1),
                      "fused_attention_factors_mb": round(batch * h * (A * A + T * T) * 4 / 2**20, 2),
                      "materialised_kronecker_mb": round(batch * h * (A * T) ** 2 * 4 / 2**20, 1), **MACHINE}))


def bench_memory() -> None:
    for n, d, h, stride in ((32, 64, 4, 2), (100, 64, 4, 2), (100, 128, 8, 2), (100, 128, 8, 1)):
        subprocess.run([sys.executable, __file__, "_memory", str(n), str(d), str(h), str(stride), "32"], check=True)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "_memory":
        _memory_child(*map(int, sys.argv[2:7]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("train", "plan", "memory"))
    ap.add_argument("--data", default="runs/default/stages/data/out/dataset")
    ap.add_argument("--model", default=None)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=20)
    a = ap.parse_args()
    if a.what == "train":
        bench_train(a.data, a.steps)
    elif a.what == "plan":
        bench_plan(a.model, a.data, a.repeats)
    else:
        bench_memory()


if __name__ == "__main__":
    main()
