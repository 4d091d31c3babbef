"""Calibration choices side by side (docs/quantization.md, design choices): for each variant, calibrate the
default policy (all 22 denoiser-block layers INT8, no sensitivity fallback), then report the
relative error of eps against the FP32 student at four DDIM steps and the selected plan's ADE on
val scenes under the same noise.

    python bench/quant_ablation.py "smooth_alpha=0.0" "smooth_alpha=0.5" "smooth_alpha=0.5,combine='per-step'"

Each variant is the body of a TOML inline table of QuantConfig keys (parsed as data, never evaluated).
"""

from __future__ import annotations

import argparse
import json
import tomllib

import numpy as np
import torch

from quant.calibrate import calibrate, fidelity
from quant.config import QuantConfig
from quant.deploy import DeployModel, pack
from quant.policy import default_policy
from teacher.train import load_model
from toolchain.dataset.loader import DriveDataset
from toolchain.diffusion.samplers import ddim_timesteps
from toolchain.diffusion.schedule import NoiseSchedule


def parse_variant(text: str, base: dict | None = None) -> QuantConfig:
    """'smooth_alpha=0.5,combine="per-step"' -> the QuantConfig with those keys over `base`."""
    try:
        overrides = tomllib.loads(f"v = {{{text}}}")["v"]
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"variant {text!r} is not a list of key=value TOML pairs ({e})") from None
    return QuantConfig.from_dict({**(base or {}), **overrides})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="+", help="QuantConfig overrides, TOML key=value pairs separated by commas")
    ap.add_argument("--student", default="runs/default/stages/distill/out/model")
    ap.add_argument("--data", default="runs/default/stages/data/out/dataset")
    ap.add_argument("--calib-scenes", type=int, default=64)
    ap.add_argument("--scenes", type=int, default=48)
    a = ap.parse_args()
    torch.set_grad_enabled(False)
    st, meta = load_model(a.student)
    norm = meta["normalization"]
    train, val = DriveDataset(a.data, "train"), DriveDataset(a.data, "val")
    sched, ts = NoiseSchedule(), ddim_timesteps(1000, 15)
    policy = default_policy(st)
    base = {"calib_scenes": a.calib_scenes, "report_scenes": a.scenes}
    try:
        cfgs = [parse_variant(v, base) for v in a.variants]
    except ValueError as e:
        ap.error(str(e))
    b = val.gather(np.arange(8))
    x = torch.randn(8 * 16, st.cfg.future, 2, generator=torch.Generator().manual_seed(0))
    for v, cfg in zip(a.variants, cfgs):
        q, _ = calibrate(st, norm, policy, sched, train, cfg, ts, quiet=True)
        dm = DeployModel.from_packed(st.cfg, norm, pack(st, policy, q), policy, ts)
        c1, c2 = st.prepare(st.encode(b), 16), dm.prepare(dm.encode(b), 16)
        errs = {}
        for t in ts[::4]:
            tt = torch.full((x.shape[0],), t)
            e1, e2 = st.eps(x, tt, c1), dm.eps(x, tt, c2)
            errs[t] = round(float((e1 - e2).norm() / e1.norm()), 4)
        f = fidelity(st, dm, sched, val, cfg, cfg.report_scenes, quiet=True)
        print(json.dumps({"variant": v, "eps_relative_error": errs, "ade_vs_fp32_student": f["emulated_vs_fp32_student"]["ade"],
                          "calib_scenes": cfg.calib_scenes, "val_scenes": f["scenes"]}), flush=True)


if __name__ == "__main__":
    main()
