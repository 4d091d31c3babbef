"""Procedural road scenes: straight and curved multi-lane roads, merges, signalized intersections,
with parked or broken-down vehicles, cones, slow leaders, cyclists and crossing pedestrians."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from toolchain.synth.geometry import DS, Corridor, SimLane, smoothstep

LANE_WIDTH_RANGE = (3.2, 3.7)     # m
URBAN_LIMITS = (11.11, 13.89, 16.67)          # 40, 50, 60 km/h
ARTERIAL_LIMITS = (16.67, 19.44, 22.22)       # 60, 70, 80 km/h


@dataclass
class LightController:
    """Two phase groups (0: main road, 1: cross road): green, 3 s yellow, 2 s all-red, repeat."""

    green: tuple[float, float]
    offset: float
    yellow: float = 3.0
    all_red: float = 2.0

    @property
    def cycle(self) -> float:
        return self.green[0] + self.green[1] + 2 * (self.yellow + self.all_red)

    def _phase_start(self, group: int) -> float:
        return 0.0 if group == 0 else self.green[0] + self.yellow + self.all_red

    def state(self, t: float, group: int) -> str:
        u = (t + self.offset - self._phase_start(group)) % self.cycle
        if u < self.green[group]:
            return "green"
        if u < self.green[group] + self.yellow:
            return "yellow"
        return "red"

    def red_remaining(self, t: float, group: int) -> float:
        """Seconds until `group` turns green (0 when not red)."""
        if self.state(t, group) != "red":
            return 0.0
        u = (t + self.offset - self._phase_start(group)) % self.cycle
        return self.cycle - u


@dataclass
class Junction:
    corr_a: int
    s_a: float
    half_a: float   # half extent of the box along corridor a
    corr_b: int
    s_b: float
    half_b: float


@dataclass
class Crosswalk:
    corridor: int
    s: float
    d_min: float            # road edges (m) the pedestrians walk between
    d_max: float
    light_group: int = -1   # pedestrians walk when this vehicle group is red; -1 = unsignalized
    rate: float = 0.1       # pedestrians arriving per second


@dataclass
class StaticObject:
    corridor: int
    s: float
    d: float
    length: float
    width: float
    heading_offset: float   # rad relative to the road
    cls: str                # "vehicle" (parked / broken down) or "static_obstacle"


@dataclass
class Scene:
    kind: str
    corridors: list[Corridor]
    lanes: list[SimLane]
    ego_lane: int
    ego_s: float
    speed_limit: float
    density: float                         # vehicles per km per lane
    lights: LightController | None = None
    junctions: list[Junction] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    statics: list[StaticObject] = field(default_factory=list)
    slow_leader: tuple[float, float] | None = None   # (distance ahead of ego, speed factor)
    cyclist_ahead: float | None = None               # distance ahead of ego, rightmost lane
    sidewalk_peds: int = 0
    spawn_corridors: tuple[int, ...] = (0,)

    def road_edges(self, corridor: int, s: float) -> tuple[float, float]:
        """(d_min, d_max) of the lanes of a corridor at station s."""
        ds = [ln.offset[min(int(s / DS), len(ln.offset) - 1)] for ln in self.lanes if ln.corridor == corridor]
        ws = [ln.width for ln in self.lanes if ln.corridor == corridor]
        vals = [(d - w / 2, d + w / 2) for d, w in zip(ds, ws) if not np.isnan(d)]
        return min(v[0] for v in vals), max(v[1] for v in vals)


def _curvature_profile(rng: np.random.Generator, n: int, limit: float) -> np.ndarray:
    """Straights, clothoid transitions and arcs; radius at least v^2 / 2.0 m/s^2."""
    kappa = np.zeros(n)
    i = int(rng.uniform(40, 120))
    r_min = max(limit**2 / 2.0, 50.0)
    while i < n:
        radius = rng.uniform(r_min, max(4 * r_min, 300.0))
        k = rng.choice([-1.0, 1.0]) / radius
        trans = int(rng.uniform(20, 40))
        arc = int(rng.uniform(30, 140))
        straight = int(rng.uniform(20, 120))
        for j in range(trans):
            if i + j < n:
                kappa[i + j] = k * (j + 1) / trans
        i += trans
        kappa[i:i + arc] = k
        i += arc
        for j in range(trans):
            if i + j < n:
                kappa[i + j] = k * (1 - (j + 1) / trans)
        i += trans + straight
    return kappa


def _two_way_lanes(corridor: int, n_stations: int, n_fwd: int, n_back: int, width: float, limit: float,
                   first_index: int) -> list[SimLane]:
    lanes = []
    for k in range(n_fwd):
        lanes.append(SimLane(corridor, +1, np.full(n_stations, -(k + 0.5) * width), width, limit, k))
    for k in range(n_back):
        lanes.append(SimLane(corridor, -1, np.full(n_stations, (k + 0.5) * width), width, limit, k))
    # neighbours: same direction, index +-1
    for a, la in enumerate(lanes):
        for b, lb in enumerate(lanes):
            if la.direction == lb.direction and lb.index == la.index + 1:
                la.right, lb.left = first_index + b, first_index + a
    return lanes


def build_scene(rng: np.random.Generator, kind: str, log_seconds: float, warmup: float) -> Scene:
    if kind == "intersection":
        return _intersection(rng, log_seconds, warmup)
    arterial = kind == "merge" or rng.random() < 0.35
    limit = float(rng.choice(ARTERIAL_LIMITS if arterial else URBAN_LIMITS))
    width = float(rng.uniform(*LANE_WIDTH_RANGE))
    travel = 1.2 * limit * (log_seconds + warmup) + 100.0
    ego_s = 200.0
    n = int((ego_s + travel + 300.0) / DS) + 1
    n_fwd = int(rng.choice([1, 2, 3], p=[0.3, 0.45, 0.25])) if kind != "merge" else int(rng.choice([1, 2, 3]))
    n_back = int(rng.choice([0, 1, 2])) if n_fwd > 1 else int(rng.choice([1, 2]))
    kappa = _curvature_profile(rng, n, limit) if kind == "curve" else np.zeros(n)
    corr = Corridor.from_curvature(rng.uniform(-2000, 2000, size=2), rng.uniform(-np.pi, np.pi), kappa)
    lanes = _two_way_lanes(0, n, n_fwd, n_back, width, limit, 0)
    scene_kind = kind
    ego_lane = int(rng.integers(n_fwd))
    if kind == "merge":
        # A ramp lane right of the rightmost forward lane: a gore, converging, an acceleration lane,
        # then the lane ends (taper) and its traffic must merge.
        s_conv = ego_s + rng.uniform(40, 160)
        conv_len, acc_len = rng.uniform(60, 100), rng.uniform(80, 160)
        s_end = s_conv + conv_len + acc_len
        stations = np.arange(n) * DS
        base = -(n_fwd + 0.5) * width
        gap = 8.0 * (1.0 - smoothstep((stations - s_conv) / conv_len))
        offset = base - gap
        offset[stations > s_end] = np.nan
        offset[stations < ego_s - 180] = np.nan
        ramp = SimLane(0, +1, offset, width, limit, n_fwd)
        ramp_idx = len(lanes)
        lanes.append(ramp)
        lanes[n_fwd - 1].right = ramp_idx
        ramp.left = n_fwd - 1
        ramp.cuts = [s_conv, s_conv + conv_len, s_end]
        if rng.random() < 0.5:
            ego_lane = ramp_idx
    scene = Scene(scene_kind, [corr], lanes, ego_lane, ego_s, limit, float(rng.uniform(8, 32)))
    _add_events(rng, scene, urban=not arterial)
    return scene


def _intersection(rng: np.random.Generator, log_seconds: float, warmup: float) -> Scene:
    limit = float(rng.choice(URBAN_LIMITS))
    width = float(rng.uniform(*LANE_WIDTH_RANGE))
    ego_s = 200.0
    n_main = int(rng.choice([1, 2]))
    n_cross = int(rng.choice([1, 2]))
    travel = 1.2 * limit * (log_seconds + warmup) + 100.0
    n = int((ego_s + travel + 300.0) / DS) + 1
    heading = rng.uniform(-np.pi, np.pi)
    origin = rng.uniform(-2000, 2000, size=2)
    main = Corridor.from_curvature(origin, heading, np.zeros(n))
    s_int = ego_s + rng.uniform(50, 160)
    angle = np.pi / 2 + rng.uniform(-0.25, 0.25)
    cross_len = 400.0
    p_int = main.xy[int(s_int / DS)]
    ch = heading + angle
    cross_origin = p_int - cross_len / 2 * np.array([np.cos(ch), np.sin(ch)])
    cross = Corridor.from_curvature(cross_origin, ch, np.zeros(int(cross_len / DS) + 1))
    s_cross = cross_len / 2
    lanes = _two_way_lanes(0, n, n_main, n_main, width, limit, 0)
    lanes += _two_way_lanes(1, len(cross.xy), n_cross, n_cross, width, limit, len(lanes))
    # Box half extents along each road: the other road's half width over sin(angle), plus margin.
    half_main = n_cross * width / abs(np.sin(angle)) + 3.0
    half_cross = n_main * width / abs(np.sin(angle)) + 3.0
    # Stop lines 4 m ahead of the box: the crosswalks (3 m wide) lie between the two.
    for ln in lanes:
        s_c, half = (s_int, half_main) if ln.corridor == 0 else (s_cross, half_cross)
        ln.stop_s = s_c - ln.direction * (half + 4.0)
        ln.light_group = ln.corridor
        ln.cuts = [s_c - half - 4.0, s_c + half + 4.0]
    ctrl = LightController(green=(rng.uniform(12, 25), rng.uniform(10, 20)), offset=rng.uniform(0, 60))
    scene = Scene("intersection", [main, cross], lanes, int(rng.integers(n_main)), ego_s, limit,
                  float(rng.uniform(8, 28)), lights=ctrl,
                  junctions=[Junction(0, s_int, half_main, 1, s_cross, half_cross)], spawn_corridors=(0, 1))
    edges = (-(n_main) * width, n_main * width)
    if rng.random() < 0.7:
        for side in (-1, 1):
            scene.crosswalks.append(Crosswalk(0, s_int + side * (half_main + 2.0), edges[0], edges[1],
                                              light_group=0, rate=float(rng.uniform(0.05, 0.2))))
    if rng.random() < 0.3:
        # a car parked after the junction, partly in the right lane
        scene.statics.append(StaticObject(0, s_int + half_main + rng.uniform(30, 80), edges[0] - 0.95 + rng.uniform(0.2, 0.8),
                                          4.6, 1.9, 0.0, "vehicle"))
    scene.sidewalk_peds = int(rng.integers(0, 4))
    return scene


def _add_events(rng: np.random.Generator, scene: Scene, urban: bool) -> None:
    lanes = [ln for ln in scene.lanes if ln.corridor == 0]
    fwd = [ln for ln in lanes if ln.direction > 0 and np.all(~np.isnan(ln.offset[int(scene.ego_s):int(scene.ego_s) + 400]))]
    right = min(fwd, key=lambda ln: ln.offset[int(scene.ego_s)])
    d_right_edge = float(right.offset[int(scene.ego_s)]) - right.width / 2
    s0 = scene.ego_s
    # Parked cars along the right edge, partly in the lane (nudging).
    if urban and rng.random() < 0.5:
        s = s0 + rng.uniform(30, 120)
        for _ in range(int(rng.integers(1, 5))):
            intrusion = rng.uniform(0.2, 0.9)
            scene.statics.append(StaticObject(0, s, d_right_edge - 0.95 + intrusion, rng.uniform(4.2, 5.2), 1.9,
                                              rng.normal(0, 0.03), "vehicle"))
            s += rng.uniform(6, 40)
    # A broken-down vehicle fully in a lane (only where another lane in that direction exists).
    if len(fwd) > 1 and rng.random() < 0.3:
        lane = fwd[int(rng.integers(len(fwd)))]
        s = s0 + rng.uniform(70, 250)
        scene.statics.append(StaticObject(0, s, float(lane.offset[int(s)]) + rng.normal(0, 0.2), 4.7, 1.9, rng.normal(0, 0.05), "vehicle"))
    # Cones partly in the rightmost lane.
    if rng.random() < 0.25:
        s = s0 + rng.uniform(40, 200)
        for k in range(int(rng.integers(3, 7))):
            scene.statics.append(StaticObject(0, s + 3.0 * k, d_right_edge + rng.uniform(0.2, 0.8), 0.5, 0.5, 0.0, "static_obstacle"))
    if rng.random() < 0.45:
        scene.slow_leader = (float(rng.uniform(30, 110)), float(rng.uniform(0.45, 0.7)))
    if urban and rng.random() < 0.35:
        scene.cyclist_ahead = float(rng.uniform(20, 120))
    if urban and rng.random() < 0.4:
        d_min, d_max = scene.road_edges(0, s0 + 100)
        scene.crosswalks.append(Crosswalk(0, s0 + rng.uniform(40, 180), d_min, d_max, -1, float(rng.uniform(0.05, 0.15))))
    scene.sidewalk_peds = int(rng.integers(0, 4)) if urban else 0
