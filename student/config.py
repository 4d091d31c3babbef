"""Distillation configuration: the loss weights, the timestep sampler, the teacher-target pool and
the optional trajectory-level matching; and the presets (`[student]` model sizes, `[train]` the
teacher's TrainConfig fields, `[distill]` this file's DistillConfig)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path

from toolchain.defaults import DDIM_STEPS
from teacher.config import ModelConfig, check_field_types
from teacher.train import TrainConfig, _from, read_preset
from toolchain.errors import InputError

PRESETS = ("smoke", "default", "paper")
SIZE_KEYS = ("d_model", "heads", "st_layers", "agent_layers", "fusion_layers", "denoiser_layers", "denoiser_d_model",
             "denoiser_heads", "chunk",
             "attention", "kappa_init", "gamma", "time_stride")


@dataclass(frozen=True)
class DistillConfig:
    # loss weights (each term can be switched off with 0)
    w_eps_teacher: float = 1.0    # ||eps_s - eps_teacher||^2 at the same (x_t, t, scene, style)
    w_eps_true: float = 0.5       # ||eps_s - eps||^2, the ground-truth epsilon loss (L_diff)
    w_feat_encoder: float = 0.1   # z_style through a learned projection, relative squared error
    w_feat_denoiser: float = 0.1  # denoiser block outputs through learned projections, relative
    w_traj: float = 0.5           # student DDIM-N plan vs the teacher's deterministic plan (traj_teacher_steps; reference set)
    # timesteps: a share drawn from the deployable's DDIM timesteps, the rest uniform on [0, T)
    ddim_share: float = 0.5
    ddim_steps: int = DDIM_STEPS
    ddim_spacing: str = "trailing"
    # the cached teacher-target pool: every train sample in `pool_views` perturbed views (the
    # teacher's recovery augmentation), each with TrainConfig.noise_per_sample (t, eps) draws
    pool_views: int = 2
    # of every view's TrainConfig.noise_per_sample draws, this many are states on the teacher's own
    # deterministic DDIM path (the deployable's timesteps, from a fresh x_T per view), at distinct
    # steps drawn uniformly: where the deployed sampler goes, not only forward-noised logged futures
    path_draws: int = 0
    # trajectory-level matching on a cached reference set of train scenes
    traj_scenes: int = 128
    traj_batch: int = 8           # scenes per trajectory-matching step
    traj_every: int = 4           # a trajectory-matching term every k-th step
    traj_teacher_steps: int = 1000  # the teacher's deterministic (eta = 0) pass over this many steps
    init: str = "teacher"         # teacher (weight selection from the teacher) | random
    # keep the teacher's encoder as it is (copied whole, not trained): only the denoiser learns, and
    # the student's scene encoding is the teacher's (needs the encoder sizes of the teacher)
    freeze_encoder: bool = False
    # on-policy distillation (DAgger, student/onpolicy.py): the last rounds x `on_policy_steps` of the
    # TrainConfig steps; before each round the student drives closed loop on train windows and the
    # teacher labels the states it visits; those states are a share of every batch after
    on_policy_rounds: int = 0
    on_policy_steps: int = 1000
    on_policy_windows: int = 64   # closed-loop windows of the train logs per round
    on_policy_seconds: float = 8.0
    on_policy_every: int = 2      # keep every k-th planning state of a rollout (10 Hz)
    on_policy_share: float = 0.5  # of each batch, from the on-policy states (all rounds so far)

    def __post_init__(self):
        check_field_types(self)
        ws = (self.w_eps_teacher, self.w_eps_true, self.w_feat_encoder, self.w_feat_denoiser, self.w_traj)
        if min(ws) < 0 or max(ws) == 0:
            raise ValueError("loss weights must be >= 0 and not all 0")
        if not 0 <= self.ddim_share <= 1:
            raise ValueError("ddim_share must be in [0, 1]")
        if not 0 <= self.path_draws <= self.ddim_steps:
            raise ValueError("path_draws must be in [0, ddim_steps]")
        if self.ddim_steps < 1 or self.pool_views < 1 or self.traj_every < 1 or self.traj_batch < 1:
            raise ValueError("ddim_steps, pool_views, traj_every and traj_batch must be positive")
        if self.traj_scenes < 0 or not 1 <= self.traj_teacher_steps <= 1000:
            raise ValueError("traj_scenes must be >= 0 and traj_teacher_steps in [1, 1000]")
        if self.on_policy_rounds < 0 or min(self.on_policy_steps, self.on_policy_windows, self.on_policy_every) < 1:
            raise ValueError("on_policy_rounds must be >= 0; on_policy_steps, on_policy_windows and on_policy_every positive")
        if not 0 < self.on_policy_share < 1 or not self.on_policy_seconds >= 1.0:
            raise ValueError("on_policy_share must be in (0, 1) and on_policy_seconds >= 1")
        if self.init not in ("teacher", "random"):
            raise ValueError("init must be 'teacher' or 'random'")
        if self.ddim_spacing not in ("trailing", "leading", "linspace"):
            raise ValueError("ddim_spacing must be trailing, leading or linspace")

    def to_dict(self) -> dict:
        return asdict(self)


def load_distill_preset(name: str | None = None, path: str | Path | None = None) -> tuple[dict, TrainConfig, DistillConfig]:
    """(student size overrides, TrainConfig, DistillConfig) from a shipped preset or a TOML file."""
    doc, where = read_preset("student", name, path, PRESETS, "student preset")
    unknown = set(doc) - {"student", "train", "distill"}
    if unknown:
        raise InputError(where, f"unknown sections {sorted(unknown)} (expected [student], [train] and [distill])")
    sizes = dict(doc.get("student", {}))
    known = {f.name for f in fields(ModelConfig)}
    bad = set(sizes) - known
    if bad:
        raise InputError(where, f"unknown [student] keys {sorted(bad)}")
    return sizes, _from(TrainConfig, dict(doc.get("train", {})), where), _from(DistillConfig, dict(doc.get("distill", {})), where)


def student_config(teacher_cfg: ModelConfig, sizes: dict) -> ModelConfig:
    """The student's ModelConfig: the teacher's with the preset's sizes (input shapes and the
    encoder's inputs stay the teacher's, so it plans through the same samplers and guidance)."""
    fixed = {k for k in sizes if k not in SIZE_KEYS}
    if fixed:
        raise InputError(None, f"[student] may set only sizes {SIZE_KEYS}; {sorted(fixed)} come from the teacher")
    try:
        return ModelConfig.from_dict({**teacher_cfg.to_dict(), **sizes})
    except ValueError as e:
        raise InputError(None, str(e)) from None
