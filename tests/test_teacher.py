"""The SDD Planner network: shapes, masking, kappa, the Kronecker identity, attention variants,
explicit projections, training (loss decreases, resume bit for bit), checkpoints."""

import copy
import json
import shutil

import pytest
import torch
from torch import nn

from teacher.config import ModelConfig
from teacher.encoder import SpatioTemporalFusion
from teacher.model import SDDPlanner
from teacher.train import PRESETS, load_model, load_preset, model_config_for, train
from toolchain.checkpoint import load_tensors
from toolchain.dataset.loader import DriveDataset, read_manifest, read_normalization
from toolchain.errors import InputError

TINY = dict(d_model=32, heads=2, st_layers=1, agent_layers=1, fusion_layers=1, denoiser_layers=1)


@pytest.fixture(scope="module")
def batch(dataset_dir):
    return next(DriveDataset(dataset_dir, "train").batches(6, shuffle=False))


@pytest.fixture(scope="module")
def model(dataset_dir):
    torch.manual_seed(0)
    cfg = model_config_for(read_manifest(dataset_dir), TINY)
    return SDDPlanner(cfg, read_normalization(dataset_dir)).eval()


def test_normalizer_refuses_missing_or_bad_statistics(dataset_dir):
    """A model without statistics used to become the identity normaliser silently."""
    cfg = model_config_for(read_manifest(dataset_dir), TINY)
    norm = read_normalization(dataset_dir)
    with pytest.raises(ValueError, match="missing"):
        SDDPlanner(cfg, None)
    bad = json.loads(json.dumps(norm))
    bad["lanes"]["std"][0] = 0.0
    with pytest.raises(ValueError, match="positive std"):
        SDDPlanner(cfg, bad)
    del bad["ego_future_pca"]
    bad["lanes"]["std"][0] = 1.0
    with pytest.raises(ValueError, match="ego_future_pca"):
        SDDPlanner(cfg, bad)


def test_shapes(model, batch):
    cond = model.encode(batch)
    B = batch["style"].shape[0]
    cfg = model.cfg
    L = cfg.max_agents + 1 + cfg.max_lanes + cfg.max_lights + 2 + int(cfg.route_token)
    assert cond["z"].shape == (B, L, cfg.d_model) and cond["z_valid"].shape == (B, L)
    x = torch.randn(B, cfg.future, 2)
    eps = model.eps(x, torch.full((B,), 500), model.prepare(cond, 1))
    assert eps.shape == (B, cfg.future, 2) and torch.isfinite(eps).all()


def test_prepared_step_equals_per_row_forward(model, batch):
    """The planning form (one prepare per call; K candidates sharing one z_style; one timestep for
    all rows, modulation once per scene) equals the per-row form on K-fold copies of every input."""
    K, B = 3, batch["style"].shape[0]
    model = copy.deepcopy(model)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():          # adaLN-zero starts with eps = 0: give every weight a value
            p.add_(torch.randn(p.shape, generator=g) * 0.2)
        cond = model.encode(batch)
        x = torch.randn(B * K, model.cfg.future, 2, generator=torch.Generator().manual_seed(1))
        rep = {k: v.repeat_interleave(K, 0) for k, v in cond.items()}
        ref = model.eps(x, torch.full((B * K,), 420), model.prepare(rep, 1))
        per_row = model.eps(x, torch.full((B * K,), 420), model.prepare(cond, K))
        shared = model.eps(x, torch.tensor([420]), model.prepare(cond, K))
        t_rows = torch.arange(B * K) * 37 % 1000                      # different timesteps per row
        mixed_ref = model.eps(x, t_rows, model.prepare(rep, 1))
        mixed = model.eps(x, t_rows, model.prepare(cond, K))
    # The two forms sum in different orders (batched vs per-row matmul kernels, which differ between
    # CPUs: CI's machine gave 1.02e-5 where this one gives < 1e-5); a wrong broadcast or a row paired
    # with another row's conditioning differs by O(0.1). 1e-4 on outputs of O(1) separates the two.
    tol = {"rtol": 1e-4, "atol": 1e-4}
    torch.testing.assert_close(per_row, ref, **tol)
    torch.testing.assert_close(shared, ref, **tol)
    torch.testing.assert_close(mixed, mixed_ref, **tol)
    assert not torch.allclose(mixed, ref)


