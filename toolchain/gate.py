"""Release gates over a `sddt validate` report: bounds from a TOML data file, regression against
a stored baseline report, results as JSON (machines), Markdown (people) and JUnit XML (CI: each
gate a test case). Fail closed: a missing, null or NaN metric fails its gate.

    [[gate]]        name, metric (dotted path), and one of max / min / equals
    [[regression]]  metric, better = "lower" | "higher", tolerance (relative), absolute (optional
                    slack in the metric's unit); the current value may be worse than the baseline's
                    by at most max(tolerance x |baseline|, absolute)

A gate whose metric is an interval (`{mean, ci_low, ci_high, half_width, n}`, the paired
statistics of `toolchain.evaluation.stats`) is resolved by the interval: it passes when the whole
interval is on the allowed side of the bound, fails when it is all outside, and is *inconclusive*
when it straddles the bound, which fails a release (fail closed) and says how many scenarios would
resolve it.

Both take an optional `range = [lo, hi]`: the metric's physical range. Without one it is inferred
from the metric's name (`physical_range`): latencies (ms), distances (m), sizes (bytes), step and
scene counts >= 0; rates, shares and fractions in [0, 1]; the evaluation's scores (pdms, nc, dac,
ttc, comfort, ep, sm_pdms; x 100) in [0, 100]; a metric under `delta` in [-(hi - lo), hi - lo].
A report value outside its range is bad input (the report is damaged or foreign), not a pass.

Everything else that is not what a gate can check is bad input too (`InputError`, exit 2): a gates
file that defines nothing to check, a bound that is not a finite number, `equals` that is not a
boolean, a boolean where a number is bounded (or the reverse), a report that is not strict JSON
(duplicate keys, NaN, huge integers, deep nesting; see strict_json), and an output that would
replace one of the inputs.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

from toolchain.atomic import atomic_file, out_dir_or_absent, write_json
from toolchain.errors import InputError
from toolchain.strict_json import load_file as _load_json

GATES_DIR = Path(__file__).resolve().parent / "gates"
DEFAULT_GATES = GATES_DIR / "default.toml"
# the shipped gates profiles: `default` (what a run on this 2-core CPU can resolve), `release` (the
# release bounds for runs on many processes or a GPU) and `smoke` (the smoke bank's few scenes);
# --gates takes a name or a TOML file
GATE_PROFILES = ("default", "release", "smoke")


def gates_path(spec: str | Path | None) -> Path:
    """A gates profile name (GATE_PROFILES) or a gates TOML file -> its path (None: the default)."""
    if spec is None or str(spec) == "":
        return DEFAULT_GATES
    if str(spec) in GATE_PROFILES:
        return GATES_DIR / f"{spec}.toml"
    p = Path(spec)
    if not p.is_file():
        raise InputError(p, f"is neither a gates profile ({', '.join(GATE_PROFILES)}) nor a gates TOML file")
    return p


GATE_KEYS = {"name", "metric", "max", "min", "equals", "range"}
REGRESSION_KEYS = {"metric", "better", "tolerance", "absolute", "range"}


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_range(path: Path, what: str, r) -> tuple[float, float] | None:
    if r is None:
        return None
    if not (isinstance(r, list) and len(r) == 2 and all(_is_num(x) and not math.isnan(x) for x in r) and r[0] < r[1]):
        raise InputError(path, f"{what}: range must be [lo, hi], two numbers with lo < hi (got {r!r})")
    return float(r[0]), float(r[1])


def _entries(path: Path, doc: dict, table: str) -> list[dict]:
    entries = doc.get(table, [])
    if not isinstance(entries, list):
        raise InputError(path, f"`{table}` must be an array of tables ([[{table}]] entries), not a {type(entries).__name__}")
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise InputError(path, f"{table} entry {i + 1} is {e!r}, not a table ([[{table}]] with its keys)")
    return entries


def load_gates(path: str | Path | None = None) -> dict:
    """The gates file (a profile name or a path; see gates_path): its [[gate]] and [[regression]]
    entries checked, and its [sequential] design (how the tiers' gates look and stop; None when the
    file has no such table: the tiers then run to their budget)."""
    path = gates_path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise InputError(path, f"cannot read the gates file ({e})") from None
    extra = set(doc) - {"gate", "regression", "sequential"}
    if extra:
        raise InputError(path, f"unknown tables {sorted(extra)} (expected [[gate]], [[regression]] and [sequential])")
    design = _sequential(path, doc.get("sequential"))
    gates, regressions = _entries(path, doc, "gate"), _entries(path, doc, "regression")
    if not gates and not regressions:
        raise InputError(path, "defines no [[gate]] and no [[regression]]: nothing to check (an empty gates file would pass anything)")
    names = set()
    for g in gates:
        bounds = [k for k in ("max", "min", "equals") if k in g]
        if not isinstance(g.get("name"), str) or not g["name"] or not isinstance(g.get("metric"), str) or not g["metric"] \
                or len(bounds) != 1 or set(g) - GATE_KEYS:
            raise InputError(path, f"gate {g!r} needs name, metric and exactly one of max / min / equals (and optionally range)")
        what = f"gate {g['name']!r}"
        if g["name"] in names:
            raise InputError(path, f"{what} is defined twice")
        names.add(g["name"])
        thr = g[bounds[0]]
        if bounds[0] == "equals":
            if not isinstance(thr, bool):
                raise InputError(path, f"{what}: equals must be true or false (a boolean metric), not {thr!r}")
            if "range" in g:
                raise InputError(path, f"{what}: a boolean gate (equals) has no range")
        elif not (_is_num(thr) and math.isfinite(thr)):
            raise InputError(path, f"{what}: {bounds[0]} must be a finite number, not {thr!r}")
        _check_range(path, what, g.get("range"))
    for r in regressions:
        if not isinstance(r.get("metric"), str) or not r["metric"] or r.get("better") not in ("lower", "higher") \
                or set(r) - REGRESSION_KEYS:
            raise InputError(path, f"regression {r!r} needs metric, better = lower|higher, tolerance (and optionally absolute, range)")
        what = f"regression {r['metric']!r}"
        for k in ("tolerance", "absolute"):
            if k in r and not (_is_num(r[k]) and math.isfinite(r[k]) and r[k] >= 0):
                raise InputError(path, f"{what}: {k} must be a finite number >= 0, not {r[k]!r}")
        _check_range(path, what, r.get("range"))
    return {"gate": gates, "regression": regressions, "path": str(path), "sequential": design,
            "profile": path.stem if path.parent == GATES_DIR else str(path)}


def _sequential(path: Path, table):
    from dataclasses import fields

    from toolchain.evaluation.sequential import SequentialDesign

    if table is None:
        return None
    if not isinstance(table, dict):
        raise InputError(path, "[sequential] must be a table")
    known = {f.name for f in fields(SequentialDesign)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise InputError(path, f"[sequential] has unknown keys {unknown} (known: {sorted(known)})")
    for k, v in table.items():
        want = float if k == "alpha" else str if k in ("spending", "fail_spending") else int
        if isinstance(v, bool) or not isinstance(v, (int, float) if want is float else want):
            raise InputError(path, f"[sequential] {k} must be {want.__name__}, got {v!r}")
    try:
        return SequentialDesign(**table)
    except ValueError as e:
        raise InputError(path, f"[sequential] {e}") from None


# ---- physical ranges -----------------------------------------------------------------------------
INF = math.inf
STATISTICS = {"median", "mean", "p50", "p90", "p99", "min", "max"}          # a statistic has its quantity's range
SCORES_X100 = {"pdms", "sm_pdms", "nc", "dac", "ttc", "comfort", "ep", "ttc_style", "comfort_style", "ep_style"}
NON_NEGATIVE_SUFFIXES = ("_ms", "_m", "_s", "_bytes", "_steps", "_count", "speed", "scenes", "scenarios", "candidates")


def physical_range(metric: str) -> tuple[float, float] | None:
    """The range a metric's value can physically take, inferred from its dotted name (None: unknown)."""
    parts = metric.split(".")
    leaf = parts[-1]
    if leaf in STATISTICS and len(parts) > 1:
        leaf = parts[-2]
    if any("error" in p for p in parts):                  # relative errors of the latency models: signed
        return None
    if leaf in SCORES_X100:
        r = (0.0, 100.0)
    elif leaf.endswith(("rate", "share", "fraction")):
        r = (0.0, 1.0)
    elif leaf in ("ms", "bytes", "ade", "fde") or leaf.endswith(NON_NEGATIVE_SUFFIXES) or parts[0] == "latency":
        r = (0.0, INF)
    else:
        return None
    if "delta" in parts[:-1]:
        span = r[1] - r[0]
        r = (-span, span)
    return r


