"""The planner every model plans through: K candidates in one batch, a sampler with dynamic
guidance at every step, feasibility post-processing and cost-based selection.

Model protocol (teacher, student and the deployable all provide it):
    model.normalizer.inputs(batch) -> inp;  model.encoder(inp, style) -> cond  (model.encode does both;
        a model with only `encode` is run with normalisation inside the encoder stage)
    model.repeat_cond(cond, K);  model.eps(x_t, t, cond)
    model.normalizer.traj_to_model / traj_from_model (metres <-> model space)
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass, field

import torch

from toolchain.diffusion.samplers import SamplerSpec
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.planning.guidance import GuidanceConfig, guide, step_weight
from toolchain.planning.scene import scene_context
from toolchain.planning.selection import SelectionConfig, make_feasible, select


@dataclass(frozen=True)
class PlannerConfig:
    num_candidates: int = 16                              # K
    sampler: SamplerSpec = SamplerSpec("ddim", 15)
    guidance: GuidanceConfig = GuidanceConfig()
    selection: SelectionConfig = SelectionConfig()
    clip_x0: float | None = 8.0                            # clamp of the denoised estimate (model units)

    def __post_init__(self):
        if self.num_candidates < 1:
            raise ValueError("num_candidates must be >= 1")

    def to_dict(self) -> dict:
        return {"num_candidates": self.num_candidates, "sampler": asdict(self.sampler),
                "guidance": self.guidance.to_dict(), "selection": self.selection.to_dict(), "clip_x0": self.clip_x0}


@dataclass
class PlanOutput:
    plan: torch.Tensor               # (B, F, 3) x, y, heading in the ego frame at t0
    candidates: torch.Tensor         # (B, K, F, 3) after feasibility correction
    valid: torch.Tensor              # (B, K)
    choice: torch.Tensor             # (B,) chosen candidate, -1 when the fallback stop was used
    fallback: torch.Tensor           # (B,)
    cost: dict[str, torch.Tensor]    # (B, K) each
    raw: torch.Tensor                # (B, K, F, 2) the sampler's output before post-processing
    guidance_log: list[dict] = field(default_factory=list)   # per denoising step, values (B,) (means over K)
    trace: list[torch.Tensor] = field(default_factory=list)  # per step x0_hat (B, K, F, 2) in metres, if asked


class Planner:
    def __init__(self, model, schedule: NoiseSchedule, cfg: PlannerConfig = PlannerConfig()):
        self.model = model
        self.schedule = schedule
        self.cfg = cfg
        self.future = model.cfg.future

    def make_sampler(self, timesteps: list[int] | None = None):
        """The sampler; its timesteps are `timesteps`, else the model's own list when it fixes one
        (the deployable stores the DDIM timesteps it was calibrated for), else the spec's."""
        s = self.cfg.sampler.build(self.schedule)
        if timesteps is None:
            timesteps = getattr(self.model, "timesteps", None)
        if timesteps is not None:
            s.set_timesteps(timesteps=timesteps)
        return s

    @torch.no_grad()
    def plan(self, batch: dict[str, torch.Tensor], style: torch.Tensor | None = None, seed: int = 0,
             timesteps: list[int] | None = None, record_trace: bool = False, stage=None) -> PlanOutput:
        """One planning call in the four stages of the paper's Table VI: input and preprocessing,
        the style-aware encoder, DDIM / DDPM denoising of K candidates with guidance, selection and
        output. `stage(name)`, when given, is a context manager wrapped around each stage (the
        latency tooling times and traces stages through it)."""
        stage = stage or _no_stage
        style = batch["style"] if style is None else style
        K, F = self.cfg.num_candidates, self.future
        B = style.shape[0]
        device = batch["ego_hist"].device
        model = self.model
        with stage("input"):
            ctx = scene_context(batch, style, F)
            ctx_k = ctx.repeat(K)
            split = hasattr(model, "encoder") and hasattr(model.normalizer, "inputs")
            inp = model.normalizer.inputs(batch) if split else None
        with stage("encoder"):
            cond = model.repeat_cond(model.encoder(inp, style) if split else model.encode(batch, style), K)
        with stage("denoise"):
            sampler = self.make_sampler(timesteps)
            g = torch.Generator(device="cpu").manual_seed(int(seed))
            x = torch.randn(B * K, F, 2, generator=g).to(device)
            ac = self.schedule.alphas_cumprod
            log, trace = [], []
            for t in sampler.timesteps:
                tt = torch.full((B * K,), t, dtype=torch.long, device=device)
                eps = model.eps(x, tt, cond)
                a_t = ac[t].item()
                prev = sampler.prev_timestep(t)
                a_prev = ac[prev].item() if prev >= 0 else 1.0
                # denoised estimate, guided in metres, then the eps consistent with it
                x0 = (x - (1 - a_t) ** 0.5 * eps) / a_t ** 0.5
                if self.cfg.clip_x0 is not None:
                    x0 = x0.clamp(-self.cfg.clip_x0, self.cfg.clip_x0)
                x0, step_log = guide(x0, model.normalizer.traj_from_model, t, self.schedule.T,
                                     step_weight(self.cfg.guidance.weighting, a_t, a_prev), ctx_k, self.cfg.guidance)
                eps = (x - a_t ** 0.5 * x0) / (1 - a_t) ** 0.5
                noise = torch.randn(x.shape, generator=g).to(device)
                x, _ = sampler.step(eps, t, x, noise=noise)
                log.append({k: (v.view(B, K).mean(1) if torch.is_tensor(v) else v) for k, v in step_log.items()})
                if record_trace:
                    trace.append(model.normalizer.traj_from_model(x0).view(B, K, F, 2).clone())
        with stage("selection"):
            raw = model.normalizer.traj_from_model(x)
            traj, valid, _ = make_feasible(raw, ctx_k.ego_speed, self.cfg.selection.limits)
            sel = select(traj, valid, ctx_k, ctx, K, self.cfg.selection)
            out = PlanOutput(plan=sel["plan"], candidates=traj.view(B, K, F, 3), valid=valid.view(B, K), choice=sel["choice"],
                             fallback=sel["fallback"], cost=sel["cost"], raw=raw.view(B, K, F, 2), guidance_log=log, trace=trace)
        return out


STAGES = ("input", "encoder", "denoise", "selection")


@contextlib.contextmanager
def _no_stage(name: str):
    yield
