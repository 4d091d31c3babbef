"""The latency model and the gates: roofline maths on hand cases, predictions that grow with
steps, candidates and slower power modes, a profile twice as slow doubling every stage, every profile parsing with
a source for each number, gate logic (fail closed, baseline regression both ways), JUnit output."""

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from teacher.model import SDDPlanner
from toolchain.dataset.loader import DriveDataset
from toolchain.diffusion.samplers import SamplerSpec
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.errors import InputError
from toolchain.gate import evaluate_gates, junit_xml, load_gates, markdown
from toolchain.latency.model import Op, op_time, predict
from toolchain.latency.profiles import REQUIRED, list_profiles, load_profile
from toolchain.planning.planner import Planner, PlannerConfig

GPU_TOML = """name = "hand"
target = "a hand-made GPU"
power_mode = "test"
device = "gpu"
[compute]
int8_tops_dense = { value = 100.0, source = "hand" }
fp16_tflops_dense = { value = 50.0, source = "hand" }
fp32_tflops = { value = 10.0, source = "hand" }
efficiency = { value = 0.5, source = "hand" }
[memory]
bandwidth_gbps = { value = 200.0, source = "hand" }
achievable_fraction = { value = 0.5, source = "hand" }
[launch]
eager_us = { value = 5.0, source = "hand" }
cuda_graph_us = { value = 1.0, source = "hand" }
[cpu]
cores = { value = 4, source = "hand" }
clock_ghz = { value = 2.0, source = "hand" }
gflops_per_core = { value = 16.0, source = "hand" }
op_dispatch_us = { value = 2.0, source = "hand" }
"""


@pytest.fixture()
def hand(tmp_path):
    p = tmp_path / "hand.toml"
    p.write_text(GPU_TOML)
    return load_profile(p)


def test_roofline_on_hand_cases(hand):
    # compute bound: an FP16 GEMM of 1e12 FLOPs and 1 MB -> 1e12 / (50e12 x 0.5) = 40 ms (+ 5 us launch)
    gemm = Op("mm", "gemm", 1e12, 5e5, 5e5, "fp16", "denoise", "x")
    assert op_time(gemm, hand, "gpu") == pytest.approx(0.04 + 5e-6)
    assert op_time(gemm, hand, "gpu", cuda_graphs=True) == pytest.approx(0.04 + 1e-6)
    # INT8 runs at the INT8 peak: 1e12 / 50e12
    assert op_time(Op("mm", "gemm", 1e12, 5e5, 5e5, "int8", "d", "x"), hand, "gpu") == pytest.approx(0.02 + 5e-6)
    # memory bound: a reduction over 400 MB (FP32 traced) at FP16 -> 200 MB / 100 GB/s = 2 ms
    red = Op("softmax", "reduction", 1e6, 2e8, 2e8, "fp16", "d", "x")
    assert op_time(red, hand, "gpu") == pytest.approx(2e-3 + 5e-6)
    # pointwise ops fuse on the GPU; on the CPU every op pays its dispatch
    pw = Op("add", "pointwise", 1e3, 8e3, 4e3, "fp32", "d", "x")
    assert op_time(pw, hand, "gpu") == 0.0
    assert op_time(pw, hand, "cpu") == pytest.approx(2e-6 + max(1e3 / 16e9, 12e3 / 100e9))


def test_every_profile_parses_with_a_source_for_each_number():
    names = list_profiles()
    for want in ("orin-agx-64gb-maxn", "orin-agx-64gb-50w", "orin-agx-64gb-30w", "orin-agx-64gb-15w", "orin-agx-32gb",
                 "orin-nx-16gb", "orin-nano-8gb"):
        assert want in names
    for n in names:
        p = load_profile(n)
        for sec, keys in REQUIRED.items():
            for k in keys:
                assert p.sources[sec][k].strip() and math.isfinite(p.values[sec][k])
    maxn = load_profile("orin-agx-64gb-maxn")
    # dense figures: half the data sheet's sparse 170 TOPS, and the GPU's share (no DLAs)
    assert maxn.get("compute", "int8_tops_dense") == pytest.approx(85.2, rel=1e-3)
    assert maxn.get("compute", "fp16_tflops_dense") == pytest.approx(42.6, rel=1e-3)


