"""The training machinery the teacher and the student share: AdamW with decoupled weight decay on
matrices, EMA with warm-up, warm-up + cosine LR, gradient clipping, validation on the EMA weights,
atomic safetensors + JSON checkpoints, bit-for-bit resume, torch.distributed (gloo on CPU, NCCL
on CUDA) and progress.

A recipe supplies `loss_fn(step) -> loss` (it draws its own batch and noise from the step number,
so resume needs no RNG state) and, optionally, `val_fn() -> float` (run on the EMA weights).
`aux` holds modules trained beside the model but not part of it (the student's feature
projections): they are optimised and checkpointed for resume, not EMA-averaged or exported.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from toolchain.atomic import refuse_foreign, write_json
from toolchain.checkpoint import CHECKPOINT_ENTRIES, load_into, load_tensors, read_meta, save_checkpoint
from toolchain.errors import InputError
from toolchain.progress import Progress


# ---- distributed ---------------------------------------------------------------------------------
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return Dist(rank=dist.get_rank(), world=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", "0")))


def setup_device(device: str | None) -> tuple[torch.device, Dist]:
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    dist_info = init_distributed(dev)
    if dev.type == "cuda" and dist_info.world > 1:
        dev = torch.device("cuda", dist_info.local_rank)
    if dev.type == "cpu":
        torch.use_deterministic_algorithms(True)
    return dev, dist_info


def allreduce_grads(params: list[nn.Parameter], d: Dist) -> None:
    """Average gradients over processes (what DDP does; explicit so the order is fixed)."""
    if d.world == 1:
        return
    import torch.distributed as dist

    grads = [p.grad for p in params if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= d.world
    off = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[off:off + n].view_as(g))
        off += n


# ---- schedule and batches --------------------------------------------------------------------------
def lr_at(step: int, cfg) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(cfg.steps - cfg.warmup_steps, 1)
    q = min((step - cfg.warmup_steps) / span, 1.0)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * q)))


def batch_indices(step: int, n: int, batch: int, seed: int) -> np.ndarray:
    """The global batch of a step: consecutive entries of per-epoch seeded permutations."""
    start = step * batch
    out = []
    while len(out) < batch:
        pos = start + len(out)
        epoch, k = divmod(pos, n)
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        out.extend(perm[k:k + batch - len(out)].tolist())
    return np.asarray(out, dtype=np.int64)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device) for k, v in batch.items()}


# ---- optimizer state as tensors (safetensors, no pickle) ------------------------------------------
def optim_state(opt: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    sd = opt.state_dict()
    out = {}
    for i, st in sd["state"].items():
        for k, v in st.items():
            out[f"{i}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def load_optim_state(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor]) -> None:
    sd = opt.state_dict()
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        i, k = key.split(".", 1)
        state.setdefault(int(i), {})[k] = v
    sd["state"] = state
    opt.load_state_dict(sd)


# ---- the loop -------------------------------------------------------------------------------------
def fit(*, out: str | Path, model: nn.Module, cfg, meta: dict, loss_fn: Callable[[int], torch.Tensor],
        val_fn: Callable[[], float] | None, dist_info: Dist, dev: torch.device, resume: bool = False,
        quiet: bool = False, label: str = "train", aux: nn.Module | None = None,
        resume_keys: tuple[str, ...] = ("model_config", "train_config"),
        before_step: Callable[[int, dict], None] | None = None) -> dict:
    """Train `model` (and `aux`) with `loss_fn`; checkpoints in OUT/checkpoints, the final EMA model
    in OUT/model. `meta` is the checkpoint's JSON (kind, configs, normalisation, ...); a resumed run
    must agree with it on `resume_keys`. `before_step(step, ema)`, when given, runs before every
    step with the EMA weights (on-policy distillation drives the EMA student there)."""
    out = Path(out)
    if dist_info.main:     # OUT/model is replaced at the end: refuse now, not after the training, if it holds other files
        refuse_foreign(out / "model", CHECKPOINT_ENTRIES, f"`sddt {'distill' if label == 'distill' else 'train-teacher'}`")
    ema = {k: v.detach().clone() for k, v in model.state_dict().items()}
    frozen = {n for n, p in model.named_parameters() if not p.requires_grad}      # copied, not averaged (exact)
    named = list(model.named_parameters()) + ([] if aux is None else [(f"aux.{n}", p) for n, p in aux.named_parameters()])
    params = [p for _, p in named]
    opt = torch.optim.AdamW([{"params": [p for _, p in named if p.ndim >= 2], "weight_decay": cfg.weight_decay},
                             {"params": [p for _, p in named if p.ndim < 2], "weight_decay": 0.0}], lr=cfg.lr, betas=cfg.betas)
    ckpt_root = out / "checkpoints"
    start, history = 0, []
    latest = ckpt_root / "latest.json"
    if resume and latest.exists():
        ck = ckpt_root / json.loads(latest.read_text())["checkpoint"]
        old = read_meta(ck)
        if any(old.get(k) != meta.get(k) for k in resume_keys):
            raise InputError(ck, "the run's configuration differs from the one being resumed; use another --out or the same preset")
        st = load_tensors(ck, "train_state", old)
        load_into(model, {k[len("w."):]: v.to(dev) for k, v in st.items() if k.startswith("w.")}, ck)
        if aux is not None:
            load_into(aux, {k[len("aux."):]: v.to(dev) for k, v in st.items() if k.startswith("aux.")}, ck)
        ema = {k[len("ema."):]: v.to(dev) for k, v in st.items() if k.startswith("ema.")}
        load_optim_state(opt, {k[len("opt."):]: v.to(dev) for k, v in st.items() if k.startswith("opt.")})
        start, history = int(old["step"]), list(old.get("history", []))
    elif resume and not quiet and dist_info.main:
        print(f"sddt: no checkpoint in {ckpt_root}; starting from scratch", file=sys.stderr)

    def checkpoint(step: int, final: bool = False) -> None:
        if not dist_info.main:
            return
        m = dict(meta, step=step, history=history)
        name = f"step-{step:07d}"
        state = {**{f"w.{k}": v for k, v in model.state_dict().items()}, **{f"ema.{k}": v for k, v in ema.items()},
                 **({} if aux is None else {f"aux.{k}": v for k, v in aux.state_dict().items()}),
                 **{f"opt.{k}": v for k, v in optim_state(opt).items()}}
        save_checkpoint(ckpt_root / name, m, {"model": ema, "train_state": state})
        write_json(latest, {"checkpoint": name, "step": step})
        olds = sorted(p for p in ckpt_root.glob("step-*") if p.name != name)
        for p in olds[: max(len(olds) - (cfg.keep_checkpoints - 1), 0)]:
            shutil.rmtree(p, ignore_errors=True)
        if final:
            save_checkpoint(out / "model", m, {"model": ema})

    def validate() -> float:
        if val_fn is None:
            return float("nan")
        backup = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(ema)
        model.eval()
        with torch.no_grad():
            v = float(val_fn())
        model.load_state_dict(backup)
        model.train()
        return v

    model.train()
    if aux is not None:
        aux.train()
    t_start = time.perf_counter()
    loss_acc, n_acc, last_val = 0.0, 0, float("nan")
    with Progress(cfg.steps - start, label, unit="step", quiet=quiet or not dist_info.main) as bar:
        for step in range(start, cfg.steps):
            if before_step is not None:
                before_step(step, ema)
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            loss = loss_fn(step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            allreduce_grads(params, dist_info)
            gnorm = float(nn.utils.clip_grad_norm_(params, cfg.grad_clip))
            opt.step()
            with torch.no_grad():
                # EMA with the usual warm-up (decay grows as (1 + s) / (10 + s) until ema_decay),
                # so early checkpoints are not dominated by the initial weights
                decay = min(cfg.ema_decay, (1 + step) / (10 + step))
                for k, v in model.state_dict().items():
                    if v.dtype.is_floating_point and k not in frozen:
                        ema[k].mul_(decay).add_(v.detach(), alpha=1 - decay)
                    else:
                        ema[k].copy_(v)
            loss_acc += float(loss.detach())
            n_acc += 1
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                history.append({"step": done, "loss": round(loss_acc / n_acc, 6), "lr": lr_at(step, cfg), "grad_norm": round(gnorm, 4)})
                loss_acc, n_acc = 0.0, 0
            if done % cfg.val_every == 0 or done == cfg.steps:
                last_val = validate()
                history.append({"step": done, "val_loss": round(last_val, 6)})
            elapsed = time.perf_counter() - t_start
            bar.update(1, loss=float(loss.detach()), val=last_val, samples_per_s=round((done - start) * cfg.batch_size / elapsed, 1))
            if done % cfg.ckpt_every == 0 or done == cfg.steps:
                checkpoint(done, final=done == cfg.steps)
    if start >= cfg.steps and dist_info.main and not (out / "model" / "checkpoint.json").is_file():
        # resumed from the final checkpoint of a run stopped before it wrote OUT/model
        save_checkpoint(out / "model", dict(meta, step=start, history=history), {"model": ema})
    wall = time.perf_counter() - t_start
    summary = {"out": str(out), "steps": cfg.steps, "resumed_from": start, "wall_s": round(wall, 1),
               "samples_per_s": round((cfg.steps - start) * cfg.batch_size / max(wall, 1e-9), 1),
               "final_loss": next((h["loss"] for h in reversed(history) if "loss" in h), None),
               "val_loss": next((h["val_loss"] for h in reversed(history) if "val_loss" in h), None),
               "processes": dist_info.world, "device": str(dev), "model": str(out / "model"),
               "parameters": sum(p.numel() for p in model.parameters())}
    if dist_info.world > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return summary
