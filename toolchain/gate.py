"""Release gates over a `sddt validate` report: bounds from a TOML data file, regression against
a stored baseline report, results as JSON (machines), Markdown (people) and JUnit XML (CI: each
gate a test case). Fail closed: a missing, null or NaN metric fails its gate.

    [[gate]]        name, metric (dotted path), and one of max / min / equals
    [[regression]]  metric, better = "lower" | "higher", tolerance (relative), absolute (optional
                    slack in the metric's unit); the current value may be worse than the baseline's
                    by at most max(tolerance x |baseline|, absolute)
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

from toolchain.atomic import atomic_file, write_json
from toolchain.errors import InputError

DEFAULT_GATES = Path(__file__).resolve().parent / "gates" / "default.toml"


def load_gates(path: str | Path | None = None) -> dict:
    path = Path(path) if path is not None else DEFAULT_GATES
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise InputError(path, f"cannot read the gates file ({e})") from None
    extra = set(doc) - {"gate", "regression"}
    if extra:
        raise InputError(path, f"unknown tables {sorted(extra)} (expected [[gate]] and [[regression]])")
    for g in doc.get("gate", []):
        bounds = [k for k in ("max", "min", "equals") if k in g]
        if not isinstance(g.get("name"), str) or not isinstance(g.get("metric"), str) or len(bounds) != 1 \
                or set(g) - {"name", "metric", "max", "min", "equals"}:
            raise InputError(path, f"gate {g!r} needs name, metric and exactly one of max / min / equals")
    for r in doc.get("regression", []):
        if not isinstance(r.get("metric"), str) or r.get("better") not in ("lower", "higher") \
                or set(r) - {"metric", "better", "tolerance", "absolute"}:
            raise InputError(path, f"regression {r!r} needs metric, better = lower|higher, tolerance")
    return {"gate": doc.get("gate", []), "regression": doc.get("regression", []), "path": str(path)}


def lookup(report: dict, dotted: str):
    cur = report
    for part in dotted.split("."):
        if isinstance(cur, dict) and part in cur:
            cur = cur[part]
        else:
            return None
    return cur


def _number(v):
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)) and math.isfinite(v):
        return v
    return None


def evaluate_gates(report: dict, gates: dict, baseline: dict | None = None) -> list[dict]:
    results = []
    for g in gates["gate"]:
        v = _number(lookup(report, g["metric"]))
        kind = next(k for k in ("max", "min", "equals") if k in g)
        thr = g[kind]
        if v is None:
            ok, margin, why = False, None, "metric missing, null or not finite"
        elif kind == "equals":
            ok, margin, why = v == thr, None, "" if v == thr else f"{v!r} != {thr!r}"
        elif isinstance(v, bool):
            ok, margin, why = False, None, "boolean metric needs an `equals` bound"
        else:
            margin = (thr - v) if kind == "max" else (v - thr)
            ok = margin >= 0
            why = "" if ok else f"{v:.6g} {'>' if kind == 'max' else '<'} {thr:.6g}"
        results.append({"name": g["name"], "metric": g["metric"], "value": v, "bound": kind, "threshold": thr,
                        "margin": None if margin is None else round(margin, 6), "passed": bool(ok), "reason": why})
    if baseline is not None:
        for r in gates["regression"]:
            v, b = _number(lookup(report, r["metric"])), _number(lookup(baseline, r["metric"]))
            slack = None
            if v is None or b is None or isinstance(v, bool) or isinstance(b, bool):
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


def markdown(results: list[dict]) -> str:
    failed = [r["name"] for r in results if not r["passed"]]
    head = f"# Gates: {'PASS' if not failed else 'FAIL'} ({len(results) - len(failed)} of {len(results)} passed)"
    lines = [head, "", "| gate | value | bound | threshold | margin | result |", "|---|---:|---|---:|---:|---|"]
    for r in results:
        val = "missing" if r["value"] is None else (f"{r['value']:.4g}" if isinstance(r["value"], float) else str(r["value"]))
        lines.append(f"| {r['name']} | {val} | {r['bound']} | {r['threshold']} | {'' if r['margin'] is None else r['margin']} | "
                     f"{'pass' if r['passed'] else 'FAIL: ' + r['reason']} |")
    return "\n".join(lines)


def write_gate_outputs(out: str | Path, results: list[dict], meta: dict) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    obj = dict(meta, passed=all(r["passed"] for r in results), failed=[r["name"] for r in results if not r["passed"]],
               gates=results)
    write_json(out / "gates.json", obj)
    with atomic_file(out / "gates.md", "w") as f:
        f.write(markdown(results) + "\n")
    with atomic_file(out / "junit.xml", "w") as f:
        f.write(junit_xml(results))
    return obj


def run_gates(report_path: str | Path, out: str | Path, gates_path: str | Path | None = None,
              baseline_path: str | Path | None = None) -> dict:
    """Read the report (and baseline), evaluate the gates file, write gates.json / gates.md /
    junit.xml into `out`; returns the gates.json object (with `gates`: every result)."""
    report = read_report(report_path)
    gates = load_gates(gates_path)
    baseline = read_report(baseline_path) if baseline_path is not None else None
    results = evaluate_gates(report, gates, baseline)
    return write_gate_outputs(out, results, {"report": str(report_path), "gates_file": gates["path"],
                                             "baseline": None if baseline_path is None else str(baseline_path)})


def read_report(path: str | Path) -> dict:
    path = Path(path)
    try:
        rep = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "no such report") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"is not a JSON report ({e})") from None
    if not isinstance(rep, dict) or rep.get("kind") != "sdd-validate-report":
        raise InputError(path, "is not a `sddt validate` report")
    return rep
