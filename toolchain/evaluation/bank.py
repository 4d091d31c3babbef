"""The benchmark bank: held-out scenes for evaluation, content-addressed.

Drive logs simulated from the bank's own seed (never the training data's: `sddt data bench` refuses
a seed a dataset was built from, and validate refuses a bank that shares a log with the dataset),
three style variants per scene (`SynthConfig.paired_styles`: the same map and traffic at t = 0 under
each style, so every style is measured on the same scenes). `bank.json` lists:

- `one_shot`: planning instants, every `one_shot_stride` frames from `first_frame` while the plan's
  horizon stays inside the log (8 per 30-s log with the defaults): the one-shot tier plans once there;
- `closed_loop`: `closed_loop_per_log` windows of `closed_loop_seconds` per log (the first from
  `first_frame`, the last ending at the log's end), for the first logs until `closed_loop` are listed.

Each entry carries its log's style and a kind with its tags. Tags are read from the log's content
(not the generator's notes, so a foreign log is labelled the same way), over the frames the entry
scores, every LABEL_EVERY-th frame, in the ego's frame at that frame:

- pedestrian_crossing: a pedestrian 0-50 m ahead on a crosswalk or within 3 m of the ego's line;
- cyclist: a cyclist 0-50 m ahead within 4 m laterally;
- parked_car: a static obstacle 0-60 m ahead within 3.5 m laterally, or a vehicle there that never
  moves in the window and sits 1-3.5 m off the ego's line (parked partly in the lane);
- queue: the ego below 2 m/s with a vehicle 0-20 m ahead within 1.8 m (stop-and-go, a queue at a light);
- slow_leader: a vehicle 0-60 m ahead within 1.8 m moving below 75 % of the route lane's limit
  while the ego moves;
- intersection: the route passes a traffic-light-controlled lane within 80 m ahead;
- merge: a lane off the route ends (no successor) 0-100 m ahead within 8 m of the route, heading
  within 30 degrees of it, while the route goes on at least 30 m beyond (an on-ramp or a lane drop:
  its traffic merges into the ego's lanes);
- curve: the route turns more than 20 degrees within 80 m ahead;
- free_road: none of the above.

The entry's `kind` is its first tag in KINDS' order (the rarer, harder situation wins); tables break
down by kind and by style. The digest (SHA-256 over the logs' hashes, the entries and the config)
names the bank in every report and cache key.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from toolchain import strict_json
from toolchain.atomic import sha256_file, write_json
from toolchain.errors import InputError

BANK_FILE = "bank.json"
BANK_KIND = "sdd-bench-bank"
BANK_VERSION = 1
KINDS = ("pedestrian_crossing", "cyclist", "parked_car", "queue", "slow_leader", "intersection", "merge", "curve", "free_road")
LABEL_EVERY = 5          # frames between the labeller's looks at a window


@dataclass(frozen=True)
class BankConfig:
    seed: int = 20261299              # the bank's own seed (the default data's is 20261214)
    logs: int = 252                   # a multiple of 3 (one per style per scene)
    log_seconds: float = 30.0
    first_frame: int = 20             # the first planning instant (2 s of logged history, the model's)
    one_shot_stride: int = 30         # frames between one-shot instants of a log
    horizon: int = 50                 # frames after a one-shot instant the log must hold (the 5-s plan)
    closed_loop_seconds: float = 15.0
    closed_loop_per_log: int = 2
    closed_loop: int = 300            # closed-loop scenarios listed (the first logs' windows)

    def __post_init__(self):
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"the bank seed must be a non-negative integer, got {self.seed}")
        if self.logs < 3 or self.logs % 3:
            raise ValueError(f"bank logs must be a positive multiple of 3 (one per style per scene), got {self.logs}")
        if self.first_frame < 1 or self.one_shot_stride < 1 or self.horizon < 1 or self.closed_loop < 0:
            raise ValueError("first_frame, one_shot_stride and horizon must be positive, closed_loop >= 0")
        frames = int(round(self.log_seconds * 10))
        if self.first_frame + self.horizon >= frames:
            raise ValueError(f"a {self.log_seconds:g}-s log leaves no one-shot instant after frame {self.first_frame} "
                             f"with a {self.horizon}-frame horizon")
        if self.closed_loop and self.first_frame + int(round(self.closed_loop_seconds * 10)) >= frames:
            raise ValueError(f"a {self.closed_loop_seconds:g}-s closed-loop window does not fit a {self.log_seconds:g}-s log")

    @property
    def one_shot_per_log(self) -> int:
        F = int(round(self.log_seconds * 10))
        return len(range(self.first_frame, F - self.horizon, self.one_shot_stride))

    def to_dict(self) -> dict:
        return asdict(self)


BANK_PRESETS = {
    # a few scenes for the tests and the smoke pipeline
    "smoke": BankConfig(logs=6, log_seconds=20.0, one_shot_stride=40, closed_loop_seconds=6.0, closed_loop_per_log=1, closed_loop=6),
    # >= 2,000 one-shot scenes (252 logs x 8) and 300 closed-loop scenarios (the first 150 logs x 2)
    "default": BankConfig(),
    # the paper-scale bank: 1,002 logs, 8,016 one-shot scenes, 1,200 closed-loop scenarios
    "paper": BankConfig(logs=1002, closed_loop=1200),
}


def config_from(d: dict, where) -> BankConfig:
    names = {f.name for f in fields(BankConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise InputError(where, f"unknown bank settings {unknown} (known: {sorted(names)})")
    try:
        return BankConfig(**d)
    except (TypeError, ValueError) as e:
        raise InputError(where, f"bank settings: {e}") from None


# ---- labels -------------------------------------------------------------------------------------
def _ego_frame(ego_row: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(ego_row[2]), np.sin(ego_row[2])
    d = xy - ego_row[None, :2]
    return d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c


def _route_ahead(log, f: int, ahead: float) -> tuple[np.ndarray | None, list]:
    """The route's centreline from the ego's projection to `ahead` m on, and the route's lanes."""
    from toolchain.dataset.features import route_centerline
    from toolchain.evaluation.geometry import project_to_polyline

    ids = tuple(log.route_at(int(log.t_ns[f])) or ())
    poly, cum = route_centerline(log, ids)
    lanes = [log.map.lanes[i] for i in ids if i in log.map.lanes]
    if poly is None:
        return None, lanes
    s0, _ = project_to_polyline(log.ego[f:f + 1, :2], poly)
    s = np.arange(float(s0[0]), min(float(s0[0]) + ahead, float(cum[-1])), 2.0)
    if len(s) < 2:
        return None, lanes
    return np.column_stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])]), lanes


