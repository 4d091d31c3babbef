"""Make a deliberately broken (but well-formed, correctly hashed) quantized model, to show that the
release gates catch it: every INT8 weight of the denoiser gets integer noise, then quant.json's
hashes are rewritten so `sddt export` and the loader accept it.

    python bench/break_artifact.py --quantized runs/default/stages/quantize/out --out runs/broken/quantized --noise 40
    sddt export --quantized runs/broken/quantized --out runs/broken/deployable
    sddt validate --artifact runs/broken/deployable --teacher runs/default/stages/teacher/out/model --out runs/broken/validate
    sddt gate --report runs/broken/validate/report.json --out runs/broken/gates     # exit 1, naming the gates
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from toolchain import safetensors_io
from toolchain.atomic import sha256_file, write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quantized", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--noise", type=int, default=40, help="largest integer added to each INT8 weight")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.out.exists():
        shutil.rmtree(a.out)
    shutil.copytree(a.quantized, a.out)
    arrays, meta = safetensors_io.load(a.out / "quantized.safetensors", mmap=False)
    rng = np.random.default_rng(a.seed)
    tensors = {k: np.array(v) for k, v in arrays.items()}
    n = 0
    for k, v in tensors.items():
        if k.endswith(".weight_int8"):
            tensors[k] = np.clip(v.astype(np.int16) + rng.integers(-a.noise, a.noise + 1, v.shape), -127, 127).astype(np.int8)
            n += 1
    safetensors_io.save(a.out / "quantized.safetensors", tensors, meta)
    q = json.loads((a.out / "quant.json").read_text())
    q["files"] = {name: sha256_file(a.out / name) for name in q["files"]}
    q["broken"] = f"{n} INT8 weight tensors perturbed by up to +-{a.noise} (bench/break_artifact.py)"
    write_json(a.out / "quant.json", q)
    print(f"perturbed {n} INT8 weight tensors into {a.out}")


if __name__ == "__main__":
    main()
