"""Planners on a benchmark bank, both tiers, one report: what `sddt evaluate --bank` and validate write.

`report.json` carries, per tier (`one_shot`, `closed_loop`), its `scenarios`, every planner's
metrics and every planner's paired delta to the reference, each as {mean, ci_low, ci_high,
half_width, n} (`tiers.tier_report`), overall, by kind and by style, the throughput (scenes/s one
shot, scenario-seconds/s closed loop, per planner) and what the comparison can resolve.
"""

from __future__ import annotations

from pathlib import Path

from toolchain.dataset.features import FeatureConfig
from toolchain.evaluation.tiers import (TIERS, Shard, TierSettings, closed_loop_entries, run_closed_loop_tier, run_one_shot,
                                        tier_report)

REPORT_KIND = "sdd-bench-report"


def _throughput(tier: str, res: dict, entries: list[dict]) -> dict:
    sec = res.get("seconds")
    if not sec:
        return {"seconds": sec, "cached": bool(res.get("cached"))}
    if tier == "one_shot":
        return {"seconds": round(sec, 2), "scenes_per_s": round(len(entries) / sec, 3), "cached": bool(res.get("cached"))}
    sim_s = sum(e["steps"] for e in entries) / 10.0
    return {"seconds": round(sec, 2), "scenario_seconds_per_s": round(sim_s / sec, 3), "cached": bool(res.get("cached"))}


def run_tier(tier: str, bank, planners: dict, fcfg: FeatureConfig, settings: TierSettings, shard: Shard, quiet: bool = False,
             shard_dir: Path | None = None) -> dict:
    """{planner: result} for one tier (the IDM baseline, the EP reference, only if asked for)."""
    fn = run_one_shot if tier == "one_shot" else run_closed_loop_tier
    res = fn(bank, planners, fcfg, settings, shard, quiet=quiet, shard_dir=shard_dir,
             label="one-shot" if tier == "one_shot" else "closed-loop")
    if "idm" not in planners:
        res.pop("idm", None)
    return res


def entries_of(bank, tier: str, settings: TierSettings) -> list[dict]:
    return bank.one_shot if tier == "one_shot" else closed_loop_entries(bank, settings.closed_loop_scenarios)


def report_tier(tier: str, bank, res: dict, reference: str, settings: TierSettings) -> dict:
    entries = entries_of(bank, tier, settings)
    rep = tier_report(res, reference)
    rep["throughput"] = {name: _throughput(tier, r, entries) for name, r in res.items()}
    return rep


def evaluate_bank(bank, planners: dict, fcfg: FeatureConfig, tiers=TIERS, settings: TierSettings = TierSettings(),
                  reference: str | None = None, shard: Shard = Shard(), quiet: bool = False, shard_dir: Path | None = None) -> dict:
    """The report (see the module) of `planners` ({name: planner}) on the bank's tiers; deltas are
    against `reference` (default: the first planner)."""
    reference = reference or next(iter(planners))
    out = {"kind": REPORT_KIND, "bank": {"path": str(bank.path), "digest": bank.digest}, "settings": settings.key(),
           "features": fcfg.to_dict(), "reference": reference, "planners": list(planners)}
    for tier in tiers:
        res = run_tier(tier, bank, planners, fcfg, settings, shard, quiet, shard_dir=shard_dir)
        out[tier] = report_tier(tier, bank, res, reference, settings)
        out[tier]["per_scenario"] = {name: r["rows"] for name, r in res.items()}
    return out


def _ci(s: dict | None, digits: int = 2) -> str:
    if not s or s.get("mean") is None:
        return "-"
    if s.get("ci_low") is None:
        return f"{s['mean']:.{digits}f}"
    return f"{s['mean']:.{digits}f} [{s['ci_low']:.{digits}f}, {s['ci_high']:.{digits}f}]"


COLUMNS = (("PDMS", "pdms"), ("SM-PDMS", "sm_pdms"), ("NC", "nc"), ("DAC", "dac"), ("TTC", "ttc"), ("Comf.", "comfort"),
           ("EP", "ep"), ("at-fault coll. %", "collision_rate"))


def markdown(rep: dict) -> str:
    lines = [f"Benchmark bank `{rep['bank']['path']}` (digest {rep['bank']['digest']}); paired deltas against "
             f"**{rep['reference']}** (same scenes, same noise); 95 % intervals from a bootstrap over scenes (a scene's style "
             "variants and instants resampled together).", ""]
    for tier in TIERS:
        if tier not in rep:
            continue
        t = rep[tier]
        name = "One-shot (one plan, tracked 4 s, non-reactive agents)" if tier == "one_shot" else \
            f"Closed loop ({'reactive' if rep['settings'].get('reactive') else 'log-replay'} agents, re-planned at 10 Hz)"
        lines += [f"## {name}: {t['scenarios']} scenarios", "", "| planner | " + " | ".join(h for h, _ in COLUMNS) + " | throughput |",
                  "|---|" + "---:|" * (len(COLUMNS) + 1)]
        for p, m in t["planners"].items():
            tp = t["throughput"].get(p, {})
            rate = tp.get("scenes_per_s") or tp.get("scenario_seconds_per_s")
            unit = "scenes/s" if "scenes_per_s" in tp else "scenario-s/s"
            lines.append(f"| {p} | " + " | ".join(_ci(m.get(k)) for _, k in COLUMNS)
                         + (" | cached |" if tp.get("cached") else f" | {rate} {unit} |" if rate else " | - |"))
        if t["deltas"]:
            lines += ["", f"Deltas (planner - {t['reference']}):", "", "| planner | " + " | ".join(h for h, _ in COLUMNS) + " |",
                      "|---|" + "---:|" * len(COLUMNS)]
            for p, d in t["deltas"].items():
                lines.append(f"| {p} | " + " | ".join(_ci(d.get(k)) for _, k in COLUMNS) + " |")
            res = ", ".join(f"{p} +-{v['pdms_delta_half_width']:.2f}" for p, v in t["resolution"].items() if v.get("pdms_delta_half_width") is not None)
            lines += ["", f"What this comparison can resolve (PDMS delta 95 % half-width, points): {res}.", ""]
            kinds = list(t["composition"]["by_kind"]) + list(t["composition"]["by_style"])
            lines += ["PDMS delta by kind and style:", "", "| planner | " + " | ".join(f"{k} (n={t['composition']['by_kind'].get(k, t['composition']['by_style'].get(k))})" for k in kinds) + " |",
                      "|---|" + "---:|" * len(kinds)]
            for p, d in t["deltas"].items():
                cells = [_ci(d["by_kind"][k]["pdms"], 1) if k in d["by_kind"] else _ci(d["by_style"][k]["pdms"], 1) for k in kinds]
                lines.append(f"| {p} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)
