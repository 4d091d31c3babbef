"""Dynamic safety / speed guidance during denoising (paper sections IV-C3 to IV-C5).

Energies on a trajectory X (metres, ego frame, F waypoints at 10 Hz):
    E_collision = sum_k sum_i exp(-d_i(k)^2 / sigma_d^2),   sigma_d = 2.5 m            (IV-C4)
      d_i(k): distance from waypoint k to agent i's *predicted* position at k (scene.predict: its
      t0 velocity, or its braking read from history held to a stop; logged futures are not
      available at inference)
    E_speed = sum_k ((v_k - v_desired(t, k)) / v_limit)^2                                 (IV-C5)
      v_desired(t, k): the style's benchmark factor(style) v_limit (1.1 / 1.0 / 0.85), lowered where
      waypoint k would close in on the predicted leader or a red stop line nearer than the style's
      time gap (1.0 / 1.5 / 2.0 s + 2 m): a benchmark speed that exists in traffic (our reading of
      the paper's v_desired(t, k); a free-road benchmark pushes a queued ego into the car ahead)
Weights, recomputed at every denoising step from the current estimate:
    w_collision(t) = alpha(t) sum_i 1/(d_i + eps) max(0, v_rel,i / v_max,rel) exp(c / sigma_c),
        alpha(t) = alpha_0 (1 + 0.8 t/T), alpha_0 = alpha_max / 1.8 (so alpha peaks at alpha_max = 1.2)
        d_i = min_k d_i(k), v_rel,i = closing speed at the closest approach (both from the current
        estimate), v_max,rel = the scene's largest closing speed, c = route curvature ahead
    w_speed(t) = beta(t) min(1, |dv| / v_desired) (1 + gamma_rho exp(-rho / sigma_rho)),
        beta(t) = beta_0 (1 - 0.6 t/T), beta_0 = beta_max = 2.5, dv = mean speed - v_desired,
        rho = valid agents within 30 m
    E = (w_c E_collision + w_s E_speed) / (w_c + w_s)                                   (IV-C6)
    lambda(t) = 0.3 + 1.2 t / T                                                        (IV-C3)

Where the gradient is applied (our choice, recorded in docs/teacher.md): the paper modifies the score,
s~ = s - lambda(t) grad_{x_t} E. With E evaluated on the denoised estimate x0_hat and the model's
Jacobian dropped (no backward pass through the network, which the INT8 deployable cannot afford),
grad_{x_t} E = grad_{x0} E / sqrt(alpha_bar_t), and the induced change of x0_hat is
(1 - alpha_bar_t)/alpha_bar_t * lambda grad E: 25,000 times the gradient at t = T - 1, which wipes
out the prior. We apply the same lambda(t) to the denoised estimate instead, in the model's (whitened) trajectory
coordinates z,
    z0_hat <- z0_hat - lambda(t) * eta * (sqrt(alpha_bar_prev) - sqrt(alpha_bar_t)) * grad_z E,
and continue the sampler from the corrected estimate (the eps consistent with it). The step weight
sqrt(alpha_bar_prev) - sqrt(alpha_bar_t) sums to ~1 over any timestep list, so DDPM-1000 and
DDIM-15 receive the same total guidance; eta sets its strength, and no waypoint moves more than
`max_step` metres in one step.

The gradient is closed-form (energy_grad: the collision and speed terms differentiated by hand,
with the weights and v_desired held constant; _pullback: the chain rule through the linear
whitening), so a guided step is plain tensor algebra with no autograd and no Python branch on a
tensor value: the whole planning call can be captured as one graph (torch.compile / export).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from toolchain.planning.scene import DT, SceneContext

GUIDANCE_MODES = ("off", "fixed", "dynamic")


@dataclass(frozen=True)
class GuidanceConfig:
    mode: str = "dynamic"          # off | fixed (Variant 2: w = 0.6 / 0.4) | dynamic
    eta: float = 3.0               # step size in the model's trajectory space (per unit energy)
    max_step: float = 5.0          # m: largest correction of one waypoint in one denoising step
    sigma_d: float = 2.5           # m (IV-C4)
    eps: float = 0.5               # m, in 1/(d_i + eps)
    v_max_rel: float = 0.0         # m/s normalising the closing speed; 0 = the scene's largest closing speed
    sigma_c: float = 0.05          # 1/m, curvature scale in exp(c / sigma_c)
    alpha_max: float = 1.2         # the paper's optimum (Fig. weights ablation)
    beta_max: float = 2.5
    gamma_rho: float = 0.5         # the density term's gain
    sigma_rho: float = 5.0         # agents
    fixed_weights: tuple[float, float] = (0.6, 0.4)   # Variant 2 (Table V)
    weighting: str = "x0"          # x0 | score: the per-step weight of the correction (step_weight)

    def __post_init__(self):
        if self.mode not in GUIDANCE_MODES:
            raise ValueError(f"guidance mode must be one of {GUIDANCE_MODES}, got {self.mode!r}")
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"guidance weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")
        if self.eta < 0 or self.max_step <= 0 or self.sigma_d <= 0:
            raise ValueError("eta >= 0, max_step > 0 and sigma_d > 0 are required")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["fixed_weights"] = list(self.fixed_weights)
        return d


WEIGHTINGS = ("x0", "score")


def step_weight(kind: str, a_t: float, a_prev: float) -> float:
    """How much of the energy gradient reaches the denoised estimate at one step.

    score: (1 - alpha_bar_t) / alpha_bar_t, the shift of x0_hat that the paper's score correction
           s~ = s - lambda grad_{x_t} E induces when the model's Jacobian is dropped (large at high
           noise, where it picks the mode; the `max_step` cap bounds it);
    x0:    sqrt(alpha_bar_prev) - sqrt(alpha_bar_t), which sums to ~1 over any timestep list.
    """
    if kind == "score":
        return (1.0 - a_t) / a_t
    if kind == "x0":
        return a_prev ** 0.5 - a_t ** 0.5
    raise ValueError(f"unknown guidance weighting {kind!r} (choose from {WEIGHTINGS})")


def lam(t: int, T: int) -> float:
    """lambda(t) = 0.3 + 1.2 t / T (section IV-C3)."""
    return 0.3 + 1.2 * t / T


def speeds(x: torch.Tensor) -> torch.Tensor:
    """(..., F, 2) waypoints after the origin -> (..., F) speeds (m/s)."""
    prev = torch.cat([torch.zeros_like(x[..., :1, :]), x[..., :-1, :]], dim=-2)
    return (x - prev).norm(dim=-1) / DT


def agent_distances(x: torch.Tensor, ctx: SceneContext) -> torch.Tensor:
    """(B, F, 2) plans vs (B, N, F, 2) predictions -> (B, N, F) distances, inf for invalid agents."""
    d = (x[:, None] - ctx.agents_future).norm(dim=-1)
    return torch.where(ctx.agents_valid[..., None], d, torch.full_like(d, float("inf")))


EXP_CUT = 87.0   # exp(-87) = 1.6e-38, just above float32's smallest normal number (1.2e-38)


def gauss(d: torch.Tensor, sigma: float) -> torch.Tensor:
    """exp(-d^2 / sigma^2), exactly 0 from exp(-87) = 1.6e-38 down (d >= 9.3 sigma, and d = inf). The
    same values as torch.exp above that; the cut keeps exp out of
    the subnormal and underflow range, where its kernels take a slow path (on this CPU 12x the time
    per element for subnormal results, 4x for underflow to 0: most waypoint-agent pairs are far
    apart) and where the products that follow are slow too."""
    q = d**2 / sigma**2
    return torch.where(q < EXP_CUT, torch.exp(-q.clamp(max=EXP_CUT)), torch.zeros_like(q))


def collision_energy(x: torch.Tensor, ctx: SceneContext, sigma_d: float = 2.5) -> torch.Tensor:
    d = agent_distances(x, ctx)
    return gauss(d, sigma_d).sum(dim=(1, 2))


def desired_speed(x: torch.Tensor, ctx: SceneContext) -> torch.Tensor:
    """v_desired(t, k) (B, F): the style's benchmark speed factor(style) * v_limit, lowered where
    reaching waypoint k at that speed would close in on the predicted leader (or a red stop line)
    closer than the style's time gap. It depends on the current estimate x (hence on t) and is
    treated as a constant when differentiating."""
    with torch.no_grad():
        prev = torch.cat([torch.zeros_like(x[..., :1, :]), x[..., :-1, :]], dim=-2)
        room = (ctx.cap_x - prev[..., 0]) / DT
        return torch.minimum(ctx.v_desired[:, None].expand_as(room), room.clamp(min=0.0))


def speed_energy(x: torch.Tensor, ctx: SceneContext) -> torch.Tensor:
    v = speeds(x)
    return (((v - desired_speed(x, ctx)) / ctx.speed_limit[:, None]) ** 2).sum(-1)


def closing_speed(x: torch.Tensor, ctx: SceneContext) -> torch.Tensor:
    """(B, N) v_rel,i(t): how fast the current estimate x (B, F, 2) and agent i's prediction close
    in on each other as they reach their closest approach, -d(distance)/dt over the step before it
    (positive = approaching). It depends on the estimate, so a plan that drives into a stopped
    vehicle has a positive closing speed."""
    return _closing_speed(agent_distances(x, ctx), ctx)


def _closing_speed(d: torch.Tensor, ctx: SceneContext) -> torch.Tensor:
    """closing_speed from the (B, N, F) distances of agent_distances."""
    d0 = ctx.agents_pos.norm(dim=-1)                                         # distance at t0 (ego at the origin)
    d_prev = torch.cat([d0[..., None], d[..., :-1]], -1)
    k = d.argmin(-1, keepdim=True)
    v = (d_prev.gather(-1, k) - d.gather(-1, k))[..., 0] / DT
    return torch.where(ctx.agents_valid, v, torch.zeros_like(v))


def weights(x: torch.Tensor, u, ctx: SceneContext, cfg: GuidanceConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(w_collision, w_speed) per scene at diffusion step t, u = t / T (a float or a 0-d tensor),
    from the current estimate x (metres)."""
    if cfg.mode == "fixed":
        return _weights(x, None, None, None, u, ctx, cfg)
    return _weights(x, agent_distances(x, ctx), speeds(x), desired_speed(x, ctx), u, ctx, cfg)