def window_tags(log, frames: np.ndarray) -> list[str]:
    """The KINDS (but free_road) seen over `frames` of `log` (see the module's rules), in KINDS' order,
    or ["free_road"]."""
    from toolchain.evaluation.geometry import points_in_polygons
    from toolchain.logformat.topics import OBJECT_CLASSES

    VEH, PED, CYC, STATIC = (OBJECT_CLASSES.index(c) for c in ("vehicle", "pedestrian", "cyclist", "static_obstacle"))
    tags: set[str] = set()
    look = np.asarray(frames)[::LABEL_EVERY]
    in_window = np.isin(log.obj_frame, frames)
    moving_tracks = set(np.unique(log.obj_track[in_window & (np.hypot(log.obj_state[:, 3], log.obj_state[:, 4]) > 0.3)]).tolist())
    for f in look:
        e = log.ego[f]
        sl = log.objects_at(int(f))
        if sl.stop > sl.start:
            st = log.obj_state[sl]
            cls = log.obj_class[sl]
            tid = log.obj_track[sl]
            lon, lat = _ego_frame(e, st[:, :2])
            speed = np.hypot(st[:, 3], st[:, 4])
            ahead = lon > 0
            ped = (cls == PED) & ahead & (lon < 50)
            if ped.any():
                on_cw = points_in_polygons(st[ped, :2], log.map.crosswalks) if log.map.crosswalks else np.zeros(int(ped.sum()), bool)
                if (on_cw | (np.abs(lat[ped]) < 3.0)).any():
                    tags.add("pedestrian_crossing")
            if ((cls == CYC) & ahead & (lon < 50) & (np.abs(lat) < 4.0)).any():
                tags.add("cyclist")
            near = ahead & (lon < 60) & (np.abs(lat) < 3.5)
            parked_veh = np.array([t not in moving_tracks for t in tid]) & (cls == VEH) & (np.abs(lat) > 1.0)
            if (near & ((cls == STATIC) | parked_veh)).any():
                tags.add("parked_car")
            in_lane = (cls == VEH) & ahead & (np.abs(lat) < 1.8)
            if e[3] < 2.0 and (in_lane & (lon < 20)).any():
                tags.add("queue")
            route, lanes = _route_ahead(log, int(f), 80.0)
            limit = max((ln.speed_limit for ln in lanes), default=float(np.max(log.ego[frames, 3])))
            if e[3] >= 2.0 and (in_lane & (lon < 60) & (speed < 0.75 * limit)).any():
                tags.add("slow_leader")
        else:
            route, lanes = _route_ahead(log, int(f), 80.0)
        if route is not None:
            controlled = [ln for ln in lanes if ln.traffic_light_controlled]
            for ln in controlled:
                lo, la = _ego_frame(e, ln.centerline)
                if ((lo > -5) & (lo < 80) & (np.abs(la) < 4)).any():
                    tags.add("intersection")
                    break
            d = np.diff(route, axis=0)
            hd = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
            if len(hd) and np.ptp(hd) > np.radians(20):
                tags.add("curve")
    # merges: a lane off the route that ends (no successor) beside the route ahead while the route goes on
    route, lanes = _route_ahead(log, int(frames[0]), 130.0)
    if route is not None and len(route) > 2:
        ids = {ln.id for ln in lanes}
        e = log.ego[int(frames[0])]
        rlon, _ = _ego_frame(e, route)
        rd = np.diff(route, axis=0)
        rh = np.arctan2(rd[:, 1], rd[:, 0])
        for ln in log.map.lanes.values():
            if ln.id in ids or len(ln.centerline) < 2 or any(s in log.map.lanes for s in ln.successors):
                continue
            end = ln.centerline[-1]
            dist = np.linalg.norm(route[:-1] - end[None], axis=1)
            j = int(np.argmin(dist))
            lon = _ego_frame(e, end[None])[0][0]
            lh = np.arctan2(*(ln.centerline[-1] - ln.centerline[-2])[::-1])
            if (dist[j] < 8.0 and 0 < lon < 100 and rlon[-1] > lon + 30
                    and abs((lh - rh[j] + np.pi) % (2 * np.pi) - np.pi) < np.radians(30)):
                tags.add("merge")
                break
    out = [k for k in KINDS if k in tags]
    return out or ["free_road"]