def test_invalid_agent_changes_nothing(model, batch):
    b = {k: v.clone() for k, v in batch.items()}
    # make agent 0 of every sample invalid, then scramble its features
    b["agents_valid"][:, 0] = False
    x = torch.randn(b["style"].shape[0], model.cfg.future, 2)
    t = torch.full((x.shape[0],), 300)
    with torch.no_grad():
        ref_cond = model.encode(b)
        ref = model.eps(x, t, model.prepare(ref_cond, 1))
        b2 = {k: v.clone() for k, v in b.items()}
        b2["agents"][:, 0] = torch.randn_like(b2["agents"][:, 0]) * 50
        b2["agents_mask"][:, 0] = True
        b2["agents_class"][:, 0] = 1
        cond = model.encode(b2)
        out = model.eps(x, t, model.prepare(cond, 1))
    keep = ref_cond["z_valid"].clone()
    keep[:, 1] = False   # the invalid agent's own token
    torch.testing.assert_close(cond["z"][keep], ref_cond["z"][keep], rtol=0, atol=1e-5)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)


def test_kappa_to_rho_is_one_inverse_used_by_the_cli(model):
    from teacher.encoder import KAPPA_MIN, rho_for_kappa
    from toolchain.cli.planning import _override_attention

    layer = model.encoder.agent_attn[0]
    before = layer.rho.detach().clone()
    try:
        for k in (2e-4, 0.1, 0.5, 0.999, 1.0):
            _override_attention(model, k, None)
            assert float(layer.rho.detach()) == pytest.approx(rho_for_kappa(k))
            assert float(layer.kappa.detach()) == pytest.approx(k, rel=1e-5, abs=1e-8)
        for bad in (0.0, KAPPA_MIN / 2, KAPPA_MIN, 1.5):   # below KAPPA_MIN the inverse used to hit a math domain error
            with pytest.raises(ValueError):
                rho_for_kappa(bad)
            with pytest.raises(InputError, match="kappa"):
                _override_attention(model, bad, None)
    finally:
        with torch.no_grad():
            for lay in model.encoder.agent_attn:
                lay.rho.copy_(before)


def test_kappa_constrained(model):
    layer = model.encoder.agent_attn[0]
    assert abs(float(layer.kappa.detach()) - 0.1) < 1e-6            # initialised at 0.1 (section IV-B)
    opt = torch.optim.SGD([layer.rho], lr=1e4)
    for sign in (1.0, -1.0):
        layer.rho.grad = torch.tensor(sign * 10.0)
        opt.step()
        assert 0 < float(layer.kappa.detach()) <= 1
    with torch.no_grad():
        layer.rho.copy_(torch.logit(torch.tensor((0.1 - 1e-4) / (1 - 1e-4))))   # restore 0.1


