"""Guidance, feasibility, selection and the planner: guidance lowers collision energy with a
vehicle in the path; selection returns a feasible plan when every candidate is infeasible or NaN;
the planner is finite and deterministic for a seed."""

import pytest
import torch

from toolchain.diffusion.samplers import SamplerSpec
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.planning.guidance import GuidanceConfig, collision_energy, lam, speeds, weights
from toolchain.planning.planner import Planner, PlannerConfig
from toolchain.planning.scene import SceneContext
from toolchain.planning.safety import FALLBACK_KINDS, SafetyConfig, fallback_stop
from toolchain.planning.selection import FeasibilityLimits, SelectionConfig, make_feasible, select

from tests.scenes import safety_fields

F = 50


def straight(B=1, v=10.0):
    t = torch.arange(1, F + 1, dtype=torch.float32) * 0.1
    x = torch.stack([v * t, torch.zeros(F)], -1)
    return x[None].expand(B, -1, -1).clone()


def context(B=1, agent_xy=(30.0, 0.0), agent_v=(-5.0, 0.0), valid=True, ego_speed=10.0):
    N = 2
    pos = torch.zeros(B, N, 2)
    vel = torch.zeros(B, N, 2)
    pos[:, 0] = torch.tensor(agent_xy)
    vel[:, 0] = torch.tensor(agent_v)
    steps = torch.arange(1, F + 1, dtype=torch.float32) * 0.1
    fut = pos[:, :, None] + vel[:, :, None] * steps[None, None, :, None]
    av = torch.zeros(B, N, dtype=torch.bool)
    av[:, 0] = valid
    path = torch.stack([torch.linspace(0, 60, 20), torch.zeros(20)], -1)[None].expand(B, -1, -1)
    cap = torch.full((B, F), float("inf"))
    return SceneContext(fut, av, pos, vel, torch.full((B,), ego_speed), torch.full((B,), 13.9), torch.full((B,), 13.9),
                        torch.zeros(B), torch.ones(B), path.clone(), cap, **safety_fields(B, N))


def test_lambda_schedule():
    assert lam(0, 1000) == pytest.approx(0.3) and lam(1000, 1000) == pytest.approx(1.5)


def test_collision_energy_and_weights_closed_forms():
    ctx = context()
    x = straight()
    d = (x[:, None] - ctx.agents_future).norm(dim=-1)[:, 0]
    assert collision_energy(x, ctx).item() == pytest.approx(torch.exp(-d**2 / 2.5**2).sum().item(), rel=1e-5)
    cfg = GuidanceConfig(v_max_rel=20.0, eps=0.5)
    ctx.cap_x = torch.full((1, F), 20.0)
    w_c, w_s = weights(x, 0.999, ctx, cfg)
    alpha = 1.2 / 1.8 * (1 + 0.8 * 0.999)
    v_rel = 15.0                                 # ego 10 m/s towards an agent coming at 5 m/s
    assert w_c.item() == pytest.approx(alpha / (d.min().item() + 0.5) * (v_rel / 20.0), rel=1e-4)
    # the default normalises by the scene's largest closing speed: the only agent gets 1
    w_c2, _ = weights(x, 0.999, ctx, GuidanceConfig())
    assert w_c2.item() == pytest.approx(alpha / (d.min().item() + 0.5), rel=1e-4)
    beta = 2.5 * (1 - 0.6 * 0.999)
    # the agent ahead in the path caps the benchmark speed, so |dv| is measured against that cap
    assert 0 < w_s.item() <= beta * 1.5 + 1e-6
    assert weights(x, 0.999, context(valid=False), cfg)[0].item() == 0.0   # no valid agent, no collision weight
    fw = weights(x, 0.999, ctx, GuidanceConfig(mode="fixed"))
    assert fw[0].item() == pytest.approx(0.6) and fw[1].item() == pytest.approx(0.4)
    assert torch.allclose(speeds(x), torch.full((1, F), 10.0))


