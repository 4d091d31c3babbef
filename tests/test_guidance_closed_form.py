"""Capture-friendly guidance and selection: the closed-form energy gradient equals
autograd's, the new `guide` equals the autograd implementation it replaced (kept below as the
oracle), the vectorised controlled stop and the hoisted feasibility loop equal the loop versions
they replaced bit for bit, and guide / make_feasible / select trace into one graph
(torch.compile with the eager backend and fullgraph=True: no C++ compile)."""

import pytest
import torch

from teacher.model import Normalizer
from toolchain.planning.guidance import (GuidanceConfig, _pullback, agent_distances, closing_speed, collision_energy,
                                         desired_speed, energy_grad, fused_energy, guide, lam, speed_energy, speeds, weights)
from toolchain.planning.safety import SafetyConfig, fallback_stop
from toolchain.planning.scene import DT, SceneContext
from toolchain.geometry import wrap_angle_t
from toolchain.planning.selection import FeasibilityLimits, SelectionConfig, make_feasible, select

from tests.scenes import safety_fields

# ---------------------------------------------------------------- the replaced implementations (oracles)


def _old_weights(x, t, T, ctx, cfg):
    if cfg.mode == "fixed":
        B = x.shape[0]
        return (torch.full((B,), cfg.fixed_weights[0], dtype=x.dtype, device=x.device),
                torch.full((B,), cfg.fixed_weights[1], dtype=x.dtype, device=x.device))
    alpha = cfg.alpha_max / 1.8 * (1 + 0.8 * t / T)
    beta = cfg.beta_max * (1 - 0.6 * t / T)
    d_min = agent_distances(x, ctx).amin(-1)
    v_rel = closing_speed(x, ctx)
    if cfg.v_max_rel > 0:
        v_max = torch.full_like(v_rel[:, :1], cfg.v_max_rel)
    else:
        v_max = torch.where(ctx.agents_valid, v_rel, torch.zeros_like(v_rel)).amax(-1, keepdim=True).clamp(min=0.5)
    approach = (v_rel / v_max).clamp(min=0, max=1)
    term = torch.where(ctx.agents_valid, approach / (d_min + cfg.eps), torch.zeros_like(approach))
    w_c = alpha * term.sum(-1) * torch.exp(ctx.curvature / cfg.sigma_c)
    vd = desired_speed(x, ctx)
    dv = (speeds(x) - vd).mean(-1)
    w_s = beta * (dv.abs() / ctx.v_desired.clamp(min=0.1)).clamp(max=1.0) * (1 + cfg.gamma_rho * torch.exp(-ctx.density / cfg.sigma_rho))
    return w_c, w_s


def _old_guide(z0, to_metres, t, T, step_weight, ctx, cfg):
    """Today's guide before #17 (also returns its largest waypoint move, for the cap checks)."""
    with torch.no_grad():
        x0_m = to_metres(z0)
        w_c, w_s = _old_weights(x0_m, t, T, ctx, cfg)
        e_c = collision_energy(x0_m, ctx, cfg.sigma_d)
        e_s = speed_energy(x0_m, ctx)
    log = {"t": t, "lambda": lam(t, T), "w_collision": w_c, "w_speed": w_s, "E_collision": e_c, "E_speed": e_s}
    if cfg.mode == "off" or cfg.eta == 0:
        return z0, log, None
    with torch.enable_grad():
        z = z0.detach().requires_grad_(True)
        energy = fused_energy(to_metres(z), ctx, w_c, w_s, cfg.sigma_d).sum()
        (grad,) = torch.autograd.grad(energy, z)
    dz = lam(t, T) * cfg.eta * step_weight * grad
    with torch.no_grad():
        moved = (to_metres(z0 - dz) - x0_m).norm(dim=-1).amax(-1)
        scale = (cfg.max_step / moved.clamp(min=cfg.max_step)).reshape(-1, *([1] * (z0.dim() - 1)))
    return z0 - dz * scale, log, moved