def _range_of(entry: dict) -> tuple[float, float] | None:
    r = entry.get("range")
    return (float(r[0]), float(r[1])) if r is not None else physical_range(entry["metric"])


def _value(doc: dict, metric: str, where, rng, boolean: bool, what: str):
    """The metric's value: None when missing, null or not finite (fails closed); anything that is
    not a value this gate can check, or a number outside its physical range, is bad input."""
    v = lookup(doc, metric)
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return None
    if boolean:
        if not isinstance(v, bool):
            raise InputError(where, f"{metric} is {v!r}, not true or false as {what} (equals) needs")
        return v
    if isinstance(v, bool):
        raise InputError(where, f"{metric} is {json.dumps(v)}, a boolean, but {what} bounds a number")
    if not _is_num(v):
        raise InputError(where, f"{metric} is a {type(v).__name__} ({json.dumps(v, default=str)[:40]}), not a number")
    if rng is not None and not rng[0] <= v <= rng[1]:
        raise InputError(where, f"{metric} = {v!r} is outside its physical range [{rng[0]:g}, {rng[1]:g}] ({what})")
    return v


def lookup(report: dict, dotted: str):
    cur = report
    for part in dotted.split("."):
        if isinstance(cur, dict) and part in cur:
            cur = cur[part]
        else:
            return None
    return cur