class TwoPathModel(torch.nn.Module):
    """A stand-in denoiser: the exact posterior-mean denoiser of a two-mode prior (a straight
    10 m/s path, or the same speed with a lane change to y = +3.5 m; each Gaussian with std `s` in
    model units). Unguided, about half the candidates drive straight through whatever is ahead;
    guidance should steer them to the other mode."""

    class Norm:
        # the whitening guidance pulls gradients back through (traj_from_model below, written out)
        traj_mean, traj_basis, traj_std = torch.zeros(2 * F), torch.eye(2 * F), torch.full((2 * F,), 20.0)

        @staticmethod
        def traj_to_model(x):
            return x / 20.0

        @staticmethod
        def traj_from_model(z):
            return z * 20.0

    class Cfg:
        future = F

    def __init__(self, schedule, s=0.05):
        super().__init__()
        self.normalizer, self.cfg, self.schedule, self.s = self.Norm(), self.Cfg(), schedule, s
        change = straight()
        change[:, :, 1] = 3.5 * torch.clamp(torch.arange(F) / 20.0, max=1.0)
        self.modes = torch.cat([straight(), change]) / 20.0            # (2, F, 2)

    def encode(self, batch, style):
        return {"n": torch.zeros(style.shape[0], 1)}

    @staticmethod
    def prepare(cond, k):
        return {k2: v.repeat_interleave(k, 0) for k2, v in cond.items()}

    def eps(self, x, t, cond, step=None):
        t = t.expand(x.shape[0])
        a = self.schedule.alphas_cumprod[t].float()[:, None, None, None]      # (M, 1, 1, 1)
        s2 = self.s**2
        var = a * s2 + 1 - a                                                # marginal variance of x_t per mode
        mu = a.sqrt() * self.modes[None]                                    # (M, 2, F, 2)
        logw = -((x[:, None] - mu) ** 2).sum((-1, -2)) / (2 * var[:, :, 0, 0])
        w = torch.softmax(logw, dim=1)[..., None, None]                     # posterior mode weights
        x0_mode = self.modes[None] + a.sqrt() * s2 / var * (x[:, None] - mu)
        x0 = (w * x0_mode).sum(1)
        a = a[:, 0]
        return (x - a.sqrt() * x0) / (1 - a).sqrt()


def _batch(agent_x=25.0, agent_v=0.0):
    B, N, T = 1, 2, 21
    agents = torch.zeros(B, N, T, 8)
    agents[:, 0, -1, :2] = torch.tensor([agent_x, 0.0])
    agents[:, 0, -1, 4] = agent_v
    agents[:, :, :, 2] = 1.0
    ego = torch.zeros(B, T, 7)
    ego[:, :, 2] = 1.0
    ego[:, -1, 4] = 10.0
    lanes = torch.zeros(B, 2, 20, 8)
    lanes[:, :, :, 0] = torch.linspace(-10, 70, 20)
    lanes[:, 1, :, 1] = 3.5
    lanes[:, :, :, 2] = 1.0
    attr = torch.zeros(B, 2, 6)
    attr[:, :, 0] = 13.9
    attr[:, 0, 1] = 1.0
    return {"agents": agents, "agents_valid": torch.tensor([[True, False]]), "ego_hist": ego, "speed_limit": torch.tensor([13.9]),
            "lanes": lanes, "lanes_valid": torch.ones(B, 2, dtype=torch.bool), "lanes_attr": attr, "style": torch.tensor([1])}


@pytest.mark.parametrize("sampler", [SamplerSpec("ddim", 15), SamplerSpec("ddim", 50)])
@pytest.mark.parametrize("agent_v", [0.0, 3.0])           # a stopped vehicle, a slow leader
def test_guidance_lowers_collision_energy_with_a_vehicle_in_the_path(sampler, agent_v):
    sched = NoiseSchedule()
    model = TwoPathModel(sched)
    b = _batch(agent_v=agent_v)
    energies = {}
    for mode in ("off", "dynamic"):
        p = Planner(model, sched, PlannerConfig(num_candidates=64, sampler=sampler, guidance=GuidanceConfig(mode=mode)))
        out = p.plan(b, seed=3)
        from toolchain.planning.scene import scene_context
        ctx = scene_context(b, b["style"], F).repeat(64)
        energies[mode] = collision_energy(out.raw.view(64, F, 2), ctx).mean().item()
        assert len(out.guidance_log) == len(sampler.build(sched).timesteps)
    # (over seeds 0-5 the ratio was 0.65-0.97 for these four cases; one seed is asserted)
    assert energies["dynamic"] < energies["off"], energies