def _old_make_feasible(x, v0, lim):
    M, F, _ = x.shape
    finite = torch.isfinite(x).all(dim=(1, 2))
    xs = torch.where(finite[:, None, None], x, torch.zeros_like(x))
    prev = torch.cat([torch.zeros_like(xs[:, :1]), xs[:, :-1]], 1)
    seg = xs - prev
    ds = seg.norm(dim=-1)
    raw_heading = torch.atan2(seg[..., 1], seg[..., 0])
    v = ds / DT
    out = torch.zeros(M, F, 3, dtype=x.dtype, device=x.device)
    px = torch.zeros(M, dtype=x.dtype, device=x.device)
    py = torch.zeros_like(px)
    th = torch.zeros_like(px)
    vp = v0.to(x.dtype).clamp(min=0.0)
    for k in range(F):
        vk = torch.minimum(torch.maximum(v[:, k], vp + lim.a_min * DT), vp + lim.a_max * DT).clamp(0.0, lim.v_max)
        moving = ds[:, k] > 0.02
        target = torch.where(moving, raw_heading[:, k], th)
        step_len = vk * DT
        kmax = torch.minimum(torch.full_like(vk, lim.kappa_max), lim.yaw_rate_max / vk.clamp(min=0.1))
        dth = wrap_angle_t(target - th).clamp(min=-(kmax * step_len), max=kmax * step_len)
        th = th + dth
        px = px + step_len * torch.cos(th)
        py = py + step_len * torch.sin(th)
        out[:, k, 0], out[:, k, 1], out[:, k, 2] = px, py, th
        vp = vk
    corr = (out[..., :2] - xs).norm(dim=-1).amax(-1)
    valid = finite & (corr <= lim.max_correction)
    return out, valid, torch.where(finite, corr, torch.full_like(corr, float("inf")))


# ---------------------------------------------------------------- fixtures


class _Norm(torch.nn.Module):
    """The trajectory half of teacher.model.Normalizer (its own traj_from_model / traj_to_model)
    on a random whitening: an orthonormal basis and random per-component scales."""
    traj_from_model = Normalizer.traj_from_model
    traj_to_model = Normalizer.traj_to_model

    def __init__(self, F, seed=0, dtype=torch.float32):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.F = F
        q, _ = torch.linalg.qr(torch.randn(2 * F, 2 * F, generator=g, dtype=torch.float64))
        self.register_buffer("traj_basis", q.to(dtype))
        self.register_buffer("traj_std", (0.05 + 3.0 * torch.rand(2 * F, generator=g, dtype=torch.float64)).to(dtype))
        self.register_buffer("traj_mean", (torch.randn(2 * F, generator=g, dtype=torch.float64) * 5).to(dtype))