# ---- building ----------------------------------------------------------------------------------
def _entries(cfg: BankConfig, logs: list[dict], read) -> tuple[list[dict], list[dict]]:
    one_shot, closed = [], []
    steps = int(round(cfg.closed_loop_seconds * 10))
    for li, rec in enumerate(logs):
        log = read(li)
        F = log.num_frames
        for f in range(cfg.first_frame, F - cfg.horizon, cfg.one_shot_stride):
            if log.frame_gap_before[f:f + cfg.horizon + 1].any():
                continue
            tags = window_tags(log, np.arange(f, f + 41))
            one_shot.append({"id": f"{Path(rec['file']).stem}@{f}", "log": li, "frame": f,
                             "style": log.style_at(int(log.t_ns[f + 1])) or "normal", "kind": tags[0], "tags": tags})
        if len(closed) < cfg.closed_loop:
            starts = [cfg.first_frame]
            last = F - 1 - steps
            if cfg.closed_loop_per_log > 1 and last > cfg.first_frame:
                starts = sorted(set(np.linspace(cfg.first_frame, last, cfg.closed_loop_per_log).round().astype(int).tolist()))
            for s in starts:
                if len(closed) >= cfg.closed_loop or s + steps >= F or log.frame_gap_before[s:s + steps + 1].any():
                    continue
                tags = window_tags(log, np.arange(s, s + steps + 1))
                closed.append({"id": f"{Path(rec['file']).stem}@{s}", "log": li, "start": s, "steps": steps,
                               "style": log.style_at(int(log.t_ns[s + 1])) or "normal", "kind": tags[0], "tags": tags})
    return one_shot, closed


def digest_of(doc: dict) -> str:
    """SHA-256 (16 hex) of what defines a bank: its config, its logs' hashes and its entries."""
    body = {"version": doc["format_version"], "config": doc["config"],
            "logs": [[r["file"], r["sha256"]] for r in doc["logs"]], "one_shot": doc["one_shot"], "closed_loop": doc["closed_loop"]}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


def build_bank(cfg: BankConfig, out: str | Path, workers: int | None = None, quiet: bool = False, force: bool = False,
               forbidden_seeds: tuple[int, ...] = ()) -> dict:
    """Simulate the bank's logs into OUT/logs and write OUT/bank.json; returns the bank document."""
    from toolchain.logformat.reader import read_log
    from toolchain.progress import Progress
    from toolchain.synth.config import SynthConfig
    from toolchain.synth.generate import synth

    if cfg.seed in forbidden_seeds:
        raise InputError(None, f"bank seed {cfg.seed} is the seed training data was generated from: a bank must be held out "
                               "(choose another --seed)")
    out = Path(out)
    scfg = SynthConfig(seed=cfg.seed, minutes=cfg.logs * cfg.log_seconds / 60.0, log_seconds=cfg.log_seconds,
                       paired_styles=True, foxglove_topics=False)
    m = synth(scfg, out / "logs", workers=workers, quiet=quiet, force=force)
    logs = [{"file": r["file"], "sha256": r["sha256"], "scene": r["kind"], "style": r["style"], "scene_index": r["scene_index"]}
            for r in m["logs"]]
    cache: dict = {}

    def read(i):
        if i not in cache:
            cache.clear()
            cache[i] = read_log(out / "logs" / logs[i]["file"])
        return cache[i]

    with Progress(len(logs), "bank labels", unit="log", quiet=quiet) as bar:
        def read_and_tick(i):
            lg = read(i)
            if i not in seen:
                seen.add(i)
                bar.update(1)
            return lg
        seen: set = set()
        one_shot, closed = _entries(cfg, logs, read_and_tick)
    doc = {"kind": BANK_KIND, "format_version": BANK_VERSION, "config": cfg.to_dict(), "logs_dir": "logs", "logs": logs,
           "one_shot": one_shot, "closed_loop": closed}
    doc["digest"] = digest_of(doc)
    doc["summary"] = summary(doc)
    write_json(out / BANK_FILE, doc)
    return doc


