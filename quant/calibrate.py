"""Calibration that runs the deployment loop, the sensitivity analysis and the fidelity report.

calibrate: the model with its INT8 layers still in FP32 (the FP16 parts already emulated) plans
    `calib_scenes` train-split scenes exactly as deployed (K candidates, DDIM over the stored
    timesteps, dynamic guidance, selection); every INT8 layer's observer records its input at each
    of the 15 steps (the cross-attention keys / values of z_style, computed once per call, at
    step -1). Seeded: the scenes and the sampler noise come from `seed`, so two runs give the same
    scales.
sensitivity: each INT8-eligible layer alone in INT8 (everything else FP32) plans the sensitivity
    scenes under the FP32 student's noise, and is measured on what selection picks: first its
    safety flips (scenes whose selected plan changes safety class against the FP32 student's: the
    fallback stop taken or left, a predicted agent within the collision radius or not), then the
    selected plan's collision cost C_col added (mean over scenes of the increase only), then the
    selected plans' ADE. Layers are ranked in that order; then, from the full policy, the
    top-ranked layers move to FP16 one at a time until the median ADE meets the budget.
weight_only: the FP16 linear layers stored as weight-only INT8 (`int8w`), all of them on top of
    the INT8 policy; when that misses the budget, each alone (everything else FP32) ranks them and
    the most sensitive move back to FP16 one at a time until the median ADE meets it again.
"""

from __future__ import annotations


import numpy as np
import torch

from toolchain.dataset.loader import evenly_spaced
from quant.config import QuantConfig
from quant.deploy import DeployModel, pack
from quant.fakequant import scale_for
from quant.observers import ActivationObserver, smoothing, weight_ranges
from quant.policy import PrecisionPolicy, default_policy, layer_kind
from toolchain.diffusion.samplers import SamplerSpec
from toolchain.diffusion.schedule import NoiseSchedule
from toolchain.evaluation.metrics import ade_fde
from toolchain.evaluation.stats import describe
from toolchain.planning.guidance import GuidanceConfig
from toolchain.planning.batch import Selected, plan_scenes
from toolchain.planning.planner import PlannerConfig
from toolchain.progress import Progress


def planner_config(cfg: QuantConfig, timesteps: list[int]) -> PlannerConfig:
    """The deployment loop: DDIM over the stored timesteps (the FP32 student has no list of its own
    and must sample the same steps as the deployable it is compared with), K, guidance."""
    return PlannerConfig(num_candidates=cfg.candidates, sampler=SamplerSpec("ddim", len(timesteps), timesteps=tuple(timesteps)),
                         guidance=GuidanceConfig(mode=cfg.guidance))


def calibration_indices(n_train: int, cfg: QuantConfig) -> np.ndarray:
    rng = np.random.default_rng(cfg.seed)
    return np.sort(rng.permutation(n_train)[: min(cfg.calib_scenes, n_train)])


def safety_effect(sel: Selected, ref: Selected) -> dict:
    """What a variant's selection does to safety against the reference's, same scenes and noise:
    the scenes whose selected plan changed safety class (fallback taken or left, a predicted hit
    or not), and the collision cost added (mean over scenes of the increase; decreases count 0)."""
    flips = (sel.fallback != ref.fallback) | (sel.hit != ref.hit)
    added = (sel.collision - ref.collision).clamp(min=0.0)
    return {"safety_flips": int(flips.sum()), "collision_cost_added": round(float(added.mean()), 5)}