def test_a_profile_without_sources_is_refused(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(GPU_TOML.replace('fp32_tflops = { value = 10.0, source = "hand" }', "fp32_tflops = 10.0"))
    with pytest.raises(InputError, match="fp32_tflops"):
        load_profile(p)
    with pytest.raises(InputError, match="no such hardware profile"):
        load_profile("orin-agx-128gb")


@pytest.fixture(scope="module")
def tiny(dataset_dir):
    from toolchain.dataset.loader import read_manifest
    from teacher.train import model_config_for
    from toolchain.dataset.loader import read_normalization

    manifest = read_manifest(dataset_dir)
    cfg = model_config_for(manifest, {"d_model": 16, "heads": 2, "denoiser_layers": 1})
    torch.manual_seed(0)
    model = SDDPlanner(cfg, read_normalization(dataset_dir, manifest)).eval()
    return model, DriveDataset(dataset_dir, "val").gather(torch.arange(1).numpy())


def _predict(model, batch, profile, steps=15, k=16):
    planner = Planner(model, NoiseSchedule(), PlannerConfig(num_candidates=k, sampler=SamplerSpec("ddim", steps)))
    return predict(lambda stage: planner.plan(batch, seed=0, stage=stage), [model], profile)


def _slowed(profile, k: float):
    """The same profile k times slower: every throughput divided by k, every fixed cost times k."""
    import copy
    from dataclasses import replace

    v = copy.deepcopy(profile.values)
    for sec, key in (("compute", "int8_tops_dense"), ("compute", "fp16_tflops_dense"), ("compute", "fp32_tflops"),
                     ("memory", "bandwidth_gbps"), ("cpu", "gflops_per_core"), ("cpu", "elementwise_gelems")):
        if key in v.get(sec, {}):
            v[sec][key] /= k
    for sec, key in (("launch", "eager_us"), ("launch", "cuda_graph_us"), ("cpu", "op_dispatch_us"), ("cpu", "autograd_op_us")):
        if key in v.get(sec, {}):
            v[sec][key] *= k
    return replace(profile, name=f"{profile.name}-x{k:g}", values=v)


def test_a_profile_twice_as_slow_doubles_every_stage_and_denoise_dominates(tiny):
    """Replaces a check that the total equals the sum of the stages (true by definition)."""
    model, batch = tiny
    maxn = load_profile("orin-agx-64gb-maxn")
    base = _predict(model, batch, maxn, steps=15, k=16)
    twice = _predict(model, batch, _slowed(maxn, 2.0), steps=15, k=16)
    assert set(base["stages"]) == set(twice["stages"]) == {"input", "encoder", "denoise", "selection"}
    for s in base["stages"]:
        assert base["stages"][s]["ms"] > 0
        assert twice["stages"][s]["ms"] == pytest.approx(2 * base["stages"][s]["ms"], rel=1e-3, abs=2e-4)
    assert twice["total_ms"] == pytest.approx(2 * base["total_ms"], rel=1e-4)
    # 15 denoiser passes over 16 candidates against one encoder pass: denoising is the largest stage
    # (no longer most of the call: the safety-first selection checks 7 x 16 candidates against the
    # predicted agents and the lanes, and for this tiny model that is the next largest stage)
    st = base["stages"]
    assert max(st, key=lambda k: st[k]["ms"]) == "denoise" and st["denoise"]["ms"] > 0.4 * base["total_ms"]
    assert st["denoise"]["ms"] > 5 * st["encoder"]["ms"]


def test_predictions_grow_with_steps_candidates_and_slower_modes(tiny):
    model, batch = tiny
    maxn, slow = load_profile("orin-agx-64gb-maxn"), load_profile("orin-agx-64gb-15w")
    base = _predict(model, batch, maxn, steps=5, k=4)
    assert set(base["stages"]) == {"input", "encoder", "denoise", "selection"}
    more_steps = _predict(model, batch, maxn, steps=10, k=4)
    more_k = _predict(model, batch, maxn, steps=5, k=16)
    assert more_steps["stages"]["denoise"]["ms"] > base["stages"]["denoise"]["ms"] * 1.5
    assert more_k["stages"]["denoise"]["ms"] > base["stages"]["denoise"]["ms"]
    slower = _predict(model, batch, slow, steps=5, k=4)
    for s in ("input", "encoder", "denoise", "selection"):
        assert slower["stages"][s]["ms"] > base["stages"][s]["ms"]


REPORT = {"kind": "sdd-validate-report", "latency": {"target": {"total_ms": 50.0, "stages": {"denoise": {"ms": 30.0}}}},
          "fidelity": {"ade": 0.5, "nan": float("nan"), "ok": True}}


def _gates(tmp_path, text):
    p = tmp_path / "g.toml"
    p.write_text(text)
    return load_gates(p)


def test_gate_logic_fails_closed(tmp_path):
    g = _gates(tmp_path, """
[[gate]]
name = "total"
metric = "latency.target.total_ms"
max = 93.0
[[gate]]
name = "denoise"
metric = "latency.target.stages.denoise.ms"
max = 20.0
[[gate]]
name = "missing"
metric = "latency.target.stages.encoder.ms"
max = 14.0
[[gate]]
name = "nan"
metric = "fidelity.nan"
max = 1.0
[[gate]]
name = "ade floor"
metric = "fidelity.ade"
min = 0.1
[[gate]]
name = "style"
metric = "fidelity.ok"
equals = true
""")
    res = {r["name"]: r for r in evaluate_gates(REPORT, g)}
    assert res["total"]["passed"] and res["total"]["margin"] == pytest.approx(43.0)
    assert not res["denoise"]["passed"] and res["denoise"]["margin"] == pytest.approx(-10.0)
    assert not res["missing"]["passed"] and not res["nan"]["passed"]          # fail closed
    assert res["ade floor"]["passed"] and res["style"]["passed"]
    with pytest.raises(InputError):
        _gates(tmp_path, '[[gate]]\nname = "x"\nmetric = "a"\nmax = 1\nmin = 0\n')


def test_baseline_regression_both_directions(tmp_path):
    g = _gates(tmp_path, """
[[regression]]
metric = "latency.target.total_ms"
better = "lower"
tolerance = 0.1
[[regression]]
metric = "fidelity.ade"
better = "higher"
tolerance = 0.0
absolute = 0.05
""")
    base = {"latency": {"target": {"total_ms": 50.0}}, "fidelity": {"ade": 0.5}}
    same = evaluate_gates(REPORT, g, base)
    assert all(r["passed"] for r in same)
    worse = {"kind": "x", "latency": {"target": {"total_ms": 56.0}}, "fidelity": {"ade": 0.44}}
    res = {r["metric"]: r for r in evaluate_gates(worse, g, base)}
    assert not res["latency.target.total_ms"]["passed"] and not res["fidelity.ade"]["passed"]
    better = {"latency": {"target": {"total_ms": 40.0}}, "fidelity": {"ade": 0.9}}
    assert all(r["passed"] for r in evaluate_gates(better, g, base))
    assert not all(r["passed"] for r in evaluate_gates(REPORT, g, {"latency": {}}))   # missing in the baseline


def test_junit_parses_as_junit(tmp_path):
    g = _gates(tmp_path, '[[gate]]\nname = "a<b"\nmetric = "latency.target.total_ms"\nmax = 10\n'
                         '[[gate]]\nname = "ok"\nmetric = "latency.target.total_ms"\nmax = 100\n')
    res = evaluate_gates(REPORT, g)
    root = ET.fromstring(junit_xml(res))
    assert root.tag == "testsuites" and root.attrib["failures"] == "1"
    cases = root.findall("./testsuite/testcase")
    assert [c.attrib["name"] for c in cases] == ["a<b", "ok"]
    assert cases[0].find("failure") is not None and cases[1].find("failure") is None
    assert "FAIL" in markdown(res)


def test_the_default_gates_file_parses():
    g = load_gates()
    names = {x["name"] for x in g["gate"]}
    assert {"latency.total", "latency.denoise", "fidelity.one_shot_pdms_delta", "fidelity.closed_loop_pdms_delta",
            "fidelity.collision_rate_delta", "fidelity.ade_to_student", "fidelity.style_ordering", "artifact.weights_bytes"} <= names
    assert any(x["metric"] == "latency.target.total_ms" and x["max"] == 93.0 for x in g["gate"])
    # the release bounds, not loosened to what today's model reaches: one-shot -0.5 / +1 point in every
    # profile; the closed loop -3 / +3 in the default profile (what its budget can resolve), -1 / +1 in release
    for profile, closed in (("default", (-3.0, 3.0)), ("release", (-1.0, 1.0))):
        bound = {x["name"]: x.get("min", x.get("max")) for x in load_gates(profile)["gate"]}
        assert bound["fidelity.one_shot_pdms_delta"] == -0.5 and bound["fidelity.one_shot_collision_rate_delta"] == 1.0
        assert (bound["fidelity.closed_loop_pdms_delta"], bound["fidelity.collision_rate_delta"]) == closed
        assert bound["fidelity.ade_to_student"] == 0.1 and bound["latency.host_compiled_p50"] == 30.0
        assert load_gates(profile)["sequential"].alpha == 0.05


HOST_TOML = GPU_TOML.replace('device = "gpu"', 'device = "cpu"').replace(
    'op_dispatch_us = { value = 2.0, source = "hand" }',
    'op_dispatch_us = { value = 2.0, source = "hand" }\nview_us = { value = 1.0, source = "hand" }\n'
    'glue_us = { value = GLUE, source = "hand" }\nglue_autograd_us = { value = 3.0, source = "hand" }')


def _host(tmp_path, glue):
    p = tmp_path / f"host{glue}.toml"
    p.write_text(HOST_TOML.replace("GLUE", str(glue)))
    return load_profile(p)


def test_kept_inputs_keep_their_layout():
    from toolchain.latency.model import _copy

    base = torch.arange(6.0).view(2, 3)
    for x in (base.t(), base[:, 1:], base[:1].expand(4, 3)):
        y = _copy(x)
        assert y.stride() == x.stride() and y.storage_offset() == x.storage_offset() and torch.equal(y, x)
        assert y.untyped_storage().data_ptr() != x.untyped_storage().data_ptr()


def test_replay_prices_every_op_and_applies_the_glue_per_op(tiny, tmp_path):
    from toolchain.latency.model import tracing
    from toolchain.latency.replay import measure_ops, price_replay

    model, batch = tiny
    planner = Planner(model, NoiseSchedule(), PlannerConfig(num_candidates=4, sampler=SamplerSpec("ddim", 3)))
    with torch.no_grad(), tracing([model], keep_inputs=True) as (trace, stage):
        planner.plan(batch, seed=0, stage=stage)
    table = measure_ops(trace, budget_s=0.0, max_reps=5)
    assert len(table) == len(trace.samples) and all(0 <= o.sig < len(table) for o in trace.ops)
    assert all(t is not None and t > 0 for t in table)           # every signature replays on its kept inputs
    a, b = price_replay(trace, _host(tmp_path, 0.0), table), price_replay(trace, _host(tmp_path, 2.0), table)
    assert set(a["stages"]) == {"input", "encoder", "denoise", "selection"}
    # each op lands in its own stage: with every replayed op at exactly 1 ms (views at the profile's
    # 1 us, glue 0 and 3 us under autograd), a stage costs its op counts (was: total == sum of
    # stages, true by definition)
    ones = price_replay(trace, _host(tmp_path, 0.0), [1e-3] * len(table))
    for name, st in ones["stages"].items():
        ops = [o for o in trace.ops if o.stage == name]
        n_view = sum(o.kind == "view" for o in ops)
        n_grad = sum(o.kind != "view" and o.autograd for o in ops)
        assert st["ms"] == pytest.approx((len(ops) - n_view) * 1.0 + n_view * 1e-3 + n_grad * 3e-3, abs=1e-3)
    assert ones["stages"]["denoise"]["ms"] > ones["stages"]["encoder"]["ms"]      # 3 denoiser passes vs one encoder
    plain = sum(1 for o in trace.ops if o.kind != "view" and not o.autograd)
    assert b["total_ms"] - a["total_ms"] == pytest.approx(plain * 2.0e-3, rel=1e-3)
    views = sum(1 for o in trace.ops if o.kind == "view")
    assert views > 0 and a["stages"]["denoise"]["replayed"] == a["stages"]["denoise"]["ops"]
    # the guidance's gradient is closed-form: no op of the planning call runs under autograd
    assert not any(o.autograd for o in trace.ops)
    with pytest.raises(ValueError):
        price_replay(trace, load_profile("orin-agx-64gb-maxn"), table)


def test_only_the_glue_may_be_negative(tmp_path):
    assert _host(tmp_path, -1.5).values["cpu"]["glue_us"] == -1.5
    p = tmp_path / "neg.toml"
    p.write_text(HOST_TOML.replace("GLUE", "0.0").replace("view_us = { value = 1.0", "view_us = { value = -1.0"))
    with pytest.raises(InputError, match="non-negative"):
        load_profile(p)


# ---- where profiles live: shipped read-only, the host calibration outside the package ----------------
FAKE_MEASUREMENT = {"int8_tops": 0.05, "fp16_tflops": 0.01, "fp32_tflops": 0.02, "bandwidth_gbps": 20.0, "dram_gbps": 8.0,
                    "dispatch_us": 4.0, "autograd_op_us": 9.0, "elementwise_gelems": 1.0, "view_us": 1.0, "glue_us": 2.0,
                    "glue_autograd_us": 3.0, "threads": 1, "cpu": "fake", "cores": 2, "torch": "x", "shape": [2, 2, 2]}


def _snapshot(d):
    from pathlib import Path

    d = Path(str(d))
    return {p: p.stat().st_mtime_ns for p in d.rglob("*")}


@pytest.fixture()
def fake_calibration(monkeypatch, tmp_path):
    """The user's cache in tmp_path, and a calibration that returns FAKE_MEASUREMENT (counted)."""
    from toolchain.latency import host

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    calls = []

    def fake(quiet=True, **kw):
        calls.append(1)
        return dict(FAKE_MEASUREMENT, glue_us=FAKE_MEASUREMENT["glue_us"] + len(calls))   # each measurement differs

    monkeypatch.setattr(host, "calibrate_host", fake)
    return calls


def test_profile_calibrate_writes_the_user_cache_never_the_package(tmp_path, fake_calibration, capsys):
    """`sddt profile calibrate` wrote profiles/host.toml beside the code; now the user's cache."""
    import json

    from toolchain import cli
    from toolchain.latency.profiles import host_profile_path, shipped_profile_dir

    before = _snapshot(shipped_profile_dir())
    cache = tmp_path / "cache" / "sddt" / "host.toml"
    assert host_profile_path() == cache
    with pytest.raises(InputError, match="calibrate") as e:       # not calibrated yet: the hint, the cache's path
        load_profile("host")
    assert str(cache) in e.value.line()
    assert cli.main(["profile", "calibrate", "--quiet"]) == 0 and cache.is_file()
    assert load_profile("host").path == str(cache) and load_profile("host").device == "cpu"
    assert _snapshot(shipped_profile_dir()) == before and "host" not in list_profiles()
    capsys.readouterr()
    assert cli.main(["profile", "list", "--json"]) == 0
    assert [p["name"] for p in json.loads(capsys.readouterr().out)["profiles"]][-1] == "host"
    assert cli.main(["profile", "calibrate", "--out", str(tmp_path / "mine.toml"), "--quiet"]) == 0
    assert load_profile(tmp_path / "mine.toml").values["cpu"]["glue_us"] == 4.0
    assert cli.main(["profile", "calibrate", "--out", str(tmp_path), "--quiet"]) == 2    # a directory: bad input
    # XDG_CACHE_HOME unset or relative (the spec says ignore it): ~/.cache
    os_env = pytest.MonkeyPatch()
    try:
        os_env.setenv("XDG_CACHE_HOME", "rel")
        os_env.setenv("HOME", str(tmp_path / "home"))
        assert host_profile_path() == tmp_path / "home" / ".cache" / "sddt" / "host.toml"
    finally:
        os_env.undo()


def test_validate_host_profile_given_or_calibrated_into_out(tmp_path, fake_calibration):
    from toolchain.latency.host import validate_host_profile

    given = _host(tmp_path, 1.0)
    assert validate_host_profile(given.path, tmp_path / "v1").path == given.path and not (tmp_path / "v1").exists()
    prof = validate_host_profile(None, tmp_path / "v2")                     # calibrated afresh beside the report
    assert prof.path == str(tmp_path / "v2" / "host.toml") and len(fake_calibration) == 1
    with pytest.raises(InputError, match="not a host"):                      # a target board is not a host profile
        validate_host_profile("orin-nx-16gb", tmp_path / "v3")
    with pytest.raises(InputError, match="no such hardware profile"):
        validate_host_profile(tmp_path / "missing.toml", tmp_path / "v3")
    (tmp_path / "cache" / "sddt").mkdir(parents=True)
    (tmp_path / "cache" / "sddt" / "host.toml").write_text(HOST_TOML.replace("GLUE", "0.5"))
    assert validate_host_profile("host", tmp_path / "v3").values["cpu"]["glue_us"] == 0.5     # the user's calibration


def test_pipeline_validate_key_hashes_the_host_calibration_in_the_run_dir(tmp_path, fake_calibration):
    """The host calibration is written under the run directory (not into the package) and its
    content is part of the validate stage's key: a recalibration reruns validate, an unchanged one
    does not."""
    from dataclasses import replace

    from toolchain.latency.profiles import shipped_profile_dir
    from toolchain.pipeline.config import STAGES, load_pipeline_config
    from toolchain.pipeline.run import Pipeline

    before = _snapshot(shipped_profile_dir())
    run = tmp_path / "run"
    cfg = load_pipeline_config("smoke")
    digests = {n: "0" * 64 for n in STAGES}
    k1 = Pipeline(cfg, run).key("validate", digests)
    host = run / "host" / "host.toml"
    assert host.is_file() and len(fake_calibration) == 1
    assert Pipeline(cfg, run).key("validate", digests) == k1 and len(fake_calibration) == 1   # kept, not remeasured
    host.write_text(HOST_TOML.replace("GLUE", "7.0"))                       # recalibrated: another key
    k2 = Pipeline(cfg, run).key("validate", digests)
    assert k2 != k1 and Pipeline(cfg, run).key("validate", digests) == k2
    # [validate] host_profile names a file: its content is hashed the same way
    mine = _host(tmp_path, 1.0)
    cfg2 = replace(cfg, validate=replace(cfg.validate, host_profile=mine.path))
    k3 = Pipeline(cfg2, tmp_path / "run2").key("validate", digests)
    assert not (tmp_path / "run2" / "host").exists() and len(fake_calibration) == 1
    (tmp_path / f"host{1.0}.toml").write_text(HOST_TOML.replace("GLUE", "1.25"))
    assert Pipeline(cfg2, tmp_path / "run2").key("validate", digests) != k3
    with pytest.raises(InputError, match="not a host"):
        Pipeline(replace(cfg, validate=replace(cfg.validate, host_profile="orin-nx-16gb")), tmp_path / "r3").key("validate", digests)
    assert _snapshot(shipped_profile_dir()) == before


# ---- the compiled path's host model -------------------------------------------------------------------
COMPILED = "\n[compiled]\n" + "\n".join(f'{k} = {{ value = {v}, source = "hand" }}' for k, v in
                                        (("call_us", 10.0), ("leaf_us", 1.0), ("kernel_us", 2.0), ("gemm_us", -1.0), ("fusion", 0.5)))


def test_compiled_kernels_are_matrix_products_and_the_fused_runs_between_them(tmp_path):
    """An oracle: a program of mm, three pointwise ops, a view, mm, a reduction is two extern
    matrix products and two fused kernels; views cost nothing; ops outside the program are eager."""
    from toolchain.latency.compiled import kernels, price_compiled
    from toolchain.latency.model import tracing

    def prog(x, w):
        y = torch.relu(x @ w) * 2.0 + 1.0          # mm | relu, mul, add
        u = y.t().contiguous().t() @ w             # view, copy (fused), view | mm
        return u.sum(-1)                           # sum

    x, w = torch.randn(8, 4), torch.randn(4, 4)
    with torch.no_grad(), tracing([]) as (trace, stage):
        with stage("denoise"):
            f = trace.programs({"step": prog})["step"]
            f(x, w)
            f(x, w)
            (x + 1).exp()                          # eager glue between calls: two ops outside any program
    calls = kernels(trace)
    assert set(calls) == {"step#0", "step#1", ""}
    c = calls["step#0"]
    assert [op.name for op in c["gemms"]] == ["mm", "mm"]
    assert [[op.name for op in k] for k in c["fused"]] == [["relu", "mul", "add", "clone"], ["sum"]]
    assert c["views"] == 2 and [op.name for op in calls[""]["ops"]] == ["add", "exp"]
    assert trace.scope.leaves["step#0"] == 3                       # x, w in; u out
    # priced, every op replayed at 5 us, the floor 1 us: per call 10 + 1 x 3 tensors + 2 x 2 kernels
    # + 0.5 x 5 fused ops x (5 - 1) us of eager compute + 2 products x (5 - 1) us
    p = tmp_path / "host.toml"
    p.write_text(HOST_TOML.replace("GLUE", "0.0") + COMPILED)
    table = [5e-6] * 64
    for op in trace.ops:
        op.sig = 0
    r = price_compiled(trace, load_profile(p), table, floor_s=1e-6)
    per_call = 10 + 3 + 2 * 2 + 0.5 * 5 * 4 + 2 * (5 - 1)
    eager = 2 * (5 + 0.0)                                           # two eager ops at their replay (glue 0)
    assert r["stages"]["denoise"]["ms"] == pytest.approx((2 * per_call + eager) * 1e-3, abs=6e-5)   # ms to 4 decimals
    assert r["stages"]["denoise"]["calls"] == 2 and r["stages"]["denoise"]["eager_ops"] == 2
    with pytest.raises(ValueError, match="compiled"):
        price_compiled(trace, _host(tmp_path, 0.0), table)          # a host profile calibrated without [compiled]


def test_compiled_constants_fit_recovers_known_constants_and_keeps_them_non_negative():
    from toolchain.latency.compiled import _nonneg_lstsq

    rng = np.random.default_rng(0)
    X = np.column_stack([np.ones(12), rng.integers(1, 30, 12), rng.integers(1, 40, 12), rng.uniform(1, 500, 12), rng.integers(0, 20, 12)])
    truth = np.array([12.0, 0.8, 1.5, 0.3, -0.7])
    assert np.allclose(_nonneg_lstsq(X, X @ truth, free=[4]), truth)
    y = X @ np.array([12.0, -0.5, 1.5, 0.3, -0.7])                 # a negative leaf cost is not physical: clamped to 0
    sol = _nonneg_lstsq(X, y, free=[4])
    assert sol[1] == 0.0 and (sol[:4] >= 0).all()


def test_compiled_calibration_builds_times_and_fits_held_out_workloads():
    """The real thing on two of the held-out workloads (a fixed-cost call, a matrix chain): AOTI
    packages built into the cache once, timed, the constants fitted finite and non-negative, and a
    second calibration reuses the package."""
    from toolchain.latency.compiled import CONSTANTS, _workload_package, calibrate_compiled
    from toolchain.latency.host import host_threads

    names = ("call1", "small_chain")
    with host_threads():
        c = calibrate_compiled(rounds=2, names=names)
    assert set(c["workloads"]) == set(names) and all(w["measured_us"] > 0 for w in c["workloads"].values())
    assert all(np.isfinite(c[k]) for k in CONSTANTS) and all(c[k] >= 0 for k in CONSTANTS if k != "gemm_us")
    pkg = _workload_package(names=names)
    stamp = pkg.stat().st_mtime_ns
    assert _workload_package(names=names) == pkg and pkg.stat().st_mtime_ns == stamp      # cached: not rebuilt
