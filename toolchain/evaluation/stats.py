"""Paired statistics for planner comparisons: a stratified bootstrap of per-scenario scores.

Two planners are compared on the same scenarios with the same noise (common random numbers), so
what varies between them is read from the per-scenario differences d_i = b_i - a_i, not from the
two means' separate spreads: scenario difficulty cancels. Each scenario belongs to a stratum (its
kind and style); a bootstrap replicate resamples scenarios with replacement *within* each stratum
(the bank's composition is fixed by design, not sampled), and the statistic is the mean over all
scenarios, i.e. the strata weighted by their sizes. The interval is the percentile interval of
`n_boot` replicates drawn from a fixed seed, so a report is reproducible bit for bit.

Every metric and delta is reported as {mean, ci_low, ci_high, half_width, n}; a bound is then
resolved by the interval (`resolve`): pass when the whole interval is on the allowed side, fail
when the whole interval is outside, inconclusive when it straddles the bound, with an estimate of
the scenarios that would resolve it (the half-width shrinks as 1 / sqrt(n)).

Strata smaller than MIN_STRATUM are pooled (a stratum of one would add no variance). Values that
are not independent (a bank's entries of one scene: its three style variants, its instants, its
windows) are resampled as whole clusters instead (`clusters`): the interval is then as wide as the
number of independent scenes warrants, not the number of rows. A known
limit: a sample with no variance at all (300 scenarios, not one collision flipped) gets a
zero-width interval; for rare events that says "not seen", not "impossible" (the rule of three:
a true rate up to 3 / n is consistent with zero events in n).
"""

from __future__ import annotations

import builtins
import math
from collections import defaultdict

import numpy as np

N_BOOT = 2000
SEED = 20261216
LEVEL = 0.95
MIN_STRATUM = 5     # smaller strata are pooled: a stratum of one resamples to itself and adds no variance


def _groups(n: int, strata) -> list[np.ndarray]:
    if strata is None:
        return [np.arange(n)]
    if len(strata) != n:
        raise ValueError(f"{len(strata)} strata labels for {n} values")
    by = defaultdict(list)
    for i, s in enumerate(strata):
        by[s].append(i)
    groups = [np.asarray(by[k]) for k in sorted(by, key=str)]
    small = [g for g in groups if len(g) < MIN_STRATUM]
    if len(small) > 1 or (small and len(groups) > 1):
        pooled = np.sort(np.concatenate(small))
        groups = [g for g in groups if len(g) >= MIN_STRATUM]
        if len(pooled) < MIN_STRATUM and groups:         # still too small: joins the smallest large stratum
            groups.sort(key=len)
            groups[0] = np.sort(np.concatenate([groups[0], pooled]))
        else:
            groups.append(pooled)
    return groups


def describe(values) -> dict:
    """A sample's spread without an interval (per-scene ADE, waypoint errors): median, mean, p90, max
    and n, rounded to 4 decimals; the one summary every report of plan distances uses."""
    a = np.asarray(values, dtype=np.float64)
    return {"median": round(float(np.median(a)), 4), "mean": round(float(a.mean()), 4),
            "p90": round(float(np.percentile(a, 90)), 4), "max": round(float(a.max()), 4), "n": int(a.size)}