@torch.no_grad()
def calibrate(student, norm: dict, policy: PrecisionPolicy, schedule: NoiseSchedule, ds, cfg: QuantConfig,
              timesteps: list[int], quiet: bool = False) -> tuple[dict, dict]:
    """-> (qparams for pack(), calibration summary)."""
    int8 = policy.names("int8")
    cal_policy = policy.with_precision(int8, "fp32")
    model = DeployModel.from_packed(student.cfg, norm, pack(student, cal_policy), cal_policy, timesteps)
    model.state.count_calls = False
    idx = calibration_indices(len(ds), cfg)
    mods = dict(student.named_modules())
    smooth = {}
    passes = 2 if cfg.smooth_alpha > 0 else 1
    prog = Progress(passes * len(idx), "calibrate", unit="scenes", quiet=quiet)
    if cfg.smooth_alpha > 0:    # pass 1: per-channel input maxima for the SmoothQuant factors
        model.state.observers = {n: ActivationObserver("minmax") for n in int8}
        plan_scenes(model, schedule, planner_config(cfg, timesteps), ds, idx, cfg.calib_batch, cfg.seed, prog)
        smooth = {n: smoothing(o.channel_amax, mods[n].weight, cfg.smooth_alpha) for n, o in model.state.observers.items()}
        model.state.observe_smooth = smooth
    observers = {n: ActivationObserver(cfg.observer_for(layer_kind(n)), cfg.samples_per_step, cfg.percentile) for n in int8}
    model.state.observers = observers
    plan_scenes(model, schedule, planner_config(cfg, timesteps), ds, idx, cfg.calib_batch, cfg.seed, prog)
    prog.close()
    qparams, layers = {}, {}
    for n in int8:
        obs = observers[n]
        steps = obs.steps
        if steps not in ([-1], list(range(len(timesteps)))):
            raise RuntimeError(f"{n}: observed at steps {steps}, expected every DDIM step or once per call")
        ranges = obs.ranges(cfg.combine)
        w = mods[n].weight.detach().float() * (smooth[n][None, :] if n in smooth else 1.0)
        qparams[n] = {"input_scale": scale_for(torch.tensor(ranges)), "weight_range": weight_ranges(w, cfg.weight_observer),
                      "smooth": smooth.get(n)}
        per_step = [round(obs.step_range(s), 6) for s in steps]
        layers[n] = {"kind": layer_kind(n), "observer": obs.kind, "observed_at": "once per call" if steps == [-1] else "every step",
                     "per_step_range": per_step, "range": [round(r, 6) for r in ranges], "calls": obs.calls}
    summ = {"scenes": int(len(idx)), "split": "train", "scene_indices_sha": _idx_hash(idx), "seed": cfg.seed,
            "candidates": cfg.candidates, "timesteps": list(timesteps), "guidance": cfg.guidance, "combine": cfg.combine,
            "weight_observer": cfg.weight_observer, "smooth_alpha": cfg.smooth_alpha, "observers": dict(cfg.observers), "percentile": cfg.percentile,
            "layers": layers}
    return qparams, summ


def _idx_hash(idx: np.ndarray) -> str:
    import hashlib

    return hashlib.sha256(np.asarray(idx, dtype=np.int64).tobytes()).hexdigest()[:16]


def build(student, norm, policy, qparams, timesteps, int8_kernel="emulate", fp16="emulate", basis="fp32") -> DeployModel:
    return DeployModel.from_packed(student.cfg, norm, pack(student, policy, qparams, basis), policy, timesteps, int8_kernel, fp16)


BASIS_SHARE = 0.1   # of the ADE budget the trajectory basis's storage rounding may take


@torch.no_grad()
def basis_precision(student, ds, cfg: QuantConfig) -> tuple[str, dict]:
    """The storage precision of the trajectory basis: FP16 when rounding it to FP16 moves the
    train split's expert trajectories (through the normaliser's inverse map, FP32 arithmetic) by
    at most BASIS_SHARE of the ADE budget on average, else FP32. -> (precision, the measurement)."""
    norm = student.normalizer
    idx = np.arange(len(ds))
    xy = torch.cat([ds.gather(idx[i:i + 1024])["ego_future"][..., :2].float() for i in range(0, len(idx), 1024)])
    z = norm.traj_to_model(xy)
    ref = norm.traj_from_model(z)
    basis = norm.traj_basis
    flat = z.reshape(*z.shape[:-2], -1) * norm.traj_std
    out = (flat @ basis.to(torch.float16).float().T + norm.traj_mean).reshape(ref.shape)
    err = (out - ref).norm(dim=-1)                                       # (S, F) metres
    ade = err.mean(-1)
    tol = BASIS_SHARE * cfg.budget_ade
    prec = "fp16" if float(ade.mean()) <= tol else "fp32"
    return prec, {"precision": prec, "trajectories": int(len(idx)), "split": "train", "tolerance_mean_ade_m": tol,
                  "fp16_mean_ade_m": round(float(ade.mean()), 6), "fp16_max_waypoint_m": round(float(err.max()), 6),
                  "bytes": int(basis.numel() * (2 if prec == "fp16" else 4))}


