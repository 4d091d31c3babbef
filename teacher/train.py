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

import tomllib
from dataclasses import asdict, dataclass, fields, replace
from importlib import resources
from pathlib import Path

import torch

from teacher.config import ModelConfig
from teacher.model import SDDPlanner
from toolchain.checkpoint import load_into, load_tensors, read_meta
from toolchain.dataset.loader import DriveDataset, read_manifest, read_normalization
from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig
from toolchain.errors import InputError
from toolchain.provenance import dataset_record
from toolchain.training import batch_indices, fit, lr_at, setup_device, to_device  # noqa: F401  (re-exported)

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
    # Ego-pose perturbation (recovery augmentation): with this probability a sample's frame is moved
    # sideways by N(0, lateral) m and turned by N(0, heading) rad, and the target converges from the
    # moved pose back onto the expert's path within `perturb_blend_s` seconds.
    perturb_prob: float = 0.5
    perturb_lateral: float = 0.8
    perturb_heading: float = 0.08
    perturb_blend_s: float = 3.0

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


def read_preset(package: str, name: str | None, path: str | Path | None, presets: tuple[str, ...] = PRESETS,
                label: str = "preset") -> tuple[dict, str]:
    """(the parsed TOML, where it came from) of a shipped preset of `package` (`name`, default
    "default") with the file `path`, when given, merged over it table by table: a key the file sets
    replaces the preset's, a key it leaves out keeps the preset's (as `sddt pipeline --config`)."""
    name = name or "default"
    if name not in presets:
        raise InputError(None, f"unknown preset {name!r} (choose from {', '.join(presets)})")
    shipped = f"{label} {name}"
    doc = _parse_toml(resources.files(package).joinpath(f"presets/{name}.toml").read_text(), shipped)
    if path is None:
        return doc, shipped
    where = str(path)
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    user = _parse_toml(text, where)
    for table, keys in user.items():
        if not isinstance(keys, dict):
            raise InputError(where, f"{table!r} must be a table")
        doc[table] = {**doc.get(table, {}), **keys}
    return doc, where


def _parse_toml(text: str, where: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(where, f"is not valid TOML ({e})") from None


def load_preset(name: str | None = None, path: str | Path | None = None) -> tuple[dict, TrainConfig]:
    """(model overrides, TrainConfig) from a shipped preset or a TOML file; unknown keys are errors."""
    doc, where = read_preset("teacher", name, path)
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
    if "route_points" in f:
        shapes["route_points"] = f["route_points"]
    elif overrides.get("route_token", True):
        raise InputError(None, "the dataset has no route_path (built by an older sddt); rebuild it with `sddt data build`")
    clash = {k for k in shapes if k in overrides and overrides[k] != shapes[k]}
    if clash:
        raise InputError(None, f"model shapes {sorted(clash)} differ from the dataset's; rebuild the dataset "
                               f"(e.g. `sddt data build ... --max-agents {overrides.get('max_agents', shapes['max_agents'])}`)")
    try:
        return ModelConfig(**{**overrides, **shapes})
    except ValueError as e:
        raise InputError(None, str(e)) from None


# ---- the recipe ----------------------------------------------------------------------------------
def step_noise(step: int, seed: int, count: int, T: int, future: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step))
    t = torch.randint(0, T, (count,), generator=g)
    eps = torch.randn(count, future, 2, generator=g)
    return t, eps


def _rigid(xy: torch.Tensor, dy: torch.Tensor, dh: torch.Tensor) -> torch.Tensor:
    """Points (B, ..., 2) of the old ego frame in a frame moved by (0, dy) and turned by dh."""
    shape = (-1,) + (1,) * (xy.dim() - 2)
    c, s = torch.cos(dh).view(shape), torch.sin(dh).view(shape)
    x, y = xy[..., 0], xy[..., 1] - dy.view(shape)
    return torch.stack([c * x + s * y, -s * x + c * y], -1)


def _turn(cs: torch.Tensor, dh: torch.Tensor) -> torch.Tensor:
    """(cos, sin) or velocity vectors (B, ..., 2) turned by -dh."""
    return _rigid(cs, torch.zeros_like(dh), dh)