def bootstrap_means(values, strata=None, n_boot: int = N_BOOT, seed: int = SEED, clusters=None) -> np.ndarray:
    """(n_boot,) means of stratified bootstrap replicates of `values` (each stratum resampled
    with replacement to its own size). `clusters` (a label per value, instead of strata): whole
    clusters are resampled, each replicate the mean over the values of the clusters drawn."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or not np.isfinite(v).all():
        raise ValueError("values must be a 1-d array of finite numbers")
    rng = np.random.default_rng(seed)
    if clusters is not None:
        if strata is not None:
            raise ValueError("give strata or clusters, not both")
        if len(clusters) != len(v):
            raise ValueError(f"{len(clusters)} cluster labels for {len(v)} values")
        _, inv = np.unique(np.asarray([str(c) for c in clusters]), return_inverse=True)
        sums, counts = np.bincount(inv, weights=v), np.bincount(inv).astype(np.float64)
        draw = rng.integers(0, len(sums), size=(n_boot, len(sums)))
        return sums[draw].sum(axis=1) / counts[draw].sum(axis=1)
    total = np.zeros(n_boot)
    for idx in _groups(len(v), strata):
        draw = rng.integers(0, len(idx), size=(n_boot, len(idx)))
        total += v[idx][draw].sum(axis=1)
    return total / len(v)


def summary(values, strata=None, n_boot: int = N_BOOT, seed: int = SEED, level: float = LEVEL, clusters=None) -> dict:
    """{mean, ci_low, ci_high, half_width, n} of `values` (and `clusters`, their number, when the
    bootstrap resamples clusters); the interval is None below 2 values (or 2 clusters)."""
    v = np.asarray(values, dtype=np.float64)
    n = int(v.size)
    if n == 0:
        return {"mean": None, "ci_low": None, "ci_high": None, "half_width": None, "n": 0}
    mean = float(v.mean())
    k = None if clusters is None else len({str(c) for c in clusters})
    extra = {} if k is None else {"clusters": k}
    if n < 2 or (k is not None and k < 2):
        return {"mean": mean, "ci_low": None, "ci_high": None, "half_width": None, "n": n, **extra}
    reps = bootstrap_means(v, strata, n_boot, seed, clusters)
    lo, hi = np.quantile(reps, [(1 - level) / 2, (1 + level) / 2])
    return {"mean": mean, "ci_low": float(lo), "ci_high": float(hi), "half_width": float((hi - lo) / 2), "n": n, **extra}


def paired_delta(a, b, strata=None, n_boot: int = N_BOOT, seed: int = SEED, level: float = LEVEL, clusters=None) -> dict:
    """summary() of b - a, scenario by scenario (a and b: the two planners' scores on the same
    scenarios, in the same order)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired scores differ in shape: {a.shape} vs {b.shape}")
    return summary(b - a, strata, n_boot, seed, level, clusters)


def resolve(stat: dict, min: float | None = None, max: float | None = None) -> dict:  # noqa: A002 - the gate's own words
    """A bound on a statistic resolved by its interval: {"verdict": pass | fail | inconclusive,
    "scenarios_to_resolve": an estimate where inconclusive (n (side / margin)^2, side the interval's
    reach from the mean toward the bound, shrinking as 1 / sqrt(n); at least n + 1; None when the
    mean sits on the bound)}."""
    if (min is None) == (max is None):
        raise ValueError("give exactly one of min and max")
    lo, hi, mean, n = stat.get("ci_low"), stat.get("ci_high"), stat.get("mean"), stat.get("n", 0)
    nums = (lo, hi, mean)
    if any(v is None or isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in nums) \
            or not isinstance(n, int) or isinstance(n, bool) or n < 2:
        return {"verdict": "inconclusive", "scenarios_to_resolve": None, "why": f"no interval (n = {n})"}
    bound = min if min is not None else max
    inside = (lo >= bound) if min is not None else (hi <= bound)
    outside = (hi < bound) if min is not None else (lo > bound)
    if inside:
        return {"verdict": "pass", "scenarios_to_resolve": 0}
    if outside:
        return {"verdict": "fail", "scenarios_to_resolve": 0}
    # the interval's side toward the bound (percentile intervals are not symmetric) shrinks as 1 / sqrt(n)
    margin, side = abs(mean - bound), ((mean - lo) if min is not None else (hi - mean))
    need = None if margin == 0 else builtins.max(n + 1, int(math.ceil(round(n * (side / margin) ** 2, 6))))
    return {"verdict": "inconclusive", "scenarios_to_resolve": need}
