"""The compiled planning call against the eager reference: torch.compile (Inductor's C++ backend)
and the AOTInductor package, on a tiny teacher and its INT8 / FP16 deployable, same noise."""

from __future__ import annotations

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
from quant.artifact import cpu_runtime, runtime_key
from toolchain.compile_cache import sddt_cache
from toolchain.errors import InputError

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
    return model.eval(), deploy, meta["normalization"]


def _batch(dataset_dir, n, start=0):
    b = DriveDataset(dataset_dir, "val").gather(np.arange(start, start + n) % len(DriveDataset(dataset_dir, "val")))
    return b


def _cfg(guidance="dynamic"):
    from toolchain.planning.guidance import GuidanceConfig
    return PlannerConfig(num_candidates=K, sampler=SamplerSpec("ddim", 15), guidance=GuidanceConfig(mode=guidance))


def _close(a, b, exact: bool):
    """exact (no rounding boundaries: FP32 layers): plans within 1e-4 m. Otherwise (INT8 / FP16):
    same choices, plans within 1e-3 m in most scenes and 0.25 m in all. A compiled kernel computes
    a quantized layer's input to the last float32 bit differently (fused reductions); where a value
    lies on a rounding boundary one integer flips, which on this tiny, barely trained model moves a
    plan by up to ~5 cm (measured). A wrong graph moves plans by metres (a stride bug: 60 m). The
    default deployable stays far below the 1e-3 m bound (docs/results.md)."""
    assert torch.equal(a.choice, b.choice) and torch.equal(a.fallback, b.fallback)
    per_scene = (a.plan - b.plan).abs().flatten(1).amax(1)
    if exact:
        assert float(per_scene.max()) <= 1e-4
    else:
        assert float(per_scene.max()) <= 0.25
        assert float(per_scene.median()) <= 1e-3


def test_torch_compile_plans_equal_eager(models, dataset_dir):
    """The deployable's network with every layer FP32, its denoising step under torch.compile,
    plans what it plans eagerly (no rounding boundary to flip: a tight bound on the compiled graph
    itself). The step is the stage the call runs 15 times and the one with the network and the
    guidance; all four stages compiled are covered by the AOTI package's tests below (compiling
    the other three here too cost a minute of the suite)."""
    from toolchain.compile_cache import compiled

    teacher, deploy, norm = models
    fp32 = default_policy(teacher, all_fp32=True)
    m = DeployModel.from_packed(teacher.cfg, norm, pack(teacher, fp32), fp32, deploy.timesteps, "int", "fp32")
    b = _batch(dataset_dir, 6)
    eager = Planner(m, NoiseSchedule(), _cfg())
    comp = Planner(m, NoiseSchedule(), _cfg())
    comp.stages["step"] = compiled(comp.stages_eager["step"])
    _close(comp.plan(b, seed=5), eager.plan(b, seed=5), exact=True)
    whole = Planner(m, NoiseSchedule(), _cfg(), engine="compile")         # --engine compile wraps all four stages
    assert all(whole.stages[k] is not whole.stages_eager[k] for k in whole.stages_eager)


MANIFEST = {"manifest_sha256": "0123456789abcdef" * 4}        # the runtime cache's key; a stand-in artifact digest


@pytest.fixture(scope="module")
def aoti(models):
    """The CPU runtime built through the artifact cache (quant.artifact.cpu_runtime), once."""
    _, deploy, _ = models
    eager = Planner(deploy, NoiseSchedule(), _cfg())
    rt, rec = cpu_runtime(MANIFEST, deploy, eager)
    return eager, rt, rec


def test_aoti_package_plans_equal_eager_at_any_batch_size(models, dataset_dir, aoti):
    _, deploy, _ = models
    eager, rt, rec = aoti
    assert set(rec["compile_s"]) == {"input", "encoder", "step", "selection"}
    planner = Planner(deploy, NoiseSchedule(), _cfg(), engine="aoti", runtime=rt)
    for n, start in ((1, 0), (5, 3), (16, 0)):
        b = _batch(dataset_dir, n, start)
        _close(planner.plan(b, seed=7), eager.plan(b, seed=7), exact=False)
    b = _batch(dataset_dir, 2)
    out = planner.plan(b, seed=7)
    assert len(out.guidance_log) == 15 and {"w_collision", "E_speed"} <= set(out.guidance_log[0])


