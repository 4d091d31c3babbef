"""The group-sequential gates: the alpha-spending boundaries against tabulated values and against a
Monte Carlo of the canonical joint normal, the error rate at the bound checked by simulating the
whole procedure on clustered, heavy-tailed deltas like the bank's, the look schedule and the monitor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from toolchain.evaluation.sequential import (Monitor, Rule, SequentialDesign, boundaries, cluster_mean, look_points, simulate, spent,
                                             spent_side, two_sided)


def test_obrien_fleming_boundaries_match_the_tabulated_lan_demets_values():
    # five equally spaced looks, two-sided alpha 0.05 (Jennison & Turnbull 2000, Table 7.6 / ldbounds)
    c = boundaries([0.2, 0.4, 0.6, 0.8, 1.0])
    assert np.allclose(c, [4.877, 3.357, 2.680, 2.290, 2.031], atol=2e-3)
    assert boundaries([1.0]) == pytest.approx([1.95996], abs=1e-4)          # one look: the fixed-sample test


@pytest.mark.parametrize("kind", ["obrien-fleming", "pocock"])
def test_boundaries_spend_what_the_spending_function_says(kind):
    """Monte Carlo of Z_k = W(t_k) / sqrt(t_k), W a Brownian motion: the probability of having left
    (-c_j, c_j) by look k is the alpha spent by t_k."""
    t = np.array([0.15, 0.3, 0.55, 0.8, 1.0])
    c = np.asarray(boundaries(t, kind=kind))
    rng = np.random.default_rng(0)
    inc = rng.standard_normal((400_000, len(t))) * np.sqrt(np.diff(np.concatenate([[0.0], t])))
    z = np.cumsum(inc, axis=1) / np.sqrt(t)
    crossed = np.cumsum(np.abs(z) >= c, axis=1) > 0
    got = crossed.mean(0)
    want = spent(t, 0.05, kind)
    assert np.allclose(got, want, atol=4 * np.sqrt(want * (1 - want) / len(inc)) + 2e-4)


def test_asymmetric_boundaries_spend_each_side_on_its_own():
    """Pass side O'Brien-Fleming, fail side Pocock (the gates' design): the probability of first
    leaving above a_k (below -b_k) by look k is what that side's function spends by t_k."""
    t = np.array([0.1, 0.25, 0.5, 0.75, 1.0])
    a, b = map(np.asarray, two_sided(t, 0.025, 0.025, "obrien-fleming", "pocock"))
    assert (np.diff(a) < 0).all() and b.max() - b.min() < 0.35 and a[-1] < b[-1]      # OBF falls to ~2, Pocock stays ~2.4
    rng = np.random.default_rng(1)
    inc = rng.standard_normal((400_000, len(t))) * np.sqrt(np.diff(np.concatenate([[0.0], t])))
    z = np.cumsum(inc, axis=1) / np.sqrt(t)
    out = (z >= a) | (z <= -b)
    first = np.where(out.any(1), out.argmax(1), -1)
    up = z[np.arange(len(z)), np.maximum(first, 0)] > 0
    for side, want in ((up, spent_side(t, 0.025, "obrien-fleming")), (~up, spent_side(t, 0.025, "pocock"))):
        got = np.array([((first >= 0) & (first <= k) & side).mean() for k in range(len(t))])
        assert np.allclose(got, want, atol=4 * np.sqrt(want / len(z)) + 2e-4)


def _simulate(delta: float, bound: float, reps: int, scenes: int, looks: int, seed: int, rows: int = 3):
    r = simulate(SequentialDesign(looks=looks), delta, bound, reps, scenes, seed, rows)
    return r["pass_rate"], r["fail_rate"], r["mean_looks"], r["looks_used"]


def test_a_planner_exactly_at_the_bound_passes_at_most_alpha_half_of_the_time():
    reps = 4000
    p, f, _, _ = _simulate(delta=-0.5, bound=-0.5, reps=reps, scenes=400, looks=10, seed=1)
    se = math.sqrt(0.025 * 0.975 / reps)
    assert p <= 0.025 + 3 * se and f <= 0.025 + 3 * se      # alpha / 2 on each side, whatever the looks
    assert p <= 0.05                                          # the design's 5 %, with room


def test_looking_without_spending_would_inflate_the_error():
    """The reason for the boundaries: a fixed 1.96 at every one of 8 looks passes the same planner
    far more often than 2.5 %."""
    import toolchain.evaluation.sequential as seq

    real = seq.boundaries
    try:
        seq.boundaries = lambda fr, *a, **k: [1.96] * len(fr)
        naive = _simulate_with(seq)
    finally:
        seq.boundaries = real
    assert naive > 0.05


