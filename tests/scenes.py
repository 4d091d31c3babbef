"""SceneContext fields the safety checks read, for hand-built contexts in tests: agents 4.8 x 2.0 m
heading along x, one straight lane along x wide enough for any test plan, no stop line."""

from __future__ import annotations

import torch


def safety_fields(B: int, N: int, dtype=torch.float32, half_width: float = 50.0, lights: dict | None = None) -> dict:
    P = 24
    x = torch.linspace(-20.0, 250.0, P, dtype=dtype)
    pts = torch.stack([x, torch.zeros_like(x)], -1)[None].expand(B, P, 2).clone()
    d = torch.zeros(B, P, 2, dtype=dtype)
    d[..., 0] = 1.0
    dirs = torch.zeros(B, N, 2, dtype=dtype)
    dirs[..., 0] = 1.0
    half = torch.tensor([2.4, 1.0], dtype=dtype).expand(B, N, 2).clone()
    out = {"ego_accel": torch.zeros(B, dtype=dtype), "agents_dir": dirs, "agents_half": half, "lane_pts": pts, "lane_dir": d,
           "lane_left": torch.full((B, P), half_width, dtype=dtype), "lane_right": torch.full((B, P), half_width, dtype=dtype),
           "lane_half": torch.full((B, P), 0.6 * 270.0 / (P - 1), dtype=dtype), "lane_ok": torch.ones(B, P, dtype=torch.bool),
           "stop_lines": torch.zeros(B, 1, 2, dtype=dtype), "stop_ok": torch.zeros(B, 1, dtype=torch.bool),
           "route_ok": torch.ones(B, dtype=torch.bool), "agents_decel": torch.zeros(B, N, dtype=dtype)}
    out.update(lights or {})
    return out
