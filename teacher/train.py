"""The teacher's training recipe: epsilon-prediction (L_diff, section IV-C2) with AdamW, EMA,
warm-up + cosine LR, gradient clipping, validation loss, atomic checkpoints, bit-for-bit resume,
torch.distributed (gloo on CPU, NCCL on CUDA), seeded and deterministic on CPU.

Determinism and resume: batch order is a seeded permutation per epoch, and the timesteps and
noise of step s come from a generator seeded by (seed, s); nothing else is random (no dropout),
so a resumed run that restores weights, EMA and optimizer state continues bit for bit. With W
processes each takes its 1/W slice of the same global batch and noise, and DDP averages the
gradients, which gives the single-process result for the same global batch.
"""

from __future__ import annotations

import json
import math
import os
import time
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch import nn

from teacher.config import ModelConfig
from teacher.model import SDDPlanner
from toolchain.atomic import write_json
from toolchain.checkpoint import load_into, load_tensors, read_meta, save_checkpoint
from toolchain.dataset.loader import DriveDataset, read_manifest, read_normalization
from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig
from toolchain.errors import InputError
from toolchain.progress import Progress

PRESETS = ("smoke", "default", "paper")


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 64          # global batch (all processes together)
    noise_per_sample: int = 4     # (t, eps) draws per sample per step; the encoder runs once
    steps: int = 3000
    warmup_steps: int = 200
    lr: float = 1e-3              # peak learning rate
    min_lr_ratio: float = 0.1     # cosine decays to lr * this
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 1.0        # max global gradient norm
    ema_decay: float = 0.999
    val_every: int = 500
    val_batches: int = 8
    ckpt_every: int = 500
    keep_checkpoints: int = 2
    log_every: int = 50
    seed: int = 0

    def __post_init__(self):
        if self.batch_size < 1 or self.noise_per_sample < 1 or self.steps < 1:
            raise ValueError("batch_size, noise_per_sample and steps must be positive")
        if not 0 <= self.ema_decay < 1 or self.lr <= 0 or self.grad_clip <= 0:
            raise ValueError("need 0 <= ema_decay < 1, lr > 0 and grad_clip > 0")
        if min(self.val_every, self.ckpt_every, self.log_every, self.val_batches) < 1:
            raise ValueError("val_every, ckpt_every, log_every and val_batches must be positive")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d


def _from(cls, d: dict, where: str):
    names = {f.name for f in fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise InputError(where, f"unknown keys {sorted(unknown)} (known: {', '.join(sorted(names))})")
    try:
        if "betas" in d:
            d = dict(d, betas=tuple(d["betas"]))
        return cls(**d)
    except (TypeError, ValueError) as e:
        raise InputError(where, str(e)) from None


def load_preset(name: str | None = None, path: str | Path | None = None) -> tuple[dict, TrainConfig]:
    """(model overrides, TrainConfig) from a shipped preset or a TOML file; unknown keys are errors."""
    if path is not None:
        where = str(path)
        try:
            text = Path(path).read_text()
        except OSError as e:
            raise InputError(path, f"cannot read: {e.strerror or e}") from None
    else:
        name = name or "default"
        if name not in PRESETS:
            raise InputError(None, f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
        where = f"preset {name}"
        text = resources.files("teacher").joinpath(f"presets/{name}.toml").read_text()
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(where, f"is not valid TOML ({e})") from None
    unknown = set(doc) - {"model", "train"}
    if unknown:
        raise InputError(where, f"unknown sections {sorted(unknown)} (expected [model] and [train])")
    model = dict(doc.get("model", {}))
    known = {f.name for f in fields(ModelConfig)}
    bad = set(model) - known
    if bad:
        raise InputError(where, f"unknown [model] keys {sorted(bad)}")
    return model, _from(TrainConfig, dict(doc.get("train", {})), where)


def model_config_for(dataset_manifest: dict, overrides: dict) -> ModelConfig:
    """Input shapes come from the dataset; sizes from the preset."""
    f = dataset_manifest["config"]["features"]
    shapes = {"history": f["history"], "future": f["future"], "max_agents": f["max_agents"],
              "max_lanes": f["max_lanes"], "lane_points": f["lane_points"], "max_lights": f["max_lights"]}
    clash = {k for k in shapes if k in overrides and overrides[k] != shapes[k]}
    if clash:
        raise InputError(None, f"model shapes {sorted(clash)} differ from the dataset's; rebuild the dataset "
                               f"(e.g. `sddt data build ... --max-agents {overrides.get('max_agents', shapes['max_agents'])}`)")
    try:
        return ModelConfig(**{**overrides, **shapes})
    except ValueError as e:
        raise InputError(None, str(e)) from None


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


def _allreduce_grads(model: nn.Module, d: Dist) -> None:
    """Average gradients over processes (what DDP does; explicit so the order is fixed)."""
    if d.world == 1:
        return
    import torch.distributed as dist

    grads = [p.grad for p in model.parameters() if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= d.world
    off = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[off:off + n].view_as(g))
        off += n


# ---- the recipe ----------------------------------------------------------------------------------
def lr_at(step: int, cfg: TrainConfig) -> float:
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


def step_noise(step: int, seed: int, count: int, T: int, future: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step))
    t = torch.randint(0, T, (count,), generator=g)
    eps = torch.randn(count, future, 2, generator=g)
    return t, eps


def diffusion_loss(model: SDDPlanner, schedule: NoiseSchedule, batch: dict, t: torch.Tensor, eps: torch.Tensor,
                   reps: int) -> torch.Tensor:
    """L_diff = E ||eps - eps_theta(x_t, t, z_style)||^2 (section IV-C2), `reps` draws per sample."""
    x0 = model.normalizer.traj_to_model(batch["ego_future"][..., :2]).repeat_interleave(reps, dim=0)
    x_t = schedule.q_sample(x0, t, eps)
    cond = model.repeat_cond(model.encode(batch), reps)
    return (model.eps(x_t, t, cond) - eps).pow(2).mean()


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device) for k, v in batch.items()}


