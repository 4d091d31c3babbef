"""The closed-loop simulator and the open-loop scorer.

Closed loop: every scenario starts from the logged state at its first frame; at 10 Hz the planner
plans from the simulated state (the same sample cut the dataset makes, from a copy of the log whose
ego rows — and, reactive, the agents' rows — are the simulated ones), and the ego tracks the plan
with a pure-pursuit steering and a fitted-speed controller on a kinematic bicycle model (wheelbase
from the log; actuators: steering within +-0.6 rad at most 0.5 rad/s, acceleration within
[-8, 3] m/s^2 at most 10 m/s^3; see `_track`). Other
agents replay the log (non-reactive) or follow their logged paths at their logged speeds under IDM
with the ego as a possible leader (reactive). All scenarios advance in lockstep so one planner call
serves every scenario of a step (the batch is the parallelism on this CPU). Deterministic: the
planner's noise seed is a function of (scenario, step).

Open loop: the planner plans from the logged state every `every` frames; each plan is scored over
its 5-s horizon against the logged agents.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import torch

from toolchain.dataset.features import FeatureConfig, SampleExtractor, from_ego
from toolchain.geometry import polyline_arclength, project_to_polyline, wrap_angle
from toolchain.evaluation.metrics import SceneAgents
from toolchain.evaluation.scenario import Scenario, track_states
from toolchain.logformat.topics import STYLES
from toolchain.progress import Progress
from toolchain.synth.traffic import idm_acceleration

DT = 0.1
MAX_STEER = 0.6


@dataclass
class Rollout:
    scenario: Scenario
    ego: np.ndarray                        # (steps + 1, 8) x, y, heading, v, 0, a_lon, a_lat, yaw rate
    agents: SceneAgents                    # on the rollout's time grid (reactive positions when reactive)
    plans: list[np.ndarray] = field(default_factory=list)   # per step (F, 3) in the map frame

    @property
    def trajectory(self) -> np.ndarray:
        return self.ego[:, :3]


# the reactive agents' IDM parameters
REACTIVE_A_MAX = 1.5        # m/s^2
REACTIVE_B_COMF = 2.0       # m/s^2, also the stop command when the log has the agent stopped
REACTIVE_HEADWAY = 1.5      # s
REACTIVE_MIN_GAP = 2.0      # m
REACTIVE_ACCEL_CAP = 2.0    # m/s^2, the acceleration clip
REACTIVE_STOP_SPEED = 0.3   # m/s: a logged speed below this is a stop
REACTIVE_MIN_V0 = 0.5       # m/s: the desired-speed floor
REACTIVE_LANE_HALF = 1.8    # m: the ego is a leader within this lateral offset of the path ...
REACTIVE_HORIZON = 50.0     # m: ... and this far ahead


class _ReactiveAgents:
    """Vehicles and cyclists that follow their logged paths at their logged speeds, under IDM with
    the ego as a possible leader (REACTIVE_*: a = 1.5, b = 2.0 m/s^2, T = 1.5 s, s0 = 2 m)."""

    def __init__(self, sc: Scenario, ego_len: float):
        self.sc = sc
        self.ego_len = ego_len
        self.items = []
        for a, tr in enumerate(sc.tracks):
            if tr.cls not in (0, 2):
                continue
            frames = np.arange(tr.frames[0], tr.frames[-1] + 1)
            st, pr = track_states(tr, frames)
            if pr.sum() < 2:
                continue
            path = st[pr, :2]
            keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 0.05])
            path = path[keep]
            if len(path) < 2:
                continue
            cum = polyline_arclength(path)
            speed_log = np.hypot(st[:, 3], st[:, 4])
            self.items.append({"a": a, "frames": frames, "path": path, "cum": cum, "speed": speed_log, "states": st,
                               "present": pr, "s": None, "v": None, "len": tr.length})

    def step(self, f: int, ego: np.ndarray) -> dict[int, np.ndarray]:
        """Advance to frame f; returns {agent index: (x, y, heading, vx, vy)} for agents alive at f."""
        out = {}
        for it in self.items:
            fr = it["frames"]
            if f < fr[0] or f > fr[-1]:
                continue
            k = f - fr[0]
            v_des = float(it["speed"][k])
            if it["s"] is None:
                if not it["present"][k]:
                    continue                   # not yet seen: it joins when the log first shows it
                sp, _ = project_to_polyline(it["states"][k:k + 1, :2], it["path"])
                it["s"], it["v"] = float(sp[0]), v_des
            else:
                se, lat = project_to_polyline(ego[None, :2], it["path"])
                stop = None if v_des > REACTIVE_STOP_SPEED else -REACTIVE_B_COMF * np.sign(it["v"])
                gap = float(se[0] - it["s"]) - (it["len"] + self.ego_len) / 2
                if not (abs(lat[0]) < REACTIVE_LANE_HALF and -self.ego_len < gap < REACTIVE_HORIZON):
                    gap = np.inf                       # the ego is not its leader
                acc = float(idm_acceleration(it["v"], max(v_des, REACTIVE_MIN_V0), gap, ego[3], REACTIVE_A_MAX, REACTIVE_B_COMF,
                                             REACTIVE_HEADWAY, REACTIVE_MIN_GAP, a_hi=REACTIVE_ACCEL_CAP, free=stop))
                v_new = max(0.0, it["v"] + acc * DT)
                it["s"] += 0.5 * (it["v"] + v_new) * DT
                it["v"] = v_new
            cum, path = it["cum"], it["path"]
            s = min(it["s"], cum[-1])
            x, y = np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])
            j = int(np.clip(np.searchsorted(cum, s) - 1, 0, len(path) - 2))
            d = path[j + 1] - path[j]
            h = float(np.arctan2(d[1], d[0]))
            out[it["a"]] = np.array([x, y, h, it["v"] * np.cos(h), it["v"] * np.sin(h)])
        return out


MAX_JERK = 10.0       # m/s^3: the acceleration command's rate limit (actuator)
MAX_STEER_RATE = 0.5  # rad/s: the road-wheel steering rate limit (actuator)
FIT_HORIZON = 10      # plan points (1 s) the speed controller fits


def initial_steer(ego: np.ndarray, wheelbase: float) -> float:
    """The steering angle consistent with a logged state's yaw rate."""
    v = float(ego[3])
    return float(np.clip(np.arctan(wheelbase * ego[7] / v), -MAX_STEER, MAX_STEER)) if v > 0.5 else 0.0


