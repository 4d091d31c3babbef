"""Group-sequential gates: a tier looked at after blocks of chunks and stopped as soon as every gate
that reads it is resolved, with the error rate kept over all the looks.

A CI gate should spend scenes only until it knows, but looking K times at a fixed-sample 95 %
interval and stopping at the first one that clears the bound passes a planner sitting on the bound
far more often than 2.5 %. The looks are therefore planned in advance and their intervals widened
by alpha spending (Lan & DeMets, Biometrika 1983), read as repeated confidence intervals (Jennison &
Turnbull, JRSS B 1989; *Group Sequential Methods with Applications to Clinical Trials*, 2000,
ch. 7, 9 and 19):

- looks k = 1..K after the first n_k entries of the tier in bank order (whole chunks, equally
  spaced up to the tier's budget), at information fractions t_k = s_k / S: s_k the scenes seen, S
  the scenes of the whole budget (scenes are the bootstrap's clusters, the unit of independence);
- at look k, a paired delta's mean m_k over the rows so far and its cluster-robust standard error
  se_k (scenes as clusters, CR1: the linearised variance of a ratio of cluster sums,
  C / (C - 1) sum_c (S_c - m n_c)^2 / N^2);
- the repeated interval of a gate reaches from m_k by a_k se_k on its pass side and b_k se_k on
  its fail side. Each side spends alpha / 2 with its own function: the pass side O'Brien-Fleming-type
  2 - 2 Phi(z_{1 - alpha/4} / sqrt(t)) (strict at early looks, close to 1.96 at the last: a
  deployable passes on the evidence of nearly the whole budget), the fail side Pocock-type
  (alpha / 2) ln(1 + (e - 1) t) (nearly constant boundaries: a deployable far below its bound fails
  at an early look, which is where a CI gate saves its time). Symmetric O'Brien-Fleming at five
  equal looks gives 4.88, 3.36, 2.68, 2.29, 2.03, as tabulated for Lan-DeMets bounds. The
  boundaries are solved so that, for the canonical joint normal of the looks (independent
  increments, corr(Z_j, Z_k) = sqrt(t_j / t_k)), the probability of first crossing a side at look k
  is what that side's function spends between t_{k-1} and t_k: numerical integration on a grid
  (Armitage, McPherson & Rowe, JRSS A 1969);
- the intervals cover the true delta at every look together with probability >= 1 - alpha, so a
  gate that reads the interval at the look where the tier stopped errs as rarely as a fixed-sample
  gate: a planner exactly at its bound passes at most alpha / 2 = 2.5 % of the time, and fails at
  most as often (`tests/test_sequential.py` checks it by simulation with the bank's cluster
  structure);
- the tier stops at the first look where every gate that reads it is resolved (its interval wholly
  on one side of its bound), or where one of them has failed resolved (the release verdict is then
  known, whatever the others would say), or at its budget; a gate still straddling its bound there
  is *inconclusive* (fail closed) and says how many scenes would resolve it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

SPENDING = ("obrien-fleming", "pocock")


@dataclass(frozen=True)
class SequentialDesign:
    looks: int = 10                  # planned looks, equally spaced over the tier's budget
    alpha: float = 0.05              # two-sided, alpha / 2 a side: a planner at its bound passes at most alpha / 2 of the time
    spending: str = "obrien-fleming"  # the pass side's spending: strict early, ~1.96 at the last look
    fail_spending: str = "pocock"     # the fail side's: a deployable far below its bound fails at an early look
    min_scenes: int = 20             # scenes the first look needs (and a tier's budget at least)

    def __post_init__(self):
        if self.spending not in SPENDING or self.fail_spending not in SPENDING:
            raise ValueError(f"spending and fail_spending must be one of {SPENDING}, got {self.spending!r}, {self.fail_spending!r}")
        if not (isinstance(self.looks, int) and self.looks >= 1):
            raise ValueError(f"looks must be a positive integer, got {self.looks!r}")
        if not 0 < self.alpha < 0.5:
            raise ValueError(f"alpha must lie in (0, 0.5), got {self.alpha!r}")
        if not (isinstance(self.min_scenes, int) and self.min_scenes >= 2):
            raise ValueError(f"min_scenes must be an integer >= 2, got {self.min_scenes!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _ndtr(x) -> np.ndarray:
    return torch.special.ndtr(torch.as_tensor(np.asarray(x, dtype=np.float64))).numpy()


def _ndtri(p: float) -> float:
    return float(torch.special.ndtri(torch.tensor(float(p), dtype=torch.float64)))


def spent(t, alpha: float, kind: str) -> np.ndarray:
    """The two-sided alpha spent by information fraction t (0 at t = 0, alpha at t = 1), alpha / 2
    on each side (spent_side)."""
    return 2 * spent_side(t, alpha / 2, kind)


def spent_side(t, alpha: float, kind: str) -> np.ndarray:
    """One side's alpha spent by information fraction t: Lan & DeMets' O'Brien-Fleming-type
    2 - 2 Phi(z_{1 - alpha/2} / sqrt(t)) or Pocock-type alpha ln(1 + (e - 1) t)."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    if kind == "obrien-fleming":
        z = _ndtri(1 - alpha / 2)
        with np.errstate(divide="ignore"):
            return np.where(t > 0, 2 - 2 * _ndtr(z / np.sqrt(np.where(t > 0, t, 1.0))), 0.0)
    if kind == "pocock":
        return alpha * np.log1p((math.e - 1) * t)
    raise ValueError(f"unknown spending function {kind!r} (choose from {SPENDING})")