def _plans(M, F, seed, dtype=torch.float64):
    """Random plans ahead at about 8 m/s, with zero-length segments (a start at the origin, a stop)."""
    g = torch.Generator().manual_seed(seed)
    step = torch.stack([8.0 + 4 * torch.randn(M, F, generator=g, dtype=dtype),
                        1.5 * torch.randn(M, F, generator=g, dtype=dtype)], -1) * DT
    step[:, 0] = 0.0                        # first waypoint at the origin
    step[:, F // 2: F // 2 + 3] = 0.0       # a standstill mid-plan
    if M > 1:
        step[1] = 0.0                       # a plan that never moves
    return step.cumsum(1)


def _context(M, F, seed, N=5, dtype=torch.float64, near=None):
    """A random SceneContext; `near` (M, F, 2) puts the agents' predictions a few metres from it."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=dtype)        # noqa: E731
    pos = r(M, N, 2) * 15
    vel = r(M, N, 2) * 5
    steps = torch.arange(1, F + 1, dtype=dtype) * DT
    fut = pos[:, :, None] + vel[:, :, None] * steps[None, None, :, None]
    if near is not None:
        fut = near[:, None] + r(M, N, 1, 2) * 2.0 + r(M, N, F, 2) * 0.3
        pos = fut[:, :, 0] - vel * DT
    valid = torch.rand(M, N, generator=g) < 0.6
    valid[0, :2] = True
    valid[0, -1] = False
    if M > 2:
        valid[2] = False                    # a scene without valid agents
    limit = 10 + 5 * torch.rand(M, generator=g, dtype=dtype)
    cap = torch.where(torch.rand(M, 1, generator=g) < 0.5, 20 + 30 * torch.rand(M, 1, generator=g, dtype=dtype),
                      torch.full((M, 1), float("inf"), dtype=dtype)).expand(M, F).clone()
    cap = cap + torch.arange(F, dtype=dtype) * 0.2
    P = 20
    ang = torch.cumsum(0.05 * r(M, P), 1)
    path = torch.cumsum(torch.stack([ang.cos(), ang.sin()], -1) * 4.0, 1) - torch.tensor([8.0, 0.0], dtype=dtype)
    return SceneContext(fut, valid, pos, vel, (8 + 3 * r(M)).clamp(min=0.0), limit, limit * 1.1,
                        0.02 * r(M).abs(), (valid.sum(-1)).to(dtype), path, cap, **safety_fields(M, N, dtype))


def _rel_err(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp(min=1e-30)).item()


# ---------------------------------------------------------------- (a) the closed-form gradient


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
@pytest.mark.parametrize("wc_zero,ws_zero", [(False, False), (True, False), (False, True), (True, True)])
def test_energy_grad_equals_autograd(dtype, tol, wc_zero, ws_zero):
    M, F = 6, 16
    x = _plans(M, F, seed=1, dtype=dtype)
    ctx = _context(M, F, seed=2, dtype=dtype, near=x)
    g = torch.Generator().manual_seed(3)
    w_c = torch.rand(M, generator=g, dtype=dtype) * 2
    w_s = torch.rand(M, generator=g, dtype=dtype) * 2
    if wc_zero:
        w_c = torch.zeros_like(w_c)
    if ws_zero:
        w_s = torch.zeros_like(w_s)
    xr = x.clone().requires_grad_(True)
    (ref,) = torch.autograd.grad(fused_energy(xr, ctx, w_c, w_s, 2.5).sum(), xr)
    got = energy_grad(x, ctx, w_c, w_s, 2.5)
    assert torch.isfinite(ref).all() and torch.isfinite(got).all()
    if wc_zero and ws_zero:
        assert torch.equal(got, torch.zeros_like(got)) and torch.equal(ref, torch.zeros_like(ref))
        return
    assert ref.abs().max() > 0
    assert _rel_err(got, ref) <= tol
    # the speed term's gradient at a zero-length segment: 0 from that segment (plan 1 never moves)
    assert torch.isfinite(got[1]).all()


def test_energy_grad_collision_term_alone_ignores_invalid_agents():
    M, F = 3, 10
    x = _plans(M, F, seed=5)
    ctx = _context(M, F, seed=6, near=x)
    w_c, w_s = torch.ones(M, dtype=x.dtype), torch.zeros(M, dtype=x.dtype)
    got = energy_grad(x, ctx, w_c, w_s, 2.5)
    xr = x.clone().requires_grad_(True)
    (ref,) = torch.autograd.grad(collision_energy(xr, ctx, 2.5).sum(), xr)
    assert _rel_err(got, ref) <= 1e-10
    assert torch.equal(got[2], torch.zeros_like(got[2]))          # scene 2 has no valid agent
    # moving an invalid agent onto the plan changes nothing
    ctx.agents_future[0, -1] = x[0]
    assert torch.equal(energy_grad(x, ctx, w_c, w_s, 2.5), got)


def test_pullback_is_the_chain_rule_through_traj_from_model():
    F = 12
    norm = _Norm(F, seed=4, dtype=torch.float64).double()
    g = torch.Generator().manual_seed(7)
    z = torch.randn(5, F, 2, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(5, F, 2, generator=g, dtype=torch.float64)
    (ref,) = torch.autograd.grad((norm.traj_from_model(z) * w).sum(), z)
    assert _rel_err(_pullback(w, norm), ref) <= 1e-12


# ---------------------------------------------------------------- (b) guide vs the autograd oracle


def _guide_case(M=8, F=16, seed=0, dtype=torch.float32):
    norm = _Norm(F, seed=seed, dtype=dtype)
    x = _plans(M, F, seed=seed + 1, dtype=dtype)
    ctx = _context(M, F, seed=seed + 2, dtype=dtype, near=x)
    z0 = norm.traj_to_model(x + 0.3 * torch.randn(M, F, 2, generator=torch.Generator().manual_seed(seed), dtype=dtype))
    return norm, ctx, z0


@pytest.mark.parametrize("mode", ["off", "fixed", "dynamic"])
@pytest.mark.parametrize("max_step", [100.0, 0.05])
@pytest.mark.parametrize("t", [0, 437, 999])
def test_guide_equals_the_autograd_oracle(mode, max_step, t):
    T, sw = 1000, 0.37
    norm, ctx, z0 = _guide_case()
    cfg = GuidanceConfig(mode=mode, max_step=max_step, eta=3.0)
    z_ref, log_ref, moved = _old_guide(z0, norm.traj_from_model, t, T, sw, ctx, cfg)   # moved: the oracle's largest move
    z_new, log = guide(z0, norm, t / T, sw, ctx, cfg)
    if mode == "off":
        assert z_new is z0 and log == {}
        return
    assert set(log) == {"w_collision", "w_speed", "E_collision", "E_speed"}
    for k in log:
        assert log[k].shape == (z0.shape[0],)
        assert _rel_err(log[k], log_ref[k]) <= 1e-5, k
    step_ref, step_new = z0 - z_ref, z0 - z_new
    assert step_ref.abs().max() > 1e-4                     # guidance moved something
    assert _rel_err(step_new, step_ref) <= 1e-5
    if max_step < 1:
        assert (moved > max_step * 1.5).any()              # the cap was active
    else:
        assert (moved < max_step).all()                    # the cap was not


def test_guide_takes_tensor_u_and_step_weight_and_eta_zero_is_off():
    norm, ctx, z0 = _guide_case()
    cfg = GuidanceConfig(mode="dynamic")
    z_f, log_f = guide(z0, norm, 0.5, 0.2, ctx, cfg)
    z_t, log_t = guide(z0, norm, torch.tensor(0.5), torch.tensor(0.2), ctx, cfg)
    assert torch.allclose(z_f, z_t, rtol=1e-6, atol=1e-6)
    assert all(torch.allclose(log_f[k], log_t[k]) for k in log_f)
    z, log = guide(z0, norm, 0.5, 0.2, ctx, GuidanceConfig(mode="dynamic", eta=0.0))
    assert z is z0 and log == {}
    wf = weights(norm.traj_from_model(z0), torch.tensor(0.999), ctx, cfg)
    wr = _old_weights(norm.traj_from_model(z0), 999, 1000, ctx, cfg)
    assert all(_rel_err(a, b) <= 1e-5 for a, b in zip(wf, wr))


# ---------------------------------------------------------------- (c) selection, bit for bit


@pytest.mark.parametrize("M,F,seed", [(1, 50, 0), (3, 50, 1), (16, 80, 2), (37, 12, 3)])
def test_make_feasible_equals_the_loop_version(M, F, seed):
    g = torch.Generator().manual_seed(seed)
    x = _plans(M, F, seed, dtype=torch.float32)
    x = x + torch.randn(M, F, 2, generator=g) * 0.3                   # jitter: turns beyond the curvature limit
    x[0, : F // 3] *= 0.0                                                 # standing, then a jump
    if M > 2:
        x[2, 5, 1] = float("nan")                                         # non-finite candidate
        x[-1, F // 2:, 1] += 20.0                                         # a sideways teleport
    v0 = (torch.rand(M, generator=g) * 15)
    v0[0] = 0.0
    for lim in (FeasibilityLimits(), FeasibilityLimits(a_max=1.0, a_min=-2.0, kappa_max=0.05, yaw_rate_max=0.3)):
        new, old = make_feasible(x, v0, lim), _old_make_feasible(x, v0, lim)
        for a, b in zip(new, old):
            assert a.dtype == b.dtype and torch.equal(a, b)


def test_select_gather_picks_the_chosen_candidate():
    B, K, F = 3, 4, 20
    ctx = _context(B, F, 0, dtype=torch.float32)
    traj, valid, _ = make_feasible(_plans(B * K, F, 1, dtype=torch.float32), ctx.repeat(K).ego_speed, FeasibilityLimits())
    valid[K: 2 * K] = False                                               # scene 1: the fallback
    sel = select(traj, valid, ctx, K, SelectionConfig())
    stop, _ = fallback_stop(ctx, F, SafetyConfig())
    for b in range(B):
        c = int(sel["choice"][b])
        if b == 1:
            assert c == -1 and torch.equal(sel["plan"][b], stop[b])
        elif c >= 0:
            assert torch.equal(sel["plan"][b], sel["candidates"][b, c]) and bool(sel["valid"][b, c])
            if c < K:                                                     # a sampled profile: the candidate itself
                assert torch.equal(sel["plan"][b], traj.view(B, K, F, 3)[b, c])


# ---------------------------------------------------------------- (d) one graph


def _no_break_compile(fn):
    torch._dynamo.reset()
    return torch.compile(fn, backend="eager", fullgraph=True)


def test_guide_traces_into_one_graph():
    norm, ctx, z0 = _guide_case(M=4, F=10)
    for mode in ("fixed", "dynamic"):
        cfg = GuidanceConfig(mode=mode, max_step=0.05)

        def step(z, u, sw):
            return guide(z, norm, u, sw, ctx, cfg)

        u, sw = torch.tensor(0.4), torch.tensor(0.3)
        z_c, log_c = _no_break_compile(step)(z0, u, sw)
        z_e, log_e = step(z0, u, sw)
        assert torch.allclose(z_c, z_e, rtol=1e-5, atol=1e-6)
        assert set(log_c) == set(log_e) and all(torch.allclose(log_c[k], log_e[k]) for k in log_c)


def test_make_feasible_and_select_trace_into_one_graph():
    B, K, F = 2, 3, 10
    ctx = _context(B, F, 0, dtype=torch.float32)
    ctx_k = ctx.repeat(K)
    x = _plans(B * K, F, 1, dtype=torch.float32)
    lim, cfg = FeasibilityLimits(), SelectionConfig()
    out_c = _no_break_compile(lambda x, v0: make_feasible(x, v0, lim))(x, ctx_k.ego_speed)
    out_e = make_feasible(x, ctx_k.ego_speed, lim)
    assert all(torch.equal(a, b) for a, b in zip(out_c, out_e))
    traj, valid, _ = out_e
    sel_c = _no_break_compile(lambda traj, valid: select(traj, valid, ctx, K, cfg))(traj, valid)
    sel_e = select(traj, valid, ctx, K, cfg)
    assert torch.equal(sel_c["plan"], sel_e["plan"]) and torch.equal(sel_c["choice"], sel_e["choice"])


def test_guidance_trace_schema_accepts_an_off_step_and_still_checks_the_rest():
    from toolchain.logformat.topics import validator

    v = validator("sddt.GuidanceTrace")
    off = {"timestamp_ns": 1, "mode": "off", "steps": [{"t": 999, "lambda": 1.5}]}
    on = {"timestamp_ns": 1, "mode": "dynamic", "steps": [{"t": 999, "lambda": 1.5, "w_collision": 0.1, "w_speed": 0.2,
                                                          "E_collision": 0.3, "E_speed": 0.4}]}
    assert v.errors(off) == [] and v.errors(on) == []
    assert v.errors({**off, "steps": [{"t": 999}]})                      # lambda still required
    assert v.errors({**off, "steps": [{"t": 999, "lambda": 1.5, "w_col": 0.1}]})   # no unknown keys