def _track(ego: np.ndarray, plan_w: np.ndarray, wheelbase: float, delta_prev: float) -> tuple[np.ndarray, float]:
    """One 0.1-s step of the bicycle model tracking a plan (world frame): (new ego row, steering).

    Speed: least-squares fit s(t) = c + v0 t + a t^2 / 2 of the plan's own arclength (from its first
    point) over its first second (robust to waypoint noise, and to a first point off to the side,
    which a fit anchored at the ego read as a hard brake), command a + 1.0 (v0 - v). Steering: pure pursuit to the plan point
    max(4 m, 0.8 v) ahead along the plan. Actuators: acceleration in [-8, 3] m/s^2 changing at most
    MAX_JERK, steering within +-MAX_STEER changing at most MAX_STEER_RATE."""
    x, y, h, v, a_prev = float(ego[0]), float(ego[1]), float(ego[2]), float(ego[3]), float(ego[5])
    pts = np.vstack([ego[None, :2], plan_w[:, :2]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arc = np.cumsum(seg)
    n = min(FIT_HORIZON, len(arc))
    t = np.arange(1, n + 1) * DT
    if n >= 3:
        # the plan's own arclength from its first point, with an intercept: where that point lies
        # relative to the ego (to the side, or a little ahead or behind) is not a speed
        A = np.column_stack([np.ones(n), t, 0.5 * t * t])
        (_, v0, a_fit), *_ = np.linalg.lstsq(A, arc[:n] - arc[0], rcond=None)
    else:
        A = np.column_stack([t, 0.5 * t * t])
        (v0, a_fit), *_ = np.linalg.lstsq(A, arc[:n], rcond=None)
    a_cmd = float(np.clip(a_fit + 1.0 * (v0 - v), -8.0, 3.0))
    a_cmd = float(np.clip(a_cmd, a_prev - MAX_JERK * DT, a_prev + MAX_JERK * DT))
    # steering: pure pursuit to the point `ld` ahead along the plan
    ld = max(4.0, 0.8 * v)
    c, s = np.cos(h), np.sin(h)
    if arc[-1] > 0.5:
        d = min(ld, arc[-1])
        px, py = np.interp(d, arc, plan_w[:, 0]), np.interp(d, arc, plan_w[:, 1])
        lon, lat = (px - x) * c + (py - y) * s, -(px - x) * s + (py - y) * c
        dist2 = lon * lon + lat * lat
        curv = 2 * lat / dist2 if lon > 0 and dist2 > 0.25 else 0.0
        delta_cmd = float(np.arctan(wheelbase * curv))
    else:
        delta_cmd = delta_prev                       # a stop plan: hold the wheel
    delta = float(np.clip(delta_cmd, delta_prev - MAX_STEER_RATE * DT, delta_prev + MAX_STEER_RATE * DT))
    delta = float(np.clip(delta, -MAX_STEER, MAX_STEER))
    v_new = max(0.0, v + a_cmd * DT)
    vm = 0.5 * (v + v_new)
    yaw_rate = vm * np.tan(delta) / wheelbase
    h_new = h + yaw_rate * DT
    hm = 0.5 * (h + h_new)
    row = np.array([x + vm * np.cos(hm) * DT, y + vm * np.sin(hm) * DT, wrap_angle(h_new), v_new, 0.0,
                    (v_new - v) / DT, vm * yaw_rate, yaw_rate])
    return row, delta


def run_closed_loop(scenarios: list[Scenario], planner, features: FeatureConfig, reactive: bool = False,
                    seed: int = 0, quiet: bool = False, label: str = "closed-loop", record_plans: bool = False) -> list[Rollout]:
    replay = getattr(planner, "name", "") == "log-replay"
    logs = [copy.deepcopy(sc.log) for sc in scenarios]
    extractors = [SampleExtractor(lg, features, i) for i, lg in enumerate(logs)]
    ego = [lg.ego[sc.start].copy() for lg, sc in zip(logs, scenarios)]
    rollouts = [Rollout(sc, np.zeros((sc.steps + 1, 8)), sc.agents()) for sc in scenarios]
    for r, e in zip(rollouts, ego):
        r.ego[0] = e
    reacts = [_ReactiveAgents(sc, sc.log.ego_size[0]) if reactive else None for sc in scenarios]
    steer = [initial_steer(e, sc.log.wheelbase) for e, sc in zip(ego, scenarios)]
    steps = max(sc.steps for sc in scenarios)
    styles = torch.tensor([STYLES.index(sc.style) for sc in scenarios])
    with Progress(steps, label, unit="step", quiet=quiet) as bar:
        for k in range(steps):
            active = [i for i, sc in enumerate(scenarios) if k < sc.steps]
            f = {i: scenarios[i].start + k for i in active}
            for i in active:
                lg = logs[i]
                lg.ego[f[i]] = ego[i]
                if reactive:
                    upd = reacts[i].step(f[i], ego[i])
                    sl = lg.objects_at(f[i])
                    rows = np.arange(sl.start, sl.stop)
                    tid_to_agent = {tr.track_id: a for a, tr in enumerate(scenarios[i].tracks)}
                    for row in rows:
                        a = tid_to_agent.get(int(lg.obj_track[row]))
                        if a is not None and a in upd:
                            lg.obj_state[row, :5] = upd[a]
                    for a, st in upd.items():
                        rollouts[i].agents.xy[a, k], rollouts[i].agents.heading[a, k] = st[:2], st[2]
            if replay:
                for i in active:
                    ego[i] = scenarios[i].log.ego[f[i] + 1].copy()
                    rollouts[i].ego[k + 1] = ego[i]
                bar.update(1)
                continue
            samples = [extractors[i].sample(f[i]) for i in active]
            batch = {key: torch.from_numpy(np.stack([s[key] for s in samples])) for key in samples[0]}
            plans = planner.plan(batch, style=styles[active], seed=seed * 100_003 + k).numpy()
            for j, i in enumerate(active):
                e = ego[i]
                pw = from_ego(plans[j, :, :2], e[:2], float(e[2]))
                plan_w = np.column_stack([pw, wrap_angle(plans[j, :, 2] + e[2])])
                if record_plans:
                    rollouts[i].plans.append(plan_w)
                ego[i], steer[i] = _track(e, plan_w, scenarios[i].log.wheelbase, steer[i])
                rollouts[i].ego[k + 1] = ego[i]
            bar.update(1)
    if reactive:
        for i, r in enumerate(rollouts):   # the last step's agent positions
            upd = reacts[i].step(scenarios[i].start + scenarios[i].steps, ego[i])
            for a, st in upd.items():
                r.agents.xy[a, -1], r.agents.heading[a, -1] = st[:2], st[2]
    return rollouts


def open_loop_plans(scenarios: list[Scenario], planner, features: FeatureConfig, every: int = 10, seed: int = 0,
                    quiet: bool = False) -> list[tuple[Scenario, int, np.ndarray]]:
    """Plans from the logged state every `every` frames: [(scenario, frame, plan (F+1, 3) map frame with the start)]."""
    out = []
    jobs = [(i, sc.start + k) for i, sc in enumerate(scenarios) for k in range(0, sc.steps - features.future + 1, every)]
    extractors = {}
    styles_all = [STYLES.index(sc.style) for sc in scenarios]
    with Progress(len(jobs), "open-loop", unit="plan", quiet=quiet) as bar:
        for start in range(0, len(jobs), 16):
            chunk = jobs[start:start + 16]
            samples = []
            for i, f in chunk:
                if i not in extractors:
                    extractors[i] = SampleExtractor(scenarios[i].log, features, i)
                samples.append(extractors[i].sample(f))
            batch = {key: torch.from_numpy(np.stack([s[key] for s in samples])) for key in samples[0]}
            plans = planner.plan(batch, style=torch.tensor([styles_all[i] for i, _ in chunk]), seed=seed + start).numpy()
            for j, (i, f) in enumerate(chunk):
                e = scenarios[i].log.ego[f]
                pw = from_ego(plans[j, :, :2], e[:2], float(e[2]))
                traj = np.vstack([e[:3], np.column_stack([pw, wrap_angle(plans[j, :, 2] + e[2])])])
                out.append((scenarios[i], f, traj))
            bar.update(len(chunk))
    return out