def test_feasibility_corrects_and_drops():
    lim = FeasibilityLimits()
    good = straight(1, 10.0)
    traj, valid, corr = make_feasible(good, torch.tensor([10.0]), lim)
    assert valid.all() and corr.item() < 1e-3
    jump = good.clone()
    jump[:, 10:] += torch.tensor([0.0, 30.0])            # a 30 m sideways teleport
    nan = good.clone()
    nan[0, 5, 0] = float("nan")
    x = torch.cat([jump, nan])
    traj, valid, corr = make_feasible(x, torch.tensor([10.0, 10.0]), lim)
    assert not valid.any() and torch.isfinite(traj).all()


def _check_feasible(plan, v0, lim=FeasibilityLimits()):
    assert torch.isfinite(plan).all()
    xy = plan[..., :2]
    v = torch.cat([torch.full((plan.shape[0], 1), v0), speeds(xy)], 1)
    a = torch.diff(v, dim=1) / 0.1
    assert (a <= lim.a_max + 1e-3).all() and (a >= lim.a_min - 1e-3).all() and (v <= lim.v_max + 1e-3).all()


def test_selection_falls_back_to_a_controlled_stop():
    ctx = context(B=2, valid=False)
    K = 3
    bad = torch.full((2 * K, F, 2), float("nan"))
    traj, valid, _ = make_feasible(bad, ctx.repeat(K).ego_speed, FeasibilityLimits())
    sel = select(traj, valid, ctx, K, SelectionConfig())
    assert sel["fallback"].all() and (sel["choice"] == -1).all()
    assert [FALLBACK_KINDS[int(k)] for k in sel["fallback_kind"]] == ["route", "route"]
    _check_feasible(sel["plan"], 10.0)
    # nothing to stop behind: the comfortable 3 m/s^2 stop, within v^2 / 2a along the route (y = 0)
    assert sel["plan"][:, -1, 0].max() < 10.0 ** 2 / (2 * 3.0) + 1e-3 and sel["plan"][..., 1].abs().max() < 1e-5


def test_fallback_brakes_behind_the_conflict_on_the_route():
    """A stopped car 40 m ahead on the route: the fallback stops behind it (gap: half lengths + 2 m)
    at the gentlest deceleration that does, not the fixed 3 m/s^2; nearer, at 10 m/s, it has to
    escalate beyond comfort (15 m ahead: 6.1 m/s^2, within the hard-braking limit)."""
    cfg = SafetyConfig()
    for ahead, lo, hi in ((40.0, 1.0, 3.0), (15.0, 3.0, 8.0)):
        ctx = context(agent_xy=(ahead, 0.0), agent_v=(0.0, 0.0))
        plan, kind = fallback_stop(ctx, F, cfg)
        stop_at = ahead - 2.4 - 2.4 - 2.0
        v = torch.cat([torch.full((1, 1), 10.0), speeds(plan[..., :2])], 1)
        decel = -(torch.diff(v, dim=1) / 0.1).min().item()
        assert lo - 1e-3 <= decel <= hi + 1e-3 and decel == pytest.approx(100 / (2 * stop_at), rel=0.02), (ahead, decel)
        assert plan[0, -1, 0] <= stop_at + 1e-3, (ahead, plan[0, -1, 0])     # at 40 m the stop lies beyond 5 s
        assert FALLBACK_KINDS[int(kind[0])] == "route"
    # a scene whose route is not a lane: a straight stop, recorded as such, still finite
    ctx = context(ego_speed=0.0)
    ctx.route_ok = torch.zeros(1, dtype=torch.bool)
    plan, kind = fallback_stop(ctx, F, cfg)
    assert torch.isfinite(plan).all() and plan[..., :2].abs().max() < 1e-5 and FALLBACK_KINDS[int(kind[0])] == "straight"


