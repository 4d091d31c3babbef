"""Paired, stratified bootstrap statistics (toolchain.evaluation.stats): oracles and properties."""

import numpy as np
import pytest

from toolchain.evaluation.stats import bootstrap_means, paired_delta, resolve, summary


def test_the_interval_covers_a_known_mean_at_its_nominal_rate():
    """An oracle by simulation: over 200 samples of n = 60 from N(1, 1), the 95 % interval
    contains the true mean about 95 % of the time (binomial: 185-199 of 200)."""
    rng = np.random.default_rng(0)
    hits = sum(1 for k in range(200)
               if (s := summary(rng.normal(1.0, 1.0, 60), n_boot=1000, seed=k))["ci_low"] <= 1.0 <= s["ci_high"])
    assert 180 <= hits <= 200


def test_half_width_matches_the_normal_theory_and_shrinks_as_one_over_root_n():
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 2.0, 400)
    s = summary(x)
    assert s["half_width"] == pytest.approx(1.96 * x.std(ddof=1) / np.sqrt(400), rel=0.12)
    s4 = summary(np.tile(x, 4))            # four times the scenarios, the same spread: half the width
    assert s4["half_width"] == pytest.approx(s["half_width"] / 2, rel=0.12)


def test_pairing_cancels_scenario_difficulty():
    """Two planners whose scores share a large per-scenario difficulty: the paired delta's interval
    is far narrower than the difference of the two separate intervals would suggest."""
    rng = np.random.default_rng(2)
    difficulty = rng.uniform(0, 100, 300)
    a = difficulty + rng.normal(0, 1, 300)
    b = difficulty + 0.5 + rng.normal(0, 1, 300)
    d = paired_delta(a, b)
    assert d["n"] == 300 and d["ci_low"] > 0 and d["half_width"] < 0.3
    assert summary(a)["half_width"] > 10 * d["half_width"]


def test_stratified_resampling_keeps_each_strata_size():
    """With two strata of constant values, every replicate's mean is exactly the stratum-weighted
    mean (nothing to resample within a stratum); unstratified resampling varies."""
    v = np.r_[np.zeros(30), np.ones(10)]
    strata = ["free_road"] * 30 + ["queue"] * 10
    assert np.all(bootstrap_means(v, strata, n_boot=200) == 0.25)
    assert bootstrap_means(v, None, n_boot=200).std() > 0.01


def test_small_strata_are_pooled_so_they_add_variance():
    """Ten strata of one scenario each would resample to themselves (zero width); pooled, they vary."""
    v = np.arange(10.0)
    assert bootstrap_means(v, [f"k{i}" for i in range(10)], n_boot=200).std() > 0.3


def test_reproducible_and_seeded():
    x = np.random.default_rng(3).normal(size=50)
    assert summary(x) == summary(x)
    assert summary(x, seed=1)["ci_low"] != summary(x, seed=2)["ci_low"]


def test_resolve_by_the_interval():
    s = {"mean": -0.2, "ci_low": -0.4, "ci_high": 0.0, "half_width": 0.2, "n": 100}
    assert resolve(s, min=-0.5)["verdict"] == "pass"
    assert resolve(s, min=0.1)["verdict"] == "fail"
    r = resolve(s, min=-0.3)                  # straddles: inconclusive (fails a release), how many would resolve
    assert r["verdict"] == "inconclusive" and r["scenarios_to_resolve"] == 400       # 100 x (0.2 / 0.1)^2
    lop = {"mean": -0.2, "ci_low": -0.25, "ci_high": 0.3, "half_width": 0.275, "n": 100}
    assert resolve(lop, min=-0.24)["scenarios_to_resolve"] == 157   # the side toward the bound (0.05), not the half-width
    assert resolve(s, max=0.05)["verdict"] == "pass" and resolve(s, max=-0.5)["verdict"] == "fail"
    assert resolve(summary([1.0]), min=0.0)["verdict"] == "inconclusive"     # no interval from one scenario
    assert resolve(dict(s, mean=float("nan")), min=0.0)["verdict"] == "inconclusive"
    with pytest.raises(ValueError):
        resolve(s, min=0.0, max=1.0)