def perturb_batch(batch: dict, gen: torch.Generator, cfg: TrainConfig) -> dict:
    """Recovery augmentation (see TrainConfig): re-express every input of a perturbed sample in the
    moved frame and bend the target back onto the expert's path."""
    B = batch["style"].shape[0]
    pick = torch.rand(B, generator=gen) < cfg.perturb_prob
    dy = torch.randn(B, generator=gen) * cfg.perturb_lateral * pick
    dh = torch.randn(B, generator=gen) * cfg.perturb_heading * pick
    return apply_perturbation(batch, dy, dh, cfg.perturb_blend_s)


def apply_perturbation(batch: dict, dy: torch.Tensor, dh: torch.Tensor, blend_s: float) -> dict:
    """Move each sample's frame sideways by dy (m) and turn it by dh (rad); (0, 0) leaves a sample
    unchanged."""
    B = batch["style"].shape[0]
    pick = (dy != 0) | (dh != 0)
    out = dict(batch)
    eh = batch["ego_hist"].clone()
    eh[..., 0:2], eh[..., 2:4] = _rigid(eh[..., 0:2], dy, dh), _turn(eh[..., 2:4], dh)
    ag = batch["agents"].clone()
    ag[..., 0:2], ag[..., 2:4], ag[..., 4:6] = _rigid(ag[..., 0:2], dy, dh), _turn(ag[..., 2:4], dh), _turn(ag[..., 4:6], dh)
    ag = ag * batch["agents_mask"][..., None]
    ln = batch["lanes"].clone()
    for a, b in ((0, 2), (4, 6), (6, 8)):
        ln[..., a:b] = _rigid(ln[..., a:b], dy, dh)
    ln[..., 2:4] = _turn(ln[..., 2:4], dh)
    ln = ln * batch["lanes_valid"][..., None, None]
    li = batch["lights"].clone()
    li[..., 0:2] = _rigid(li[..., 0:2], dy, dh) * batch["lights_valid"][..., None]
    fut = batch["ego_future"].clone()
    xy = _rigid(fut[..., 0:2], dy, dh)
    start = _rigid(torch.zeros(B, 1, 2), dy, dh)                     # the expert's t0 pose, seen from the moved frame
    F = fut.shape[1]
    t = torch.arange(1, F + 1, dtype=fut.dtype) * 0.1
    u = (t / blend_s).clamp(max=1.0)
    w = 1 - u * u * (3 - 2 * u)                                      # 1 -> 0, smooth
    xy = xy - w[None, :, None] * start
    d = torch.diff(torch.cat([torch.zeros(B, 1, 2), xy], 1), dim=1)
    fut[..., 2] = torch.where(pick[:, None], torch.atan2(d[..., 1], d[..., 0]), fut[..., 2])
    fut[..., 0:2] = xy
    out.update(ego_hist=eh, agents=ag, lanes=ln, lights=li, ego_future=fut)
    if "route_path" in batch:
        out["route_path"] = _rigid(batch["route_path"], dy, dh)
    return out


def diffusion_loss(model: SDDPlanner, schedule: NoiseSchedule, batch: dict, t: torch.Tensor, eps: torch.Tensor,
                   reps: int) -> torch.Tensor:
    """L_diff = E ||eps - eps_theta(x_t, t, z_style)||^2 (section IV-C2), `reps` draws per sample."""
    x0 = model.normalizer.traj_to_model(batch["ego_future"][..., :2]).repeat_interleave(reps, dim=0)
    x_t = schedule.q_sample(x0, t, eps)
    cond = model.prepare(model.encode(batch), reps)
    return (model.eps(x_t, t, cond) - eps).pow(2).mean()


def build_model(meta: dict) -> SDDPlanner:
    return SDDPlanner(ModelConfig.from_dict(meta["model_config"]), meta["normalization"])


MODEL_KINDS = ("sdd-teacher", "sdd-student")