def test_selection_prefers_the_collision_free_candidate():
    ctx = context(agent_xy=(20.0, 0.0), agent_v=(0.0, 0.0))
    through = straight(1, 10.0)
    around = through.clone()
    around[:, :, 1] = 3.5 * torch.clamp(torch.arange(F) / 15.0, max=1.0)
    x = torch.cat([through, around])
    traj, valid, _ = make_feasible(x, torch.tensor([10.0, 10.0]), FeasibilityLimits())
    sel = select(traj, valid, ctx, 2, SelectionConfig())
    assert int(sel["choice"]) % 2 == 1              # the swerving path (under one of its speed profiles)
    # base selection takes the first valid candidate: with the safety checks off that is the one
    # through the parked car; with them on, that one is removed (the conflict), the swerve is first
    off = SelectionConfig(mode="base", safety=SafetyConfig(enabled=False))
    assert int(select(traj, valid, ctx, 2, off)["choice"]) == 0
    base = select(traj, valid, ctx, 2, SelectionConfig(mode="base"))
    assert int(base["choice"]) == 1 and bool(base["conflict"][0, 0]) and not bool(base["conflict"][0, 1])


def test_safety_removes_conflicts_and_keeps_a_slowed_variant():
    """A slower leader 25 m ahead in the lane at 4 m/s: the sampled plan at 12 m/s would hit it
    (removed), a braking variant of the same path stays; the chosen plan is that path slowed
    (same lateral position), conflict-free against the prediction."""
    ctx = context(agent_xy=(25.0, 0.0), agent_v=(4.0, 0.0), ego_speed=12.0)
    x = straight(1, 12.0)
    traj, valid, _ = make_feasible(x, torch.tensor([12.0]), FeasibilityLimits())
    sel = select(traj, valid, ctx, 1, SelectionConfig())
    V = len(SafetyConfig().profiles)
    assert sel["candidates"].shape == (1, 1 + V, F, 3)
    assert bool(sel["conflict"][0, 0]) and not bool(sel["valid"][0, 0]) and sel["valid"][0].any()
    assert not bool(sel["fallback"][0]) and int(sel["choice"][0]) > 0
    plan = sel["plan"][0]
    assert plan[:, 1].abs().max() < 1e-4
    gap = ctx.agents_future[0, 0, :, 0] - plan[:, 0]
    assert gap.min() > 4.8, gap.min()


def test_safety_removes_a_plan_that_leaves_the_lanes_or_runs_a_red_line():
    # a lane 3.5 m wide: a plan drifting 4 m left leaves it; the straight one stays
    ctx = context(valid=False)
    for k, v in safety_fields(1, 2, half_width=1.75).items():
        setattr(ctx, k, v)
    drift = straight(1, 10.0)
    drift[:, :, 1] = 4.0 * torch.clamp(torch.arange(F) / 30.0, max=1.0)
    x = torch.cat([straight(1, 10.0), drift])
    traj, valid, _ = make_feasible(x, torch.tensor([10.0, 10.0]), FeasibilityLimits())
    sel = select(traj, valid, ctx, 2, SelectionConfig())
    assert not bool(sel["conflict"][0, 0]) and bool(sel["conflict"][0, 1])
    # a red stop line 30 m ahead: the 10 m/s plan (50 m in 5 s) runs it; a braking variant stops
    ctx.stop_lines = torch.tensor([[[30.0, 0.0]]])
    ctx.stop_ok = torch.ones(1, 1, dtype=torch.bool)
    sel = select(traj[:1], valid[:1], ctx, 1, SelectionConfig())
    assert bool(sel["conflict"][0, 0]) and not bool(sel["fallback"][0])
    assert sel["plan"][0, :, 0].max() < 30.0 - 2.4 + 1e-3


def test_fallback_from_standstill_is_finite():
    ctx = context(ego_speed=0.0)
    stop, _ = fallback_stop(ctx, F, SafetyConfig())
    assert torch.isfinite(stop).all() and stop[..., :2].abs().max() < 1e-5


