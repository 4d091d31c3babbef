"""The compiled planning call against the eager reference: torch.compile (Inductor's C++ backend)
and the AOTInductor package, on a tiny teacher and its INT8 / FP16 deployable, same noise."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from quant.calibrate import calibrate
from quant.config import QuantConfig
from quant.deploy import DeployModel, pack
from quant.policy import default_policy
from teacher.train import load_model
from toolchain.dataset.loader import DriveDataset
from toolchain.diffusion.samplers import SamplerSpec, ddim_timesteps
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.planning.planner import Planner, PlannerConfig
from toolchain.planning.runtime import B_EXAMPLE, AotiRuntime, build_runtime

TINY = QuantConfig(calib_scenes=8, calib_batch=4, candidates=4, sensitivity_scenes=4, report_scenes=4)
K = 4


@pytest.fixture(scope="module")
def models(smoke_run, dataset_dir):
    out, _, _ = smoke_run
    model, meta = load_model(out / "model")
    ts = ddim_timesteps(1000, 15)
    policy = default_policy(model)
    q, _ = calibrate(model, meta["normalization"], policy, NoiseSchedule(), DriveDataset(dataset_dir, "train"), TINY, ts, quiet=True)
    deploy = DeployModel.from_packed(model.cfg, meta["normalization"], pack(model, policy, q), policy, ts, "int", "emulate")
    deploy.state.count_calls = False
    return model.eval(), deploy


def _batch(dataset_dir, n, start=0):
    b = DriveDataset(dataset_dir, "val").gather(np.arange(start, start + n) % len(DriveDataset(dataset_dir, "val")))
    return b


def _cfg(guidance="dynamic"):
    from toolchain.planning.guidance import GuidanceConfig
    return PlannerConfig(num_candidates=K, sampler=SamplerSpec("ddim", 15), guidance=GuidanceConfig(mode=guidance))


def _close(a, b):
    assert torch.equal(a.choice, b.choice) and torch.equal(a.fallback, b.fallback)
    assert float((a.plan - b.plan).abs().max()) <= 1e-3
    assert float((a.candidates - b.candidates).abs().max()) <= 1e-3


def test_torch_compile_plans_equal_eager(models, dataset_dir):
    """The INT8 / FP16-emulated deployable under torch.compile (the FP16 roundings kept:
    compile_cache.INDUCTOR_OPTIONS) plans what the eager deployable plans."""
    _, deploy = models
    b = _batch(dataset_dir, 6)
    eager = Planner(deploy, NoiseSchedule(), _cfg())
    comp = Planner(deploy, NoiseSchedule(), _cfg(), engine="compile")
    _close(comp.plan(b, seed=5), eager.plan(b, seed=5))


@pytest.fixture(scope="module")
def aoti(models, dataset_dir, tmp_path_factory):
    _, deploy = models
    from quant.artifact import example_batch
    eager = Planner(deploy, NoiseSchedule(), _cfg())
    ex = {k: v.repeat_interleave(B_EXAMPLE, 0) for k, v in example_batch(deploy.cfg).items()}
    path = tmp_path_factory.mktemp("aoti") / "runtime.pt2"
    t0 = time.perf_counter()
    rec = build_runtime(eager, ex, path)
    rec["wall_s"] = time.perf_counter() - t0
    return eager, AotiRuntime(path, eager, ex), rec


def test_aoti_package_plans_equal_eager_at_any_batch_size(models, dataset_dir, aoti):
    _, deploy = models
    eager, rt, rec = aoti
    assert set(rec["compile_s"]) == {"input", "encoder", "step", "selection"}
    planner = Planner(deploy, NoiseSchedule(), _cfg(), engine="aoti", runtime=rt)
    for n, start in ((1, 0), (5, 3), (16, 0)):
        b = _batch(dataset_dir, n, start)
        _close(planner.plan(b, seed=7), eager.plan(b, seed=7))
    b = _batch(dataset_dir, 2)
    out = planner.plan(b, seed=7)
    assert len(out.guidance_log) == 15 and {"w_collision", "E_speed"} <= set(out.guidance_log[0])


def test_aoti_refuses_a_batch_without_its_inputs(models, dataset_dir, aoti):
    _, deploy = models
    _, rt, _ = aoti
    planner = Planner(deploy, NoiseSchedule(), _cfg(), engine="aoti", runtime=rt)
    b = _batch(dataset_dir, 2)
    del b["lanes_attr"]
    with pytest.raises(ValueError, match="lanes_attr"):
        planner.plan(b, seed=0)