def load_model(path: str | Path, device: str | torch.device = "cpu", kinds: tuple[str, ...] = MODEL_KINDS) -> tuple[SDDPlanner, dict]:
    """A trained model (EMA weights) from a checkpoint directory, verified: the teacher or a
    distilled student (the same family, so both plan through the same planner)."""
    meta = read_meta(path)
    if meta.get("kind") not in kinds:
        what = " or ".join(k.replace("sdd-", "an SDD ") for k in kinds)
        raise InputError(path, f"checkpoint kind {meta.get('kind')!r} is not {what}")
    try:
        model = build_model(meta)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"checkpoint config is invalid ({e})") from None
    load_into(model, load_tensors(path, "model", meta), path)
    return model.to(device).eval(), meta


def train(data_dir: str | Path, out_dir: str | Path, model_overrides: dict, cfg: TrainConfig, resume: bool = False,
          device: str | None = None, quiet: bool = False, schedule_cfg: ScheduleConfig = ScheduleConfig()) -> dict:
    dev, dist_info = setup_device(device)
    if cfg.batch_size % dist_info.world:
        raise InputError(None, f"batch_size {cfg.batch_size} is not divisible by {dist_info.world} processes")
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
    meta = {"kind": "sdd-teacher", "model_config": mcfg.to_dict(), "train_config": cfg.to_dict(),
            "schedule": schedule_cfg.to_dict(), "normalization": norm, "features": manifest["config"]["features"],
            "dataset": dataset_record(data_dir)}
    per_rank = cfg.batch_size // dist_info.world
    lo = dist_info.rank * per_rank
    reps = cfg.noise_per_sample

    def loss_fn(step: int) -> torch.Tensor:
        batch = train_batch(train_ds, step, cfg)
        batch = to_device({k: v[lo:lo + per_rank] for k, v in batch.items()}, dev)
        t, eps = step_noise(step, cfg.seed, cfg.batch_size * reps, schedule.T, mcfg.future)
        t, eps = t[lo * reps:(lo + per_rank) * reps].to(dev), eps[lo * reps:(lo + per_rank) * reps].to(dev)
        return diffusion_loss(model, schedule, batch, t, eps, reps)

    def val_fn() -> float:
        return validation_loss(model, schedule, val_ds, cfg, dev)

    return fit(out=out_dir, model=model, cfg=cfg, meta=meta, loss_fn=loss_fn, val_fn=val_fn, dist_info=dist_info,
               dev=dev, resume=resume, quiet=quiet, label="train-teacher")


def train_batch(train_ds: DriveDataset, step: int, cfg: TrainConfig) -> dict:
    """The global batch of a step, with the recovery augmentation applied (seeded by the step)."""
    batch = train_ds.gather(batch_indices(step, len(train_ds), cfg.batch_size, cfg.seed))
    if cfg.perturb_prob > 0:
        batch = perturb_batch(batch, torch.Generator().manual_seed(int(cfg.seed) * 7_000_003 + step), cfg)
    return batch


def validation_loss(model: SDDPlanner, schedule: NoiseSchedule, val_ds: DriveDataset, cfg: TrainConfig, dev) -> float:
    """L_diff on the first `val_batches` val batches with fixed noise (one draw per sample)."""
    if len(val_ds) == 0:
        return float("nan")
    total, count = 0.0, 0
    for i, b in enumerate(val_ds.batches(cfg.batch_size, shuffle=False)):
        if i >= cfg.val_batches:
            break
        n = b["style"].shape[0]
        t, eps = step_noise(10**9 + i, cfg.seed, n, schedule.T, model.cfg.future)
        total += float(diffusion_loss(model, schedule, to_device(b, dev), t.to(dev), eps.to(dev), 1)) * n
        count += n
    return total / max(count, 1)


def _sha_manifest(data_dir) -> str:
    from toolchain.atomic import sha256_file

    return sha256_file(Path(data_dir) / "manifest.json")


def effective_config(preset: str | None, config_path: str | None, steps: int | None) -> tuple[dict, TrainConfig]:
    model, tcfg = load_preset(preset, config_path)
    if steps is not None:
        tcfg = replace(tcfg, steps=steps)
    return model, tcfg