def test_planner_is_deterministic_and_finite(dataset_dir):
    from teacher.model import SDDPlanner
    from teacher.train import model_config_for
    from toolchain.dataset.loader import DriveDataset, read_manifest, read_normalization

    torch.manual_seed(0)
    cfg = model_config_for(read_manifest(dataset_dir), dict(d_model=32, heads=2, denoiser_layers=1))
    m = SDDPlanner(cfg, read_normalization(dataset_dir)).eval()
    b = next(DriveDataset(dataset_dir, "val").batches(3, shuffle=False))
    p = Planner(m, NoiseSchedule(), PlannerConfig(num_candidates=4, sampler=SamplerSpec("ddim", 5)))
    o1, o2 = p.plan(b, seed=7), p.plan(b, seed=7)
    assert torch.equal(o1.plan, o2.plan) and torch.isfinite(o1.plan).all()
    assert o1.plan.shape == (3, F, 3) and o1.candidates.shape == (3, 4 * (1 + len(SafetyConfig().profiles)), F, 3)
    o3 = p.plan(b, seed=8)
    assert not torch.equal(o1.raw, o3.raw)


def test_benchmark_speed_respects_a_stopped_leader():
    from toolchain.planning.guidance import desired_speed
    from toolchain.planning.scene import scene_context

    b = _batch(agent_x=12.0, agent_v=0.0)                    # a stopped car 12 m ahead
    b["agents"][:, 0, -1, 6] = 4.5
    b["ego_hist"][:, -1, 4] = 0.0
    ctx = scene_context(b, torch.tensor([0]), F)               # aggressive: benchmark 1.1 x limit
    x = straight(1, 3.0)
    vd = desired_speed(x, ctx)
    assert vd[0, 0] <= (12.0 - 4.5 / 2 - 4.8 / 2 - 2.0) / 0.1 + 1e-4
    assert vd[0, -1] == 0.0                                    # by the end it must have stopped behind it


def test_an_agent_closing_from_behind_is_no_hard_conflict():
    """A faster car 20 m behind in the ego's lane (16 vs 10 m/s) is predicted to run into the ego:
    the evaluation's at-fault rule would not blame the ego (it is hit from behind), and braking
    cannot avoid it, so it removes no candidate and the fallback does not stop for it; J_sel's
    collision cost still prefers the candidate that stays ahead of it (the faster profile)."""
    ctx = context(agent_xy=(-20.0, 0.0), agent_v=(16.0, 0.0), ego_speed=10.0)
    traj, valid, _ = make_feasible(straight(1, 10.0), torch.tensor([10.0]), FeasibilityLimits())
    sel = select(traj, valid, ctx, 1, SelectionConfig())
    assert not sel["conflict"].any() and not bool(sel["fallback"][0])
    speed = lambda i: float(speeds(sel["candidates"][0, i, :, :2]).mean())   # noqa: E731
    assert speed(int(sel["choice"][0])) >= max(speed(i) for i in range(sel["candidates"].shape[1])) - 1e-3
    stop, _ = fallback_stop(ctx, F, SafetyConfig())
    assert stop[0, -1, 0] == pytest.approx(10.0 ** 2 / (2 * 3.0), abs=0.05)   # the comfortable stop: nothing ahead
    # the same car ahead of the ego's rear quarter (beside it, 1 m behind its centre) still counts
    ctx = context(agent_xy=(-1.0, 0.0), agent_v=(16.0, 0.0), ego_speed=10.0)
    assert select(traj, valid, ctx, 1, SelectionConfig())["conflict"][0, 0]


def test_benchmark_speed_ignores_a_car_closing_from_behind():
    from toolchain.planning.scene import scene_context

    b = _batch(agent_x=-15.0, agent_v=20.0)                   # faster, behind: not a leader
    b["ego_hist"][:, -1, 4] = 10.0
    ctx = scene_context(b, torch.tensor([1]), F)
    assert torch.isinf(ctx.cap_x).all()
    b = _batch(agent_x=15.0, agent_v=5.0)                     # slower, ahead: a leader
    assert torch.isfinite(scene_context(b, torch.tensor([1]), F).cap_x).all()