def _optim_state(opt: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    sd = opt.state_dict()
    out = {}
    for i, st in sd["state"].items():
        for k, v in st.items():
            out[f"{i}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def _load_optim_state(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor]) -> None:
    sd = opt.state_dict()
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        i, k = key.split(".", 1)
        state.setdefault(int(i), {})[k] = v
    sd["state"] = state
    opt.load_state_dict(sd)


def build_model(meta: dict) -> SDDPlanner:
    return SDDPlanner(ModelConfig.from_dict(meta["model_config"]), meta["normalization"])


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[SDDPlanner, dict]:
    """A trained model (EMA weights) from a checkpoint directory, verified."""
    meta = read_meta(path)
    if meta.get("kind") != "sdd-teacher":
        raise InputError(path, f"checkpoint kind {meta.get('kind')!r} is not an SDD teacher")
    try:
        model = build_model(meta)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"checkpoint config is invalid ({e})") from None
    load_into(model, load_tensors(path, "model", meta), path)
    return model.to(device).eval(), meta


def train(data_dir: str | Path, out_dir: str | Path, model_overrides: dict, cfg: TrainConfig, resume: bool = False,
          device: str | None = None, quiet: bool = False, schedule_cfg: ScheduleConfig = ScheduleConfig()) -> dict:
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    dist_info = init_distributed(dev)
    if dev.type == "cuda" and dist_info.world > 1:
        dev = torch.device("cuda", dist_info.local_rank)
    if dev.type == "cpu":
        torch.use_deterministic_algorithms(True)
    if cfg.batch_size % dist_info.world:
        raise InputError(None, f"batch_size {cfg.batch_size} is not divisible by {dist_info.world} processes")
    out = Path(out_dir)
    manifest = read_manifest(data_dir)
    norm = read_normalization(data_dir, manifest)
    mcfg = model_config_for(manifest, model_overrides)
    train_ds = DriveDataset(data_dir, "train")
    val_ds = DriveDataset(data_dir, "val")
    if len(train_ds) == 0:
        raise InputError(data_dir, "the train split is empty")
    schedule = NoiseSchedule(schedule_cfg)
    torch.manual_seed(cfg.seed)
    model = SDDPlanner(mcfg, norm).to(dev)
    ema = {k: v.detach().clone() for k, v in model.state_dict().items()}
    decay_params = [p for n, p in model.named_parameters() if p.ndim >= 2]
    other_params = [p for n, p in model.named_parameters() if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay_params, "weight_decay": cfg.weight_decay},
                             {"params": other_params, "weight_decay": 0.0}], lr=cfg.lr, betas=cfg.betas)
    ckpt_root = out / "checkpoints"
    start, history = 0, []
    latest = ckpt_root / "latest.json"
    if resume and latest.exists():
        ck = ckpt_root / json.loads(latest.read_text())["checkpoint"]
        meta = read_meta(ck)
        if meta["model_config"] != mcfg.to_dict() or meta["train_config"] != cfg.to_dict():
            raise InputError(ck, "the run's configuration differs from the one being resumed; use another --out or the same preset")
        st = load_tensors(ck, "train_state", meta)
        load_into(model, {k[len("w."):]: v.to(dev) for k, v in st.items() if k.startswith("w.")}, ck)
        ema = {k[len("ema."):]: v.to(dev) for k, v in st.items() if k.startswith("ema.")}
        _load_optim_state(opt, {k[len("opt."):]: v.to(dev) for k, v in st.items() if k.startswith("opt.")})
        start, history = int(meta["step"]), list(meta.get("history", []))
    elif resume and not quiet and dist_info.main:
        print(f"sddt: no checkpoint in {ckpt_root}; starting from scratch")

    def checkpoint(step: int, final: bool = False) -> None:
        if not dist_info.main:
            return
        meta = {"kind": "sdd-teacher", "step": step, "model_config": mcfg.to_dict(), "train_config": cfg.to_dict(),
                "schedule": schedule_cfg.to_dict(), "normalization": norm, "history": history,
                "features": manifest["config"]["features"],
                "dataset": {"path": str(Path(data_dir)), "manifest_sha256": _sha_manifest(data_dir)}}
        name = f"step-{step:07d}"
        state = {**{f"w.{k}": v for k, v in model.state_dict().items()}, **{f"ema.{k}": v for k, v in ema.items()},
                 **{f"opt.{k}": v for k, v in _optim_state(opt).items()}}
        save_checkpoint(ckpt_root / name, meta, {"model": ema, "train_state": state})
        write_json(latest, {"checkpoint": name, "step": step})
        olds = sorted(p for p in ckpt_root.glob("step-*") if p.name != name)
        for p in olds[: max(len(olds) - (cfg.keep_checkpoints - 1), 0)]:
            _rmtree(p)
        if final:
            save_checkpoint(out / "model", meta, {"model": ema})

    def val_loss() -> float:
        if len(val_ds) == 0:
            return float("nan")
        backup = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(ema)
        model.eval()
        total, count = 0.0, 0
        with torch.no_grad():
            for i, b in enumerate(val_ds.batches(cfg.batch_size, shuffle=False)):
                if i >= cfg.val_batches:
                    break
                n = b["style"].shape[0]
                t, eps = step_noise(10**9 + i, cfg.seed, n, schedule.T, mcfg.future)
                total += float(diffusion_loss(model, schedule, _to(b, dev), t.to(dev), eps.to(dev), 1)) * n
                count += n
        model.load_state_dict(backup)
        model.train()
        return total / max(count, 1)

    per_rank = cfg.batch_size // dist_info.world
    lo = dist_info.rank * per_rank
    reps = cfg.noise_per_sample
    model.train()
    t_start = time.perf_counter()
    loss_acc, n_acc, last_val = 0.0, 0, float("nan")
    with Progress(cfg.steps - start, "train-teacher", unit="step", quiet=quiet or not dist_info.main) as bar:
        for step in range(start, cfg.steps):
            idx = batch_indices(step, len(train_ds), cfg.batch_size, cfg.seed)[lo:lo + per_rank]
            batch = _to(train_ds.gather(idx), dev)
            t, eps = step_noise(step, cfg.seed, cfg.batch_size * reps, schedule.T, mcfg.future)
            t, eps = t[lo * reps:(lo + per_rank) * reps].to(dev), eps[lo * reps:(lo + per_rank) * reps].to(dev)
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            loss = diffusion_loss(model, schedule, batch, t, eps, reps)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            _allreduce_grads(model, dist_info)
            gnorm = float(nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
            opt.step()
            with torch.no_grad():
                # EMA with the usual warm-up (decay grows as (1 + s) / (10 + s) until ema_decay),
                # so early checkpoints are not dominated by the initial weights
                decay = min(cfg.ema_decay, (1 + step) / (10 + step))
                for k, v in model.state_dict().items():
                    if v.dtype.is_floating_point:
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
                last_val = val_loss()
                history.append({"step": done, "val_loss": round(last_val, 6)})
            elapsed = time.perf_counter() - t_start
            bar.update(1, loss=float(loss.detach()), val=last_val, samples_per_s=round((done - start) * cfg.batch_size / elapsed, 1))
            if done % cfg.ckpt_every == 0 or done == cfg.steps:
                checkpoint(done, final=done == cfg.steps)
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


def _sha_manifest(data_dir) -> str:
    from toolchain.atomic import sha256_file

    return sha256_file(Path(data_dir) / "manifest.json")


def _rmtree(p: Path) -> None:
    import shutil

    shutil.rmtree(p, ignore_errors=True)


def effective_config(preset: str | None, config_path: str | None, steps: int | None) -> tuple[dict, TrainConfig]:
    model, tcfg = load_preset(preset, config_path)
    if steps is not None:
        tcfg = replace(tcfg, steps=steps)
    return model, tcfg
