"""`sddt evaluate`: score planners on a split's scenarios, closed or open loop, and print the
paper's Table I (NC, DAC, TTC, Comf., EP, SM-PDMS, overall and per style) and the Val14 part of
Table II (PDMS in the Score column's place, Collisions, TTC, Drivable, Comfort, Progress)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from toolchain.atomic import sha256_file
from toolchain.dataset.features import FeatureConfig
from toolchain.dataset.loader import read_manifest
from toolchain.errors import InputError
from toolchain.evaluation.baselines import IDMPlanner
from toolchain.evaluation.closed_loop import open_loop_plans, run_closed_loop
from toolchain.evaluation.metrics import MetricConfig, displacement_errors, route_progress, score_trajectory, style_statistics
from toolchain.evaluation.record import safe_name, write_rollout
from toolchain.evaluation.scenario import make_scenarios
from toolchain.logformat.reader import read_log
from toolchain.logformat.topics import STYLES

TABLE1 = (("NC", "nc"), ("DAC", "dac"), ("TTC", "ttc_style"), ("Comf.", "comfort_style"), ("EP", "ep_style"), ("SM-PDMS", "sm_pdms"))
TABLE2 = (("PDMS", "pdms"), ("Collisions", "nc"), ("TTC", "ttc"), ("Drivable", "dac"), ("Comfort", "comfort"), ("Progress", "ep"))


def split_logs(data_dir: str | Path, split: str, logs_dir: str | Path | None = None):
    manifest = read_manifest(data_dir)
    if split not in manifest["splits"]:
        raise InputError(data_dir, f"unknown split {split!r}")
    base = Path(logs_dir or manifest.get("logs_dir", ""))
    if not base.is_dir():
        raise InputError(data_dir, f"the dataset's logs directory {str(base)!r} is not there; pass --logs DIR")
    logs = []
    for src in manifest["sources"]:
        if src["split"] != split:
            continue
        p = base / src["file"]
        if not p.exists():
            raise InputError(p, "a log of the dataset is missing")
        if sha256_file(p) != src["sha256"]:
            raise InputError(p, "this log differs from the one the dataset was built from (SHA-256 mismatch)")
        logs.append(read_log(p))
    if not logs:
        raise InputError(data_dir, f"the {split} split has no logs")
    return logs, FeatureConfig(**manifest["config"]["features"])


def _features_dict(f: dict) -> dict:
    """Feature settings with the defaults of settings an older writer did not record."""
    try:
        return FeatureConfig(**f).to_dict()
    except (TypeError, ValueError):
        return dict(f)


def check_features(data_dir, dataset_features: dict, planners: dict) -> None:
    """A model planning on samples cut with other feature settings (stride, max_agents, agent_range,
    ...) than it was trained on is refused: InputError naming the dataset and the differing keys.
    A planner declares its training settings as a `features` attribute (the model meta's)."""
    ours = _features_dict(dataset_features)
    for name, planner in planners.items():
        theirs = getattr(planner, "features", None)
        if theirs is None:
            continue
        theirs = _features_dict(theirs)
        diff = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
        if diff:
            what = ", ".join(f"{k} {ours.get(k)!r} (model {theirs.get(k)!r})" for k in diff)
            raise InputError(data_dir, f"was built with other feature settings than planner {name!r} was trained on: {what}; "
                                       "rebuild it with the model's settings (sddt data build --stride/--max-agents/--agent-range)")


def _mean(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else float("nan")


def summarise(rows: list[dict]) -> dict:
    out = {"scenarios": len(rows)}
    for _, key in TABLE1 + TABLE2:
        out[key] = round(100 * _mean(rows, key), 2)
    for key in ("ade", "fde", "speed", "abs_acc", "headway", "progress_m"):
        v = _mean(rows, key)
        out[key] = None if not np.isfinite(v) else round(v, 3)
    out["collision_rate"] = round(float(np.mean([r["nc"] < 1 for r in rows])) if rows else float("nan"), 4)
    return out


def _by_style(rows):
    return {s: summarise([r for r in rows if r["style"] == s]) for s in STYLES if any(r["style"] == s for r in rows)}


def evaluate(planners: dict, data_dir, split: str = "test", mode: str = "closed", style: str = "all",
             duration: float = 15.0, reactive: bool = False, seed: int = 0, logs_dir=None, quiet: bool = False,
             metric_cfg: MetricConfig = MetricConfig(), open_every: int = 10, record_dir=None, per_log: int = 2,
             rollout_sink=None) -> dict:
    """Score `planners` ({name: planner}) on the split's scenarios. `record_dir` (closed loop):
    write every rollout to RECORD_DIR/<planner>/<scenario>.mcap. `rollout_sink(name, rollouts,
    rows)` (closed loop): called with each planner's rollouts (their plans kept) and metric rows,
    for recordings and renders."""
    if mode not in ("closed", "open"):
        raise InputError(None, f"unknown mode {mode!r} (closed or open)")
    if style != "all" and style not in STYLES:
        raise InputError(None, f"unknown style {style!r} (all, {', '.join(STYLES)})")
    manifest = read_manifest(data_dir)
    check_features(data_dir, manifest.get("config", {}).get("features", {}), planners)
    logs, fcfg = split_logs(data_dir, split, logs_dir)
    scenarios = make_scenarios(logs, duration, fcfg.history, max_per_log=per_log)
    if style != "all":
        scenarios = [sc for sc in scenarios if sc.style == style]
    if not scenarios:
        raise InputError(data_dir, f"no {duration:g}-s scenario fits the {split} logs")
    t0 = time.perf_counter()
    results: dict = {"split": split, "mode": mode, "reactive": reactive, "duration_s": duration, "style": style, "per_log": per_log,
                     "scenarios": len(scenarios), "planners": {}}
    idm = IDMPlanner()
    if mode == "closed":
        ref = {}
        idm_roll = run_closed_loop(scenarios, idm, fcfg, reactive=reactive, seed=seed, quiet=True)
        for sc, r in zip(scenarios, idm_roll):
            ref[sc.name] = max(route_progress(sc.expert, sc.route()), route_progress(r.trajectory, sc.route()))
        for name, planner in planners.items():
            keep = record_dir is not None or rollout_sink is not None
            if name == "idm" and not keep:
                roll = idm_roll
            else:
                roll = run_closed_loop(scenarios, planner, fcfg, reactive=reactive, seed=seed, quiet=quiet,
                                       label=f"closed-loop {name}", record_plans=keep)
            rows = []
            for sc, r in zip(scenarios, roll):
                m = score_trajectory(r.trajectory, sc.log.ego_size, r.agents, sc.log.map.drivable_area, sc.route(),
                                     ref[sc.name], sc.style, metric_cfg)
                m["ade"], m["fde"] = displacement_errors(r.trajectory, sc.expert)
                m.update(style_statistics(r.trajectory, r.agents, sc.log.ego_size))
                m.update(style=sc.style, scenario=sc.name)
                rows.append(m)
                if record_dir is not None:
                    write_rollout(Path(record_dir) / safe_name(name) / f"{safe_name(sc.name)}.mcap", r, name, m,
                                  {"reactive": reactive, "seed": seed})
            results["planners"][name] = {"overall": summarise(rows), "by_style": _by_style(rows), "per_scenario": _slim(rows)}
            if rollout_sink is not None:
                rollout_sink(name, roll, rows)
    else:
        F = fcfg.future
        idm_plans = {(sc.name, f): tr for sc, f, tr in open_loop_plans(scenarios, idm, fcfg, open_every, seed, True)}
        for name, planner in planners.items():
            plans = open_loop_plans(scenarios, planner, fcfg, open_every, seed, quiet)
            rows = []
            for sc, f, traj in plans:
                frames = np.arange(f, f + F + 1)
                agents = sc.agents(frames)
                route = sc.route()
                expert = sc.log.ego[frames, :3]
                ref = max(route_progress(expert, route), route_progress(idm_plans[(sc.name, f)], route))
                m = score_trajectory(traj, sc.log.ego_size, agents, sc.log.map.drivable_area, route, ref, sc.style, metric_cfg)
                m["ade"], m["fde"] = displacement_errors(traj[1:], expert[1:])
                m.update(style_statistics(traj, agents, sc.log.ego_size))
                m.update(style=sc.style, scenario=f"{sc.name}+{f - sc.start}")
                rows.append(m)
            results["planners"][name] = {"overall": summarise(rows), "by_style": _by_style(rows), "per_scenario": _slim(rows)}
    # the expert's own style statistics, for style alignment
    exp_rows = []
    for sc in scenarios:
        st = style_statistics(sc.expert, sc.agents(), sc.log.ego_size)
        exp_rows.append(dict(st, style=sc.style))
    results["expert_style"] = {s: {k: _round(np.nanmean([r[k] for r in exp_rows if r["style"] == s])) for k in ("speed", "abs_acc", "headway")}
                               for s in STYLES if any(r["style"] == s for r in exp_rows)}
    results["wall_s"] = round(time.perf_counter() - t0, 1)
    return results


def _round(v):
    return None if not np.isfinite(v) else round(float(v), 3)


def _slim(rows):
    keys = ("scenario", "style", "pdms", "sm_pdms", "nc", "dac", "ttc", "comfort", "ep", "ade", "fde", "speed", "progress_m")
    return [{k: (round(r[k], 4) if isinstance(r[k], float) else r[k]) for k in keys} for r in rows]


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.2f}"


def markdown(results: dict, sampler_note: str = "") -> str:
    lines = [f"Evaluation: {results['split']} split, {results['mode']}-loop"
             + (" (reactive agents)" if results.get("reactive") else "")
             + f", {results['scenarios']} scenarios of {results['duration_s']:g} s" + (f"; {sampler_note}" if sampler_note else ""), ""]
    lines.append("Table I (style-modulated; scores x 100)")
    lines.append("")
    lines.append("| Planner | " + " | ".join(h for h, _ in TABLE1) + " |")
    lines.append("|---" * (len(TABLE1) + 1) + "|")
    for name, res in results["planners"].items():
        for tag, summ in [(name, res["overall"])] + [(f"{name} ({s[0].upper()})", v) for s, v in res["by_style"].items()]:
            lines.append(f"| {tag} | " + " | ".join(_fmt(summ[k]) for _, k in TABLE1) + " |")
    lines += ["", "Table II (Val14 columns; scores x 100; the score is PDMS, not nuPlan's closed-loop score: docs/evaluation.md)", ""]
    lines.append("| Planner | " + " | ".join(h for h, _ in TABLE2) + " | ADE (m) | FDE (m) |")
    lines.append("|---" * (len(TABLE2) + 3) + "|")
    for name, res in results["planners"].items():
        o = res["overall"]
        lines.append(f"| {name} | " + " | ".join(_fmt(o[k]) for _, k in TABLE2) + f" | {_fmt(o['ade'])} | {_fmt(o['fde'])} |")
    lines += ["", "Style alignment (mean speed m/s, mean |a_lon| m/s^2, median time headway s)", ""]
    lines.append("| | " + " | ".join(f"{s} speed / acc / headway" for s in results["expert_style"]) + " |")
    lines.append("|---" * (len(results["expert_style"]) + 1) + "|")
    rows = [("expert", results["expert_style"])] + [(n, r["by_style"]) for n, r in results["planners"].items()]
    for name, by in rows:
        cells = []
        for s in results["expert_style"]:
            v = by.get(s, {})
            cells.append(" / ".join("-" if v.get(k) is None else f"{v[k]:.2f}" for k in ("speed", "abs_acc", "headway")))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