@pytest.mark.parametrize("use", ["correct", "fallback"])
def test_variant_use_keeps_the_sampled_profile_while_it_is_valid(use):
    """variant_use = correct / fallback (the ablation of the speed-profile variants): a valid
    sampled profile is chosen over its variants; a conflicting one is still replaced by a slowed
    variant of its path rather than the fallback."""
    import dataclasses
    cfg = SelectionConfig(safety=dataclasses.replace(SafetyConfig(), variant_use=use))
    free = context(valid=False, ego_speed=12.0)
    x = straight(1, 12.0)
    x[:, :, 0] += 0.02 * torch.sin(torch.arange(F, dtype=torch.float32))       # a sampled profile with some jerk
    traj, valid, _ = make_feasible(x, torch.tensor([12.0]), FeasibilityLimits())
    assert int(select(traj, valid, free, 1, cfg)["choice"][0]) == 0
    lead = context(agent_xy=(25.0, 0.0), agent_v=(4.0, 0.0), ego_speed=12.0)
    sel = select(traj, valid, lead, 1, cfg)
    assert int(sel["choice"][0]) > 0 and not bool(sel["fallback"][0])
    with pytest.raises(ValueError):
        SafetyConfig(variant_use="sometimes")


def test_predict_is_constant_deceleration_to_a_stop():
    """Oracle: 10 m/s braking at 2.5 m/s^2 stops after 4 s and 20 m (15 m at 2 s), then stays;
    decel 0 is constant velocity; the direction is the velocity's."""
    from toolchain.planning.scene import predict

    t = torch.tensor([1.0, 2.0, 4.0, 5.0])
    p = predict(torch.zeros(1, 2), torch.tensor([[10.0, 0.0]]), torch.tensor([2.5]), t)
    assert torch.allclose(p[0, :, 0], torch.tensor([8.75, 15.0, 20.0, 20.0])) and (p[0, :, 1] == 0).all()
    p = predict(torch.tensor([[1.0, 2.0]]), torch.tensor([[3.0, 4.0]]), torch.tensor([1.0]), torch.tensor([2.0]))
    assert torch.allclose(p[0, 0], torch.tensor([1.0, 2.0]) + 8.0 * torch.tensor([0.6, 0.8]))
    g = torch.Generator().manual_seed(0)
    pos, vel = torch.randn(64, 2, generator=g) * 20, torch.randn(64, 2, generator=g) * 8
    decel = torch.rand(64, generator=g) * 8 * (torch.rand(64, generator=g) < 0.7)
    t = torch.arange(1, 51) * 0.1
    p = predict(pos, vel, decel, t)
    s = (p - pos[:, None]).norm(dim=-1)
    speed = vel.norm(dim=-1)
    assert (torch.diff(s, dim=1) >= -1e-4).all()                                     # never moves back
    stop = torch.where(decel > 0, speed**2 / (2 * decel.clamp(min=1e-6)), torch.full_like(speed, float("inf")))
    assert (s <= stop[:, None] + 1e-3).all()                                         # never past its stop
    cv = decel == 0
    assert torch.allclose(p[cv], (pos[:, None] + vel[:, None] * t[None, :, None])[cv], atol=1e-4)


def _braking_batch(v0=8.0, decel=4.0, x0=25.0):
    """_batch with agent 0 ahead at x0, v0 m/s at t0, braking at `decel` over its 2 s history."""
    b = _batch(agent_x=x0, agent_v=v0)
    tk = (torch.arange(21) - 20) * 0.1                                               # history times, t0 last
    b["agents"][:, 0, :, 4] = v0 - decel * tk
    b["agents"][:, 0, :, 0] = x0 + v0 * tk - 0.5 * decel * tk**2
    b["agents_mask"] = torch.ones(1, 2, 21, dtype=torch.bool)
    return b


def test_agent_decel_reads_braking_from_the_history():
    from toolchain.planning.scene import agent_decel

    assert agent_decel(_braking_batch(decel=3.0))[0, 0] == pytest.approx(3.0, abs=1e-4)
    assert agent_decel(_braking_batch(decel=20.0, v0=30.0))[0, 0] == pytest.approx(8.0)      # capped at hard braking
    for gentle in (0.0, 0.8, -2.0):                    # steady, below the 1 m/s^2 threshold, speeding up
        assert agent_decel(_braking_batch(decel=gentle))[0, 0] == 0.0, gentle
    b = _braking_batch(decel=3.0)
    b["agents_mask"][:, 0, -6] = False                 # the frame 0.5 s ago was not observed: nothing read
    assert agent_decel(b)[0, 0] == 0.0
    b = _braking_batch(decel=3.0)
    b["agents"] = b["agents"][:, :, -1:]                # a one-frame history: constant velocity, no error
    b["agents_mask"] = b["agents_mask"][:, :, -1:]
    assert agent_decel(b)[0, 0] == 0.0