INTERVAL_KEYS = {"mean", "ci_low", "ci_high", "half_width", "n"}


def _interval_gate(g: dict, kind: str, stat: dict, where, what: str) -> dict:
    """A bound on an interval metric, resolved by its interval (fail closed when inconclusive)."""
    from toolchain.evaluation.stats import resolve

    rng = _range_of(g)
    for k in ("mean", "ci_low", "ci_high"):
        v = stat.get(k)
        if v is not None and (isinstance(v, bool) or not _is_num(v)):
            raise InputError(where, f"{g['metric']}.{k} is {v!r}, not a number ({what})")
        if v is not None and rng is not None and math.isfinite(v) and not rng[0] <= v <= rng[1]:   # NaN: fails closed below
            raise InputError(where, f"{g['metric']}.{k} = {v!r} is outside its physical range [{rng[0]:g}, {rng[1]:g}] ({what})")
    thr = g[kind]
    r = resolve(stat, **{kind: thr})
    lo, hi, n = stat.get("ci_low"), stat.get("ci_high"), stat.get("n")
    shown = "no interval" if lo is None else f"95 % interval [{lo:.4g}, {hi:.4g}], n = {n}"
    why = {"pass": "", "fail": f"{shown}: outside the bound {thr:.6g}",
           "inconclusive": f"inconclusive: {shown} straddles {thr:.6g}"
                           + (f"; about {r['scenarios_to_resolve']} scenarios would resolve it" if r.get("scenarios_to_resolve") else "")}
    mean = stat.get("mean")
    mean = mean if _is_num(mean) and not isinstance(mean, bool) and math.isfinite(mean) else None
    margin = None if mean is None else round((thr - mean) if kind == "max" else (mean - thr), 6)
    return {"name": g["name"], "metric": g["metric"], "value": mean, "bound": kind, "threshold": thr, "margin": margin,
            "interval": None if lo is None else [lo, hi], "n": n, "verdict": r["verdict"],
            "scenarios_to_resolve": r.get("scenarios_to_resolve"), "passed": r["verdict"] == "pass", "reason": why[r["verdict"]]}


