"""What a bank can resolve: the spread of a paired one-shot delta, how correlated the rows of one
scene are, and the rows a target half-width needs (the numbers behind the bank's design, on the
results page):

    python bench/bank_power.py --report EVAL/report.json [--report EVAL_SEED1/report.json] [--metric pdms] [--target 0.25]

Each --report is a `sddt evaluate --bank` (or validate rows file, `OUT/one_shot_rows.json`) of two
planners on the same bank; the delta is the second planner minus the first, per row. With two
reports of the same planners and bank under two noise seeds (`--seed`), also the correlation of a
row with itself under other noise. Correlations: between the style rows of one scene at one
instant, between two instants of one log, and the one-way intra-scene correlation over all of a
scene's rows; the half-width is the cluster-robust 1.96 se (scenes as clusters), and the rows a
target needs follow from it as 1 / sqrt(rows).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from toolchain.evaluation.sequential import cluster_mean  # noqa: E402


def rows_of(path: Path) -> dict:
    doc = json.loads(Path(path).read_text())
    if "one_shot" in doc and "per_scenario" in doc["one_shot"]:
        return doc["one_shot"]["per_scenario"]
    return doc["rows"]


def deltas(rows: dict, metric: str, planners: list[str] | None) -> tuple[np.ndarray, list[dict]]:
    names = planners or [n for n in rows if n != "idm"][:2]
    a, b = rows[names[0]], rows[names[1]]
    if [r["id"] for r in a] != [r["id"] for r in b]:
        raise SystemExit("the two planners' rows are not on the same entries")
    return np.array([100 * (y[metric] - x[metric]) for x, y in zip(a, b)]), a


def corr(x, y) -> float | None:
    return None if len(x) < 3 else round(float(np.corrcoef(x, y)[0, 1]), 4)


def icc(d: np.ndarray, clusters: list[str]) -> float:
    """One-way ANOVA intra-cluster correlation (clusters of unequal size: the mean size)."""
    _, inv = np.unique(clusters, return_inverse=True)
    n = np.bincount(inv)
    m = np.bincount(inv, d) / n
    k = n.mean()
    msb = (n * (m - d.mean()) ** 2).sum() / (len(n) - 1)
    msw = ((d - m[inv]) ** 2).sum() / (len(d) - len(n))
    return float((msb - msw) / (msb + (k - 1) * msw))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", type=Path, action="append", required=True, help="one or two reports (two noise seeds)")
    ap.add_argument("--planners", default=None, help="reference,planner (default: the first two that are not idm)")
    ap.add_argument("--metric", default="pdms")
    ap.add_argument("--target", type=float, default=0.25, help="the half-width to plan rows for (points)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    planners = a.planners.split(",") if a.planners else None
    d, ref = deltas(rows_of(a.report[0]), a.metric, planners)
    scene = [str(r.get("scene", r["id"])) for r in ref]
    frame = [r["id"].rsplit("@", 1)[1] for r in ref]
    log = [r["id"].rsplit("@", 1)[0] for r in ref]
    style = [r["style"] for r in ref]
    m, se, C = cluster_mean(d, scene)
    out = {"rows": len(d), "scenes": C, "mean": round(m, 4), "row_sd": round(float(d.std(ddof=1)), 3),
           "half_width": round(1.96 * se, 4), "icc_scene": round(icc(d, scene), 4)}
    by_si: dict = {}
    for i, (s, f) in enumerate(zip(scene, frame)):
        by_si.setdefault((s, f), []).append(i)
    pairs = [(g[x], g[y]) for g in by_si.values() for x in range(len(g)) for y in range(x + 1, len(g))]
    out["corr_styles"] = corr(d[[p[0] for p in pairs]], d[[p[1] for p in pairs]]) if pairs else None
    by_log: dict = {}
    for i, lg in enumerate(log):
        by_log.setdefault(lg, []).append(i)
    pairs = [(g[0], g[1]) for g in by_log.values() if len(g) >= 2]
    out["corr_instants"] = corr(d[[p[0] for p in pairs]], d[[p[1] for p in pairs]]) if pairs else None
    if len(a.report) > 1:
        d2, ref2 = deltas(rows_of(a.report[1]), a.metric, planners)
        if [r["id"] for r in ref2] != [r["id"] for r in ref]:
            raise SystemExit("the two reports are not on the same entries")
        out["corr_seeds"] = corr(d, d2)
    out["rows_for_target"] = int(math.ceil(len(d) * (1.96 * se / a.target) ** 2))
    out["styles"] = sorted(set(style))
    if a.json:
        print(json.dumps(out, indent=2))
        return
    for k, v in out.items():
        print(f"{k:18s} {v}")


if __name__ == "__main__":
    main()