def test_bad_input():
    with pytest.raises(ValueError):
        summary([1.0, float("nan")])
    with pytest.raises(ValueError):
        paired_delta([1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        summary([1.0, 2.0], strata=["a"])
    assert summary([])["n"] == 0 and summary([])["mean"] is None


def test_a_gate_on_an_interval_passes_fails_or_is_inconclusive(tmp_path):
    """The release gates read paired intervals: pass only when the interval clears the bound;
    an interval straddling it fails the release and says what would resolve it."""
    from toolchain.errors import InputError
    from toolchain.gate import evaluate_gates, load_gates, markdown

    p = tmp_path / "gates.toml"
    p.write_text('[[gate]]\nname = "pdms"\nmetric = "one_shot.delta.pdms"\nmin = -0.5\n'
                 '[[gate]]\nname = "col"\nmetric = "closed_loop.delta.collision_rate"\nmax = 0.01\n')
    g = load_gates(p)

    def report(pdms, col):
        return {"one_shot": {"delta": {"pdms": pdms}}, "closed_loop": {"delta": {"collision_rate": col}}}

    iv = lambda m, lo, hi, n: {"mean": m, "ci_low": lo, "ci_high": hi, "half_width": (hi - lo) / 2, "n": n}   # noqa: E731
    res = {r["name"]: r for r in evaluate_gates(report(iv(-0.1, -0.3, 0.1, 2000), iv(0.0, -0.004, 0.004, 300)), g)}
    assert res["pdms"]["passed"] and res["pdms"]["verdict"] == "pass" and res["col"]["passed"]
    res = {r["name"]: r for r in evaluate_gates(report(iv(-0.4, -0.7, -0.1, 2000), iv(0.03, 0.02, 0.04, 300)), g)}
    assert res["pdms"]["verdict"] == "inconclusive" and not res["pdms"]["passed"]
    assert res["pdms"]["scenarios_to_resolve"] == 18000 and "18000 scenarios" in res["pdms"]["reason"]
    assert res["col"]["verdict"] == "fail" and not res["col"]["passed"]
    assert "inconclusive" in markdown(list(res.values()))
    with pytest.raises(InputError, match="physical range"):        # a rate above 1 in an interval is a damaged report
        evaluate_gates(report(iv(0.0, -0.1, 0.1, 10), iv(0.5, 0.2, 1.4, 10)), g)


def test_a_cluster_bootstrap_is_as_wide_as_its_independent_units():
    """Six copies of each of 50 independent values are 50 values of information, not 300: the
    row bootstrap's interval is about sqrt(6) too narrow, the cluster bootstrap's is not."""
    import numpy as np

    from toolchain.evaluation.stats import summary

    rng = np.random.default_rng(3)
    base = rng.normal(size=50)
    v = np.repeat(base, 6)
    clusters = np.repeat(np.arange(50), 6)
    rows = summary(v)
    clus = summary(v, clusters=clusters)
    alone = summary(base)
    assert clus["clusters"] == 50 and clus["n"] == 300
    assert abs(clus["half_width"] / alone["half_width"] - 1) < 0.15
    assert clus["half_width"] / rows["half_width"] > 2.0
    one = summary(v[:6], clusters=clusters[:6])                   # one cluster: no interval
    assert one["ci_low"] is None and one["clusters"] == 1


def test_describe_is_the_spread_every_distance_report_uses():
    from toolchain.evaluation.stats import describe

    d = describe([0.0, 1.0, 2.0, 3.0, 4.0])
    assert d == {"median": 2.0, "mean": 2.0, "p90": 3.6, "max": 4.0, "n": 5}


def test_evenly_spaced_scenes_cover_the_split_and_never_repeat():
    from toolchain.dataset.loader import evenly_spaced

    assert evenly_spaced(10, 3).tolist() == [0, 4, 9]
    assert evenly_spaced(3, 8).tolist() == [0, 1, 2] and evenly_spaced(5, 5).dtype == np.int64