def boundaries(fractions, alpha: float = 0.05, kind: str = "obrien-fleming", grid: int = 1201) -> list[float]:
    """Critical values c_k (on the z scale) of a symmetric two-sided group-sequential design with
    looks at information fractions `fractions` (increasing, in (0, 1]): under the null the
    probability of first leaving (-c_k, c_k) at look k equals spent(t_k) - spent(t_{k-1})."""
    return two_sided(fractions, alpha / 2, alpha / 2, kind, kind, grid)[0]


def two_sided(fractions, alpha_up: float, alpha_down: float, up: str, down: str, grid: int = 1201) -> tuple[list[float], list[float]]:
    """(a_k, b_k): the upper and lower critical values of a two-sided design, each side spending
    its own alpha with its own function: under the null the probability of first crossing above
    a_k at look k is spent_side(t_k, alpha_up, up) - spent_side(t_{k-1}, ...), and below -b_k
    likewise. Numerical integration of the continuation sub-density on a grid."""
    t = np.asarray(fractions, dtype=np.float64)
    if t.ndim != 1 or len(t) == 0 or not (t > 0).all() or not (t <= 1 + 1e-12).all() or (np.diff(t) <= 0).any():
        raise ValueError(f"information fractions must increase within (0, 1], got {list(t)}")
    inc_up = np.diff(np.concatenate([[0.0], spent_side(t, alpha_up, up)]))
    inc_dn = np.diff(np.concatenate([[0.0], spent_side(t, alpha_down, down)]))
    a_out: list[float] = []
    b_out: list[float] = []
    s = f = w = None             # the continuation sub-density of the score S_k = Z_k sqrt(t_k) on a grid
    for k in range(len(t)):
        rt = math.sqrt(t[k])
        if k == 0:
            a = _ndtri(1 - inc_up[0]) if inc_up[0] > 0 else 40.0
            b = _ndtri(1 - inc_dn[0]) if inc_dn[0] > 0 else 40.0
            s = np.linspace(-b * rt, a * rt, grid)
            f = np.exp(-s**2 / (2 * t[0])) / math.sqrt(2 * math.pi * t[0])
        else:
            sd = math.sqrt(t[k] - t[k - 1])
            mass = w * f

            def solve(target, tail):
                lo, hi = 0.0, 40.0 * rt
                if target <= 0 or tail(hi) >= target:
                    return hi
                for _ in range(100):                 # a tail probability decreases as its boundary moves out
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if tail(mid) > target else (lo, mid)
                return 0.5 * (lo + hi)

            A = solve(inc_up[k], lambda x: float((mass * (1 - _ndtr((x - s) / sd))).sum()))
            B = solve(inc_dn[k], lambda x: float((mass * _ndtr((-x - s) / sd)).sum()))
            a, b = A / rt, B / rt
            u = np.linspace(-B, A, grid)
            kern = np.exp(-(u[:, None] - s[None]) ** 2 / (2 * sd**2)) / (math.sqrt(2 * math.pi) * sd)
            s, f = u, kern @ mass
        a_out.append(float(a))
        b_out.append(float(b))
        h = s[1] - s[0]
        w = np.full(grid, h)
        w[0] = w[-1] = h / 2                        # trapezoid weights
    return a_out, b_out