def evaluate_gates(report: dict, gates: dict, baseline: dict | None = None,
                   report_where: str | Path = "report", baseline_where: str | Path = "baseline") -> list[dict]:
    results = []
    for g in gates["gate"]:
        kind = next(k for k in ("max", "min", "equals") if k in g)
        thr = g[kind]
        raw = lookup(report, g["metric"])
        if isinstance(raw, dict) and INTERVAL_KEYS <= set(raw) and kind != "equals":
            results.append(_interval_gate(g, kind, raw, report_where, f"gate {g['name']!r}"))
            continue
        v = _value(report, g["metric"], report_where, _range_of(g), kind == "equals", f"gate {g['name']!r}")
        if v is None:
            ok, margin, why = False, None, "metric missing, null or not finite"
        elif kind == "equals":
            ok, margin, why = v is thr, None, "" if v is thr else f"{json.dumps(v)} != {json.dumps(thr)}"
        else:
            margin = (thr - v) if kind == "max" else (v - thr)
            ok = margin >= 0
            why = "" if ok else f"{v:.6g} {'>' if kind == 'max' else '<'} {thr:.6g}"
        results.append({"name": g["name"], "metric": g["metric"], "value": v, "bound": kind, "threshold": thr,
                        "margin": None if margin is None else round(margin, 6), "passed": bool(ok), "reason": why})
    if baseline is not None:
        for r in gates["regression"]:
            rng, what = _range_of(r), f"regression {r['metric']!r}"
            v = _value(report, r["metric"], report_where, rng, False, what)
            b = _value(baseline, r["metric"], baseline_where, rng, False, what)
            slack = None
            if v is None or b is None:
                ok, margin, why = False, None, "metric missing, null or not finite in the report or the baseline"
            else:
                slack = max(float(r.get("tolerance", 0.0)) * abs(b), float(r.get("absolute", 0.0)))
                worse = (v - b) if r["better"] == "lower" else (b - v)
                margin = slack - worse
                ok = margin >= 0
                why = "" if ok else f"{v:.6g} vs baseline {b:.6g}: worse by {worse:.6g} (allowed {slack:.6g})"
            results.append({"name": f"regression.{r['metric']}", "metric": r["metric"], "value": v, "baseline": b,
                            "bound": f"{r['better']} is better", "threshold": None if slack is None else round(slack, 6),
                            "margin": None if margin is None else round(margin, 6), "passed": bool(ok), "reason": why})
    return results


def junit_xml(results: list[dict], suite: str = "sddt.gates") -> str:
    failures = sum(not r["passed"] for r in results)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f'<testsuites name={quoteattr(suite)} tests="{len(results)}" failures="{failures}">',
             f'  <testsuite name={quoteattr(suite)} tests="{len(results)}" failures="{failures}" errors="0" skipped="0">']
    for r in results:
        lines.append(f'    <testcase classname={quoteattr(suite)} name={quoteattr(r["name"])} time="0">')
        lines.append(f'      <system-out>{escape(json.dumps({k: r[k] for k in ("metric", "value", "threshold", "margin")}, default=str))}</system-out>')
        if not r["passed"]:
            lines.append(f'      <failure message={quoteattr(r["reason"])} type="GateFailed">{escape(r["reason"])}</failure>')
        lines.append("    </testcase>")
    lines += ["  </testsuite>", "</testsuites>", ""]
    return "\n".join(lines)


