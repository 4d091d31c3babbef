"""The planner's ablations on a benchmark bank, side by side on the same scenes and noise: one
model (the teacher by default) under several planner settings (safety-first selection on / off,
guidance off / fixed / dynamic, cost-based vs base selection, K, DDPM-1000, the encoder's kappa / gamma
set at inference), the paired one-shot
and closed-loop tiers of `sddt evaluate --bank` with 95 % intervals against the first variant,
and how often each variant's valid set was empty (before and after the speed-profile variants).

    python bench/planner_ablation.py --model runs/default/stages/teacher/out/model --bank bank \
        --variants full,no-safety,guidance-off,guidance-fixed,base-selection --scenes 2016 --scenarios 64 \
        --out ablation

Under torchrun the scenes are sharded like `sddt evaluate --bank`. Writes OUT/report.json and
OUT/report.md and prints the Markdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from toolchain.evaluation.baselines import SDDPlannerAdapter

VARIANTS = {
    "full": {},
    "no-safety": {"safety": False},
    "guidance-off": {"guidance": "off"},
    "guidance-fixed": {"guidance": "fixed"},
    "base-selection": {"selection": "base"},
    "no-safety-guidance-off": {"safety": False, "guidance": "off"},
    "no-safety-base": {"safety": False, "selection": "base"},
    "k1": {"candidates": 1},
    "ddpm": {"sampler": "ddpm"},
}


class StatsAdapter(SDDPlannerAdapter):
    """SDDPlannerAdapter that also counts fallbacks and scenes whose sampled set was empty."""

    def __init__(self, planner):
        super().__init__(planner)
        self.n = self.fallback = self.sampled_empty = 0

    def plan(self, batch, style=None, seed: int = 0):
        out = self.plan_output(batch, style, seed)
        self.n += int(out.plan.shape[0])
        self.fallback += int(out.fallback.sum())
        if out.sampled_empty is not None:
            self.sampled_empty += int(out.sampled_empty.sum())
        return out.plan.double().cpu()


def build(model, schedule, base_cfg, spec: dict):
    import copy

    from teacher.encoder import set_attention
    from toolchain.diffusion.samplers import SamplerSpec
    from toolchain.planning.planner import Planner, PlannerConfig
    from toolchain.planning.safety import SafetyConfig

    sel = base_cfg.selection
    for key, value in spec.get("set", {}).items():       # selection.X / safety.X / guidance.X = value
        part, field = key.split(".", 1)
        if part == "selection":
            sel = dataclasses.replace(sel, **{field: value})
        elif part == "safety":
            sel = dataclasses.replace(sel, safety=dataclasses.replace(sel.safety, **{field: value}))
    attn = {k.split(".", 1)[1]: v for k, v in spec.get("set", {}).items() if k.startswith("model.")}
    if attn:                                              # model.kappa / model.gamma: the Table III sweeps
        model = copy.deepcopy(model)                      # at inference, on this variant's own copy
        set_attention(model.encoder, **attn)
    if "safety" in spec:
        sel = dataclasses.replace(sel, safety=SafetyConfig(enabled=spec["safety"]))
    if "selection" in spec:
        sel = dataclasses.replace(sel, mode=spec["selection"])
    g = base_cfg.guidance if "guidance" not in spec else dataclasses.replace(base_cfg.guidance, mode=spec["guidance"])
    for key, value in spec.get("set", {}).items():
        if key.startswith("guidance."):
            g = dataclasses.replace(g, **{key.split(".", 1)[1]: value})
    sampler = base_cfg.sampler if "sampler" not in spec else SamplerSpec("ddpm", schedule.T)
    cfg = PlannerConfig(num_candidates=spec.get("candidates", base_cfg.num_candidates), sampler=sampler, guidance=g,
                        selection=sel, clip_x0=base_cfg.clip_x0)
    return Planner(model, schedule, cfg)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--bank", type=Path, required=True)
    ap.add_argument("--variants", default="full,no-safety",
                    help=f"comma-separated, from {', '.join(VARIANTS)}, or settings of the default planner: "
                         "'selection.eta_spd=2;safety.jerk=3', or the encoder's kappa / gamma at inference: 'model.kappa=0.2'")
    ap.add_argument("--tier", choices=("both", "one-shot", "closed-loop"), default="both")
    ap.add_argument("--scenes", type=int, default=None, help="one-shot: the bank's first N scenes (default all)")
    ap.add_argument("--scenarios", type=int, default=64, help="closed loop: the first N windows (each log's first first)")
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--no-idm", action="store_true", help="leave IDM out of the closed-loop tier")
    a = ap.parse_args()
    names = a.variants.split(",")
    for n in names:                       # "selection.eta_spd=2;safety.jerk=3": settings of the default planner
        if "=" in n:
            VARIANTS[n] = {"set": {k: _value(v) for k, v in (kv.split("=", 1) for kv in n.split(";"))}}
    bad = [n for n in names if n not in VARIANTS]
    if bad:
        sys.exit(f"unknown variants {bad} (choose from {', '.join(VARIANTS)})")

    from teacher.train import load_model
    from toolchain.dataset.features import FeatureConfig
    from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig
    from toolchain.evaluation.bank import load_bank
    from toolchain.evaluation.baselines import IDMPlanner
    from toolchain.evaluation.tiers import (TierSettings, closed_loop_entries, run_closed_loop_tier, run_one_shot,
                                            shard_from_env, tier_report)
    from toolchain.planning.planner import PlannerConfig

    shard = shard_from_env()
    model, meta = load_model(a.model)
    sch = NoiseSchedule(ScheduleConfig(**meta["schedule"])) if "schedule" in meta else NoiseSchedule(ScheduleConfig())
    base = PlannerConfig()
    adapters = {n: StatsAdapter(build(model, sch, base, VARIANTS[n])) for n in names}
    bank = load_bank(a.bank)
    one_shot = bank.one_shot if a.scenes is None else bank.one_shot[:a.scenes]
    bank.doc = dict(bank.doc, one_shot=one_shot, closed_loop=closed_loop_entries(bank, a.scenarios))
    fcfg = FeatureConfig(**meta["features"])
    st = TierSettings(chunk=a.chunk)
    report = {"model": str(a.model), "bank": bank.digest, "variants": {n: VARIANTS[n] for n in names}, "tiers": {}}
    tiers = ["one-shot", "closed-loop"] if a.tier == "both" else [a.tier]
    for tier in tiers:
        planners = dict({"idm": IDMPlanner()}, **adapters)
        for ad in adapters.values():
            ad.n = ad.fallback = ad.sampled_empty = 0
        if tier == "one-shot":
            res = run_one_shot(bank, planners, fcfg, st, shard)
        else:
            if a.no_idm:
                planners.pop("idm")
            res = run_closed_loop_tier(bank, planners, fcfg, st, shard)
        mine = {n: (ad.n, ad.fallback, ad.sampled_empty) for n, ad in adapters.items()}
        counts = shard.gather(mine) if shard.world > 1 else [mine]      # collective: every rank calls it
        if not shard.main:
            continue
        rep = tier_report(res, names[0])
        tot = {n: [sum(c[n][i] for c in counts) for i in range(3)] for n in names}
        rep["valid_set"] = {n: {"calls": t[0], "fallback_rate": t[1] / max(t[0], 1), "sampled_empty_rate": t[2] / max(t[0], 1)}
                            for n, t in tot.items()}
        report["tiers"][tier] = {k: rep[k] for k in ("scenarios", "planners", "deltas", "valid_set") if k in rep}
        report["tiers"][tier]["per_scenario"] = {n: r["rows"] for n, r in res.items()}
    if not shard.main:
        return
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    md = markdown(report)
    (a.out / "report.md").write_text(md)
    print(md)


def _value(text: str):
    import ast
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _ci(d: dict, scale: float = 1.0) -> str:
    if d.get("ci_low") is None:
        return f"{d['mean'] * scale:+.2f} [too few scenes]"
    return f"{d['mean'] * scale:+.2f} [{d['ci_low'] * scale:+.2f}, {d['ci_high'] * scale:+.2f}]"


def markdown(report: dict) -> str:
    lines = [f"model `{report['model']}`, bank `{report['bank']}`", ""]
    for tier, r in report["tiers"].items():
        lines += [f"## {tier} ({r['scenarios']})", "",
                  "| planner | PDMS | NC | DAC | TTC | EP | at-fault coll. % | Δ PDMS vs first [95 % CI] | fallback % | sampled set empty % |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for name, p in r["planners"].items():
            d = r["deltas"].get(name, {}).get("pdms")
            vs = r.get("valid_set", {}).get(name)
            fb = "-" if vs is None else f"{100 * vs['fallback_rate']:.1f}"
            se = "-" if vs is None else f"{100 * vs['sampled_empty_rate']:.1f}"
            lines.append(f"| {name} | {p['pdms']['mean']:.2f} | {p['nc']['mean']:.3f} | {p['dac']['mean']:.3f} | {p['ttc']['mean']:.3f} | "
                         f"{p['ep']['mean']:.3f} | {p['collision_rate']['mean']:.1f} | {_ci(d) if d else '-'} | {fb} | {se} |")
        lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
