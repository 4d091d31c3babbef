"""Held-out workloads the host models are calibrated on: networks that are not the planner, so a
host profile's constants are never fitted to what they later predict. Shared by the eager
op-replay model (`toolchain.latency.host`) and the compiled-path model (`toolchain.latency.compiled`)."""

from __future__ import annotations

import torch


def glue_workload_net(batch: int = 8, seed: int = 0):
    """(net, x0): a 2-layer transformer (explicit q/k/v projections, LayerNorm, GELU MLP) over 12
    tokens of 2-d points for `batch` candidates, and its input: held-out workloads' core."""
    g = torch.Generator().manual_seed(seed)
    D, T = 32, 12

    class Block(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.q, self.k, self.v, self.o = (torch.nn.Linear(D, D) for _ in range(4))
            self.n1, self.n2 = torch.nn.LayerNorm(D), torch.nn.LayerNorm(D)
            self.f1, self.f2 = torch.nn.Linear(D, 2 * D), torch.nn.Linear(2 * D, D)

        def forward(self, x):
            B = x.shape[0]
            h = self.n1(x)
            q, k, v = (m(h).view(B, T, 2, D // 2).transpose(1, 2) for m in (self.q, self.k, self.v))
            a = torch.softmax(q @ k.transpose(-1, -2) / (D // 2) ** 0.5, -1) @ v
            x = x + self.o(a.transpose(1, 2).reshape(B, T, D))
            return x + self.f2(torch.nn.functional.gelu(self.f1(self.n2(x))))

    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(2, D), Block(), Block(), torch.nn.Linear(D, 2))
    return net, torch.randn(batch, T, 2, generator=g)
