"""Scenarios for evaluation: a window of a drive log, its agents as boxes on the window's time grid,
the drivable area, the route centreline and the expert's trajectory."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolchain.geometry import wrap_angle
from toolchain.dataset.features import route_centerline
from toolchain.evaluation.metrics import SceneAgents
from toolchain.logformat.reader import DriveLog

MIN_OBSERVATIONS = 5     # shorter tracks are taken for false positives and left out of the metrics
MIN_CONFIDENCE = 0.5     # median confidence of a track that counts as a real object
MAX_GAP = 10             # frames: dropouts up to 1 s are interpolated


@dataclass
class Track:
    track_id: int
    cls: int
    length: float
    width: float
    frames: np.ndarray     # (M,) frames observed
    state: np.ndarray      # (M, 5) x, y, heading, vx, vy


def tracks(log: DriveLog) -> list[Track]:
    out = []
    for tid in np.unique(log.obj_track):
        rows = np.nonzero(log.obj_track == tid)[0]
        if len(rows) < MIN_OBSERVATIONS or np.median(log.obj_conf[rows]) < MIN_CONFIDENCE:
            continue
        st = log.obj_state[rows]
        cls = int(np.bincount(log.obj_class[rows]).argmax())
        out.append(Track(int(tid), cls, float(np.median(st[:, 5])), float(np.median(st[:, 6])), log.obj_frame[rows].astype(np.int64),
                         st[:, [0, 1, 2, 3, 4]]))
    return out


def track_states(track: Track, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 5) states on `frames` (interpolated across gaps up to MAX_GAP), (F,) present."""
    f = track.frames
    st = np.zeros((len(frames), 5))
    present = np.zeros(len(frames), dtype=bool)
    idx = np.searchsorted(f, frames)
    for j, fr in enumerate(frames):
        i = idx[j]
        if i < len(f) and f[i] == fr:
            st[j], present[j] = track.state[i], True
        elif 0 < i < len(f) and f[i] - f[i - 1] <= MAX_GAP:
            w = (fr - f[i - 1]) / (f[i] - f[i - 1])
            a, b = track.state[i - 1], track.state[i]
            st[j] = a + w * (b - a)
            dh = wrap_angle(b[2] - a[2])
            st[j, 2] = a[2] + w * dh
            present[j] = True
    return st, present


def agents_on(tracks_: list[Track], frames: np.ndarray) -> SceneAgents:
    A, T = len(tracks_), len(frames)
    xy = np.zeros((A, T, 2))
    hd = np.zeros((A, T))
    pr = np.zeros((A, T), dtype=bool)
    for a, tr in enumerate(tracks_):
        st, p = track_states(tr, frames)
        xy[a], hd[a], pr[a] = st[:, :2], st[:, 2], p
    return SceneAgents(xy, hd, np.array([t.length for t in tracks_]), np.array([t.width for t in tracks_]),
                       np.array([t.cls for t in tracks_], dtype=np.int64), pr)


def route_polyline(log: DriveLog, t_ns: int, extend: float = 150.0) -> np.ndarray:
    """The route's lane centrelines in order, extended straight beyond the last lane."""
    poly, _ = route_centerline(log, tuple(log.route_at(t_ns) or ()))
    if poly is None:
        x, y, h = log.ego[0, :3]
        return np.array([[x, y], [x + extend * np.cos(h), y + extend * np.sin(h)]])
    d = poly[-1] - poly[-2]
    d = d / max(np.linalg.norm(d), 1e-9)
    return np.vstack([poly, poly[-1] + extend * d])


@dataclass
class Scenario:
    log: DriveLog
    name: str
    start: int            # first frame (the ego starts in its logged state there)
    steps: int            # simulated steps (10 Hz)
    style: str            # the requested style
    tracks: list[Track]

    @property
    def frames(self) -> np.ndarray:
        return np.arange(self.start, self.start + self.steps + 1)

    @property
    def expert(self) -> np.ndarray:
        return self.log.ego[self.frames, :3].copy()

    def agents(self, frames: np.ndarray | None = None) -> SceneAgents:
        """The scenario's agents on its own frames, or on another window (open-loop horizons)."""
        return agents_on(self.tracks, self.frames if frames is None else frames)

    def route(self) -> np.ndarray:
        return route_polyline(self.log, int(self.log.t_ns[self.start]))


def make_scenarios(logs: list[DriveLog], duration_s: float, history: int, style: str | None = None,
                   max_per_log: int = 2) -> list[Scenario]:
    """Up to `max_per_log` windows of `duration_s` per log (from the first frame with a full history,
    and one ending at the log's end; more than two are spaced evenly between them and may overlap),
    each with the log's style unless `style` forces one."""
    steps = int(round(duration_s * 10))
    out = []
    for log in logs:
        F = log.num_frames
        starts = [history]
        last = F - 1 - steps
        if max_per_log > 2 and last > history:
            # evenly spaced windows from the first to the last that fits (they may overlap)
            starts = sorted(set(np.linspace(history, last, max_per_log).round().astype(int).tolist()))
        elif last > history + steps // 2 and max_per_log > 1:
            starts.append(last)
        tr = tracks(log)
        for s in starts:
            if s + steps >= F or log.frame_gap_before[s:s + steps + 1].any():
                continue
            st = style or log.style_at(int(log.t_ns[s + 1])) or "normal"
            out.append(Scenario(log, f"{log.path.stem}@{s}", s, steps, st, tr))
    return out
