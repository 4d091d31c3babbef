"""The SDD Planner network: normaliser + Multi-Source Style-Aware Encoder + denoiser.

The model interface every planner uses (teacher, student, deployable):
    cond = model.encode(batch)            # once per planning call
    prep = model.prepare(cond, K)         # once per call: K candidates (consecutive rows) share one encoding
    eps  = model.eps(x_t, t, prep)        # per denoising step: t (B*K,) per row, or one timestep for all rows
    model.normalizer.traj_to_model / traj_from_model  # metres <-> the model's trajectory space
"""

from __future__ import annotations

import torch
from torch import nn

from teacher.config import ModelConfig
from teacher.denoiser import Denoiser
from teacher.encoder import StyleAwareEncoder

ROUTE_SCALE = 20.0  # m: the route path's fixed normalisation
NORM_KEYS = ("ego_hist", "agents", "lanes", "lanes_attr", "lights", "ego_future")


class Normalizer(nn.Module):
    """Per-channel standardisation with the train split's statistics (stored with the model)."""

    def __init__(self, stats: dict, cfg: ModelConfig):
        super().__init__()
        # No silent identity: a model without its dataset's statistics would plan on unscaled inputs.
        if not isinstance(stats, dict):
            raise ValueError("normalisation statistics are missing (the model needs its train split's normalization.json)")
        self.time_stride = cfg.time_stride
        self.ego_history = cfg.ego_history
        self.ego_speed_only = cfg.ego_state == "speed"
        dims = {"ego_hist": 7, "agents": 8, "lanes": 8, "lanes_attr": 6, "lights": 6, "ego_future": 3}
        for k in NORM_KEYS:
            if not isinstance(stats.get(k), dict):
                raise ValueError(f"normalisation statistics lack {k!r}")
            mean = torch.tensor(stats[k]["mean"], dtype=torch.float32)
            std = torch.tensor(stats[k]["std"], dtype=torch.float32)
            if mean.shape != (dims[k],) or std.shape != (dims[k],):
                raise ValueError(f"normalisation statistics for {k} have the wrong size")
            if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std > 0).all()):
                raise ValueError(f"normalisation statistics for {k} are not finite with a positive std")
            self.register_buffer(f"{k}_mean", mean)
            self.register_buffer(f"{k}_std", std)
        F = cfg.future
        pca = stats.get("ego_future_pca")
        if not isinstance(pca, dict):
            raise ValueError("normalisation statistics lack 'ego_future_pca' (dataset built by an older sddt; rebuild it)")
        mean = torch.tensor(pca["mean"], dtype=torch.float32)
        comps = torch.tensor(pca["components"], dtype=torch.float32)
        std = torch.tensor(pca["std"], dtype=torch.float32)
        if mean.shape != (2 * F,) or comps.shape != (2 * F, 2 * F) or std.shape != (2 * F,):
            raise ValueError(f"trajectory whitening statistics must be of size {2 * F}")
        if not (torch.isfinite(mean).all() and torch.isfinite(comps).all() and torch.isfinite(std).all() and (std > 0).all()):
            raise ValueError("trajectory whitening statistics are not finite with a positive std")
        self.F = F
        self.register_buffer("traj_mean", mean)
        self.register_buffer("traj_basis", comps)     # columns: principal directions
        self.register_buffer("traj_std", std)

    def _n(self, x, key, mask=None):
        y = (x - getattr(self, f"{key}_mean")) / getattr(self, f"{key}_std")
        if mask is not None:
            y = y * mask[..., None].to(y.dtype)
        return y

    def inputs(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        T = batch["ego_hist"].shape[1]
        k = self.time_stride
        steps = torch.arange(T - 1, -1, -k, device=batch["ego_hist"].device).flip(0)   # ..., t0 - k, t0
        ego_hist, ego_mask = batch["ego_hist"][:, steps], batch["ego_hist_mask"][:, steps]
        if not self.ego_history:   # only the current state (speed, acceleration, yaw rate) at t0
            keep = torch.zeros_like(ego_mask)
            keep[:, -1] = True
            ego_mask = ego_mask & keep
        batch = dict(batch, ego_hist=ego_hist, ego_hist_mask=ego_mask,
                     agents=batch["agents"][:, :, steps], agents_mask=batch["agents_mask"][:, :, steps])
        lanes_valid = batch["lanes_valid"]
        pos = torch.cat([torch.zeros_like(batch["agents"][:, :1, -1, :2]), batch["agents"][:, :, -1, :2]], 1)
        ego = self._n(batch["ego_hist"], "ego_hist", batch["ego_hist_mask"])
        if self.ego_speed_only:    # acceleration and yaw rate at their train means: the planner cannot copy them
            ego = torch.cat([ego[..., :5], torch.zeros_like(ego[..., 5:])], -1)
        return {
            "ego_hist": ego,
            "ego_hist_mask": batch["ego_hist_mask"],
            "agents": self._n(batch["agents"], "agents", batch["agents_mask"]),
            "agents_mask": batch["agents_mask"],
            "agents_valid": batch["agents_valid"],
            "agents_class": batch["agents_class"],
            "lanes": self._n(batch["lanes"], "lanes", lanes_valid[..., None].expand(batch["lanes"].shape[:3])),
            "lanes_attr": self._n(batch["lanes_attr"], "lanes_attr", lanes_valid),
            "lanes_valid": lanes_valid,
            "lights": self._n(batch["lights"], "lights", batch["lights_valid"]),
            "lights_valid": batch["lights_valid"],
            "speed_limit": batch["speed_limit"].float() / 15.0,
            **({"route_path": batch["route_path"].float() / ROUTE_SCALE} if "route_path" in batch else {}),
            "pos_t0": pos,
        }

    def traj_to_model(self, xy: torch.Tensor) -> torch.Tensor:
        """Metres (..., F, 2) -> the model's trajectory space: whitened principal coordinates of
        the train split's trajectories (a linear, invertible map; the diffusion runs there)."""
        flat = xy.reshape(*xy.shape[:-2], 2 * self.F) - self.traj_mean
        return ((flat @ self.traj_basis) / self.traj_std).reshape(xy.shape)

    def traj_from_model(self, z: torch.Tensor) -> torch.Tensor:
        flat = (z.reshape(*z.shape[:-2], 2 * self.F) * self.traj_std) @ self.traj_basis.T + self.traj_mean
        return flat.reshape(z.shape)

    def traj_pullback(self, g: torch.Tensor) -> torch.Tensor:
        """A gradient in metres (..., F, 2) -> the gradient w.r.t. the model-space trajectory
        (traj_from_model is linear: the transpose of its matrix)."""
        return ((g.reshape(*g.shape[:-2], 2 * self.F) @ self.traj_basis) * self.traj_std).reshape(g.shape)

    def traj_delta_to_metres(self, dz: torch.Tensor) -> torch.Tensor:
        """A model-space displacement -> the displacement in metres (the mean cancels)."""
        return ((dz.reshape(*dz.shape[:-2], 2 * self.F) * self.traj_std) @ self.traj_basis.T).reshape(dz.shape)


class SDDPlanner(nn.Module):
    def __init__(self, cfg: ModelConfig, norm_stats: dict):
        super().__init__()
        self.cfg = cfg
        self.normalizer = Normalizer(norm_stats, cfg)
        self.encoder = StyleAwareEncoder(cfg)
        self.denoiser = Denoiser(cfg)

    def encode(self, batch: dict[str, torch.Tensor], style: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        style = batch["style"] if style is None else style
        return self.encoder(self.normalizer.inputs(batch), style)

    def prepare(self, cond: dict[str, torch.Tensor], k: int) -> dict:
        return self.denoiser.prepare(cond, k)

    def eps(self, x_t: torch.Tensor, t: torch.Tensor, prep: dict, step: int | torch.Tensor | None = None) -> torch.Tensor:
        """`step`, the index of t in the sampler's list, is for models whose layers depend on it
        (the deployable's per-step INT8 input scales); the full-precision model ignores it."""
        return self.denoiser.step(x_t, t, prep)

    def forward(self, x_t, t, batch):
        return self.eps(x_t, t, self.prepare(self.encode(batch), 1))
