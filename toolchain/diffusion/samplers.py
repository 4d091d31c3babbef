"""Samplers as small objects: `set_timesteps(...)`, then for t in `.timesteps`: `step(eps, t, x)`.

Both are pure functions of (eps, t, x, noise); guidance is applied by the caller, which passes the
guided eps (toolchain/planning/planner.py). The previous timestep always comes from the stored
`timesteps` list (never `t - T // n`: two sources of truth for one fact is the diffusers bug
#12633 / #11347), and after the last entry alpha_bar_prev = 1.

Each sampler also gives `coefficients(t) -> (c_x0, c_eps, c_noise)`: its update written through the
(clipped, guided) denoised estimate x0 and the eps consistent with it, x_prev = c_x0 x0 + c_eps eps +
c_noise z (equal to `step` in real arithmetic, tested; the planning call compiles this one form).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from toolchain.defaults import DDIM_STEPS
from toolchain.diffusion.schedule import NoiseSchedule

SPACINGS = ("trailing", "leading", "linspace")


def ddim_timesteps(T: int, n: int, spacing: str = "trailing") -> list[int]:
    """The n timesteps a DDIM sampler visits, in decreasing order.

    trailing: round(T - i T / n) - 1, first step T - 1 (for T = 1000, n = 15: 999, 932, 866, ..., 66);
    leading:  i * (T // n), never starts at T - 1 (924, 858, ..., 0; Lin et al. 2023);
    linspace: round(linspace(0, T - 1, n)).
    """
    if not 1 <= n <= T:
        raise ValueError(f"number of steps must be in [1, {T}], got {n}")
    if spacing == "trailing":
        ts = np.round(np.arange(T, 0, -T / n)).astype(np.int64) - 1
    elif spacing == "leading":
        ts = (np.arange(n) * (T // n))[::-1]
    elif spacing == "linspace":
        ts = np.round(np.linspace(0, T - 1, n)).astype(np.int64)[::-1]
    else:
        raise ValueError(f"unknown timestep spacing {spacing!r} (choose from {', '.join(SPACINGS)})")
    out = [int(t) for t in ts]
    if len(set(out)) != len(out):
        raise ValueError(f"{spacing} spacing repeats timesteps for T={T}, n={n}")
    return out


class _Sampler:
    name = "base"

    def __init__(self, schedule: NoiseSchedule):
        self.schedule = schedule
        self.timesteps: list[int] = []
        self._prev: dict[int, int] = {}

    def _set(self, timesteps: list[int]) -> None:
        if any(b >= a for a, b in zip(timesteps, timesteps[1:])):
            raise ValueError("timesteps must be strictly decreasing")
        if timesteps[0] >= self.schedule.T or timesteps[-1] < 0:
            raise ValueError(f"timesteps must lie in [0, {self.schedule.T - 1}]")
        self.timesteps = list(timesteps)
        self._prev = {t: (timesteps[i + 1] if i + 1 < len(timesteps) else -1) for i, t in enumerate(timesteps)}

    def prev_timestep(self, t: int) -> int:
        if not self.timesteps:
            raise RuntimeError(f"{type(self).__name__}.set_timesteps() must be called before step()")
        try:
            return self._prev[int(t)]
        except KeyError:
            raise ValueError(f"timestep {t} is not in this sampler's timesteps") from None

    def alpha_bars(self, t: int) -> tuple[float, float]:
        """(alpha_bar_t, alpha_bar_prev) as float64 Python numbers; alpha_bar_prev = 1 after the last step."""
        prev = self.prev_timestep(t)
        ac = self.schedule.alphas_cumprod
        return float(ac[t]), (float(ac[prev]) if prev >= 0 else 1.0)

    def _alphas(self, t: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ac = self.schedule.alphas_cumprod
        prev = self.prev_timestep(t)
        a_t = ac[t]
        a_prev = ac[prev] if prev >= 0 else torch.tensor(1.0, dtype=torch.float64)
        return a_t.to(like.dtype).to(like.device), a_prev.to(like.dtype).to(like.device)


class DDPMSampler(_Sampler):
    """Ancestral DDPM over all T steps (paper eq. for x^(t-1), section IV-C1):

        x_{t-1} = 1/sqrt(alpha_t) (x_t - (1 - alpha_t)/sqrt(1 - alpha_bar_t) eps) + sigma_t z,
        sigma_t^2 = (1 - alpha_bar_{t-1}) / (1 - alpha_bar_t) * (1 - alpha_t)   (the Bayesian form).
    """

    name = "ddpm"

    def set_timesteps(self, num_steps: int | None = None) -> None:
        T = self.schedule.T
        if num_steps not in (None, T):
            raise ValueError(f"DDPM samples all {T} steps (got {num_steps}); use DDIM for fewer")
        self._set(list(range(T - 1, -1, -1)))

    def coefficients(self, t: int) -> tuple[float, float, float]:
        a_t, a_prev = self.alpha_bars(t)
        beta = 1.0 - a_t / a_prev
        coef_x0 = a_prev ** 0.5 * beta / (1.0 - a_t)
        coef_xt = (1.0 - beta) ** 0.5 * (1.0 - a_prev) / (1.0 - a_t)
        # mean = coef_x0 x0 + coef_xt x_t, with x_t = sqrt(a_t) x0 + sqrt(1 - a_t) eps
        noise = 0.0 if self.prev_timestep(t) < 0 else ((1.0 - a_prev) / (1.0 - a_t) * beta) ** 0.5
        return coef_x0 + coef_xt * a_t ** 0.5, coef_xt * (1.0 - a_t) ** 0.5, noise

    def step(self, eps: torch.Tensor, t: int, x: torch.Tensor, noise: torch.Tensor | None = None,
             clip_x0: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (x_{t-1}, x0_hat)."""
        a_t, a_prev = self._alphas(t, x)
        beta = (1.0 - a_t / a_prev)            # 1 - alpha_t for consecutive steps
        # 1. the denoised estimate
        x0 = (x - (1.0 - a_t).sqrt() * eps) / a_t.sqrt()
        if clip_x0 is not None:
            x0 = x0.clamp(-clip_x0, clip_x0)
        # 2. posterior mean, written through x0 (equal to the paper's form without clipping)
        coef_x0 = a_prev.sqrt() * beta / (1.0 - a_t)
        coef_xt = (1.0 - beta).sqrt() * (1.0 - a_prev) / (1.0 - a_t)
        mean = coef_x0 * x0 + coef_xt * x
        # 3. noise with the Bayesian variance; none at the last step
        if self.prev_timestep(t) < 0:
            return mean, x0
        var = (1.0 - a_prev) / (1.0 - a_t) * beta
        if noise is None:
            noise = torch.randn_like(x)
        return mean + var.sqrt() * noise, x0


class DDIMSampler(_Sampler):
    """DDIM (Song et al. 2020, eq. 12) with `num_steps`, eta (0 = deterministic) and a spacing."""

    name = "ddim"

    def __init__(self, schedule: NoiseSchedule, eta: float = 0.0, spacing: str = "trailing"):
        super().__init__(schedule)
        if eta < 0:
            raise ValueError("eta must be >= 0")
        ddim_timesteps(schedule.T, 1, spacing)  # validates the spacing name
        self.eta = eta
        self.spacing = spacing

    def set_timesteps(self, num_steps: int = DDIM_STEPS, timesteps: list[int] | None = None) -> None:
        """Either a step count (with this sampler's spacing) or an explicit timestep list (the
        deployable stores its list and passes it here)."""
        self._set(list(timesteps) if timesteps is not None else ddim_timesteps(self.schedule.T, num_steps, self.spacing))

    def coefficients(self, t: int) -> tuple[float, float, float]:
        a_t, a_prev = self.alpha_bars(t)
        sigma = self.eta * ((1.0 - a_prev) / (1.0 - a_t)) ** 0.5 * max(1.0 - a_t / a_prev, 0.0) ** 0.5
        noise = sigma if self.eta > 0 and self.prev_timestep(t) >= 0 else 0.0
        return a_prev ** 0.5, max(1.0 - a_prev - sigma ** 2, 0.0) ** 0.5, noise

    def step(self, eps: torch.Tensor, t: int, x: torch.Tensor, noise: torch.Tensor | None = None,
             clip_x0: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (x_prev, x0_hat)."""
        # 1. alphas of this and the previous timestep (from the stored list)
        a_t, a_prev = self._alphas(t, x)
        # 2. x0_hat = (x_t - sqrt(1 - a_t) eps) / sqrt(a_t)           (eq. 12, "predicted x0")
        x0 = (x - (1.0 - a_t).sqrt() * eps) / a_t.sqrt()
        if clip_x0 is not None:
            x0 = x0.clamp(-clip_x0, clip_x0)
            eps = (x - a_t.sqrt() * x0) / (1.0 - a_t).sqrt()
        # 3. sigma_t(eta) = eta sqrt((1 - a_prev)/(1 - a_t)) sqrt(1 - a_t/a_prev)   (eq. 16)
        sigma = self.eta * ((1.0 - a_prev) / (1.0 - a_t)).sqrt() * (1.0 - a_t / a_prev).clamp(min=0).sqrt()
        # 4. direction pointing to x_t, and the update
        direction = (1.0 - a_prev - sigma**2).clamp(min=0).sqrt() * eps
        x_prev = a_prev.sqrt() * x0 + direction
        if self.eta > 0 and self.prev_timestep(t) >= 0:
            if noise is None:
                noise = torch.randn_like(x)
            x_prev = x_prev + sigma * noise
        return x_prev, x0


@dataclass(frozen=True)
class SamplerSpec:
    """What `--sampler ddpm|ddim --steps N` asks for, as data stored with plans and artifacts."""
    kind: str = "ddim"
    steps: int = DDIM_STEPS
    eta: float = 0.0
    spacing: str = "trailing"
    timesteps: tuple[int, ...] | None = None    # DDIM: an explicit list (a deployable's or a student's stored one)

    def __post_init__(self):
        if self.timesteps is not None:
            object.__setattr__(self, "timesteps", tuple(int(t) for t in self.timesteps))
            if self.kind != "ddim" or len(self.timesteps) != self.steps:
                raise ValueError(f"an explicit timestep list is for DDIM with steps = its length ({len(self.timesteps)})")

    def build(self, schedule: NoiseSchedule) -> _Sampler:
        if self.kind == "ddpm":
            s = DDPMSampler(schedule)
            s.set_timesteps()
        elif self.kind == "ddim":
            s = DDIMSampler(schedule, eta=self.eta, spacing=self.spacing)
            s.set_timesteps(self.steps, timesteps=None if self.timesteps is None else list(self.timesteps))
        else:
            raise ValueError(f"unknown sampler {self.kind!r} (choose ddpm or ddim)")
        return s