def _fall_back(cur: PrecisionPolicy, order: list[str], med: float, budget: float, median_ade, key: str):
    """Move the layers of `order` to FP16 one at a time until the median ADE meets the budget.
    -> (the policy, the layers moved, one search record per move, the last median ADE)."""
    moved, steps = [], []
    for n in order:
        if med <= budget:
            break
        moved.append(n)
        cur = cur.with_precision(n, "fp16")
        med, mean = median_ade(cur)
        steps.append({key: list(moved), "median_ade": round(med, 5), "mean_ade": round(mean, 5)})
    return cur, moved, steps, med


@torch.no_grad()
def reference_plans(student, schedule: NoiseSchedule, ds, cfg: QuantConfig, timesteps: list[int], progress=None) -> Selected:
    """What the FP32 student's selection picks on the sensitivity scenes, the searches' reference."""
    idx = calibration_indices(len(ds), cfg)[: cfg.sensitivity_scenes]
    return plan_scenes(student, schedule, planner_config(cfg, timesteps), ds, idx, cfg.calib_batch, cfg.seed + 10_000, progress,
                       safety=True)


@torch.no_grad()
def sensitivity(student, norm: dict, policy: PrecisionPolicy, qparams: dict, schedule: NoiseSchedule, ds, cfg: QuantConfig,
                timesteps: list[int], quiet: bool = False, ref: Selected | None = None) -> tuple[PrecisionPolicy, dict]:
    """-> (the policy after the FP16 fallback, the analysis). `ref`: reference_plans, when already made."""
    idx = calibration_indices(len(ds), cfg)[: cfg.sensitivity_scenes]
    pcfg = planner_config(cfg, timesteps)
    int8 = policy.names("int8")
    fp32 = default_policy(student, all_fp32=True)
    prog = Progress(len(idx) * (len(int8) + (2 if ref is not None else 3)), "sensitivity", unit="plans", quiet=quiet)
    ref = reference_plans(student, schedule, ds, cfg, timesteps, prog) if ref is None else ref

    def select(pol) -> Selected:
        return plan_scenes(build(student, norm, pol, qparams, timesteps), schedule, pcfg, ds, idx, cfg.calib_batch,
                           cfg.seed + 10_000, prog, safety=True)

    def median_ade(pol):
        ade, _ = ade_fde(select(pol).plans, ref.plans)
        return float(np.median(ade)), float(np.mean(ade))

    per_layer = {}
    for n in int8:
        sel = select(fp32.with_precision(n, "int8"))
        ade, _ = ade_fde(sel.plans, ref.plans)
        per_layer[n] = {**safety_effect(sel, ref), "median_ade": round(float(np.median(ade)), 5),
                        "mean_ade": round(float(np.mean(ade)), 5)}
    fp16_only = median_ade(policy.with_precision(int8, "fp16"))
    order = sorted(int8, key=lambda n: (-per_layer[n]["safety_flips"], -per_layer[n]["collision_cost_added"],
                                        -per_layer[n]["median_ade"], -per_layer[n]["mean_ade"], n))
    cur = policy
    med, mean = median_ade(cur)
    search = [{"fp16_fallback": [], "median_ade": round(med, 5), "mean_ade": round(mean, 5)}]
    prog.total = prog.n + len(idx) * len(order)
    cur, moved, steps, med = _fall_back(cur, order, med, cfg.budget_ade, median_ade, "fp16_fallback")
    search += steps
    prog.close()
    analysis = {"scenes": int(len(idx)), "split": "train",
                "metric": "against the FP32 student's selection, same noise: safety flips (fallback or predicted hit changed), "
                          "then the selected plan's collision cost added, then the selected plans' ADE (m); the budget is on the ADE",
                "budget_median_ade": cfg.budget_ade, "met": med <= cfg.budget_ade, "per_layer": per_layer,
                "ranking": order, "fp16_only": {"median_ade": round(fp16_only[0], 5), "mean_ade": round(fp16_only[1], 5)},
                "search": search, "fp16_fallback": moved}
    return cur, analysis