def _simulate_with(seq):
    rng = np.random.default_rng(2)
    reps, scenes, looks = 3000, 400, 8
    c = np.asarray(seq.boundaries([k / looks for k in range(1, looks + 1)]))
    v = rng.standard_normal((reps, scenes)) - 0.5
    passed = np.zeros(reps, bool)
    for k in range(looks):
        s = (k + 1) * scenes // looks
        m, se = v[:, :s].mean(1), v[:, :s].std(1, ddof=1) / np.sqrt(s)
        passed |= m - c[k] * se >= -0.5
    return passed.mean()


def test_a_faithful_planner_passes_and_a_broken_one_fails_within_a_quarter_of_the_budget():
    """With the bank's spread (a PDMS delta of ~18 points per row, 1,500 scenes x 3 rows, a far
    less noisy faithful planner than the default run's): 5 points below the teacher fails by the
    second of ten looks, every time."""
    p, f, looks, _ = _simulate(delta=0.0, bound=-0.5, reps=400, scenes=1500, looks=10, seed=3)
    assert p > 0.85 and f == 0.0
    p, f, looks, used = _simulate(delta=-5.0, bound=-0.5, reps=400, scenes=1500, looks=10, seed=4)
    assert f == 1.0 and p == 0.0 and used.max() <= 2


def test_cluster_mean_is_the_ratio_estimator_with_its_robust_error():
    v = np.array([1.0, 3.0, 2.0, 6.0, 0.0])
    cl = ["a", "a", "b", "b", "c"]
    m, se, C = cluster_mean(v, cl)
    assert C == 3 and m == pytest.approx(12 / 5)
    S, n = np.array([4.0, 8.0, 0.0]), np.array([2, 2, 1])
    assert se == pytest.approx(math.sqrt(3 / 2 * ((S - m * n) ** 2).sum() / 25))


def _rows(deltas, scenes_of):
    ref = [{"id": str(i), "scene": s, "pdms": 0.9, "collision_rate": 0.0} for i, s in enumerate(scenes_of)]
    dep = [dict(r, pdms=0.9 + d / 100) for r, d in zip(ref, deltas)]
    return {"teacher": ref, "deployable": dep}


def test_the_monitor_stops_when_every_gate_is_resolved_and_records_its_looks():
    scenes = [f"s{i // 3}" for i in range(300)]                # 100 scenes, three rows each
    entries = [{"id": str(i), "scene": s} for i, s in enumerate(scenes)]
    design = SequentialDesign(looks=4, min_scenes=10)
    pts = look_points(entries, 30, len(entries), design, lambda e: e["scene"])
    assert [p["entries"] for p in pts] == [90, 150, 240, 300] and pts[-1]["fraction"] == 1.0
    rules = [Rule("pdms", "deployable", "pdms", "min", -0.5), Rule("coll", "deployable", "collision_rate", "max", 1.0)]
    rng = np.random.default_rng(0)
    broken = -8.0 + rng.standard_normal(300)
    mon = Monitor(rules, "teacher", pts, design)
    rows = _rows(broken, scenes)
    assert mon.look(0, {k: v[:90] for k, v in rows.items()}) is True            # both resolved at the first look
    assert mon.stopped["look"] == 1 and mon.history[0]["gates"]["pdms"]["verdict"] == "fail"
    assert mon.history[0]["gates"]["coll"]["verdict"] == "pass" and mon.stopped["reason"] == "every gate resolved"
    # a resolved failure stops the tier even while another gate is open: the release verdict is known
    mon = Monitor(rules + [Rule("ttc", "deployable", "ttc", "min", 0.0)], "teacher", pts, design)
    rows = _rows(broken, scenes)
    for r, v in zip(rows["deployable"], rng.standard_normal(300)):
        r["ttc"] = v / 100
    for r in rows["teacher"]:
        r["ttc"] = 0.0
    assert mon.look(0, {k: v[:90] for k, v in rows.items()}) is True
    assert mon.history[0]["gates"]["ttc"]["verdict"] == "inconclusive" and mon.stopped["reason"].startswith("a gate failed")
    unsure = -0.5 + rng.standard_normal(300)
    mon = Monitor(rules, "teacher", pts, design)
    rows = _rows(unsure, scenes)
    for k, p in enumerate(pts):
        if mon.look(k, {n: v[:p["entries"]] for n, v in rows.items()}):
            break
    assert k == len(pts) - 1 and mon.stopped["reason"].startswith("budget spent") and len(mon.history) == len(pts)
    with pytest.raises(ValueError, match="fewer than"):
        look_points(entries[:9], 3, 9, design, lambda e: e["scene"])