def cluster_mean(values, clusters) -> tuple[float, float, int]:
    """(mean, cluster-robust standard error (CR1), number of clusters) of `values`, rows of one
    cluster (scene) correlated, clusters independent."""
    v = np.asarray(values, dtype=np.float64)
    _, inv = np.unique(np.asarray([str(c) for c in clusters]), return_inverse=True)
    sums, counts = np.bincount(inv, weights=v), np.bincount(inv).astype(np.float64)
    n, C = counts.sum(), len(sums)
    m = float(sums.sum() / n)
    if C < 2:
        return m, float("nan"), C
    r = sums - m * counts
    return m, float(math.sqrt(C / (C - 1) * float((r**2).sum()) / n**2)), C


def repeated_interval(values, clusters, c: float, look: int, looks: int) -> dict:
    """The repeated confidence interval m +- c se of a delta at one look, in the statistics' shape
    ({mean, ci_low, ci_high, half_width, n, clusters}) with the look it belongs to."""
    m, se, C = cluster_mean(values, clusters)
    n = int(np.asarray(values).size)
    if not math.isfinite(se):
        return {"mean": m, "ci_low": None, "ci_high": None, "half_width": None, "n": n, "clusters": C,
                "interval": "repeated", "look": look, "looks": looks, "boundary": round(c, 4)}
    return {"mean": m, "ci_low": m - c * se, "ci_high": m + c * se, "half_width": c * se, "n": n, "clusters": C, "se": se,
            "interval": "repeated", "look": look, "looks": looks, "boundary": round(c, 4)}


@dataclass(frozen=True)
class Rule:
    """One gate that reads a tier: planner's paired delta of `key` bounded by `kind` (min | max) `bound`."""
    name: str
    planner: str
    key: str
    kind: str
    bound: float


def rules_for(gates: dict, tier: str) -> list[Rule]:
    """The interval gates of a gates file (`toolchain.gate.load_gates`) that read `tier`'s paired
    deltas: metric `fidelity.<tier>.deltas.<planner>.<key>` with a min or max bound."""
    out = []
    for g in gates["gate"]:
        parts = g["metric"].split(".")
        kind = next((k for k in ("min", "max") if k in g), None)
        if kind and len(parts) == 5 and parts[0] == "fidelity" and parts[1] == tier and parts[2] == "deltas":
            out.append(Rule(g["name"], parts[3], parts[4], kind, float(g[kind])))
    return out


def verdict(stat: dict, rule: Rule) -> str:
    from toolchain.evaluation.stats import resolve

    return resolve(stat, **{rule.kind: rule.bound})["verdict"]


def look_points(entries: list[dict], chunk: int, budget: int, design: SequentialDesign, scene_of) -> list[dict]:
    """The planned looks over the first `budget` entries (bank order): {entries, scenes, fraction}
    at chunk boundaries, equally spaced, the first with at least `min_scenes` scenes, the last at
    the budget."""
    n = min(budget, len(entries))
    scenes = [scene_of(e) for e in entries[:n]]
    first_seen, seen = [], set()
    for s in scenes:
        seen.add(s)
        first_seen.append(len(seen))
    total = len(seen)
    if total < design.min_scenes:
        raise ValueError(f"the tier's budget holds {total} scenes, fewer than the {design.min_scenes} a sequential gate needs")
    ends = sorted({min(n, int(math.ceil(n * k / design.looks / chunk)) * chunk) for k in range(1, design.looks + 1)})
    ends = [e for e in ends if first_seen[e - 1] >= design.min_scenes] or [n]
    if ends[-1] != n:
        ends.append(n)
    kept: list[int] = []
    for e in ends:                       # a look that adds no scene to the one before it is no look: the later one stays
        if kept and first_seen[kept[-1] - 1] == first_seen[e - 1]:
            kept.pop()
        kept.append(e)
    return [{"entries": e, "scenes": first_seen[e - 1], "fraction": first_seen[e - 1] / total} for e in kept]


