"""Distillation: the student loads the teacher's compatible weights; each loss term is zero when
student and teacher agree and positive otherwise; the timestep sampler's weighting is as
configured; a smoke distillation lowers the student-teacher epsilon error; cached teacher targets
are reused; the CLI end to end."""

import copy
import json

import numpy as np
import pytest
import torch

from student.config import DistillConfig, load_distill_preset, student_config
from student.distill import (BlockTap, Projections, TimestepSampler, denoise, distill, distill_losses, trajectory_loss)
from student.init import init_from_teacher, layer_map
from teacher.model import SDDPlanner
from teacher.train import load_model
from toolchain.dataset.loader import DriveDataset
from toolchain.diffusion.samplers import DDIMSampler, ddim_timesteps
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.errors import InputError
from toolchain.safetensors_io import load as safetensors_load


@pytest.fixture(scope="module")
def teacher(smoke_run):
    out, _, _ = smoke_run
    model, meta = load_model(out / "model")
    return model, meta, out / "model"


def test_layer_map():
    assert layer_map(2, 3) == [1, 2] and layer_map(1, 3) == [2] and layer_map(3, 3) == [0, 1, 2] and layer_map(4, 2) == [0, 0, 1, 1]


def test_student_loads_the_teachers_compatible_weights(teacher):
    t, meta, _ = teacher
    # same width, fewer blocks: everything is copied, the blocks by depth
    deep = SDDPlanner(student_config(t.cfg, {"denoiser_layers": 3, "fusion_layers": 2}), meta["normalization"])
    s = SDDPlanner(student_config(t.cfg, {"denoiser_layers": 1, "fusion_layers": 1}), meta["normalization"])
    rep = init_from_teacher(s, deep)
    assert rep["fresh"] == [] and rep["selected"] == 0
    assert rep["layer_maps"]["denoiser.blocks"] == [2] and rep["layer_maps"]["encoder.fusion"] == [1]
    assert torch.equal(s.denoiser.blocks[0].ada.weight, deep.denoiser.blocks[2].ada.weight)
    assert torch.equal(s.encoder.fusion[0].attn.q_proj.weight, deep.encoder.fusion[1].attn.q_proj.weight)
    # half the width: structured selection, chunk by chunk
    cfg = student_config(t.cfg, {"d_model": t.cfg.d_model // 2, "heads": max(1, t.cfg.heads // 2)})
    s = SDDPlanner(cfg, meta["normalization"])
    rep = init_from_teacher(s, t)
    assert rep["selected"] > 0 and rep["parameters_from_teacher"] > 0.9 * (rep["parameters_from_teacher"] + rep["parameters_fresh"])
    ds, dt = s.cfg.d_model, t.cfg.d_model
    wt, ws = t.denoiser.blocks[0].ada.weight, s.denoiser.blocks[0].ada.weight          # (9 D, D): nine chunks
    for c in range(9):
        assert torch.equal(ws[c * ds:(c + 1) * ds], wt[c * dt:c * dt + ds, :ds])
    pt, ps = t.encoder.pool.weight, s.encoder.pool.weight                              # (D, 2 D): [last, pooled]
    assert torch.equal(ps[:, ds:], pt[:ds, dt:dt + ds])
    lt, ls = t.encoder.lane_out[0].weight, s.encoder.lane_out[0].weight                # (D, D + 6)
    assert torch.equal(ls[:, ds:], lt[:ds, dt:])
    # an identical configuration reproduces the teacher exactly
    s = SDDPlanner(t.cfg, meta["normalization"])
    init_from_teacher(s, t)
    s.eval()
    b = DriveDataset(meta["dataset"]["path"], "val").gather(np.arange(3))
    x, tt = torch.randn(3, t.cfg.future, 2), torch.tensor([10, 500, 990])
    with torch.no_grad():
        assert torch.equal(s(x, tt, b), t(x, tt, b))


def _batch(meta, n=4):
    return DriveDataset(meta["dataset"]["path"], "train").gather(np.arange(n))


def _targets(t, schedule, b, tt, eps, reps, blocks):
    tap = BlockTap([t.denoiser.blocks[i] for i in blocks])
    with torch.no_grad():
        cond = t.encode(b)
        x0 = t.normalizer.traj_to_model(b["ego_future"][..., :2]).repeat_interleave(reps, 0)
        e = t.eps(schedule.q_sample(x0, tt, eps), tt, t.prepare(cond, reps))
        h = torch.stack(tap.take(), 1)
    tap.close()
    return e, cond["z"], cond["z_valid"], h


def test_each_loss_is_zero_when_student_and_teacher_agree(teacher):
    t, meta, _ = teacher
    schedule = NoiseSchedule()
    b = _batch(meta)
    reps, F = 2, t.cfg.future
    g = torch.Generator().manual_seed(0)
    tt = torch.randint(0, 1000, (4 * reps,), generator=g)
    eps = torch.randn(4 * reps, F, 2, generator=g)
    blocks = list(range(len(t.denoiser.blocks)))
    e_t, z_t, zv, h_t = _targets(t, schedule, b, tt, eps, reps, blocks)
    student = copy.deepcopy(t)
    proj = Projections(t.cfg.d_model, t.cfg.d_model, len(blocks), selection_init=True)
    tap = BlockTap(list(student.denoiser.blocks))
    with torch.no_grad():
        same = distill_losses(student, proj, schedule, b, tt, eps, e_t, z_t, zv, h_t, reps, tap)
    for k in ("eps_teacher", "feat_encoder", "feat_denoiser"):
        assert same[k].item() < 1e-6, k
    assert same["eps_true"].item() > 0      # against the true noise, not the teacher: never exactly zero
    sampler = DDIMSampler(schedule)
    sampler.set_timesteps(15)
    xT = torch.randn(4, F, 2, generator=g)
    with torch.no_grad():
        x0_t = denoise(t, sampler, t.encode(b), xT)
        assert trajectory_loss(student, sampler, b, xT, x0_t).item() < 1e-10
    # disagreement: every term positive
    with torch.no_grad():
        for p in student.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
        diff = distill_losses(student, proj, schedule, b, tt, eps, e_t, z_t, zv, h_t, reps, tap)
        assert trajectory_loss(student, sampler, b, xT, x0_t).item() > 1e-6
    for k, v in diff.items():
        assert v.item() > 1e-4, k
    tap.close()


def test_on_path_draws_are_the_teachers_own_ddim_states(teacher):
    """`path_draws`: the replaced (t, eps) draws put q_sample(x_0, t, eps) on the teacher's
    deterministic DDIM path from the view's fresh x_T (the state the step at t starts from), at
    distinct steps per view; the other draws are left as they were."""
    from student.distill import CLIP_X0, on_path

    t, meta, _ = teacher
    schedule = NoiseSchedule()
    b = _batch(meta)
    n, R, F = b["style"].shape[0], 3, t.cfg.future
    dcfg = DistillConfig(path_draws=2, ddim_steps=5)
    tt = torch.randint(0, 1000, (n, R), generator=torch.Generator().manual_seed(1))
    eps = torch.randn(n, R, F, 2, generator=torch.Generator().manual_seed(2))
    t0, e0 = tt.clone(), eps.clone()
    on_path(t, schedule, [b], tt, eps, dcfg, torch.Generator().manual_seed(3), "cpu", n, quiet=True)
    assert torch.equal(tt[:, 2], t0[:, 2]) and torch.equal(eps[:, 2], e0[:, 2])
    assert (tt[:, 0] != tt[:, 1]).all()
    # the same path, walked here: x_T from the generator's first draw
    g = torch.Generator().manual_seed(3)
    x = torch.randn(n, F, 2, generator=g)
    sampler = DDIMSampler(schedule, eta=0.0, spacing=dcfg.ddim_spacing)
    sampler.set_timesteps(timesteps=ddim_timesteps(1000, 5, dcfg.ddim_spacing))
    x0 = t.normalizer.traj_to_model(b["ego_future"][..., :2])
    states = {}
    with torch.no_grad():
        prep = t.prepare(t.encode(b), 1)
        for ti in sampler.timesteps:
            states[ti] = x.clone()
            x, _ = sampler.step(t.eps(x, torch.full((1,), ti), prep), ti, x, clip_x0=CLIP_X0)
    for r in range(2):
        for j in range(n):
            ti = int(tt[j, r])
            assert ti in states
            got = schedule.q_sample(x0[j:j + 1], tt[j:j + 1, r], eps[j:j + 1, r])
            assert torch.allclose(got, states[ti][j:j + 1], atol=1e-5)


def test_the_ground_truth_term_is_the_diffusion_loss(teacher):
    from teacher.train import diffusion_loss

    t, meta, _ = teacher
    schedule = NoiseSchedule()
    b = _batch(meta, 2)
    tt = torch.tensor([5, 5, 700, 700])
    eps = torch.randn(4, t.cfg.future, 2)
    e_t, z_t, zv, h_t = _targets(t, schedule, b, tt, eps, 2, [0])
    proj = Projections(t.cfg.d_model, t.cfg.d_model, 1, True)
    tap = BlockTap([t.denoiser.blocks[0]])
    with torch.no_grad():
        out = distill_losses(t, proj, schedule, b, tt, eps, e_t, z_t, zv, h_t, 2, tap)
        ref = diffusion_loss(t, schedule, b, tt, eps, 2)
    tap.close()
    assert out["eps_true"].item() == pytest.approx(ref.item(), rel=1e-6)


@pytest.mark.parametrize("share", [0.0, 0.5, 0.9])
def test_timestep_sampler_weighting(share):
    ts = ddim_timesteps(1000, 15, "trailing")
    s = TimestepSampler(1000, ts, share)
    p = s.probabilities()
    assert p.sum().item() == pytest.approx(1.0)
    n = 300_000
    draws = s.sample(n, torch.Generator().manual_seed(1))
    counts = torch.bincount(draws, minlength=1000).double() / n
    on = torch.zeros(1000, dtype=torch.bool)
    on[ts] = True
    assert counts[on].sum().item() == pytest.approx(share + (1 - share) * 15 / 1000, abs=0.01)
    off = counts[~on]
    assert off.sum().item() == pytest.approx((1 - share) * 985 / 1000, abs=0.01)
    assert (counts > 0).sum() > 900 if share < 1 else True            # the rest keeps its coverage
    # each DDIM timestep about equally often
    if share > 0:
        per = counts[on]
        assert per.max() / per.min() < 1.2


def test_config_validation():
    with pytest.raises(ValueError):
        DistillConfig(ddim_share=1.5)
    with pytest.raises(ValueError):
        DistillConfig(w_eps_teacher=0, w_eps_true=0, w_feat_encoder=0, w_feat_denoiser=0, w_traj=0)
    sizes, tcfg, dcfg = load_distill_preset("smoke")
    assert sizes["d_model"] == 16 and tcfg.steps == 30 and dcfg.pool_views == 1


@pytest.fixture(scope="module")
def smoke_distill(teacher, tmp_path_factory):
    _, meta, tdir = teacher
    sizes, tcfg, dcfg = load_distill_preset("smoke")
    root = tmp_path_factory.mktemp("distill")
    s = distill(tdir, meta["dataset"]["path"], root / "a", sizes, tcfg, dcfg, quiet=True, cache_dir=root / "cache")
    return s, root, (sizes, tcfg, dcfg)


def _eps_error(model, t, meta):
    schedule = NoiseSchedule()
    ds = DriveDataset(meta["dataset"]["path"], "val")
    b = ds.gather(np.arange(min(32, len(ds))))
    g = torch.Generator().manual_seed(5)
    n = b["style"].shape[0]
    tt = torch.tensor(ddim_timesteps(1000, 15))[torch.randint(0, 15, (n,), generator=g)]
    eps = torch.randn(n, t.cfg.future, 2, generator=g)
    with torch.no_grad():
        x0 = t.normalizer.traj_to_model(b["ego_future"][..., :2])
        xt = schedule.q_sample(x0, tt, eps)
        return (model(xt, tt, b) - t(xt, tt, b)).pow(2).mean().item()


def test_smoke_distillation_lowers_the_student_teacher_error(teacher, smoke_distill):
    from student.distill import build_student

    t, meta, _ = teacher
    s, root, (sizes, tcfg, dcfg) = smoke_distill
    assert s["cache"]["reused"] is False and s["steps"] == tcfg.steps
    init, _ = build_student(t, meta, sizes, dcfg, tcfg.seed)
    init.eval()
    student, smeta = load_model(root / "a" / "model")
    assert smeta["kind"] == "sdd-student" and student.cfg.d_model == 16
    assert smeta["deploy"]["timesteps"] == ddim_timesteps(1000, 15)
    before, after = _eps_error(init, t, meta), _eps_error(student, t, meta)
    assert after < 0.8 * before, (before, after)


def test_teacher_targets_are_cached_and_runs_are_deterministic(teacher, smoke_distill):
    from toolchain.checkpoint import load_tensors, read_meta

    _, meta, tdir = teacher
    s, root, (sizes, tcfg, dcfg) = smoke_distill
    s2 = distill(tdir, meta["dataset"]["path"], root / "b", sizes, tcfg, dcfg, quiet=True, cache_dir=root / "cache")
    assert s2["cache"]["reused"] is True and s2["cache"]["key"] == s["cache"]["key"]
    wa = load_tensors(root / "a" / "model", "model", read_meta(root / "a" / "model"))
    wb = load_tensors(root / "b" / "model", "model", read_meta(root / "b" / "model"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # a tampered cache is refused with a clear message
    pool = next((root / "cache").glob("*/pool.safetensors"))
    data = bytearray(pool.read_bytes())
    data[-10] ^= 0xFF
    pool.write_bytes(bytes(data))
    with pytest.raises(InputError, match="SHA-256"):
        distill(tdir, meta["dataset"]["path"], root / "c", sizes, tcfg, dcfg, quiet=True, cache_dir=root / "cache")


def test_student_plans_through_the_same_planner(smoke_distill):
    from toolchain.diffusion.samplers import SamplerSpec
    from toolchain.planning.planner import Planner, PlannerConfig

    _, root, _ = smoke_distill
    student, meta = load_model(root / "a" / "model")
    b = DriveDataset(meta["dataset"]["path"], "val").gather(np.arange(2))
    out = Planner(student, NoiseSchedule(), PlannerConfig(num_candidates=4, sampler=SamplerSpec("ddim", 15))).plan(b, seed=1)
    assert out.plan.shape == (2, student.cfg.future, 3) and torch.isfinite(out.plan).all()


def test_report_counts_flops(teacher, smoke_distill):
    from student.report import distill_report

    t, meta, _ = teacher
    _, root, _ = smoke_distill
    student, _ = load_model(root / "a" / "model")
    rep = distill_report(t, student, NoiseSchedule(), meta["dataset"]["path"], scenes=4, teacher_ddpm=False, quiet=True)
    assert rep["teacher"]["denoiser_step_flops"] > rep["student"]["denoiser_step_flops"] > 0
    assert rep["teacher"]["call_flops"] == rep["teacher"]["encoder_flops"] + 15 * rep["teacher"]["denoiser_step_flops"]
    assert rep["ratios"]["denoiser_step_flops"] > 2
    f = rep["fidelity"]
    assert f["scenes"] == 4 and f["student_ddim15_vs_teacher_ddim15"]["ade"] >= 0
    json.dumps(rep, allow_nan=False)


def test_a_student_keeps_the_teachers_encoder_with_a_narrower_denoiser(teacher):
    """denoiser_d_model / denoiser_heads: the encoder at the teacher's width is copied whole, only
    the denoiser is selected (along its own width), and the student plans at the narrower width."""
    t, meta, _ = teacher
    dd = t.cfg.d_model // 2
    cfg = student_config(t.cfg, {"denoiser_d_model": dd, "denoiser_heads": 1, "denoiser_layers": 1})
    assert cfg.den_dim == dd and cfg.d_model == t.cfg.d_model and cfg.den_heads == 1
    s = SDDPlanner(cfg, meta["normalization"])
    rep = init_from_teacher(s, t)
    assert rep["fresh"] == []
    te = t.encoder.state_dict()
    assert all(torch.equal(v, te[k]) for k, v in s.encoder.state_dict().items())          # copied whole
    dt = t.cfg.d_model
    wt, ws = t.denoiser.blocks[-1].ada.weight, s.denoiser.blocks[0].ada.weight             # (9 D, D) chunks
    for c in range(9):
        assert torch.equal(ws[c * dd:(c + 1) * dd], wt[c * dt:c * dt + dd, :dd])
    assert tuple(s.denoiser.blocks[0].cross_attn.k_proj.weight.shape) == (dd, dt)          # reads z_style at D_enc
    assert torch.equal(s.denoiser.z_proj.weight, t.denoiser.z_proj.weight[:dd])
    b = DriveDataset(meta["dataset"]["path"], "val").gather(np.arange(2))
    with torch.no_grad():
        e = s(torch.randn(2, cfg.future, 2), torch.tensor([10, 900]), b)
    assert e.shape == (2, cfg.future, 2) and torch.isfinite(e).all()
    p = Projections(cfg.d_model, dt, 1, True, cfg.den_dim, t.cfg.den_dim)
    assert p.z.weight.shape == (dt, dt) and p.blocks[0].weight.shape == (dt, dd)
    with pytest.raises(InputError, match="divisible"):
        student_config(t.cfg, {"denoiser_d_model": 10, "denoiser_heads": 3})
    with pytest.raises(InputError, match="denoiser_d_model must be int"):
        student_config(t.cfg, {"denoiser_d_model": "x"})


def test_a_frozen_encoder_stays_the_teachers_and_on_path_draws_train(teacher, tmp_path):
    """freeze_encoder: after distillation (with on-path draws) the student's encoder is still the
    teacher's, bit for bit, its denoiser has learned; a student whose encoder sizes differ is
    refused with one line."""
    from dataclasses import replace

    t, meta, tdir = teacher
    sizes, tcfg, dcfg = load_distill_preset("smoke")
    sizes = {"denoiser_d_model": t.cfg.d_model // 2, "denoiser_heads": 1, "denoiser_layers": 1}
    dcfg = replace(dcfg, freeze_encoder=True, path_draws=1)
    tcfg = replace(tcfg, steps=6, ckpt_every=6, val_every=6)
    distill(tdir, meta["dataset"]["path"], tmp_path / "a", sizes, tcfg, dcfg, quiet=True, cache_dir=tmp_path / "cache")
    s, _ = load_model(tmp_path / "a" / "model")
    te = t.encoder.state_dict()
    assert all(torch.equal(v, te[k]) for k, v in s.encoder.state_dict().items())
    init = SDDPlanner(student_config(t.cfg, sizes), meta["normalization"])
    init_from_teacher(init, t)
    assert any(not torch.equal(v, init.denoiser.state_dict()[k]) for k, v in s.denoiser.state_dict().items())
    with pytest.raises(InputError, match="freeze_encoder"):
        distill(tdir, meta["dataset"]["path"], tmp_path / "b", {"d_model": t.cfg.d_model // 2, "heads": 1}, tcfg, dcfg,
                quiet=True, cache_dir=tmp_path / "cache")
    with pytest.raises(InputError, match="path_draws"):
        distill(tdir, meta["dataset"]["path"], tmp_path / "c", sizes, tcfg, replace(dcfg, path_draws=tcfg.noise_per_sample),
                quiet=True, cache_dir=tmp_path / "cache")


def test_a_config_file_merges_over_the_preset(tmp_path):
    """`sddt distill --preset P --config F`: F's keys replace P's, the keys F leaves out keep P's
    (a file with only [distill] no longer gives a teacher-sized student)."""
    p = tmp_path / "d.toml"
    p.write_text("[distill]\nw_traj = 1.0\n[student]\ndenoiser_d_model = 8\n")
    base_sizes, base_t, base_d = load_distill_preset("smoke")
    sizes, tcfg, dcfg = load_distill_preset("smoke", p)
    assert dcfg.w_traj == 1.0 and dcfg.traj_every == base_d.traj_every and tcfg == base_t
    assert sizes == {**base_sizes, "denoiser_d_model": 8}
    p.write_text("[distill]\nw_trajj = 1.0\n")
    with pytest.raises(InputError, match="unknown"):
        load_distill_preset("smoke", p)


def test_on_policy_rounds_label_the_states_the_student_visits_with_the_teachers_plans(teacher, tmp_path):
    """DAgger: after the base steps the EMA student drives closed loop on train windows; every kept
    state carries the teacher planner's plan for it as its ego future, the styles cycle, the round
    is written under OUT/on_policy, a rerun gives the same weights and a resume reads the round back."""
    from dataclasses import replace

    from student import onpolicy
    from toolchain.checkpoint import load_tensors, read_meta
    from toolchain.diffusion.samplers import SamplerSpec
    from toolchain.planning.planner import Planner, PlannerConfig

    t, meta, tdir = teacher
    sizes, tcfg, dcfg = load_distill_preset("smoke")
    dcfg = replace(dcfg, on_policy_rounds=1, on_policy_steps=6, on_policy_windows=3, on_policy_seconds=2.0, on_policy_every=4)
    data = meta["dataset"]["path"]
    s = distill(tdir, data, tmp_path / "a", sizes, tcfg, dcfg, quiet=True, cache_dir=tmp_path / "cache")
    assert s["steps"] == tcfg.steps                 # the rounds take the last steps of the same budget
    [rec] = s["on_policy"]
    assert rec["round"] == 0 and rec["step"] == tcfg.steps - 6 and rec["windows"] == 3
    assert rec["states"] == 3 * 5                 # 20 steps, every 4th state, 3 windows
    f = onpolicy.round_file(tmp_path / "a", 0, 0)
    arrays, _ = safetensors_load(f)
    st = {k: torch.from_numpy(np.array(v)) for k, v in arrays.items()}
    assert sorted(set(st["style"].tolist())) == [0, 1, 2]
    # the oracle: the teacher's planner on the first call's states (3 windows), at its noise seed
    ts = ddim_timesteps(1000, dcfg.ddim_steps, dcfg.ddim_spacing)
    planner = Planner(t, NoiseSchedule(), PlannerConfig(sampler=SamplerSpec("ddim", len(ts), timesteps=tuple(ts))))
    keys = DriveDataset(data, "train").arrays.keys()
    b = {k: st[k][:3] for k in keys}
    want = planner.plan(b, style=b["style"], seed=(tcfg.seed * 1_000) * 100_003).plan.float()
    torch.testing.assert_close(st["ego_future"][:3], want)
    assert st["eps_teacher"].shape[:2] == st["t"].shape and torch.isfinite(st["eps_teacher"]).all()
    # deterministic, and a resumed run reads the round back
    s2 = distill(tdir, data, tmp_path / "b", sizes, tcfg, dcfg, quiet=True, cache_dir=tmp_path / "cache")
    wa = load_tensors(tmp_path / "a" / "model", "model", read_meta(tmp_path / "a" / "model"))
    wb = load_tensors(tmp_path / "b" / "model", "model", read_meta(tmp_path / "b" / "model"))
    assert s2["on_policy"] == s["on_policy"] and all(torch.equal(wa[k], wb[k]) for k in wa)
    before = f.stat().st_mtime_ns
    s3 = distill(tdir, data, tmp_path / "a", sizes, replace(tcfg), dcfg, resume=True, quiet=True, cache_dir=tmp_path / "cache")
    assert s3["resumed_from"] == s3["steps"] and f.stat().st_mtime_ns == before
    # resumed between the base steps and the round: the round is read back, its record as written
    # (the windows it drove were recorded as null before they were kept in the round file)
    ckpts = tmp_path / "b" / "checkpoints"
    mid = ckpts / "step-0000015"
    assert mid.is_dir() and 15 < rec["step"]
    (ckpts / "latest.json").write_text(json.dumps({"checkpoint": mid.name, "step": 15}))
    s4 = distill(tdir, data, tmp_path / "b", sizes, tcfg, dcfg, resume=True, quiet=True, cache_dir=tmp_path / "cache")
    assert s4["resumed_from"] == 15 and s4["on_policy"] == s["on_policy"]
    wb = load_tensors(tmp_path / "b" / "model", "model", read_meta(tmp_path / "b" / "model"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_on_policy_refuses_a_train_log_that_changed(teacher, tmp_path):
    import shutil
    from dataclasses import replace

    _, meta, tdir = teacher
    sizes, tcfg, dcfg = load_distill_preset("smoke")
    src = meta["dataset"]["path"]
    data = tmp_path / "ds"
    shutil.copytree(src, data)
    m = json.loads((data / "manifest.json").read_text())
    logs = tmp_path / "logs"
    shutil.copytree(m["logs_dir"], logs)
    m["logs_dir"] = str(logs)
    (data / "manifest.json").write_text(json.dumps(m))
    first = next(s["file"] for s in m["sources"] if s["split"] == "train")
    with open(logs / first, "ab") as fh:
        fh.write(b"x")
    dcfg = replace(dcfg, on_policy_rounds=1, on_policy_steps=2, on_policy_windows=2, on_policy_seconds=2.0)
    with pytest.raises(InputError, match="SHA-256") as e:
        distill(tdir, data, tmp_path / "out", sizes, replace(tcfg, steps=4), dcfg, quiet=True, cache_dir=tmp_path / "cache")
    assert first in str(e.value)
