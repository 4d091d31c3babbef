"""INT8 vs FP32 denoiser step in the same compiled graph, at the default student's widths and the
paper preset's (results on docs/results.md):

    python bench/bench_int8_compiled.py --artifact runs/default/deployable

One denoiser step (what runs 15 times per planning call) of the deployable's network under
torch.compile (Inductor, C++), K = 16 candidates for 1 and 16 scenes, one thread. Two precision
policies on the same network and the same compiled code path: every linear layer FP32, or the
default policy (the denoiser blocks' linears INT8: the activation quantize fused by Inductor into
the producer's kernel, `torch._int_mm`, the rescale + bias fused into the consumer's kernel; the
other layers FP32 arithmetic on FP16-stored weights, as on this CPU). Widths: the artifact's own
model (default student D = 32) and the paper preset's student (D = 64, H = 4) and teacher (D = 128,
H = 8), with calibration-free scales (timing does not depend on them). Alternating calls, medians.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace

import torch

sys.path.insert(0, os.path.dirname(__file__))
from bench_quant import MACHINE, interleaved  # noqa: E402

from quant.artifact import read_manifest  # noqa: E402
from quant.deploy import DeployModel, pack  # noqa: E402
from quant.policy import default_policy  # noqa: E402
from teacher.config import ModelConfig  # noqa: E402
from teacher.model import SDDPlanner  # noqa: E402
from toolchain.compile_cache import compiled  # noqa: E402
from quant.artifact import example_batch  # noqa: E402

WIDTHS = {"default student (artifact)": {}, "paper student": {"d_model": 64, "heads": 4},
          "paper teacher": {"d_model": 128, "heads": 8, "denoiser_layers": 3}}


def deployables(cfg: ModelConfig, norm: dict):
    torch.manual_seed(0)
    m = SDDPlanner(cfg, norm).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    out = {}
    for name, all_fp32 in (("fp32", True), ("int8", False)):
        pol = default_policy(m, all_fp32=all_fp32)
        mods = dict(m.named_modules())
        q = {n: {"input_scale": torch.tensor([0.05]), "weight_range": mods[n].weight.detach().abs().amax(1)}
             for n in pol.names(precision="int8")}
        d = DeployModel.from_packed(cfg, norm, pack(m, pol, q), pol, list(range(999, -1, -67))[:15], "int", "fp32")
        d.state.count_calls = False
        out[name] = d
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifact", default="runs/default/deployable")
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    man = read_manifest(a.artifact)
    base = ModelConfig.from_dict(man["model_config"])
    res = {"machine": dict(MACHINE, threads=a.threads), "rows": []}
    for wname, over in WIDTHS.items():
        cfg = replace(base, **over)
        models = deployables(cfg, man["normalization"])
        for scenes in (1, 16):
            batch = {k: v.repeat_interleave(scenes, 0) for k, v in example_batch(cfg).items()}
            fns = {}
            for pname, d in models.items():
                with torch.no_grad():
                    prep = d.prepare(d.encode(batch), 16)
                x = torch.randn(scenes * 16, cfg.future, 2)
                t, i = torch.tensor([500]), torch.tensor(7)
                step = compiled(lambda x, t, prep, i, d=d: d.eps(x, t, prep, step=i))
                with torch.no_grad():
                    step(x, t, prep, i)
                fns[pname] = (lambda step=step, x=x, t=t, prep=prep, i=i: step(x, t, prep, i))
            with torch.no_grad():
                med = interleaved(fns, a.repeats)
            row = {"widths": wname, "d_model": cfg.d_model, "heads": cfg.heads, "blocks": cfg.denoiser_layers,
                   "rows": scenes * 16 * (cfg.future // cfg.chunk), "fp32_us": round(med["fp32"] * 1e6, 1),
                   "int8_us": round(med["int8"] * 1e6, 1), "int8_speedup": round(med["fp32"] / med["int8"], 2)}
            res["rows"].append(row)
            if not a.json:
                print(row, flush=True)
    if a.json:
        print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