class Monitor:
    """The sequential gates of one tier: `look(k, rows)` after each planned look, True to stop."""

    def __init__(self, rules: list[Rule], reference: str, points: list[dict], design: SequentialDesign):
        self.rules, self.reference, self.points, self.design = rules, reference, points, design
        fr = [p["fraction"] for p in points]
        self.c, self.c_fail = two_sided(fr, design.alpha / 2, design.alpha / 2, design.spending, design.fail_spending)
        self.history: list[dict] = []
        self.stopped: dict | None = None

    def stat(self, rows: dict, planner: str, key: str, k: int, rule: Rule | None = None) -> dict:
        """The delta's repeated interval at look k. For a gate (`rule`) its pass side reaches out by
        the pass boundary and its fail side by the fail boundary (a min bound passes on the
        interval's low end, a max bound on its high end); otherwise both sides by the pass boundary."""
        from toolchain.evaluation.tiers import EXTRA

        scale = 1.0 if key in EXTRA else 100.0
        a = np.array([scale * r[key] for r in rows[self.reference]], dtype=np.float64)
        b = np.array([scale * r[key] for r in rows[planner]], dtype=np.float64)
        clusters = [r.get("scene", r["id"]) for r in rows[self.reference]]
        st = repeated_interval(b - a, clusters, self.c[k], k + 1, len(self.points))
        if rule is not None and st.get("se") is not None:
            lo, hi = (self.c[k], self.c_fail[k]) if rule.kind == "min" else (self.c_fail[k], self.c[k])
            m, se = st["mean"], st["se"]
            st.update(ci_low=m - lo * se, ci_high=m + hi * se, half_width=0.5 * (lo + hi) * se,
                      boundary=round(self.c[k], 4), fail_boundary=round(self.c_fail[k], 4))
        return st

    def look(self, k: int, rows: dict) -> bool:
        """rows: {planner: [row, ...]} for the first points[k]["entries"] entries."""
        gates = {}
        for r in self.rules:
            st = self.stat(rows, r.planner, r.key, k, r)
            gates[r.name] = {"mean": round(st["mean"], 4), "interval": None if st["ci_low"] is None else
                             [round(st["ci_low"], 4), round(st["ci_high"], 4)], "bound": r.bound, "side": r.kind,
                             "verdict": verdict(st, r)}
        last = k == len(self.points) - 1
        done = all(g["verdict"] != "inconclusive" for g in gates.values())
        failed = any(g["verdict"] == "fail" for g in gates.values())
        self.history.append(dict(self.points[k], look=k + 1, boundary=round(self.c[k], 4), fail_boundary=round(self.c_fail[k], 4),
                                 gates=gates))
        if done or failed or last:
            why = ("every gate resolved" if done else "a gate failed, resolved: the release verdict is known" if failed
                   else "budget spent with a gate unresolved")
            self.stopped = {"look": k + 1, "entries": self.points[k]["entries"], "scenes": self.points[k]["scenes"], "reason": why}
            return True
        return False

    def report(self) -> dict:
        return {"design": self.design.to_dict(), "method": "group-sequential, alpha spending, repeated confidence intervals",
                "planned": [dict(p, boundary=round(c, 4), fail_boundary=round(cf, 4)) for p, c, cf in zip(self.points, self.c, self.c_fail)],
                "looks": self.history, "stopped": self.stopped}


def simulate(design: SequentialDesign, delta: float, bound: float, reps: int, scenes: int, seed: int = 0, rows: int = 3) -> dict:
    """The whole sequential gate (a min bound, equal looks) on `reps` simulated banks of `scenes`
    scenes x `rows` rows, with the bank's kind of deltas: per scene a shared difficulty, per row
    mostly a small change and now and then a large swing (a collision or a lost lane moves PDMS by
    tens of points), symmetric, so the true mean is `delta`. Returns the pass and fail rates, the
    mean number of looks taken and each replication's looks."""
    rng = np.random.default_rng(seed)
    fractions = [k / design.looks for k in range(1, design.looks + 1)]
    a, b = map(np.asarray, two_sided(fractions, design.alpha / 2, design.alpha / 2, design.spending, design.fail_spending))
    u = rng.standard_normal((reps, scenes, 1))
    jump = rng.random((reps, scenes, rows)) < 0.06 * (1 + np.abs(u))
    v = np.where(jump, rng.normal(0.0, 30.0, (reps, scenes, rows)), rng.normal(0.0, 0.5, (reps, scenes, rows))) + 0.8 * u + delta
    sums = v.sum(-1)                                                        # (reps, scenes): cluster sums
    passed, failed = np.zeros(reps, bool), np.zeros(reps, bool)
    open_, used = np.ones(reps, bool), np.zeros(reps)
    for k, f in enumerate(fractions):
        s = int(round(f * scenes))
        S, n = sums[:, :s], s * rows
        m = S.sum(1) / n
        se = np.sqrt(s / (s - 1) * ((S - m[:, None] * rows) ** 2).sum(1) / n**2)
        lo, hi = m - a[k] * se, m + b[k] * se              # a min bound passes on the low end, fails on the high end
        p, fl = open_ & (lo >= bound), open_ & (hi < bound)
        passed |= p
        failed |= fl
        used[open_] = k + 1
        open_ &= ~(p | fl)
    return {"pass_rate": float(passed.mean()), "fail_rate": float(failed.mean()), "mean_looks": float(used.mean()), "looks_used": used}