def test_aoti_refuses_a_batch_without_its_inputs(models, dataset_dir, aoti):
    _, deploy, _ = models
    _, rt, _ = aoti
    planner = Planner(deploy, NoiseSchedule(), _cfg(), engine="aoti", runtime=rt)
    b = _batch(dataset_dir, 2)
    del b["lanes_attr"]
    with pytest.raises(ValueError, match="lanes_attr"):
        planner.plan(b, seed=0)


def test_the_cached_runtime_is_reused_and_verified(models, aoti):
    """A second load is a cache hit (no compile); a damaged package or a record of another
    artifact is one clear error naming the file."""
    _, deploy, _ = models
    eager, _, rec = aoti
    from toolchain.compile_cache import code_digest

    d = sddt_cache() / "runtime" / runtime_key(MANIFEST, deploy)
    assert f"-code{code_digest()}-" in d.name          # a package traced from other source is never loaded
    assert rec["sha256"] and (d / "runtime.pt2").stat().st_size == rec["bytes"]
    mtime = (d / "runtime.pt2").stat().st_mtime_ns
    _, rec2 = cpu_runtime(MANIFEST, deploy, eager, build=False)
    assert rec2 == rec and (d / "runtime.pt2").stat().st_mtime_ns == mtime
    other = {"manifest_sha256": "f" * 64}
    assert cpu_runtime(other, deploy, eager, build=False) == (None, None)
    data = (d / "runtime.pt2").read_bytes()
    try:
        (d / "runtime.pt2").write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
        with pytest.raises(InputError, match="does not match the SHA-256"):
            cpu_runtime(MANIFEST, deploy, eager)
    finally:
        (d / "runtime.pt2").write_bytes(data)


def test_the_compiled_host_model_prices_the_runtimes_stage_calls(models, dataset_dir, aoti, tmp_path):
    """validate's host check of the compiled runtime: measured stages beside the compiled-path
    model's prediction, with one program call per stage and one per denoising step."""
    from test_latency import COMPILED, HOST_TOML

    from toolchain.latency.profiles import load_profile
    from toolchain.validate import host_check_compiled

    _, deploy, _ = models
    _, rt, _ = aoti
    p = tmp_path / "host.toml"
    p.write_text(HOST_TOML.replace("GLUE", "0.0") + COMPILED)
    planner = Planner(deploy, NoiseSchedule(), _cfg(), engine="aoti", runtime=rt)
    h = host_check_compiled(planner, deploy, NoiseSchedule(), _cfg(), _batch(dataset_dir, 1), load_profile(p), runs=2)
    st = h["predicted"]["stages"]
    assert h["engine"] == "aoti" and set(st) == {"input", "encoder", "denoise", "selection"}
    assert [st[s]["calls"] for s in ("input", "encoder", "denoise", "selection")] == [1, 1, 15, 1]
    assert st["denoise"]["gemms"] > 0 and st["denoise"]["eager_ops"] > 0      # the per-step Python glue runs eagerly
    assert set(h["relative_error"]) == {"input", "encoder", "denoise", "selection", "total"}


def test_the_inductor_cache_is_sddts_not_torchs_tmp_default(monkeypatch, tmp_path):
    """Inductor writes its /tmp default into TORCHINDUCTOR_CACHE_DIR the first time it looks; that
    is not a user's choice (every compile went to /tmp before this was checked). A user's own wins."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    from toolchain.compile_cache import cache_dir

    monkeypatch.setenv("SDDT_CACHE", str(tmp_path / "sddt"))
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())
    assert cache_dir() == tmp_path / "sddt" / "inductor"
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine" and (tmp_path / "mine").is_dir()
