"""Synthesis configuration and the driver models (the style constants live here, documented).

Style constants (the expert ego). The paper fixes one number: the aggressive desired speed is
1.1 x the speed limit (section IV-C4). The rest are chosen so the three styles differ clearly and
plausibly, in the ranges reported for human car following (IDM time headways of 0.8-2.5 s,
comfortable decelerations of 1.5-3.5 m/s^2; Treiber & Kesting, *Traffic Flow Dynamics*, ch. 11)
and MOBIL lane changing (politeness 0-1, thresholds 0.1-0.5 m/s^2; Kesting et al. 2007):

| parameter                      | aggressive | normal | conservative |
|--------------------------------|-----------:|-------:|-------------:|
| desired speed / limit          | 1.10       | 1.00   | 0.85         |
| IDM time headway T (s)         | 0.9        | 1.5    | 2.2          |
| IDM standstill gap s0 (m)      | 1.5        | 2.0    | 3.0          |
| IDM max acceleration a (m/s^2) | 2.6        | 1.8    | 1.2          |
| IDM comfortable braking b      | 3.2        | 2.5    | 1.8          |
| MOBIL politeness p             | 0.05       | 0.25   | 0.5          |
| MOBIL threshold (m/s^2)        | 0.05       | 0.2    | 0.45         |
| MOBIL safe braking b_safe      | 4.5        | 3.5    | 2.0          |
| lane-change duration (s)       | 3.0        | 4.0    | 5.0          |
| curve lateral acceleration     | 3.0        | 2.2    | 1.6          |
| nudge clearance (m)            | 0.45       | 0.65   | 0.9          |
| stops on yellow below (m/s^2)  | 2.0        | 3.0    | 4.5          |
| min lane-change gap (m)        | 3.0        | 5.0    | 8.0          |
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from toolchain.logformat.topics import STYLES


@dataclass(frozen=True)
class DriverParams:
    speed_factor: float   # desired speed / lane speed limit
    headway: float        # IDM time headway T, s
    min_gap: float        # IDM standstill gap s0, m
    max_accel: float      # IDM maximum acceleration a, m/s^2
    comfort_decel: float  # IDM comfortable deceleration b, m/s^2
    politeness: float     # MOBIL politeness factor p
    lc_threshold: float   # MOBIL switching threshold, m/s^2
    safe_decel: float     # MOBIL safety limit on the new follower's braking, m/s^2
    lc_duration: float    # s, time to move one lane over
    lat_accel: float      # m/s^2, lateral acceleration accepted in curves
    clearance: float      # m, lateral clearance kept when nudging past an obstacle
    max_nudge: float      # m, largest in-lane lateral shift for nudging
    yellow_decel: float   # m/s^2, stops at a yellow light if the needed braking is below this
    min_lc_gap: float     # m, smallest front/rear gap accepted for a lane change


EGO_STYLES: dict[str, DriverParams] = {
    "aggressive": DriverParams(1.10, 0.9, 1.5, 2.6, 3.2, 0.05, 0.05, 4.5, 3.0, 3.0, 0.45, 1.2, 2.0, 3.0),
    "normal": DriverParams(1.00, 1.5, 2.0, 1.8, 2.5, 0.25, 0.20, 3.5, 4.0, 2.2, 0.65, 0.9, 3.0, 5.0),
    "conservative": DriverParams(0.85, 2.2, 3.0, 1.2, 1.8, 0.50, 0.45, 2.0, 5.0, 1.6, 0.90, 0.7, 4.5, 8.0),
}
assert tuple(EGO_STYLES) == STYLES


def background_driver(rng: np.random.Generator) -> DriverParams:
    """Background traffic: IDM/MOBIL parameters randomized per vehicle."""
    u = rng.uniform
    return DriverParams(
        speed_factor=u(0.85, 1.10), headway=u(1.0, 2.0), min_gap=u(1.5, 3.0), max_accel=u(1.0, 2.5),
        comfort_decel=u(1.5, 3.0), politeness=u(0.1, 0.5), lc_threshold=u(0.1, 0.4), safe_decel=3.5,
        lc_duration=u(3.0, 5.0), lat_accel=u(1.8, 2.8), clearance=u(0.5, 0.9), max_nudge=0.9,
        yellow_decel=u(2.5, 4.0), min_lc_gap=u(4.0, 8.0),
    )


SCENE_KINDS = ("straight", "curve", "merge", "intersection")


@dataclass(frozen=True)
class SynthConfig:
    seed: int = 20261214          # the embedded default's seed
    minutes: float = 60.0         # total driving to generate (all logs together)
    log_seconds: float = 30.0     # length of one drive log
    warmup_seconds: float = 5.0   # simulated before recording starts, so traffic is settled
    style_onset: float = 2.0      # s into the log at which the log's style starts (before: normal)
    paired_styles: bool = True    # each scene is driven once per style (same map, same traffic at t=0)
    scene_weights: tuple[float, float, float, float] = (0.25, 0.25, 0.2, 0.3)  # SCENE_KINDS
    perception_range: float = 80.0  # m, tracked objects beyond it are not reported
    foxglove_topics: bool = True  # also write /tf, /ego/pose, /viz/* for Foxglove

    def __post_init__(self):
        if not self.minutes > 0 or not self.log_seconds >= 10:
            raise ValueError("minutes must be > 0 and log_seconds >= 10")
        if not 0 <= self.style_onset < self.log_seconds - 5:
            raise ValueError("style_onset must leave at least 5 s of the log after it")
        if len(self.scene_weights) != len(SCENE_KINDS) or min(self.scene_weights) < 0 or sum(self.scene_weights) <= 0:
            raise ValueError(f"scene_weights needs {len(SCENE_KINDS)} non-negative weights")

    @property
    def num_logs(self) -> int:
        n = max(int(round(self.minutes * 60.0 / self.log_seconds)), 1)
        if self.paired_styles:
            n = max(3 * int(round(n / 3)), 3)
        return n

    def to_dict(self) -> dict:
        d = asdict(self)
        d["scene_weights"] = list(self.scene_weights)
        return d


@dataclass
class LogSpec:
    index: int          # log number
    scene_index: int    # logs of one scene share it (paired styles)
    kind: str
    style: str
    name: str = field(default="")
    seconds: float | None = None   # this log's length (None: the config's log_seconds)

    def __post_init__(self):
        if not self.name:
            self.name = f"log_{self.index:04d}_{self.kind}_{self.style}.mcap"


def scene_kinds(seed: int, scenes: int, weights=SynthConfig.scene_weights) -> list[str]:
    """The kinds of paired-style scenes 0..scenes-1 drawn from `seed` (what plan_logs draws)."""
    rng = np.random.default_rng([seed, 7])
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    return [SCENE_KINDS[int(rng.choice(len(SCENE_KINDS), p=w))] for _ in range(scenes)]


def plan_logs(cfg: SynthConfig) -> list[LogSpec]:
    specs = []
    if cfg.paired_styles:
        for k, kind in enumerate(scene_kinds(cfg.seed, cfg.num_logs // 3, cfg.scene_weights)):
            for j, style in enumerate(STYLES):
                specs.append(LogSpec(3 * k + j, k, kind, style))
    else:
        rng = np.random.default_rng([cfg.seed, 7])
        w = np.asarray(cfg.scene_weights, dtype=np.float64)
        w = w / w.sum()
        for k in range(cfg.num_logs):
            kind = SCENE_KINDS[int(rng.choice(len(SCENE_KINDS), p=w))]
            specs.append(LogSpec(k, k, kind, STYLES[int(rng.integers(3))]))
    return specs
