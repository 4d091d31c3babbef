"""Schedule and samplers against their closed forms; DDIM's exact-recovery oracle."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from toolchain.diffusion.samplers import SPACINGS, DDIMSampler, DDPMSampler, SamplerSpec, ddim_timesteps
from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig

S = NoiseSchedule()


def test_linear_schedule_closed_form():
    betas = np.linspace(1e-4, 0.02, 1000)
    np.testing.assert_allclose(S.betas.numpy(), betas, rtol=1e-12)
    np.testing.assert_allclose(S.alphas_cumprod.numpy(), np.cumprod(1 - betas), rtol=1e-10)
    assert S.alphas_cumprod[-1] < 1e-4 and S.T == 1000


def test_q_sample_moments():
    g = torch.Generator().manual_seed(0)
    x0 = torch.full((20000, 1, 2), 1.5, dtype=torch.float64)
    t = torch.full((20000,), 300)
    xt = S.q_sample(x0, t, torch.randn(x0.shape, generator=g, dtype=torch.float64))
    a = S.alphas_cumprod[300]
    assert abs(xt.mean() - a.sqrt() * 1.5) < 0.02 and abs(xt.var() - (1 - a)) < 0.02


def test_ddim_timesteps_match_reference():
    assert ddim_timesteps(1000, 15, "trailing")[:3] == [999, 932, 866] and ddim_timesteps(1000, 15)[-1] == 66
    assert ddim_timesteps(1000, 15, "leading")[:2] == [924, 858] and ddim_timesteps(1000, 15, "leading")[-1] == 0
    with pytest.raises(ValueError):
        ddim_timesteps(1000, 0)
    with pytest.raises(ValueError):
        ddim_timesteps(1000, 15, "sideways")


def test_step_before_set_timesteps_is_an_error():
    s = DDIMSampler(S)
    with pytest.raises(RuntimeError, match="set_timesteps"):
        s.step(torch.zeros(1, 2, 2), 999, torch.zeros(1, 2, 2))


def test_previous_timestep_comes_from_the_list():
    s = DDIMSampler(S)
    s.set_timesteps(timesteps=[999, 500, 7])
    assert [s.prev_timestep(t) for t in s.timesteps] == [500, 7, -1]
    with pytest.raises(ValueError):
        s.prev_timestep(600)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 60), st.sampled_from(SPACINGS), st.integers(0, 10_000))
def test_ddim_eta0_with_true_noise_returns_x0_exactly(n, spacing, seed):
    try:
        ts = ddim_timesteps(1000, n, spacing)
    except ValueError:
        return
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randn(3, 50, 2, generator=g, dtype=torch.float64)
    eps = torch.randn(3, 50, 2, generator=g, dtype=torch.float64)
    s = DDIMSampler(S, eta=0.0, spacing=spacing)
    s.set_timesteps(n)
    x = S.q_sample(x0, torch.full((3,), ts[0]), eps)
    for t in s.timesteps:
        x, x0_hat = s.step(eps, t, x)
        torch.testing.assert_close(x0_hat, x0, rtol=0, atol=1e-9)
    torch.testing.assert_close(x, x0, rtol=0, atol=1e-9)


def test_ddpm_step_matches_the_papers_form():
    s = DDPMSampler(S)
    s.set_timesteps()
    assert s.timesteps[0] == 999 and s.timesteps[-1] == 0 and len(s.timesteps) == 1000
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
    eps = torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
    z = torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
    for t in (999, 500, 1):
        out, _ = s.step(eps, t, x, noise=z)
        a, ab, abp = S.alphas[t], S.alphas_cumprod[t], S.alphas_cumprod[t - 1]
        sigma2 = (1 - abp) / (1 - ab) * (1 - a)                 # the Bayesian variance (section IV-C1)
        ref = (x - (1 - a) / (1 - ab).sqrt() * eps) / a.sqrt() + sigma2.sqrt() * z
        torch.testing.assert_close(out, ref, rtol=1e-9, atol=1e-9)
    out, _ = s.step(eps, 0, x, noise=z)                        # last step: no noise
    ref = (x - (1 - S.alphas[0]) / (1 - S.alphas_cumprod[0]).sqrt() * eps) / S.alphas[0].sqrt()
    torch.testing.assert_close(out, ref, rtol=1e-9, atol=1e-9)


def test_sampler_spec_and_bad_config():
    assert len(SamplerSpec("ddim", 15).build(S).timesteps) == 15
    assert len(SamplerSpec("ddpm", 1000).build(S).timesteps) == 1000
    with pytest.raises(ValueError):
        SamplerSpec("euler", 10).build(S)
    with pytest.raises(ValueError):
        ScheduleConfig(beta_start=0.1, beta_end=0.01)


@pytest.mark.parametrize("kind,eta", [("ddim", 0.0), ("ddim", 0.7), ("ddpm", 0.0)])
def test_update_coefficients_equal_the_step(kind, eta):
    """The planning call's one update form, x_prev = c_x0 x0 + c_eps eps + c_noise z, equals each
    sampler's step at every timestep (oracle: the step itself)."""
    sched = NoiseSchedule(ScheduleConfig())
    s = (DDIMSampler(sched, eta=eta) if kind == "ddim" else DDPMSampler(sched))
    s.set_timesteps(15) if kind == "ddim" else s.set_timesteps()
    g = torch.Generator().manual_seed(3)
    ts = s.timesteps if kind == "ddim" else s.timesteps[::97] + [0]
    for t in ts:
        x = torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
        eps = torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
        z = torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
        ref, x0 = s.step(eps, t, x, noise=z)
        c_x0, c_eps, c_noise = s.coefficients(t)
        torch.testing.assert_close(c_x0 * x0 + c_eps * eps + c_noise * z, ref, rtol=1e-9, atol=1e-9)
    assert s.coefficients(s.timesteps[-1])[2] == 0.0          # no noise after the last step