@torch.no_grad()
def weight_only(student, norm: dict, policy: PrecisionPolicy, qparams: dict, schedule: NoiseSchedule, ds, cfg: QuantConfig,
                timesteps: list[int], basis: str = "fp32", quiet: bool = False,
                ref: Selected | None = None) -> tuple[PrecisionPolicy, dict]:
    """-> (the policy with the FP16 linear layers that tolerate it in int8w, the analysis). `ref`:
    reference_plans, when already made (the sensitivity analysis's)."""
    idx = calibration_indices(len(ds), cfg)[: cfg.sensitivity_scenes]
    pcfg = planner_config(cfg, timesteps)
    cand = policy.names("fp16", "linear")
    fp32 = default_policy(student, all_fp32=True)
    prog = Progress(len(idx) * (2 if ref is not None else 3), "weight-only INT8", unit="plans", quiet=quiet)
    ref = reference_plans(student, schedule, ds, cfg, timesteps, prog) if ref is None else ref

    def median_ade(pol, b=basis):
        plans = plan_scenes(build(student, norm, pol, qparams, timesteps, basis=b), schedule, pcfg, ds, idx,
                            cfg.calib_batch, cfg.seed + 10_000, prog)
        ade, _ = ade_fde(plans, ref.plans)
        return round(float(np.median(ade)), 5), round(float(np.mean(ade)), 5)

    start = median_ade(policy)
    analysis = {"scenes": int(len(idx)), "split": "train", "budget_median_ade": cfg.budget_ade, "candidates": len(cand),
                "start": {"median_ade": start[0], "mean_ade": start[1]}}
    if start[0] > cfg.budget_ade or not cand:
        prog.close()
        return policy, {**analysis, "skipped": "the INT8 policy alone misses the budget" if cand else "no FP16 linear layers",
                        "int8w": [], "met": start[0] <= cfg.budget_ade}
    cur = policy.with_precision(cand, "int8w")
    med, mean = median_ade(cur)
    search = [{"fp16": [], "median_ade": med, "mean_ade": mean}]
    per_layer, order = {}, []
    if med > cfg.budget_ade:          # only then is the per-layer ranking needed (one pass per layer)
        for n in cand:
            lm, lmean = median_ade(fp32.with_precision(n, "int8w"), "fp32")
            per_layer[n] = {"median_ade": lm, "mean_ade": lmean}
        order = sorted(cand, key=lambda n: (-per_layer[n]["median_ade"], -per_layer[n]["mean_ade"], n))
        prog.total = prog.n + len(idx) * len(order)
    cur, back, steps, med = _fall_back(cur, order, med, cfg.budget_ade, median_ade, "fp16")
    search += steps
    prog.close()
    return cur, {**analysis, "per_layer": per_layer, "ranking": order, "search": search, "kept_fp16": back,
                 "int8w": cur.names("int8w"), "met": med <= cfg.budget_ade}


@torch.no_grad()
def fidelity(student, deploy: DeployModel, schedule: NoiseSchedule, ds, cfg: QuantConfig, scenes: int, quiet: bool = False,
             seed: int = 20_000) -> dict:
    """The deployable (emulated path, then the integer path) against the FP32 student on `scenes`
    val scenes, same noise: ADE / FDE of the selected plan and the integer-vs-emulated difference."""
    idx = evenly_spaced(len(ds), scenes)
    pcfg = planner_config(cfg, deploy.timesteps)
    prog = Progress(3 * len(idx), "fidelity", unit="plans", quiet=quiet)
    ref = plan_scenes(student, schedule, pcfg, ds, idx, cfg.calib_batch, seed, prog)
    modes = (deploy.state.int8_kernel, deploy.state.fp16)
    deploy.set_modes("emulate", "emulate")
    emu = plan_scenes(deploy, schedule, pcfg, ds, idx, cfg.calib_batch, seed, prog)
    deploy.set_modes("int", "emulate")
    real = plan_scenes(deploy, schedule, pcfg, ds, idx, cfg.calib_batch, seed, prog)
    deploy.set_modes(*modes)
    prog.close()
    ade, fde = ade_fde(emu, ref)
    ade_r, fde_r = ade_fde(real, ref)
    diff = (real - emu).norm(dim=-1).amax(-1).numpy()
    return {"scenes": int(len(idx)), "split": "val", "seed": seed,
            "emulated_vs_fp32_student": {"ade": describe(ade), "fde": describe(fde)},
            "int8_kernels_vs_fp32_student": {"ade": describe(ade_r), "fde": describe(fde_r)},
            "int8_kernels_vs_emulated_max_waypoint_m": describe(diff)}