def test_kronecker_fusion_equals_materialized_product():
    torch.manual_seed(1)
    cfg = ModelConfig(d_model=8, heads=2, history=4, time_stride=1, max_agents=3)
    blk = SpatioTemporalFusion(cfg)
    B, A, T, D = 2, 4, 5, 8
    x = torch.randn(B, A, T, D)
    mask = torch.rand(B, A, T) > 0.3
    mask[:, 0] = True
    valid = torch.tensor([[True, True, False, True], [True, True, True, True]])
    mask &= valid[..., None]
    pos = torch.randn(B, A, 2) * 10
    h = blk.norm(x)
    a_t, a_s = blk.attention(h, mask, valid, pos)
    v = blk.v_proj(h).view(B, A, T, 2, 4).permute(0, 3, 1, 2, 4)       # (B, H, A, T, dh)
    ref = torch.zeros(B, 2, A, T, 4)
    for b in range(B):
        for hh in range(2):
            K = torch.kron(a_s[b, hh], a_t[b, hh])                       # the (A T) x (A T) fused matrix
            w = K * mask[b].reshape(-1).float()[None, :]                 # observed (m, j) only
            w = w / w.sum(1, keepdim=True).clamp(min=1e-6)
            ref[b, hh] = (w @ v[b, hh].reshape(A * T, 4)).reshape(A, T, 4)
    expect = x + blk.out_proj(ref.permute(0, 2, 3, 1, 4).reshape(B, A, T, D)) * mask[..., None].float()
    torch.testing.assert_close(blk(x, mask, valid, pos), expect, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(a_t.sum(-1), torch.ones_like(a_t.sum(-1)))              # proper weightings
    torch.testing.assert_close(a_s.sum(-1), torch.ones_like(a_s.sum(-1)))


@pytest.mark.parametrize("variant", ["uniform", "static", "learnable"])
def test_attention_variants(dataset_dir, batch, variant):
    cfg = model_config_for(read_manifest(dataset_dir), dict(TINY, attention=variant))
    m = SDDPlanner(cfg, read_normalization(dataset_dir))
    out = m(torch.randn(batch["style"].shape[0], cfg.future, 2), torch.full((batch["style"].shape[0],), 10), batch)
    assert torch.isfinite(out).all()
    learnable = any(n.endswith("rho") for n, _ in m.named_parameters())
    assert learnable == (variant == "learnable")


def test_every_matmul_is_visible(model):
    assert not any(isinstance(m, nn.MultiheadAttention | nn.TransformerEncoderLayer) for m in model.modules())
    assert sum(isinstance(m, nn.Linear) for m in model.modules()) > 20


def test_presets_parse():
    for name in PRESETS:
        m, t = load_preset(name)
        ModelConfig(**m)
        assert t.steps > 0
    _, paper = load_preset("paper")
    assert load_preset("paper")[0]["d_model"] == 128 and load_preset("paper")[0]["heads"] == 8 and paper.batch_size == 32


def test_bad_config_files(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[model]\nd_model = 30\nheads = 4\n[train]\nsteps = 3\n")
    m, t = load_preset(path=p)
    with pytest.raises(ValueError):
        ModelConfig(**m)                                               # 30 not divisible by 4
    p.write_text("[train]\nstepz = 3\n")
    with pytest.raises(InputError, match="unknown keys"):
        load_preset(path=p)
    p.write_text("[trian]\n")
    with pytest.raises(InputError, match="unknown sections"):
        load_preset(path=p)


def test_smoke_training_lowers_the_loss(smoke_run):
    out, summary, _ = smoke_run
    meta = json.loads((out / "model" / "checkpoint.json").read_text())
    losses = [h["loss"] for h in meta["history"] if "loss" in h]
    assert len(losses) >= 4 and losses[-1] < 0.6 * losses[0]
    assert summary["steps"] == 30 and (out / "checkpoints" / "latest.json").exists()


def test_resume_is_bit_for_bit(dataset_dir, smoke_run, tmp_path):
    out, _, (m, t) = smoke_run
    run2 = tmp_path / "run2"
    shutil.copytree(out, run2)
    ck = run2 / "checkpoints"
    shutil.rmtree(ck / "step-0000030")
    shutil.rmtree(run2 / "model")
    (ck / "latest.json").write_text(json.dumps({"checkpoint": "step-0000015", "step": 15}))
    s = train(dataset_dir, run2, m, t, resume=True, quiet=True)
    assert s["resumed_from"] == 15
    a, b = load_tensors(out / "model", "model"), load_tensors(run2 / "model", "model")
    assert all(torch.equal(a[k], b[k]) for k in a)
    # killed after the final checkpoint but before OUT/model: the resumed run writes the model, trains nothing
    shutil.rmtree(run2 / "model")
    s = train(dataset_dir, run2, m, t, resume=True, quiet=True)
    assert s["resumed_from"] == 30
    b = load_tensors(run2 / "model", "model")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_checkpoint_refuses_tampering_and_mismatch(smoke_run, tmp_path):
    out, _, _ = smoke_run
    model, meta = load_model(out / "model")
    assert meta["kind"] == "sdd-teacher" and not model.training
    bad = tmp_path / "bad"
    shutil.copytree(out / "model", bad)
    raw = bytearray((bad / "model.safetensors").read_bytes())
    raw[-3] ^= 0xFF
    (bad / "model.safetensors").write_bytes(bytes(raw))
    with pytest.raises(InputError, match="SHA-256"):
        load_model(bad)
    shutil.copytree(out / "model", tmp_path / "shape")
    meta = json.loads((tmp_path / "shape" / "checkpoint.json").read_text())
    meta["model_config"]["d_model"] = 64
    meta["model_config"]["heads"] = 4
    (tmp_path / "shape" / "checkpoint.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="shape|do not fit"):
        load_model(tmp_path / "shape")
    with pytest.raises(InputError, match="not a checkpoint"):
        load_model(tmp_path)
