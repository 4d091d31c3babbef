"""The traffic simulator: IDM car following, MOBIL lane changes, a kinematic bicycle model.

Every mover lives in one corridor in Frenet coordinates (station s, offset d, heading error psi
relative to its direction of travel). Vehicles and cyclists integrate the exact kinematic bicycle
model written in Frenet form,

    ds/dt   = sigma v cos(psi) / (1 - kappa d)
    dd/dt   = sigma v sin(psi)
    dpsi/dt = v tan(delta) / L - kappa ds/dt

with sigma = +-1 the direction of travel, steering delta from a lateral tracking controller
(saturated at 0.55 rad, rate-limited), and longitudinal acceleration from IDM
(Treiber et al. 2000) against the nearest obstacle ahead in the mover's path band: vehicles,
cyclists, pedestrians on a crosswalk, parked cars, red or yellow stop lines, the end of a merge
lane, and vehicles of the crossing road inside a junction box. Lane changes follow MOBIL
(Kesting et al. 2007) with a gap-acceptance check; obstacles that only partly block a lane are
passed by nudging within the lane when the clearance allows. Pedestrians walk straight across
crosswalks after gap acceptance (unsignalized) or on their walk phase (signalized).

Everything is vectorised over movers with numpy; one step is dt = 0.1 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolchain.geometry import box_corners, boxes_overlap
from toolchain.synth.config import DriverParams, background_driver
from toolchain.synth.geometry import DS
from toolchain.synth.scenes import Scene

DT = 0.1
CAP = 160                 # mover capacity
VEH, PED, CYC, STATIC = 0, 1, 2, 3
CLASS_OF_KIND = {VEH: "vehicle", PED: "pedestrian", CYC: "cyclist"}
MAX_STEER = 0.55          # rad
STEER_RATE = 0.7          # rad/s
LAT_OMEGA = 0.9           # rad/s, bandwidth of the lateral controller
WINDOW_BACK, WINDOW_FRONT = 160.0, 230.0   # m, traffic is kept around the ego in this window
SPAWN_CLEAR = 95.0        # m, new traffic only appears farther than this from the ego (unseen)
SYNTH_IDM_GAP_FLOOR = 0.2   # m, the simulated drivers' IDM gap floor
SYNTH_IDM_MIN_DECEL = -9.0  # m/s^2, their hardest IDM braking

def _clip(x, lo, hi):
    """np.clip without its dispatch overhead (it dominates on the small arrays used here)."""
    return np.minimum(np.maximum(x, lo), hi)


# ---- IDM car following (Treiber et al. 2000): the one implementation, used by the traffic simulator,
# the IDM baseline planner and the closed-loop simulator's reactive agents ---------------------------
IDM_DELTA = 4              # free-road acceleration exponent
IDM_MIN_DECEL = -8.0       # m/s^2: the hardest braking the model commands (default)
IDM_GAP_FLOOR = 0.1        # m: gaps below this count as this (no division by zero at contact)


def idm_acceleration(v, v0, gap, v_lead, a_max, b_comf, headway, min_gap, *, gap_floor=IDM_GAP_FLOOR,
                     a_min=IDM_MIN_DECEL, a_hi=None, free_floor=False, free=None):
    """IDM acceleration (m/s^2), numpy-vectorised over any of its arguments:
        a_max (1 - (v / v0)^4) - a_max (s* / gap)^2,  s* = min_gap + max(0, v T + v (v - v_lead) / (2 sqrt(a_max b_comf)))
    clipped to [a_min, a_hi] (a_hi defaults to a_max). A gap of +inf is no leader. free_floor: the
    free-road term is at least -b_comf (above the desired speed the driver brakes comfortably, not
    hard); `free` replaces the free-road term (e.g. a stop command)."""
    if free is None:
        free = (1.0 - (v / v0) ** IDM_DELTA) * a_max
        if free_floor:
            free = np.maximum(free, -b_comf)
    s_star = min_gap + np.maximum(0.0, v * headway + v * (v - v_lead) / (2 * np.sqrt(a_max * b_comf)))
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, gap_floor)) ** 2, 0.0)
    return _clip(free - a_max * inter, a_min, a_max if a_hi is None else a_hi)


_P = ("speed_factor", "headway", "min_gap", "max_accel", "comfort_decel", "politeness", "lc_threshold",
      "safe_decel", "lc_duration", "lat_accel", "clearance", "max_nudge", "yellow_decel", "min_lc_gap")


@dataclass
class MoverView:
    """World-frame snapshot of the live movers (for perception and logging)."""
    uid: np.ndarray
    cls: list[str]
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray


class TrafficSim:
    def __init__(self, scene: Scene, rng: np.random.Generator, ego: DriverParams,
                 ego_size=(4.8, 1.9), ego_wheelbase=2.9):
        self.scene = scene
        self.rng = rng
        self.t = 0.0
        self.step_count = 0
        corrs = scene.corridors
        S = max(len(c.xy) for c in corrs)
        self.S = S
        nc = len(corrs)
        self.cxy = np.zeros((nc, S, 2))
        self.cth = np.zeros((nc, S))
        self.ck = np.zeros((nc, S))
        self.clen = np.array([c.length for c in corrs])
        for i, c in enumerate(corrs):
            m = len(c.xy)
            self.cxy[i, :m], self.cth[i, :m], self.ck[i, :m] = c.xy, c.theta, c.kappa
            self.cxy[i, m:], self.cth[i, m:] = c.xy[-1], c.theta[-1]
        # max |kappa| over the next 60 m in each direction (curve speed anticipation)
        self.kfwd = np.zeros((nc, S))
        self.kbwd = np.zeros((nc, S))
        w = int(60 / DS)
        for i in range(nc):
            a = np.abs(self.ck[i])
            pad = np.concatenate([a, np.zeros(w)])
            self.kfwd[i] = np.max(np.lib.stride_tricks.sliding_window_view(pad, w + 1)[:S], axis=1)
            padb = np.concatenate([np.zeros(w), a])
            self.kbwd[i] = np.max(np.lib.stride_tricks.sliding_window_view(padb, w + 1)[:S], axis=1)
        L = scene.lanes
        self.nl = len(L)
        self.loff = np.full((self.nl, S), np.nan)
        for i, ln in enumerate(L):
            self.loff[i, :len(ln.offset)] = ln.offset
        # Offsets for geometry: beyond a lane's ends, the nearest existing value (existence checks
        # use `loff` with its NaNs).
        self.loff_geo = self.loff.copy()
        for i in range(self.nl):
            row = self.loff_geo[i]
            ok = np.nonzero(~np.isnan(row))[0]
            row[:ok[0]] = row[ok[0]]
            row[ok[-1] + 1:] = row[ok[-1]]
            nan = np.isnan(row)
            if nan.any():
                row[nan] = np.interp(np.nonzero(nan)[0], ok, row[ok])
        self.ldir = np.array([ln.direction for ln in L])
        self.lcorr = np.array([ln.corridor for ln in L])
        self.lw = np.array([ln.width for ln in L])
        self.llim = np.array([ln.speed_limit for ln in L])
        self.lleft = np.array([ln.left for ln in L])
        self.lright = np.array([ln.right for ln in L])
        self.lstop = np.array([ln.stop_s for ln in L])
        self.lgroup = np.array([ln.light_group for ln in L])
        self.lend = np.full(self.nl, np.nan)  # station where a lane ends in its travel direction
        for i, ln in enumerate(L):
            a, b = ln.s_range()
            end = b if ln.direction > 0 else a
            if (ln.direction > 0 and end < len(ln.offset) * DS - 2 - 1e-6 and end < corrs[ln.corridor].length - 1) or \
               (ln.direction < 0 and end > 1.0):
                self.lend[i] = end
        self._alloc()
        self.next_uid = 1
        self.ego_size = ego_size
        self._spawn(VEH, scene.ego_lane, scene.ego_s, 0.0, ego, ego_size[0], ego_size[1], ego_wheelbase, speed=None, ego=True)
        self.ego_collisions = 0
        self._populate()

    # ------------------------------------------------------------------------------------------
    def _alloc(self):
        n = CAP
        z = lambda dt=np.float64: np.zeros(n, dtype=dt)  # noqa: E731
        self.alive = z(bool)
        self.kind = z(np.int8)
        self.cls = np.empty(n, dtype=object)
        self.uid = z(np.int64)
        self.corr = z(np.int64)
        self.lane = np.full(n, -1, dtype=np.int64)
        self.s, self.d, self.psi, self.v, self.acc, self.delta = z(), z(), z(), z(), z(), z()
        self.dir = np.ones(n, dtype=np.int64)
        self.Lm, self.Wm, self.wb = z(), z(), z()
        self.par = np.zeros((n, len(_P)))
        self.v0abs = np.full(n, np.nan)    # absolute desired speed (slow leaders)
        self.no_lc = z(bool)
        self.side_off = z()                # permanent lateral offset (cyclists near the edge)
        self.heading_off = z()             # static objects: heading relative to the road
        self.lc_on = z(bool)
        self.lc_to = np.full(n, -1, dtype=np.int64)
        self.lc_s0, self.lc_len = z(), np.ones(n)
        self.lc_ready = z()                # time before which no new lane change starts
        # A driver blocked by an obstacle (or a lane end) that cannot change lanes yet asks the
        # target lane to let it in; polite drivers there treat it as a leader (a zipper merge).
        self.req_lane = np.full(n, -1, dtype=np.int64)
        self.req_until = z()
        self.nudge = z()
        self.ped_state = z(np.int8)        # 0 waiting, 1 crossing, 2 on the sidewalk
        self.ped_dir = np.ones(n)
        self.ped_speed = z()
        self.ped_cw = np.full(n, -1, dtype=np.int64)
        self.ped_gap = z()
        self.ped_wait = z()
        self.ped_end = z()

    def _free_slot(self) -> int | None:
        free = np.nonzero(~self.alive)[0]
        return int(free[0]) if len(free) else None

    def _spawn(self, kind, lane, s, d_extra, params: DriverParams | None, length, width, wheelbase,
               speed=None, ego=False, corridor=None, cls=None):
        i = 0 if ego else self._free_slot()
        if i is None or (not ego and i == 0):
            return None
        self.alive[i] = True
        self.kind[i] = kind
        self.cls[i] = cls or CLASS_OF_KIND.get(kind, "static_obstacle")
        self.uid[i] = self.next_uid
        self.next_uid += 1
        self.lane[i] = lane
        self.corr[i] = self.lcorr[lane] if lane >= 0 else corridor
        self.dir[i] = self.ldir[lane] if lane >= 0 else 1
        self.s[i] = s
        base = self._lane_offset(np.array([lane]), np.array([s]))[0] if lane >= 0 else 0.0
        self.d[i] = base + d_extra
        self.psi[i] = 0.0
        self.delta[i] = 0.0
        self.acc[i] = 0.0
        self.Lm[i], self.Wm[i], self.wb[i] = length, width, wheelbase
        if params is not None:
            self.par[i] = [getattr(params, k) for k in _P]
            v0 = self._v0(np.array([i]))[0]
            self.v[i] = v0 if speed is None else speed
        else:
            self.v[i] = 0.0 if speed is None else speed
        self.v0abs[i] = np.nan
        self.no_lc[i] = False
        self.side_off[i] = 0.0
        self.heading_off[i] = 0.0
        self.lc_on[i] = False
        self.lc_to[i] = -1
        self.lc_ready[i] = 0.0
        self.req_lane[i] = -1
        self.req_until[i] = 0.0
        self.nudge[i] = 0.0
        self.ped_cw[i] = -1
        self.ped_state[i] = 0
        return i

    # ------------------------------------------------------------------------------------------
    # geometry helpers
    def _idx(self, s):
        return _clip((s / DS).astype(np.int64), 0, self.S - 2)

    def _lane_offset(self, lane, s):
        u = _clip(s / DS, 0, self.S - 1.001)
        i = u.astype(np.int64)
        f = u - i
        return self.loff_geo[lane, i] * (1 - f) + self.loff_geo[lane, i + 1] * f

    def _lane_exists(self, lane, s):
        return ~np.isnan(self.loff[lane, self._idx(s)])

    def _world(self, idx):
        c, s, d = self.corr[idx], self.s[idx], self.d[idx]
        u = _clip(s / DS, 0, self.S - 1.001)
        i = u.astype(np.int64)
        f = u - i
        x = self.cxy[c, i, 0] * (1 - f) + self.cxy[c, i + 1, 0] * f
        y = self.cxy[c, i, 1] * (1 - f) + self.cxy[c, i + 1, 1] * f
        th = self.cth[c, i] * (1 - f) + self.cth[c, i + 1] * f
        return x - np.sin(th) * d, y + np.cos(th) * d, th

    def _v0(self, idx):
        lane = self.lane[idx]
        lim = np.where(lane >= 0, self.llim[np.maximum(lane, 0)], 10.0)
        v0 = self.par[idx, 0] * lim
        kap = np.where(self.dir[idx] > 0, self.kfwd[self.corr[idx], self._idx(self.s[idx])],
                       self.kbwd[self.corr[idx], self._idx(self.s[idx])])
        v_curve = np.sqrt(self.par[idx, 9] / np.maximum(kap, 1e-4))
        v0 = np.minimum(v0, v_curve)
        return np.where(np.isnan(self.v0abs[idx]), v0, np.minimum(self.v0abs[idx], v0))

    # ------------------------------------------------------------------------------------------
    # population
    def _populate(self):
        sc = self.scene
        rng = self.rng
        ego_s = sc.ego_s
        # scripted events
        for st in sc.statics:
            i = self._spawn(STATIC, -1, st.s, 0.0, None, st.length, st.width, 0.0, corridor=st.corridor, cls=st.cls)
            if i is not None:
                self.d[i] = st.d
                self.heading_off[i] = st.heading_offset
        for li in range(self.nl):
            if self.lcorr[li] not in sc.spawn_corridors:
                continue
            lo, hi = self._window(li)
            n = rng.poisson(sc.density * (hi - lo) / 1000.0)
            for s in np.sort(rng.uniform(lo, hi, size=n)):
                if self.lcorr[li] == 0 and abs(s - ego_s) < 15:
                    continue
                self._try_spawn_vehicle(li, float(s))
        if sc.slow_leader is not None:
            ahead, factor = sc.slow_leader
            s = ego_s + ahead
            self._clear_lane(sc.ego_lane, s, 25.0)
            while not self._spawn_clear(sc.ego_lane, s) and s < ego_s + 400:
                s += 10.0
            truck = rng.random() < 0.5
            i = self._spawn(VEH, sc.ego_lane, s, 0.0, background_driver(rng), 11.0 if truck else 4.6,
                            2.5 if truck else 1.9, 6.5 if truck else 2.8)
            if i is not None:
                self.v0abs[i] = factor * self.llim[sc.ego_lane]
                self.v[i] = self.v0abs[i]
                self.no_lc[i] = True
        if sc.cyclist_ahead is not None:
            fwd = [li for li in range(self.nl) if self.lcorr[li] == 0 and self.ldir[li] > 0 and self.lright[li] < 0
                   and self._lane_exists(np.array([li]), np.array([ego_s + sc.cyclist_ahead]))[0]]
            if fwd:
                li = fwd[0]
                s = ego_s + sc.cyclist_ahead
                while not self._spawn_clear(li, s) and s < ego_s + 400:
                    s += 10.0
                i = self._spawn(CYC, li, s, 0.0, background_driver(rng), 1.8, 0.7, 1.1)
                if i is not None:
                    self.v0abs[i] = rng.uniform(4.0, 7.0)
                    self.v[i] = self.v0abs[i]
                    self.no_lc[i] = True
                    self.side_off[i] = -(self.lw[li] / 2 - 0.75)
        for _ in range(sc.sidewalk_peds):
            d_min, d_max = sc.road_edges(0, ego_s)
            side = rng.choice([-1, 1])
            i = self._spawn(PED, -1, ego_s + rng.uniform(-40, 120), 0.0, None, 0.6, 0.6, 0.0, corridor=0)
            if i is not None:
                self.d[i] = (d_max + 2.0) if side > 0 else (d_min - 2.0)
                self.ped_state[i] = 2
                self.ped_dir[i] = rng.choice([-1.0, 1.0])
                self.ped_speed[i] = rng.uniform(0.9, 1.6)

    def _window(self, lane) -> tuple[float, float]:
        c = self.lcorr[lane]
        a, b = self.scene.lanes[lane].s_range()
        if c == 0:
            lo, hi = self.s[0] - WINDOW_BACK, self.s[0] + WINDOW_FRONT
        else:
            j = next(j for j in self.scene.junctions if j.corr_b == c)
            lo, hi = j.s_b - 170.0, j.s_b + 170.0
        return max(lo, a + 2.0, 3.0), min(hi, b - 2.0, self.clen[c] - 3.0)

    def _clear_lane(self, lane, s, radius):
        idx = np.nonzero(self.alive & (self.lane == lane) & (np.abs(self.s - s) < radius))[0]
        self.alive[idx[idx != 0]] = False

    def _spawn_clear(self, lane, s) -> bool:
        """No mover within 20 m and no static obstacle from 10 m behind to 45 m ahead, in the lane."""
        c = self.lcorr[lane]
        d = self._lane_offset(np.array([lane]), np.array([s]))[0]
        others = np.nonzero(self.alive & (self.corr == c))[0]
        lat = np.abs(self.d[others] - d) < 2.6
        rel = self.ldir[lane] * (self.s[others] - s)
        static = self.kind[others] == STATIC
        bad = lat & ((np.abs(rel) < 20.0) | (static & (rel > -10.0) & (rel < 45.0)))
        return not bad.any()

    def _try_spawn_vehicle(self, lane, s):
        if not self._lane_exists(np.array([lane]), np.array([s]))[0]:
            return None
        stop = self.lstop[lane]
        if np.isfinite(stop):
            to_stop = self.ldir[lane] * (stop - s)
            if -40.0 < to_stop < 60.0:   # never appear just before a stop line or in the junction
                return None
        c = self.lcorr[lane]
        d = self._lane_offset(np.array([lane]), np.array([s]))[0]
        if not self._spawn_clear(lane, s):
            return None
        others = np.nonzero(self.alive & (self.corr == c))[0]
        rng = self.rng
        p = background_driver(rng)
        r = rng.random()
        if r < 0.08:
            dims = (rng.uniform(9, 12), 2.5, 6.0)      # truck / bus
        elif r < 0.2:
            dims = (rng.uniform(5.0, 5.8), 2.0, 3.2)   # van
        else:
            dims = (rng.uniform(4.2, 5.0), rng.uniform(1.75, 1.95), 2.8)
        i = self._spawn(VEH, lane, s, 0.0, p, *dims)
        if i is None:
            return None
        # Speed no faster than the leader allows (IDM equilibrium gap).
        ahead = others[(np.abs(self.d[others] - d) < 2.5) & (self.dir[lane] * (self.s[others] - s) > 0)]
        v = self._v0(np.array([i]))[0] * rng.uniform(0.85, 1.0)
        if len(ahead):
            gaps = self.dir[lane] * (self.s[ahead] - s) - (self.Lm[ahead] + dims[0]) / 2
            j = ahead[int(np.argmin(gaps))]
            g = float(gaps.min())
            v = min(v, max(0.0, (g - p.min_gap) / p.headway), self.v[j] + 2.0)
        self.v[i] = v
        return i

    def _respawn(self):
        ego_xy = np.array(self._world(np.array([0]))[:2]).ravel()
        live = np.nonzero(self.alive)[0]
        live = live[live != 0]
        x, y, _ = self._world(live)
        dist = np.hypot(x - ego_xy[0], y - ego_xy[1])
        kind = self.kind[live]
        gone = (kind != STATIC) & ((dist > 300.0) | (self.s[live] < 2.0) | (self.s[live] > self.clen[self.corr[live]] - 2.0))
        # drivers whose lane vanished under them (should not happen; the lane end stops them)
        drv = (kind == VEH) | (kind == CYC)
        lost = drv & ~self._lane_exists(np.maximum(self.lane[live], 0), self.s[live])
        self.alive[live[gone | lost]] = False
        if self.step_count % 10:
            return
        sc = self.scene
        for li in range(self.nl):
            if self.lcorr[li] not in sc.spawn_corridors:
                continue
            lo, hi = self._window(li)
            if hi - lo < 30:
                continue
            inlane = np.sum(self.alive & (self.lane == li) & (self.s >= lo) & (self.s <= hi) & (self.kind == VEH))
            want = sc.density * (hi - lo) / 1000.0
            if inlane >= want or self.rng.random() > 0.5:
                continue
            s = self.rng.uniform(lo, hi)
            xs, ys, _ = self.scene.corridors[self.lcorr[li]].world(np.array([s]), np.array([0.0]))
            if np.hypot(xs[0] - ego_xy[0], ys[0] - ego_xy[1]) < SPAWN_CLEAR:
                continue
            self._try_spawn_vehicle(li, float(s))

    # ------------------------------------------------------------------------------------------
    # obstacles seen by drivers
    def _obstacles(self, drivers):
        """Arrays describing every obstacle: real movers and virtual ones (stop lines, lane ends,
        crossing-road vehicles in a junction box). Virtual obstacles may be tied to a lane."""
        live = np.nonzero(self.alive)[0]
        k = self.kind[live]
        crossing = (k == PED) & (self.ped_state[live] == 1)
        # Pedestrians on a crosswalk occupy the band they will walk through in ~1.5 s.
        ahead_d = np.where(crossing, self.ped_dir[live] * self.ped_speed[live] * 1.5, 0.0)
        # Extent across and along the corridor of each (possibly yawed) footprint.
        yaw = np.where(k == STATIC, self.heading_off[live], np.where(k == PED, 0.0, self.psi[live]))
        cs, sn = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
        half_w = np.where(k == PED, np.where(crossing, 0.6 + np.abs(ahead_d) / 2, 0.3),
                          (self.Wm[live] * cs + self.Lm[live] * sn) / 2)
        half_l = np.where(k == PED, 0.3, (self.Lm[live] * cs + self.Wm[live] * sn) / 2)
        center = self.d[live] + ahead_d / 2
        v_along = np.where((k == VEH) | (k == CYC), self.dir[live] * self.v[live] * np.cos(self.psi[live]), 0.0)
        # drivers stop well back from static obstacles (room to pull out), and from pedestrians
        extra = np.where(k == STATIC, 5.0, np.where(k == PED, 2.0, 0.0))
        obs = dict(idx=live, corr=self.corr[live], s=self.s[live], d=center, hw=half_w, hl=half_l,
                   v=v_along, lane=np.full(len(live), -1), extra=extra, static=(k == STATIC) | (k == PED),
                   stopline=np.zeros(len(live), bool))
        vc, vs, vd, vhw, vhl, vl, vst = [], [], [], [], [], [], []
        # Stop lines of red/yellow lights (lane-specific).
        if self.scene.lights is not None:
            for li in np.nonzero(~np.isnan(self.lstop))[0]:
                st = self.scene.lights.state(self.t, int(self.lgroup[li]))
                if st != "green":
                    vc.append(self.lcorr[li]); vs.append(self.lstop[li] + self.ldir[li] * 0.5); vd.append(0.0)
                    vhw.append(0.0); vhl.append(0.5); vl.append(li); vst.append(1 if st == "red" else 2)
        # Merge requests: the requester as a leader for polite drivers in the target lane (3).
        for i in np.nonzero(self.alive & (self.req_until > self.t) & (self.req_lane >= 0))[0]:
            vc.append(self.corr[i]); vs.append(self.s[i]); vd.append(0.0); vhw.append(0.0)
            vhl.append(self.Lm[i] / 2); vl.append(self.req_lane[i]); vst.append(3)
        # Lane ends (merge lanes): a geometric obstacle across the ending lane, so a driver that is
        # already changing out of it is not stopped by it.
        for li in np.nonzero(~np.isnan(self.lend))[0]:
            vc.append(self.lcorr[li]); vs.append(self.lend[li] + self.ldir[li] * 0.5)
            vd.append(float(self._lane_offset(np.array([li]), np.array([self.lend[li]]))[0]))
            vhw.append(self.lw[li] / 2 - 0.3); vhl.append(0.5); vl.append(-1); vst.append(0)
        # Vehicles of the crossing road inside a junction box, projected into the other road.
        for j in self.scene.junctions:
            for ca, sa, ha, cb, sb in ((j.corr_a, j.s_a, j.half_a, j.corr_b, j.s_b), (j.corr_b, j.s_b, j.half_b, j.corr_a, j.s_a)):
                # In the box, or past the stop line heading into it (committed).
                sl = live[(self.corr[live] == ca) & ((self.kind[live] == VEH) | (self.kind[live] == CYC))]
                into = self.dir[sl] * (self.s[sl] - sa)            # < 0 before the centre
                inbox = sl[(np.abs(self.s[sl] - sa) < ha + self.Lm[sl] / 2)
                           | ((into > -(ha + 3.0 + self.Lm[sl] / 2)) & (into < 0) & (self.v[sl] > 0.5))]
                for i in inbox:
                    x, y, _ = self._world(np.array([i]))
                    s_b, d_b = self.scene.corridors[cb].project(np.array([x[0], y[0]]), sb)
                    vc.append(cb); vs.append(s_b); vd.append(d_b); vhw.append(self.Lm[i] / 2 + 0.3)
                    vhl.append(self.Wm[i] / 2 + 0.3); vl.append(-1); vst.append(0)
        if vc:
            n = len(vc)
            obs = {
                "idx": np.concatenate([obs["idx"], np.full(n, -1)]),
                "corr": np.concatenate([obs["corr"], vc]), "s": np.concatenate([obs["s"], vs]),
                "d": np.concatenate([obs["d"], vd]), "hw": np.concatenate([obs["hw"], vhw]),
                "hl": np.concatenate([obs["hl"], vhl]), "v": np.concatenate([obs["v"], np.zeros(n)]),
                "lane": np.concatenate([obs["lane"], vl]), "extra": np.concatenate([obs["extra"], np.zeros(n)]),
                "static": np.concatenate([obs["static"], np.ones(n, bool)]),
                "stopline": np.concatenate([obs["stopline"], np.asarray(vst)]),
            }
        return obs

    def _leaders(self, drv, band_d, lanes, obs, lanes2=None):
        """For drivers `drv` with path band centred on `band_d`: gap to, and speed of, the nearest
        obstacle ahead. Lane-tied obstacles apply when tied to `lanes` (or `lanes2`)."""
        n, m = len(drv), len(obs["s"])
        if m == 0 or n == 0:
            return np.full(n, np.inf), np.zeros(n), np.full(n, -1), np.zeros(n, bool)
        sig = self.dir[drv][:, None]
        rel = sig * (obs["s"][None, :] - self.s[drv][:, None])
        gap = rel - self.Lm[drv][:, None] / 2 - obs["hl"][None, :]
        same = obs["corr"][None, :] == self.corr[drv][:, None]
        not_self = obs["idx"][None, :] != drv[:, None]
        hw = self.Wm[drv][:, None] / 2 + obs["hw"][None, :]
        band = np.abs(obs["d"][None, :] - band_d[:, None]) < hw + 0.25
        # Close obstacles are checked against where the driver will be laterally when it gets
        # there (it converges to its band over about ell metres), so a car can creep while it
        # steers out from behind an obstacle instead of deadlocking.
        # (critically damped response of the lateral controller, slowed for steering saturation)
        ell = 1.5 * np.maximum(self.v[drv], 2.0) / LAT_OMEGA
        x = np.maximum(rel - self.Lm[drv][:, None] / 2 - obs["hl"][None, :], 0.0) / ell[:, None]
        frac = 1.0 - (1.0 + x) * np.exp(-x)
        # (only when creeping; at speed the current lateral position is used, conservatively)
        frac = np.where(self.v[drv][:, None] < 3.0, frac, 0.0)
        d_pred = self.d[drv][:, None] + (band_d[:, None] - self.d[drv][:, None]) * frac
        # the range covers the distance needed to stop for it at 3 m/s^2
        closing = np.maximum(self.v[drv][:, None] - sig * obs["v"][None, :], 0.0)
        near_range = 8.0 + 0.5 * self.v[drv][:, None] + closing**2 / 6.0
        near = (gap < near_range) & (np.abs(obs["d"][None, :] - d_pred) < hw + 0.1)
        tied = obs["lane"][None, :] >= 0
        lane_hit = obs["lane"][None, :] == lanes[:, None]
        if lanes2 is not None:
            lane_hit |= obs["lane"][None, :] == lanes2[:, None]
        geo = ~tied & (band | near)
        mask = same & not_self & (rel > 0) & (geo | (tied & lane_hit))
        # Yellow (2): stop only if the needed braking is below the driver's threshold; red (1):
        # stop unless it is physically too late (> 6.5 m/s^2).
        sl = obs["stopline"][None, :]
        need = self.v[drv][:, None] ** 2 / (2 * np.maximum(gap, 0.1))
        mask &= ~((sl == 2) & (need > self.par[drv, 12][:, None]))
        mask &= ~((sl == 1) & (need > 6.5))
        # merge requests only concern polite drivers that can still brake for them comfortably
        mask &= ~((sl == 3) & ((self.par[drv, 5][:, None] < 0.2) | (need > self.par[drv, 4][:, None])))
        # The standoff behind static obstacles applies to obstacles on the planned path; one
        # that is only close beside the path lets the driver creep past while steering out.
        g = np.where(mask, gap - np.where(band, obs["extra"][None, :], 0.0), np.inf)
        j = np.argmin(g, axis=1)
        rows = np.arange(n)
        gmin = g[rows, j]
        vlead = self.dir[drv] * obs["v"][j]
        near_only = np.isfinite(gmin) & ~band[rows, j] & (obs["lane"][j] < 0)
        return gmin, np.where(np.isfinite(gmin), vlead, 0.0), np.where(np.isfinite(gmin), j, -1), near_only

    def _idm(self, drv, gap, vlead, v=None, vcap=None):
        p = self.par[drv]
        v = self.v[drv] if v is None else v
        v0 = np.maximum(self._v0(drv), 0.5)
        if vcap is not None:
            v0 = np.minimum(v0, vcap)
        return idm_acceleration(v, v0, gap, vlead, p[:, 3], p[:, 4], p[:, 1], p[:, 2], gap_floor=SYNTH_IDM_GAP_FLOOR,
                                a_min=SYNTH_IDM_MIN_DECEL, free_floor=True)

    # ------------------------------------------------------------------------------------------
    def _band_center(self, drv, ahead=0.0):
        lane = self.lane[drv]
        st = self.s[drv] + self.dir[drv] * ahead
        base = self._lane_offset(lane, st)
        on = self.lc_on[drv]
        tgt = np.where(on, self._lane_offset(np.maximum(self.lc_to[drv], 0), st), base)
        u = _clip(self.dir[drv] * (st - self.lc_s0[drv]) / self.lc_len[drv], 0, 1)
        sm = u * u * u * (10 - 15 * u + 6 * u * u)
        cur = base + (tgt - base) * np.where(on, sm, 0.0)
        return base, tgt, cur

    def _nudges(self, drv, base, obs):
        """In-lane lateral shift (and a speed cap) to pass obstacles that only partly block the lane.

        Each obstacle in view that overlaps the lane bounds the shift from one side: one on the
        right needs shift >= off + need, one on the left shift <= off - need. Oncoming vehicles
        in view bound it too (never swerve into them) but never ask for a shift themselves. The
        driver takes the smallest shift in the feasible interval with its preferred clearance if
        it is within its `max_nudge`; else squeezes past with 0.3 m clearance at walking pace if
        a shift of at most 1.4 m does it; else the obstacles block the lane and stay IDM leaders.
        """
        n = len(drv)
        out = np.zeros(n)
        cap = np.full(n, np.inf)
        movers = obs["idx"] >= 0
        if n == 0 or not movers.any():
            return out, cap
        cols = np.nonzero(movers & (obs["lane"] < 0))[0]
        sig = self.dir[drv][:, None]
        rel = sig * (obs["s"][cols][None, :] - self.s[drv][:, None])
        look = self.Lm[drv][:, None] / 2 + 14.0 + 3.0 * self.v[drv][:, None]
        same = obs["corr"][cols][None, :] == self.corr[drv][:, None]
        not_self = obs["idx"][cols][None, :] != drv[:, None]
        off = obs["d"][cols][None, :] - base[:, None]            # obstacle offset from lane centre
        off = np.where(np.abs(off) < 0.05, -sig * 0.05, off)    # dead centre: pass on the travel-left
        body = self.Wm[drv][:, None] / 2 + obs["hw"][cols][None, :]
        need = body + self.par[drv, 10][:, None]
        k = self.kind[np.maximum(obs["idx"][cols], 0)]
        v_al = sig * obs["v"][cols][None, :]
        crossing_ped = (k == PED) & (self.ped_state[np.maximum(obs["idx"][cols], 0)] == 1)
        blocker = ((k == STATIC) | ((k == PED) & ~crossing_ped))[None, :] | ((v_al > -0.5) & (np.abs(obs["v"][cols])[None, :] < 8.0) & (np.abs(off) > 0.5))
        oncoming = ((k == VEH) | (k == CYC))[None, :] & (v_al < -0.5)
        in_view = same & not_self & (rel > -obs["hl"][cols][None, :] - self.Lm[drv][:, None]) & (rel < look)
        needs = (in_view & blocker & (np.abs(off) < need)).any(axis=1)

        def interval(clear):
            req = body + clear
            rel_ok = in_view & (blocker | oncoming) & (np.abs(off) < req)
            lo = np.max(np.where(rel_ok & (off < 0), off + req, -np.inf), axis=1)
            hi = np.min(np.where(rel_ok & (off > 0), off - req, np.inf), axis=1)
            shift = _clip(0.0, lo, hi)
            return shift, lo <= hi

        pref, ok_p = interval(self.par[drv, 10][:, None])
        ok_p &= np.abs(pref) <= self.par[drv, 11]
        tight, ok_t = interval(0.3)
        ok_t &= np.abs(tight) <= 1.4
        use_p = needs & ok_p
        use_t = needs & ~ok_p & ok_t
        out[use_p] = pref[use_p]
        out[use_t] = tight[use_t]
        cap[use_t] = 4.0
        return out, cap

    def step(self):
        drv = np.nonzero(self.alive & ((self.kind == VEH) | (self.kind == CYC)))[0]
        obs = self._obstacles(drv)
        base, tgt, cur = self._band_center(drv)
        nud, vcap = self._nudges(drv, np.where(self.lc_on[drv], tgt, base) + self.side_off[drv], obs)
        # smooth the nudge target so the lateral reference has no steps
        self.nudge[drv] += _clip(nud - self.nudge[drv], -0.08, 0.08)
        # lateral reference a little ahead (anticipation), so lane changes are tracked without lag
        _, _, cur_ahead = self._band_center(drv, ahead=np.maximum(0.4 * self.v[drv], 1.0))
        d_ref = cur_ahead + self.nudge[drv] + self.side_off[drv]
        band = np.where(self.lc_on[drv], tgt, base) + nud + self.side_off[drv]
        lanes2 = np.where(self.lc_on[drv], self.lc_to[drv], -2)
        gap, vlead, _, near_only = self._leaders(drv, band, self.lane[drv], obs, lanes2)
        # A leader that is only beside the planned path: creep up to 0.5 m while steering out
        # (the exact footprint check below keeps it collision-free).
        gap = np.where(near_only, gap + self.par[drv, 2] - 0.5, gap)
        vcap = np.where(near_only, np.minimum(vcap, 2.0), vcap)
        acc = self._idm(drv, gap, vlead, vcap=vcap)
        self.acc[drv] = acc
        self._abort_unsafe(drv)
        if self.step_count % 5 == 0:
            self._mobil(drv, obs, base, gap, vlead, acc)
        # ---- integrate (bicycle model in Frenet form) -----------------------------------------
        v_old = self.v[drv]
        v_new = np.maximum(0.0, v_old + acc * DT)
        self.acc[drv] = (v_new - v_old) / DT
        vm = 0.5 * (v_old + v_new)
        ci, si = self.corr[drv], self._idx(self.s[drv])
        kap = self.ck[ci, si]
        sig = self.dir[drv]
        d = self.d[drv]
        psi = self.psi[drv]
        e = sig * (d - d_ref)
        vc = np.maximum(vm, 2.0)
        k_cmd = sig * kap / (1 - kap * d) - (LAT_OMEGA / vc) ** 2 * e - 2.0 * (LAT_OMEGA / vc) * np.sin(psi)
        k_cmd = _clip(k_cmd, -6.0 / vc**2 - 0.2, 6.0 / vc**2 + 0.2)
        delta_cmd = _clip(np.arctan(self.wb[drv] * k_cmd), -MAX_STEER, MAX_STEER)
        self.delta[drv] += _clip(delta_cmd - self.delta[drv], -STEER_RATE * DT, STEER_RATE * DT)
        s_prev, d_prev, psi_prev = self.s[drv].copy(), d.copy(), psi.copy()
        sdot = sig * vm * np.cos(psi) / (1 - kap * d)
        self.s[drv] += sdot * DT
        self.d[drv] += sig * vm * np.sin(psi) * DT
        self.psi[drv] = psi + (vm * np.tan(self.delta[drv]) / self.wb[drv] - kap * sdot) * DT
        self.v[drv] = v_new
        self._footprint_guard(drv, s_prev, d_prev, psi_prev)
        # finish lane changes
        tgt_now = self._lane_offset(np.maximum(self.lc_to[drv], 0), self.s[drv]) + self.nudge[drv] + self.side_off[drv]
        done = self.lc_on[drv] & (sig * (self.s[drv] - self.lc_s0[drv]) >= self.lc_len[drv]) & (np.abs(self.d[drv] - tgt_now) < 0.5)
        fin = drv[done]
        self.lane[fin] = self.lc_to[fin]
        self.lc_on[fin] = False
        self.lc_ready[fin] = self.t + 4.0   # no new lane change for 4 s
        self._pedestrians()
        self.t += DT
        self.step_count += 1
        self._respawn()
        self._check_ego_collision()

    def _footprint_guard(self, drv, s_prev, d_prev, psi_prev):
        """Slow drivers (< 3 m/s) never move into an overlap with another footprint: the step is
        undone and the driver stops. At speed, IDM and the path bands keep the distances."""
        slow = np.nonzero(self.v[drv] < 3.0)[0]
        if len(slow) == 0:
            return
        live = np.nonzero(self.alive & (self.kind != PED))[0]
        x, y, h = self.headings(live)
        pos = {int(i): k for k, i in enumerate(live)}
        for k in slow:
            i = drv[k]
            me = pos[int(i)]
            near = np.nonzero((np.hypot(x - x[me], y - y[me]) < (self.Lm[live] + self.Lm[i]) / 2 + 1.0) & (live != i))[0]
            for j in near:
                a = (x[me], y[me], h[me], self.Lm[i] + 0.1, self.Wm[i] + 0.1)
                b = (x[j], y[j], h[j], self.Lm[live[j]], self.Wm[live[j]])
                if rects_overlap(a, b):
                    # moving made it overlap? (an overlap that existed before is not ours to fix)
                    s_new, d_new, p_new = self.s[i], self.d[i], self.psi[i]
                    self.s[i], self.d[i], self.psi[i] = s_prev[k], d_prev[k], psi_prev[k]
                    xo, yo, ho = self.headings(np.array([i]))
                    if rects_overlap((xo[0], yo[0], ho[0], self.Lm[i] + 0.1, self.Wm[i] + 0.1), b):
                        self.s[i], self.d[i], self.psi[i] = s_new, d_new, p_new
                    else:
                        self.v[i] = 0.0
                        self.acc[i] = 0.0
                    break

    # ------------------------------------------------------------------------------------------
    def _mobil(self, drv, obs, base, gap_cur, vlead_cur, acc_cur):
        cand = (~self.lc_on[drv]) & (self.kind[drv] == VEH) & (~self.no_lc[drv]) & (self.lc_ready[drv] <= self.t)
        # no lane changes close to a stop line or inside a junction
        lane = self.lane[drv]
        stop = self.lstop[lane]
        to_stop = self.dir[drv] * (stop - self.s[drv])
        cand &= ~(np.isfinite(stop) & (to_stop > -25.0) & (to_stop < 35.0))
        if not cand.any():
            return
        pos = {int(i): k for k, i in enumerate(drv)}
        # Blocked: stopped or slow close behind a static obstacle / lane end: a mandatory change.
        _, _, lead, _ = self._leaders(drv, self._band_center(drv)[0] + self.nudge[drv], lane, obs)
        lead_static = np.where(lead >= 0, obs["static"][np.maximum(lead, 0)], False)
        blocked = lead_static & (gap_cur < 30.0) & (self.v[drv] < 4.0)
        best_gain = np.full(len(drv), -np.inf)
        best_lane = np.full(len(drv), -1)
        for side, table in ((+1, self.lleft), (-1, self.lright)):
            tl = table[lane]
            ok = cand & (tl >= 0)
            if not ok.any():
                continue
            tls = np.maximum(tl, 0)
            ahead = self.s[drv] + self.dir[drv] * 30.0
            ok &= self._lane_exists(tls, self.s[drv]) & self._lane_exists(tls, ahead)
            # never into a lane that ends ahead (a merge lane), unless ours ends sooner
            t_end = self.lend[tls]
            o_end = self.lend[lane]
            t_left = np.where(np.isfinite(t_end), self.dir[drv] * (t_end - self.s[drv]), np.inf)
            o_left = np.where(np.isfinite(o_end), self.dir[drv] * (o_end - self.s[drv]), np.inf)
            ok &= ~((t_left < 400.0) & (t_left <= o_left))
            d_t = self._lane_offset(tls, self.s[drv])
            # only where the lanes touch (not across a gore)
            ok &= np.abs(d_t - base) < 0.5 * (self.lw[lane] + self.lw[tls]) + 0.4
            if not ok.any():
                continue
            idx = drv[ok]
            g_new, v_new, _, _ = self._leaders(idx, d_t[ok], tls[ok], obs)
            a_new = self._idm(idx, g_new, v_new)
            # new follower in the target lane, old follower in ours
            gains = a_new - acc_cur[ok]
            safe = np.isinf(g_new) | (g_new > self.par[idx, 13] * 0.5 + 0.2 * self.v[idx])
            mand = blocked[ok]
            for k, i in enumerate(idx):
                fol_new, gb = self._follower(i, d_t[ok][k])
                fol_old, gb_old = self._follower(i, self.d[i])
                pol = self.par[i, 5]
                extra = 0.0
                if fol_new >= 0:
                    a_n = self.acc[fol_new]
                    a_n2 = self._idm(np.array([fol_new]), np.array([gb]), np.array([self.v[i]]))[0]
                    b_ok = max(self.par[i, 7], 4.0) if mand[k] else self.par[i, 7]
                    g_ok = (2.0 + 0.6 * self.v[fol_new]) if mand[k] else (self.par[i, 13] * 0.6 + 0.3 * self.v[fol_new])
                    if a_n2 < -b_ok or gb < g_ok:
                        safe[k] = False
                    extra += a_n2 - a_n
                if fol_old >= 0:
                    a_o = self.acc[fol_old]
                    k0 = pos[int(i)]
                    g_o2 = gb_old + self.Lm[i] + (gap_cur[k0] if np.isfinite(gap_cur[k0]) else np.inf)
                    a_o2 = self._idm(np.array([fol_old]), np.array([g_o2]), np.array([vlead_cur[k0]]))[0]
                    extra += a_o2 - a_o
                gains[k] += pol * extra
            bias = 0.1 if side < 0 else 0.0    # keep-right tendency
            gains = gains + bias - self.par[idx, 6] + 2.0 * mand   # a blocked lane must be left
            rows = np.nonzero(ok)[0]
            want = mand & ~safe & (gains > 0)
            self.req_lane[idx[want]] = tl[ok][want]
            self.req_until[idx[want]] = self.t + 1.0
            better = safe & (gains > 0) & (gains > best_gain[rows])
            best_gain[rows[better]] = gains[better]
            best_lane[rows[better]] = tl[ok][better]
        go = np.nonzero(best_lane >= 0)[0]
        for k in go:
            i = drv[k]
            self.req_until[i] = 0.0
            self.lc_on[i] = True
            self.lc_to[i] = best_lane[k]
            self.lc_s0[i] = self.s[i]
            self.lc_len[i] = max(self.v[i] * self.par[i, 8], 15.0)

    def _abort_unsafe(self, drv):
        """Return to the own lane when, before crossing the lane line, the new follower would have
        to brake harder than b_safe + 1 m/s^2 or is alongside (the gap closed after the decision)."""
        for i in drv[self.lc_on[drv]]:
            d_t = self._lane_offset(np.array([self.lc_to[i]]), np.array([self.s[i]]))[0]
            d_o = self._lane_offset(np.array([self.lane[i]]), np.array([self.s[i]]))[0]
            if abs(self.d[i] - d_t) < abs(self.d[i] - d_o):
                continue  # already more in the target lane than in its own: finish the change
            fol, gb = self._follower(i, d_t)
            if fol < 0:
                continue
            a_n = self._idm(np.array([fol]), np.array([gb]), np.array([self.v[i]]))[0]
            if a_n < -(self.par[i, 7] + 1.0) or gb < 1.0:
                self.lc_on[i] = False
                self.lc_ready[i] = self.t + 2.0

    def _follower(self, i, d_band):
        """Nearest driver behind mover i whose band covers lateral offset d_band, and the gap."""
        c = self.corr[i]
        sig = self.dir[i]
        others = np.nonzero(self.alive & (self.corr == c) & ((self.kind == VEH) | (self.kind == CYC)) & (self.dir == sig))[0]
        others = others[others != i]
        if len(others) == 0:
            return -1, np.inf
        rel = sig * (self.s[i] - self.s[others])
        lat = np.abs(self.d[others] - d_band) < (self.Wm[others] + self.Wm[i]) / 2 + 0.3
        m = (rel > 0) & lat
        if not m.any():
            return -1, np.inf
        k = np.argmin(np.where(m, rel, np.inf))
        j = others[k]
        return int(j), float(rel[k] - (self.Lm[i] + self.Lm[j]) / 2)

    # ------------------------------------------------------------------------------------------
    def _pedestrians(self):
        sc = self.scene
        rng = self.rng
        # arrivals at crosswalks
        for ci, cw in enumerate(sc.crosswalks):
            if rng.random() < cw.rate * DT:
                side = rng.choice([-1.0, 1.0])
                i = self._spawn(PED, -1, cw.s + rng.uniform(-1.0, 1.0), 0.0, None, 0.6, 0.6, 0.0, corridor=cw.corridor)
                if i is not None:
                    self.d[i] = (cw.d_max + 1.0) if side > 0 else (cw.d_min - 1.0)
                    self.ped_dir[i] = -side
                    self.ped_speed[i] = rng.uniform(1.0, 1.6)
                    self.ped_cw[i] = ci
                    self.ped_gap[i] = rng.uniform(3.0, 6.0)
                    self.ped_wait[i] = 0.0
                    self.ped_end[i] = (cw.d_min - 1.5) if side > 0 else (cw.d_max + 1.5)
                    self.ped_state[i] = 0
        peds = np.nonzero(self.alive & (self.kind == PED))[0]
        for i in peds:
            st = self.ped_state[i]
            if st == 0:
                cw = sc.crosswalks[self.ped_cw[i]]
                self.ped_wait[i] += DT
                if cw.light_group >= 0:
                    go = sc.lights.red_remaining(self.t, cw.light_group) > 8.0
                else:
                    drv = np.nonzero(self.alive & (self.corr == cw.corridor) & ((self.kind == VEH) | (self.kind == CYC)))[0]
                    rel = self.dir[drv] * (cw.s - self.s[drv])
                    app = drv[(rel > 0) & (rel < 150)]
                    tta = (self.dir[app] * (cw.s - self.s[app]) - self.Lm[app] / 2) / np.maximum(self.v[app], 0.1)
                    slow = self.v[app] < 0.5
                    need = self.ped_gap[i] if self.ped_wait[i] < 20 else 2.5
                    go = bool(np.all((tta > need) | slow))
                if go:
                    self.ped_state[i] = 1
            elif st == 1:
                # wait while a vehicle stands in the way
                nxt = self.d[i] + self.ped_dir[i] * 0.8
                veh = np.nonzero(self.alive & (self.corr == self.corr[i]) & (self.kind != PED))[0]
                blocked = (np.abs(self.s[veh] - self.s[i]) < self.Lm[veh] / 2 + 0.6) & (np.abs(self.d[veh] - nxt) < self.Wm[veh] / 2 + 0.4)
                if blocked.any():
                    continue
                self.d[i] += self.ped_dir[i] * self.ped_speed[i] * DT
                if self.ped_dir[i] * (self.d[i] - self.ped_end[i]) > 0:
                    self.ped_state[i] = 2
                    self.ped_dir[i] = rng.choice([-1.0, 1.0])
            else:
                self.s[i] += self.ped_dir[i] * self.ped_speed[i] * DT
        # peds on the sidewalk far from the ego leave
        far = peds[(self.ped_state[peds] == 2) & (np.abs(self.s[peds] - self.s[0]) > 150) & (self.corr[peds] == 0)]
        self.alive[far] = False

    # ------------------------------------------------------------------------------------------
    def headings(self, idx):
        x, y, th = self._world(idx)
        k = self.kind[idx]
        travel = th + np.where(self.dir[idx] < 0, np.pi, 0.0) + self.psi[idx]
        ped_cross = th + np.where(self.ped_dir[idx] > 0, np.pi / 2, -np.pi / 2)
        ped_walk = th + np.where(self.ped_dir[idx] < 0, np.pi, 0.0)
        h = np.where(k == STATIC, th + self.heading_off[idx],
                     np.where(k == PED, np.where(self.ped_state[idx] == 1, ped_cross, ped_walk), travel))
        return x, y, h

    def view(self, exclude_ego=True) -> MoverView:
        idx = np.nonzero(self.alive)[0]
        if exclude_ego:
            idx = idx[idx != 0]
        x, y, h = self.headings(idx)
        k = self.kind[idx]
        speed = np.where((k == VEH) | (k == CYC), self.v[idx], np.where(k == PED, np.where(self.ped_state[idx] == 0, 0.0, self.ped_speed[idx]), 0.0))
        return MoverView(self.uid[idx], [self.cls[i] for i in idx], x, y, h, speed * np.cos(h), speed * np.sin(h),
                         self.Lm[idx], self.Wm[idx])

    def set_ego_params(self, params: DriverParams) -> None:
        """Switch the ego's driver model (a style segment starts)."""
        self.par[0] = [getattr(params, k) for k in _P]

    def ego_state(self) -> dict:
        x, y, h = self.headings(np.array([0]))
        v = float(self.v[0])
        delta = float(self.delta[0])
        wb = float(self.wb[0])
        yaw_rate = v * np.tan(delta) / wb
        beta = np.arctan(0.5 * np.tan(delta))
        return {"x": float(x[0]), "y": float(y[0]), "heading": float(h[0]), "v_lon": v * float(np.cos(beta)),
                "v_lat": v * float(np.sin(beta)), "a_lon": float(self.acc[0]), "a_lat": v * yaw_rate,
                "yaw_rate": float(yaw_rate), "steer": delta}

    def ego_lane(self) -> int:
        return int(self.lc_to[0]) if self.lc_on[0] else int(self.lane[0])

    def _check_ego_collision(self):
        idx = np.nonzero(self.alive)[0]
        idx = idx[idx != 0]
        if len(idx) == 0:
            return
        x, y, h = self.headings(np.concatenate([[0], idx]))
        close = np.hypot(x[1:] - x[0], y[1:] - y[0]) < 8.0
        for k in np.nonzero(close)[0]:
            if rects_overlap((x[0], y[0], h[0], self.Lm[0], self.Wm[0]),
                             (x[k + 1], y[k + 1], h[k + 1], self.Lm[idx[k]], self.Wm[idx[k]])):
                self.ego_collisions += 1
                return


def rects_overlap(a, b) -> bool:
    """Two oriented rectangles given as (x, y, heading, length, width) overlap: the separating-axis
    test of toolchain.geometry (the one implementation) on their corners."""
    return bool(boxes_overlap(box_corners(*a), box_corners(*b)))
