"""The DDPM noise schedule (paper section III-B and IV-C1): T = 1000, linear betas 1e-4 to 0.02.

Indexing: timesteps t = 0 .. T-1 in code stand for the paper's 1 .. T; alpha_bar[t] is the
cumulative product of alpha_s = 1 - beta_s for s <= t, so alpha_bar[T-1] ~ 4e-5 (x_T is nearly pure
noise) and the forward process is q(x_t | x_0) = N(sqrt(alpha_bar_t) x_0, (1 - alpha_bar_t) I).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch


@dataclass(frozen=True)
class ScheduleConfig:
    num_train_timesteps: int = 1000   # T (section IV-C1)
    beta_start: float = 1e-4          # linear schedule, as DDPM (Ho et al. 2020)
    beta_end: float = 0.02

    def __post_init__(self):
        if self.num_train_timesteps < 2 or not 0 < self.beta_start < self.beta_end < 1:
            raise ValueError("need T >= 2 and 0 < beta_start < beta_end < 1")

    def to_dict(self) -> dict:
        return asdict(self)


class NoiseSchedule:
    """Betas and their cumulative products in float64 (cast where used)."""

    def __init__(self, cfg: ScheduleConfig = ScheduleConfig()):
        self.cfg = cfg
        self.T = cfg.num_train_timesteps
        self.betas = torch.linspace(cfg.beta_start, cfg.beta_end, self.T, dtype=torch.float64)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)
        # alpha_bar of the previous step; 1 before the first (x_{-1} := x_0)
        self.alphas_cumprod_prev = torch.cat([torch.ones(1, dtype=torch.float64), self.alphas_cumprod[:-1]])

    def alpha_bar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """alpha_bar_t for integer timesteps t (B,), shaped to broadcast against `like` (B, ...)."""
        a = self.alphas_cumprod.to(like.device)[t.long()].to(like.dtype)
        return a.reshape(a.shape + (1,) * (like.dim() - a.dim()))

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps (section IV-C1, eq. for x^(t))."""
        a = self.alpha_bar(t, x0)
        return a.sqrt() * x0 + (1.0 - a).sqrt() * noise

    def predict_x0(self, x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        a = self.alpha_bar(t, x_t)
        return (x_t - (1.0 - a).sqrt() * eps) / a.sqrt()
