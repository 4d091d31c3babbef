"""The latency model and the gates: roofline maths on hand cases, predictions that grow with
steps, candidates and slower power modes, stages summing to the total, every profile parsing with
a source for each number, gate logic (fail closed, baseline regression both ways), JUnit output."""

import math
import xml.etree.ElementTree as ET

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


def test_predictions_grow_with_steps_candidates_and_slower_modes_and_stages_sum(tiny):
    model, batch = tiny
    maxn, slow = load_profile("orin-agx-64gb-maxn"), load_profile("orin-agx-64gb-15w")
    base = _predict(model, batch, maxn, steps=5, k=4)
    assert set(base["stages"]) == {"input", "encoder", "denoise", "selection"}
    assert base["total_ms"] == pytest.approx(sum(s["ms"] for s in base["stages"].values()), abs=1e-3)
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
    assert {"latency.total", "latency.denoise", "fidelity.ade_to_teacher", "fidelity.style_ordering", "artifact.weights_bytes"} <= names
    assert any(x["metric"] == "latency.target.total_ms" and x["max"] == 93.0 for x in g["gate"])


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
    assert a["total_ms"] == pytest.approx(sum(s["ms"] for s in a["stages"].values()), abs=1e-3)
    plain = sum(1 for o in trace.ops if o.kind != "view" and not o.autograd)
    assert b["total_ms"] - a["total_ms"] == pytest.approx(plain * 2.0e-3, rel=1e-3)
    views = sum(1 for o in trace.ops if o.kind == "view")
    assert views > 0 and a["stages"]["denoise"]["replayed"] == a["stages"]["denoise"]["ops"]
    # the guidance's gradient runs under autograd: its ops carry the flag and the autograd glue
    assert any(o.autograd for o in trace.ops if o.stage == "denoise")
    with pytest.raises(ValueError):
        price_replay(trace, load_profile("orin-agx-64gb-maxn"), table)


def test_only_the_glue_may_be_negative(tmp_path):
    assert _host(tmp_path, -1.5).values["cpu"]["glue_us"] == -1.5
    p = tmp_path / "neg.toml"
    p.write_text(HOST_TOML.replace("GLUE", "0.0").replace("view_us = { value = 1.0", "view_us = { value = -1.0"))
    with pytest.raises(InputError, match="non-negative"):
        load_profile(p)