def test_a_leader_braking_to_a_stop_is_predicted_to_stop():
    """A leader 25 m ahead at 8 m/s braking at 4 m/s^2 stops 8 m on (at 33 m): the braking
    prediction holds it there, so a constant 10 m/s plan conflicts (the fallback stops behind it);
    under constant velocity it drives on to 65 m and the same plan looks safe."""
    from toolchain.planning.scene import scene_context

    b = _braking_batch()
    traj, valid, _ = make_feasible(straight(1, 10.0), torch.tensor([10.0]), FeasibilityLimits())
    for prediction, end in (("braking", 33.0), ("constant-velocity", 65.0)):
        cfg = SelectionConfig(safety=SafetyConfig(prediction=prediction))
        ctx = scene_context(b, torch.tensor([1]), F, prediction=prediction)
        assert ctx.agents_future[0, 0, -1, 0] == pytest.approx(end, abs=1e-3)
        assert bool(select(traj, valid, ctx, 1, cfg)["conflict"][0, 0]) == (prediction == "braking")
        stop, _ = fallback_stop(ctx, F, cfg.safety)
        assert stop[0, -1, 0] <= 33.0 - 2.4 - 2.4 - 2.0 + 1e-3
    with pytest.raises(ValueError, match="prediction"):
        SafetyConfig(prediction="psychic")


def test_gauss_is_exp_wherever_exp_is_a_normal_float_and_zero_below():
    """The subnormal-free Gaussian: bit for bit torch.exp(-d^2 / sigma^2) above exp(-87) = 1.6e-38,
    exactly 0 from there down (subnormals included), for inf (invalid agents) and for a sweep of
    distances across the cut."""
    from toolchain.planning.guidance import EXP_CUT, gauss

    d = torch.cat([torch.linspace(0, 40, 40_001), torch.tensor([float("inf"), 2.5 * 87 ** 0.5])])
    want = torch.exp(-(d**2) / 2.5**2)
    got = gauss(d, 2.5)
    normal = (d**2 / 2.5**2) < EXP_CUT
    assert torch.equal(got[normal], want[normal])
    assert (got[~normal] == 0).all() and (want[~normal] <= 1.7e-38).all() and (want[~normal] < 1.2e-38).any()


def test_the_off_road_check_in_blocks_equals_the_whole_batch():
    """Eagerly the off-road check runs a few scenes at a time (cache-sized pair tensors): the same
    booleans, bit for bit, as one pass over the whole batch."""
    from toolchain.planning import safety

    g = torch.Generator().manual_seed(0)
    B, Q, L = 9, 1856, 640
    u = torch.nn.functional.normalize(torch.randn(B, L, 2, generator=g), dim=-1)
    ctx = SceneContext(**{**{k: None for k in SceneContext.__dataclass_fields__},
                          "lane_dir": u, "lane_pts": 40 * torch.rand(B, L, 2, generator=g) - 20,
                          "lane_half": 1 + torch.rand(B, L, generator=g), "lane_left": 1.5 + torch.rand(B, L, generator=g),
                          "lane_right": 1.5 + torch.rand(B, L, generator=g), "lane_ok": torch.rand(B, L, generator=g) > 0.2})
    q = 50 * torch.rand(B, Q, 2, generator=g) - 25
    cfg = SafetyConfig()
    whole = safety._offroad_points(q, ctx.lane_dir, ctx.lane_pts, ctx.lane_half, ctx.lane_left, ctx.lane_right, ctx.lane_ok, cfg)
    assert B * Q * L > safety.OFFROAD_BLOCK                     # the blocked path runs
    got = safety.offroad_points(q, ctx, cfg)
    assert torch.equal(got, whole) and whole.any() and not whole.all()