def summary(doc: dict) -> dict:
    def count(entries, key):
        out: dict = {}
        for e in entries:
            out[e[key]] = out.get(e[key], 0) + 1
        return dict(sorted(out.items()))
    return {"logs": len(doc["logs"]), "one_shot": len(doc["one_shot"]), "closed_loop": len(doc["closed_loop"]),
            "one_shot_by_kind": count(doc["one_shot"], "kind"), "one_shot_by_style": count(doc["one_shot"], "style"),
            "closed_loop_by_kind": count(doc["closed_loop"], "kind"), "closed_loop_by_style": count(doc["closed_loop"], "style")}


# ---- loading -----------------------------------------------------------------------------------
class Bank:
    """A verified bank: its document, its directory, its logs read on demand."""

    def __init__(self, path: Path, doc: dict):
        self.path, self.doc = path, doc
        self.digest = doc["digest"]
        self.logs_dir = path / doc.get("logs_dir", "logs")
        self._logs: dict = {}
        self.verified = False

    @property
    def one_shot(self) -> list[dict]:
        return self.doc["one_shot"]

    @property
    def closed_loop(self) -> list[dict]:
        return self.doc["closed_loop"]

    def log(self, i: int):
        from toolchain.logformat.reader import read_log

        if i not in self._logs:
            # the schema was checked when the bank was built; `verified`: the bytes are those (SHA-256)
            self._logs[i] = read_log(self.logs_dir / self.doc["logs"][i]["file"], schema_checked=self.verified)
        return self._logs[i]

    def log_hashes(self) -> set[str]:
        return {r["sha256"] for r in self.doc["logs"]}


def load_bank(path: str | Path, verify: bool = True) -> Bank:
    """bank.json checked (schema, digest) and, with `verify`, every log against its SHA-256:
    InputError naming the file and the problem otherwise."""
    path = Path(path)
    f = path / BANK_FILE if path.is_dir() else path
    if path.is_dir() and not f.is_file():
        raise InputError(path, f"is not a benchmark bank (no {BANK_FILE}); build one with `sddt data bench --out DIR`")
    root = f.parent
    doc = strict_json.load_file(f)
    if not isinstance(doc, dict) or doc.get("kind") != BANK_KIND:
        raise InputError(f, f"is not a benchmark bank (no kind {BANK_KIND!r}); build one with `sddt data bench`")
    if doc.get("format_version") != BANK_VERSION:
        raise InputError(f, f"bank format {doc.get('format_version')!r} is not the supported {BANK_VERSION}")
    try:
        config_from(doc["config"], f)
        from toolchain.logformat.topics import STYLES

        for r in doc["logs"]:
            if not isinstance(r, dict) or not isinstance(r.get("file"), str) or Path(r["file"]).name != r["file"] \
                    or not isinstance(r.get("sha256"), str):
                raise InputError(f, f"a log record is malformed: {str(r)[:120]}")
        ints = {"one_shot": ("log", "frame"), "closed_loop": ("log", "start", "steps")}
        for key, need in (("one_shot", ("id", "log", "frame", "style", "kind")), ("closed_loop", ("id", "log", "start", "steps", "style", "kind"))):
            if not isinstance(doc[key], list):
                raise InputError(f, f"{key} is not a list")
            for e in doc[key]:
                if not isinstance(e, dict) or not all(k in e for k in need) \
                        or not all(isinstance(e[k], int) and not isinstance(e[k], bool) and e[k] >= 0 for k in ints[key]) \
                        or not e["log"] < len(doc["logs"]) or e["style"] not in STYLES or e["kind"] not in KINDS:
                    raise InputError(f, f"a {key} entry is malformed: {str(e)[:120]}")
        if digest_of(doc) != doc.get("digest"):
            raise InputError(f, "its content does not match its digest (edited or damaged); rebuild it with `sddt data bench`")
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f, f"malformed bank: {e}") from None
    bank = Bank(root, doc)
    if verify:
        for r in doc["logs"]:
            p = bank.logs_dir / r["file"]
            if not p.is_file():
                raise InputError(p, "a log of the bank is missing")
            if sha256_file(p) != r["sha256"]:
                raise InputError(p, "this log differs from the one the bank lists (SHA-256 mismatch)")
        bank.verified = True
    return bank