def _weights(x, d, v, vd, u, ctx: SceneContext, cfg: GuidanceConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """weights() from the estimate's agent distances d (B, N, F), speeds v and benchmark vd (B, F)."""
    if cfg.mode == "fixed":
        B = x.shape[0]
        return (torch.full((B,), cfg.fixed_weights[0], dtype=x.dtype, device=x.device),
                torch.full((B,), cfg.fixed_weights[1], dtype=x.dtype, device=x.device))
    alpha = cfg.alpha_max / 1.8 * (1 + 0.8 * u)
    beta = cfg.beta_max * (1 - 0.6 * u)
    d_min = d.amin(-1)                                                         # (B, N), inf if invalid
    v_rel = _closing_speed(d, ctx)
    if cfg.v_max_rel > 0:
        v_max = torch.full_like(v_rel[:, :1], cfg.v_max_rel)
    else:  # the scene's largest closing speed among valid agents (each scene normalised to [0, 1])
        v_max = torch.where(ctx.agents_valid, v_rel, torch.zeros_like(v_rel)).amax(-1, keepdim=True).clamp(min=0.5)
    approach = (v_rel / v_max).clamp(min=0, max=1)
    term = torch.where(ctx.agents_valid, approach / (d_min + cfg.eps), torch.zeros_like(approach))
    w_c = alpha * term.sum(-1) * torch.exp(ctx.curvature / cfg.sigma_c)
    dv = (v - vd).mean(-1)
    w_s = beta * (dv.abs() / ctx.v_desired.clamp(min=0.1)).clamp(max=1.0) * (1 + cfg.gamma_rho * torch.exp(-ctx.density / cfg.sigma_rho))
    return w_c, w_s


def fused_energy(x: torch.Tensor, ctx: SceneContext, w_c: torch.Tensor, w_s: torch.Tensor, sigma_d: float) -> torch.Tensor:
    total = (w_c + w_s).clamp(min=1e-9)
    return (w_c * collision_energy(x, ctx, sigma_d) + w_s * speed_energy(x, ctx)) / total


def _segments(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., F, 2) -> the segments from the previous waypoint (the origin before the first) and their lengths."""
    prev = torch.cat([torch.zeros_like(x[..., :1, :]), x[..., :-1, :]], dim=-2)
    seg = x - prev
    return seg, seg.norm(dim=-1)


def _energy_grad(diff, d, seg, n, vd, ctx: SceneContext, w_c, w_s, sigma_d: float, e: torch.Tensor | None = None) -> torch.Tensor:
    """energy_grad from its pieces: diff = x - agents_future (M, N, F, 2), d its norms (inf for
    invalid agents), seg / n the segments and their lengths, vd the benchmark speed (a constant);
    e = gauss(d, sigma_d) when already computed."""
    # collision: d/dx_k exp(-|x_k - a_ik|^2 / s^2) = -2 / s^2 exp(.) (x_k - a_ik); exp(-inf^2) = 0
    # weights invalid agents out without multiplying an inf by 0
    e = gauss(d, sigma_d) if e is None else e
    g_col = (e[..., None] * diff).sum(1) * (-2.0 / sigma_d**2)
    # speed: E = sum_k r_k^2, r_k = (|s_k| / DT - vd_k) / v_limit, s_k = x_k - x_{k-1};
    # dE/ds_k = 2 r_k / (v_limit DT) s_k / |s_k| (0 at a zero-length segment, as autograd's norm gives)
    limit = ctx.speed_limit[:, None]
    r = (n / DT - vd) / limit
    unit = seg / torch.where(n > 0, n, torch.ones_like(n))[..., None]
    g_seg = (2.0 / DT) * (r / limit)[..., None] * unit
    g_spd = g_seg - torch.cat([g_seg[..., 1:, :], torch.zeros_like(g_seg[..., :1, :])], dim=-2)
    total = (w_c + w_s).clamp(min=1e-9)
    return (w_c / total)[:, None, None] * g_col + (w_s / total)[:, None, None] * g_spd


def energy_grad(x: torch.Tensor, ctx: SceneContext, w_c: torch.Tensor, w_s: torch.Tensor, sigma_d: float) -> torch.Tensor:
    """d/dx of fused_energy(x, ctx, w_c, w_s, sigma_d).sum() in closed form (x (M, F, 2) metres;
    the weights w_c, w_s (M,) and the benchmark speed desired_speed(x) held constant, as guidance
    treats them). No autograd: it runs inside a captured graph."""
    diff = x[:, None] - ctx.agents_future
    d = torch.where(ctx.agents_valid[..., None], diff.norm(dim=-1), torch.full_like(diff[..., 0], float("inf")))
    seg, n = _segments(x)
    return _energy_grad(diff, d, seg, n, desired_speed(x, ctx), ctx, w_c, w_s, sigma_d)


def _pullback(g: torch.Tensor, norm) -> torch.Tensor:
    """A gradient in metres (..., F, 2) -> the gradient in the model's trajectory space: the
    normaliser maps z to metres by flat(z) * traj_std @ traj_basis.T + traj_mean (traj_from_model),
    so grad_z = (flat(g) @ traj_basis) * traj_std."""
    flat = g.reshape(*g.shape[:-2], g.shape[-2] * g.shape[-1])
    return ((flat @ norm.traj_basis) * norm.traj_std).reshape(g.shape)


def _push(dz: torch.Tensor, norm) -> torch.Tensor:
    """The move in metres of a model-space step dz (traj_from_model is linear; the mean cancels)."""
    flat = dz.reshape(*dz.shape[:-2], dz.shape[-2] * dz.shape[-1])
    return ((flat * norm.traj_std) @ norm.traj_basis.T).reshape(dz.shape)


def guide(z0: torch.Tensor, norm, u, step_weight, ctx: SceneContext,
          cfg: GuidanceConfig) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Correct a denoised estimate z0 (model space) along -grad_z E(norm.traj_from_model(z0)).

    u = t / T and step_weight are Python floats or 0-d tensors; norm is the model's Normalizer
    (traj_from_model and its traj_mean / traj_basis / traj_std). The step is taken in the model's
    trajectory space (whitened principal coordinates), so the correction in metres is grad_X E
    preconditioned by the trajectories' covariance: it moves the plan along directions real
    trajectories vary in (smooth changes of speed and path) rather than waypoint by waypoint.
    Gradients are closed-form (energy_grad, _pullback): no autograd and no tensor-valued Python
    branch, so the call can be captured in one graph. Returns (corrected z0, log of this step:
    w_collision, w_speed, E_collision, E_speed, each (M,)); with guidance off (mode off or eta = 0)
    nothing is computed and the log is empty."""
    if cfg.mode == "off" or cfg.eta == 0:
        return z0, {}
    x0_m = norm.traj_from_model(z0)
    diff = x0_m[:, None] - ctx.agents_future                                 # (M, N, F, 2)
    d = torch.where(ctx.agents_valid[..., None], diff.norm(dim=-1), torch.full_like(diff[..., 0], float("inf")))
    seg, n = _segments(x0_m)
    v = n / DT
    vd = desired_speed(x0_m, ctx)
    w_c, w_s = _weights(x0_m, d, v, vd, u, ctx, cfg)
    e = gauss(d, cfg.sigma_d)                                                # (M, N, F): the energy and its gradient share it
    e_c = e.sum(dim=(1, 2))
    e_s = (((v - vd) / ctx.speed_limit[:, None]) ** 2).sum(-1)
    log = {"w_collision": w_c, "w_speed": w_s, "E_collision": e_c, "E_speed": e_s}
    grad = _pullback(_energy_grad(diff, d, seg, n, vd, ctx, w_c, w_s, cfg.sigma_d, e), norm)
    dz = (0.3 + 1.2 * u) * cfg.eta * step_weight * grad                     # lambda(t) = 0.3 + 1.2 t / T
    moved = _push(dz, norm).norm(dim=-1).amax(-1)                            # largest waypoint move (m)
    scale = (cfg.max_step / moved.clamp(min=cfg.max_step)).reshape(-1, *([1] * (z0.dim() - 1)))
    return z0 - dz * scale, log
