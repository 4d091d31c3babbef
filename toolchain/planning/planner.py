"""The planner every model plans through: K candidates in one batch, a sampler with dynamic
guidance at every step, feasibility post-processing and cost-based selection.

Model protocol (teacher, student and the deployable all provide it):
    model.normalizer.inputs(batch) -> inp;  model.encoder(inp, style) -> cond  (model.encode does both;
        a model with only `encode` is run with normalisation inside the encoder stage)
    model.prepare(cond, K) -> prep;  model.eps(x_t, t, prep, step=i)  (t: one timestep for all rows;
        i: its index in the sampler's list, which the deployable's per-step INT8 scales need)
    model.normalizer.traj_to_model / traj_from_model (metres <-> model space), traj_pullback (a
        gradient in metres -> model space)
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass, field

import torch

from toolchain.defaults import CANDIDATES, DDIM_STEPS
from toolchain.diffusion.samplers import SamplerSpec
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.planning.guidance import GuidanceConfig, guide, lam, step_weight
from toolchain.planning.scene import SceneContext, scene_context
from toolchain.planning.selection import SelectionConfig, make_feasible, select


@dataclass(frozen=True)
class PlannerConfig:
    num_candidates: int = CANDIDATES                      # K
    sampler: SamplerSpec = SamplerSpec("ddim", DDIM_STEPS)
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
    candidates: torch.Tensor         # (B, C, F, 3) after feasibility correction; C = K (1 + V): index
                                     # v K + k is sampled path k under speed profile v (0: its own)
    valid: torch.Tensor              # (B, C) kinematically feasible and free of predicted conflicts
    choice: torch.Tensor             # (B,) chosen candidate, -1 when the fallback stop was used
    fallback: torch.Tensor           # (B,)
    cost: dict[str, torch.Tensor]    # (B, C) each
    raw: torch.Tensor                # (B, K, F, 2) the sampler's output before post-processing
    fallback_kind: torch.Tensor | None = None   # (B,) index into safety.FALLBACK_KINDS (none / route / straight)
    sampled_empty: torch.Tensor | None = None   # (B,) no sampled profile (v = 0) was valid: the set before the variants
    conflict: torch.Tensor | None = None        # (B, C) a predicted at-fault conflict removed the candidate
    guidance_log: list[dict] = field(default_factory=list)   # per denoising step, values (B,) (means over K)
    trace: list[torch.Tensor] = field(default_factory=list)  # per step x0_hat (B, K, F, 2) in metres, if asked


ENGINES = ("eager", "compile", "aoti")
COEFS = ("sqrt_a", "sqrt_1ma", "c_x0", "c_eps", "c_noise", "u", "w")   # one row per denoising step


class Planner:
    """One planning call as four tensor functions, one per stage of the paper's Table VI:
        input      scene_context + the normaliser       (batch, style) -> (ctx, ctx_k, inp)
        encoder    encoder + the denoiser's prepare      (inp, style) -> prep
        step       one denoising step with guidance     (x, noise, coef, i, t, prep, ctx_k) -> (x_prev, x0, log)
        selection  feasibility + cost-based selection   (x, ctx_k, ctx) -> plan, candidates, costs
    with no Python branch on a tensor value, no autograd and no per-candidate loop, so each is one
    captured graph. `engine`: eager (the reference), compile (torch.compile, Inductor: C++ on the
    CPU, Triton on CUDA; the step graph is compiled once and called for every timestep, the
    timestep's constants being inputs) or aoti (the artifact's AOTInductor package, `runtime`)."""

    def __init__(self, model, schedule: NoiseSchedule, cfg: PlannerConfig = PlannerConfig(), engine: str = "eager",
                 runtime=None):
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        if (engine == "aoti") != (runtime is not None):
            raise ValueError("the aoti engine runs a compiled runtime (and only it takes one)")
        self.model = model
        self.schedule = schedule
        self.cfg = cfg
        self.future = model.cfg.future
        self.engine = engine
        self.stages_eager = {"input": self.input_stage, "encoder": self.encoder_stage, "step": self.step_stage,
                             "selection": self.selection_stage}
        self.stages = dict(self.stages_eager)
        if engine == "compile":
            from toolchain.compile_cache import compiled
            self.stages = {k: compiled(f) for k, f in self.stages.items()}
        elif engine == "aoti":
            self.stages = runtime.stages(self)

    def make_sampler(self, timesteps: list[int] | None = None):
        """The sampler; its timesteps are `timesteps`, else the model's own list when it fixes one
        (the deployable stores the DDIM timesteps it was calibrated for), else the spec's."""
        s = self.cfg.sampler.build(self.schedule)
        if timesteps is None:
            timesteps = getattr(self.model, "timesteps", None)
        if timesteps is not None:
            s.set_timesteps(timesteps=timesteps)
        return s

    def step_table(self, sampler) -> torch.Tensor:
        """(S, len(COEFS)) float32: each step's constants, computed in float64 then rounded once."""
        rows = []
        for t in sampler.timesteps:
            a_t, a_prev = sampler.alpha_bars(t)
            c_x0, c_eps, c_noise = sampler.coefficients(t)
            w = step_weight(self.cfg.guidance.weighting, a_t, a_prev)
            rows.append([a_t ** 0.5, (1 - a_t) ** 0.5, c_x0, c_eps, c_noise, t / self.schedule.T, w])
        return torch.tensor(rows, dtype=torch.float64).to(torch.float32)

    # ---- the four stages: pure tensor functions --------------------------------------------------
    def input_stage(self, batch: dict[str, torch.Tensor], style: torch.Tensor):
        ctx = scene_context(batch, style, self.future, prediction=self.cfg.selection.safety.prediction)
        split = hasattr(self.model, "encoder") and hasattr(self.model.normalizer, "inputs")
        inp = self.model.normalizer.inputs(batch) if split else batch
        return ctx, ctx.repeat(self.cfg.num_candidates), inp

    def encoder_stage(self, inp: dict[str, torch.Tensor], style: torch.Tensor):
        m = self.model
        split = hasattr(m, "encoder") and hasattr(m.normalizer, "inputs")
        return m.prepare(m.encoder(inp, style) if split else m.encode(inp, style), self.cfg.num_candidates)

    def step_stage(self, x, noise, coef, i, t, prep, ctx_k: SceneContext):
        """One denoising step: eps, the denoised estimate (clipped), guided in metres, the eps
        consistent with it, the sampler's update. coef: this step's row of `step_table`; i its
        index (a 0-d tensor: the deployable's per-step INT8 scales); t (1,) the timestep.
        Returns (x_prev, x0, log (M, 4) or (M, 0))."""
        sqrt_a, sqrt_1ma, c_x0, c_eps, c_noise, u, w = coef.unbind(0)
        eps = self.model.eps(x, t, prep, step=i)
        x0 = (x - sqrt_1ma * eps) / sqrt_a
        if self.cfg.clip_x0 is not None:
            x0 = x0.clamp(-self.cfg.clip_x0, self.cfg.clip_x0)
        x0, log = guide(x0, self.model.normalizer, u, w, ctx_k, self.cfg.guidance)
        eps = (x - sqrt_a * x0) / sqrt_1ma
        x = c_x0 * x0 + c_eps * eps
        if noise is not None:
            x = x + c_noise * noise
        logt = torch.stack([log[k] for k in LOG_KEYS], -1) if log else x.new_zeros(x.shape[0], 0)
        return x, x0, logt

    def selection_stage(self, x, ctx_k: SceneContext, ctx: SceneContext):
        K = self.cfg.num_candidates
        raw = self.model.normalizer.traj_from_model(x)
        traj, valid, _ = make_feasible(raw, ctx_k.ego_speed, self.cfg.selection.limits)
        sel = select(traj, valid, ctx, K, self.cfg.selection)
        return raw, sel

    # ---- the call ----------------------------------------------------------------------------------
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
        f = self.stages
        with stage("input"):
            ctx, ctx_k, inp = f["input"](batch, style)
        with stage("encoder"):
            prep = f["encoder"](inp, style)
        with stage("denoise"):
            sampler = self.make_sampler(timesteps)
            table = self.step_table(sampler).to(device)
            stochastic = bool((table[:, COEFS.index("c_noise")] != 0).any())   # DDIM eta = 0: no noise drawn
            g = torch.Generator(device="cpu").manual_seed(int(seed))
            x = torch.randn(B * K, F, 2, generator=g).to(device)
            steps = list(sampler.timesteps)
            index = torch.arange(len(steps), device=device)              # per-step constants built once per call
            ts = torch.tensor(steps, device=device).view(-1, 1)
            logs, trace = [], []
            for i in range(len(steps)):
                noise = torch.randn(x.shape, generator=g).to(device) if stochastic else None
                x, x0, lg = f["step"](x, noise, table[i], index[i], ts[i], prep, ctx_k)
                logs.append(lg)
                if record_trace:
                    trace.append(self.model.normalizer.traj_from_model(x0).view(B, K, F, 2).clone())
            # the guidance log: per step and scene, the mean over its K candidates (one reduction per call)
            means = torch.stack(logs).view(len(steps), B, K, -1).mean(2) if logs[0].shape[-1] else None
            log = [dict({"t": t, "lambda": lam(t, self.schedule.T)},
                        **({} if means is None else {k: means[i, :, j] for j, k in enumerate(LOG_KEYS)}))
                   for i, t in enumerate(steps)]
        with stage("selection"):
            raw, sel = f["selection"](x, ctx_k, ctx)
            out = PlanOutput(plan=sel["plan"], candidates=sel["candidates"], valid=sel["valid"], choice=sel["choice"],
                             fallback=sel["fallback"], cost=sel["cost"], raw=raw.view(B, K, F, 2), guidance_log=log,
                             trace=trace, fallback_kind=sel["fallback_kind"], sampled_empty=sel["sampled_empty"],
                             conflict=sel["conflict"])
        return out


LOG_KEYS = ("w_collision", "w_speed", "E_collision", "E_speed")
STAGES = ("input", "encoder", "denoise", "selection")


@contextlib.contextmanager
def _no_stage(name: str):
    yield