def markdown(results: list[dict], profile: str | None = None) -> str:
    failed = [r["name"] for r in results if not r["passed"]]
    head = f"# Gates: {'PASS' if not failed else 'FAIL'} ({len(results) - len(failed)} of {len(results)} passed)"
    lines = [head, ""] + ([f"Gates profile: `{profile}`.", ""] if profile else [])
    lines += ["| gate | value | 95 % interval | n | bound | threshold | margin | result |", "|---|---:|---|---:|---|---:|---:|---|"]
    for r in results:
        val = "missing" if r["value"] is None else (f"{r['value']:.4g}" if isinstance(r["value"], float) else str(r["value"]))
        iv = r.get("interval")
        iv = "" if not iv else f"[{iv[0]:.4g}, {iv[1]:.4g}]"
        lines.append(f"| {r['name']} | {val} | {iv} | {r.get('n') or ''} | {r['bound']} | {r['threshold']} | "
                     f"{'' if r['margin'] is None else r['margin']} | {'pass' if r['passed'] else 'FAIL: ' + r['reason']} |")
    return "\n".join(lines)


OUTPUT_FILES = ("gates.json", "gates.md", "junit.xml")


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name the same file (hard and symbolic links included)."""
    a, b = Path(a), Path(b)
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def check_outputs(outputs: list[str | Path], inputs: dict[str, str | Path | None]) -> None:
    """Refuse (bad input) an output that would replace one of the inputs."""
    for o in outputs:
        for label, i in inputs.items():
            if i is not None and same_file(o, i):
                raise InputError(o, f"is the {label} this command reads; writing it would replace its input (choose another path)")


def check_out_dir(out: str | Path) -> Path:
    return out_dir_or_absent(out, "gates.json, gates.md and junit.xml")


def write_gate_outputs(out: str | Path, results: list[dict], meta: dict) -> dict:
    out = check_out_dir(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(out, f"cannot create the output directory ({e.strerror or e})") from None
    obj = dict(meta, passed=all(r["passed"] for r in results), failed=[r["name"] for r in results if not r["passed"]],
               gates=results)
    write_json(out / "gates.json", obj)
    with atomic_file(out / "gates.md", "w") as f:
        f.write(markdown(results, meta.get("profile")) + "\n")
    with atomic_file(out / "junit.xml", "w") as f:
        f.write(junit_xml(results))
    return obj


def run_gates(report_path: str | Path, out: str | Path, gates: str | Path | None = None,
              baseline_path: str | Path | None = None) -> dict:
    """Read the report (and baseline), evaluate the gates file, write gates.json / gates.md /
    junit.xml into `out`; returns the gates.json object (with `gates`: every result). Inputs are
    checked before anything is written, and no output may replace an input."""
    out = check_out_dir(out)
    gates_file = gates_path(gates)
    check_outputs([out / n for n in OUTPUT_FILES], {"report": report_path, "baseline": baseline_path, "gates file": gates_file})
    report = read_report(report_path)
    gates = load_gates(gates_file)
    if not gates["gate"] and baseline_path is None:
        raise InputError(gates_file, "has only [[regression]] checks and no --baseline was given: nothing to check")
    baseline = read_report(baseline_path) if baseline_path is not None else None
    results = evaluate_gates(report, gates, baseline, report_where=report_path,
                             baseline_where=baseline_path if baseline_path is not None else "baseline")
    return write_gate_outputs(out, results, {"report": str(report_path), "gates_file": gates["path"], "profile": gates["profile"],
                                             "baseline": None if baseline_path is None else str(baseline_path)})


def read_report(path: str | Path) -> dict:
    """A `sddt validate` report, parsed strictly (strict_json: duplicate keys, NaN, huge integers
    and deep nesting are refused)."""
    path = Path(path)
    try:
        rep = _load_json(path, "JSON")
    except InputError as e:
        if e.message == "no such file":
            raise InputError(path, "no such report") from None
        raise InputError(path, e.message.replace("is not valid JSON", "is not a JSON report", 1)) from None
    if not isinstance(rep, dict) or rep.get("kind") != "sdd-validate-report":
        raise InputError(path, "is not a `sddt validate` report")
    return rep
