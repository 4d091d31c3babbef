"""`sddt data synth`: simulate scenes and write one drive log per (scene, style).

Determinism: everything random comes from numpy Generators seeded by (seed, scene index, stream),
so a seed gives byte-identical logs whatever the number of worker processes. The three style
variants of a scene share the scene and its traffic at t = 0; they diverge as the egos differ.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from toolchain import __version__
from toolchain.atomic import out_dir_or_absent, sha256_file, write_json
from toolchain import strict_json
from toolchain.errors import InputError
from toolchain.logformat.topics import FORMAT_VERSION
from toolchain.logformat.writer import DriveLogWriter
from toolchain.progress import Progress
from toolchain.synth.config import EGO_STYLES, LogSpec, SynthConfig, plan_logs
from toolchain.synth.geometry import export_map
from toolchain.synth.perception import Perception, wrap
from toolchain.synth.scenes import build_scene
from toolchain.synth.traffic import TrafficSim

EGO_SIZE = (4.8, 1.9)
EGO_WHEELBASE = 2.9
EPOCH_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z
MANIFEST = "synth_manifest.json"


def _route(sim: TrafficSim, lane: int) -> list[int]:
    return sim.scene.lanes[lane].segments_ahead(float(sim.s[0]))


def generate_log(cfg: SynthConfig, spec: LogSpec, out_dir: Path) -> dict:
    """One log (its scene simulated for it alone): generate_scene of a scene with this one log."""
    return generate_scene(cfg, [spec], out_dir)[0]


def _log_frames(cfg: SynthConfig, spec: LogSpec) -> int:
    return int(round((spec.seconds if spec.seconds is not None else cfg.log_seconds) * 10))


def generate_scene(cfg: SynthConfig, specs: list[LogSpec], out_dir: Path) -> list[dict]:
    """The logs of one scene (its style variants, each of its own length): the scene is built and
    its traffic simulated once up to the style onset, which every variant shares (the ego drives the
    normal style until then), then the simulation is copied for each variant and continued under its
    style. Each log is byte-identical to the one a separate simulation of its own would write (the
    simulation is deterministic and a copy carries its random state); only the work is shared."""
    import copy

    if len({(s.scene_index, s.kind) for s in specs}) != 1:
        raise ValueError("generate_scene takes the logs of one scene")
    first = specs[0]
    lengths = [_log_frames(cfg, s) for s in specs]
    scene_rng = np.random.default_rng([cfg.seed, first.scene_index, 0])
    # the road is sized for the scene's longest log (every log of a scene drives the same map)
    scene = build_scene(scene_rng, first.kind, max(lengths) / 10.0, cfg.warmup_seconds)
    # The three style variants of a scene share everything up to the style switch: traffic warms up
    # and the first `style_onset` seconds are recorded with the ego driving the normal style, then
    # the log's style starts (a new /driver/style segment). Samples just after the switch therefore
    # have the same history in all three variants and differ only in the style label and the future.
    sim = TrafficSim(scene, np.random.default_rng([cfg.seed, first.scene_index, 1]), EGO_STYLES["normal"],
                     EGO_SIZE, EGO_WHEELBASE)
    onset = int(round(cfg.style_onset * 10))
    map_msg = export_map(scene.corridors, scene.lanes, f"synth-{cfg.seed}-{first.scene_index:04d}", 0, [
        _crosswalk_polygon(scene, cw) for cw in scene.crosswalks])
    for _ in range(int(round(cfg.warmup_seconds * 10))):
        sim.step()
    sim.ego_collisions = 0
    controlled = [(li, ln) for li, ln in enumerate(scene.lanes) if not np.isnan(ln.stop_s)]

    def frame_state(sim, route_lane):
        """What frame f of a log records from the simulation: (route change or None, ego, view, lights)."""
        lane_now = sim.ego_lane()
        route = None
        if lane_now != route_lane:
            route = (lane_now, _route(sim, lane_now))
        e = sim.ego_state()
        lights = []
        if scene.lights is not None:
            for li, ln in controlled:
                lights.append({"lane_id": ln.segment_at(ln.stop_s - ln.direction * 1.0), "state": scene.lights.state(sim.t, ln.light_group)})
        return route, e, sim.view(), lights

    # the shared prefix: frames before the style onset (and the step into the onset frame)
    route_lane0 = sim.ego_lane()
    route0 = _route(sim, route_lane0)
    prefix, route_lane = [], route_lane0
    for f in range(min(onset, max(lengths))):
        if f:
            sim.step()
        st = frame_state(sim, route_lane)
        if st[0] is not None:
            route_lane = st[0][0]
        prefix.append(st)
    if onset > 0 and onset < max(lengths):
        sim.step()
    results = []
    for n, (spec, frames) in enumerate(zip(specs, lengths)):
        vsim = sim if n == len(specs) - 1 else copy.deepcopy(sim)
        results.append(_write_log(cfg, spec, frames, onset, scene, map_msg, route_lane0, route0, prefix, route_lane, vsim,
                                   frame_state, out_dir))
    return results


def _write_log(cfg, spec, frames, onset, scene, map_msg, route_lane0, route0, prefix, route_lane, sim, frame_state, out_dir):
    perception = Perception(np.random.default_rng([cfg.seed, spec.scene_index, 2, spec.index]), cfg.perception_range)
    t0 = EPOCH_NS + spec.scene_index * 3_600_000_000_000 + spec.index * 60_000_000_000
    map_msg = dict(map_msg, timestamp_ns=t0)
    info = {"scene": spec.kind, "style": spec.style, "seed": str(cfg.seed), "scene_index": str(spec.scene_index),
            "generator": f"sddt-synth {__version__}"}
    path = out_dir / spec.name
    speeds = []
    with DriveLogWriter(path, ego_size=EGO_SIZE, wheelbase=EGO_WHEELBASE, info=info,
                        foxglove_topics=cfg.foxglove_topics) as w:
        w.map(map_msg)
        w.style(t0, "normal" if onset > 0 else spec.style)
        w.route(t0, route0)
        for f in range(frames):
            t = t0 + f * 100_000_000
            if f < len(prefix):
                route, e, view, lights = prefix[f]
            else:
                if f > onset:
                    sim.step()
                if f == onset:
                    sim.set_ego_params(EGO_STYLES[spec.style])
                    if onset > 0 and spec.style != "normal":
                        w.style(t, spec.style)
                route, e, view, lights = frame_state(sim, route_lane)
                if route is not None:
                    route_lane = route[0]
            if route is not None:
                w.route(t, route[1])
            speeds.append(e["v_lon"])
            ego_msg = {
                "timestamp_ns": t, "frame_id": "map",
                "pose": {"x": round(e["x"], 4), "y": round(e["y"], 4), "heading": round(float(wrap(e["heading"])), 5)},
                "velocity": {"longitudinal": round(e["v_lon"], 4), "lateral": round(e["v_lat"], 4)},
                "acceleration": {"longitudinal": round(e["a_lon"], 4), "lateral": round(e["a_lat"], 4)},
                "yaw_rate": round(e["yaw_rate"], 5), "steering_angle": round(e["steer"], 5),
            }
            objs = perception.observe(np.array([e["x"], e["y"]]), view)
            w.frame(ego_msg, {"timestamp_ns": t, "frame_id": "map", "objects": objs}, {"timestamp_ns": t, "lights": lights})
    return {"file": spec.name, "kind": spec.kind, "style": spec.style, "scene_index": spec.scene_index,
            "frames": frames, "mean_speed": round(float(np.mean(speeds)), 3), "ego_collision_frames": int(sim.ego_collisions),
            "sha256": sha256_file(path)}


def _crosswalk_polygon(scene, cw) -> np.ndarray:
    c = scene.corridors[cw.corridor]
    s = np.array([cw.s - 1.5, cw.s + 1.5, cw.s + 1.5, cw.s - 1.5])
    d = np.array([cw.d_min - 0.5, cw.d_min - 0.5, cw.d_max + 0.5, cw.d_max + 0.5])
    x, y, _ = c.world(s, d)
    return np.stack([x, y], axis=1)


def _work(args):
    cfg, specs, out_dir, label = args
    out = generate_scene(cfg, specs, Path(out_dir))
    if label is not None:       # read back and labelled here, in parallel, while the file is in the page cache
        for r, spec in zip(out, specs):
            r["labels"] = label(str(Path(out_dir) / r["file"]), spec)
    return out


def scenes_of(specs: list[LogSpec]) -> list[list[LogSpec]]:
    """The logs grouped by scene (paired styles share one simulation), in order of first appearance."""
    by: dict[int, list[LogSpec]] = {}
    for s in specs:
        by.setdefault(s.scene_index, []).append(s)
    return list(by.values())


def _previous_logs(out: Path) -> set[str] | None:
    """The logs an earlier synth wrote into `out` (from its manifest), or None without one of ours."""
    try:
        m = strict_json.load_file(out / MANIFEST)
    except InputError:
        return None
    if not (isinstance(m, dict) and str(m.get("generator", "")).startswith("sddt-synth") and isinstance(m.get("logs"), list)):
        return None
    names = {r.get("file") for r in m["logs"] if isinstance(r, dict)}
    return {n for n in names if isinstance(n, str) and n and Path(n).name == n}


def synth(cfg: SynthConfig, out_dir: str | Path, workers: int | None = None, quiet: bool = False,
          force: bool = False, specs: list[LogSpec] | None = None, label=None) -> dict:
    """Write the logs and `synth_manifest.json` into out_dir; returns the manifest.

    An existing out_dir must be empty or hold only what an earlier synth wrote there (the logs its
    synth_manifest.json lists); those logs are replaced. Anything else is refused, unless `force`:
    the logs are then written beside the other files, which are left alone (a file named like a new
    log is overwritten). Only logs an earlier manifest lists are ever deleted. `specs`: the logs
    to write (default: plan_logs(cfg)); the logs of one scene are simulated together. `label`:
    a picklable function (path, spec) -> dict run on each log by the worker that wrote it; the
    returned records carry its result as "labels" (not written to the manifest)."""
    out = out_dir_or_absent(out_dir)
    previous: set[str] = set()
    if out.is_dir():
        entries = [p.name for p in out.iterdir() if not p.name.startswith(".")]
        listed = _previous_logs(out)
        foreign = sorted(n for n in entries if n != MANIFEST and n not in (listed or set())) if entries else []
        if entries and listed is None and not force:
            raise InputError(out, f"is not empty and not a synth output directory (no {MANIFEST} of ours; contains "
                                  f"{sorted(entries)[:3]}); choose another --out or pass --force")
        if foreign and not force:
            raise InputError(out, f"is not a synth output directory: it holds files an earlier `sddt data synth` did not write "
                                  f"({foreign[:3]}); choose another --out or pass --force (they are left alone; a file named "
                                  "like a new log is overwritten)")
        previous = listed or set()
    out.mkdir(parents=True, exist_ok=True)
    specs = plan_logs(cfg) if specs is None else specs
    if any(s.name not in previous for s in specs):
        # Claim the logs about to be written first, so a rerun after an interruption recognises them.
        write_json(out / MANIFEST, {"generator": f"sddt-synth {__version__}", "format_version": FORMAT_VERSION, "complete": False,
                                    "logs": [{"file": n} for n in sorted(previous | {s.name for s in specs})]})
    workers = workers or min(os.cpu_count() or 1, 8)
    t_start = time.perf_counter()
    results = []
    groups = scenes_of(specs)
    with Progress(len(specs), "synth", unit="log", quiet=quiet) as bar:
        if workers > 1 and len(groups) > 1:
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                for r in pool.map(_work, [(cfg, g, str(out), label) for g in groups], chunksize=max(1, len(groups) // (8 * workers))):
                    results.extend(r)
                    bar.update(len(r))
        else:
            for g in groups:
                r = _work((cfg, g, str(out), label))
                results.extend(r)
                bar.update(len(r))
    elapsed = time.perf_counter() - t_start
    # remove logs of an earlier, larger run into the same directory (only those its manifest lists)
    keep = {r["file"] for r in results}
    for name in sorted(previous - keep):
        p = out / name
        if p.is_file() and not p.is_symlink():
            p.unlink()
    frames = sum(r["frames"] for r in results)
    manifest = {
        "format_version": FORMAT_VERSION,
        "generator": f"sddt-synth {__version__}",
        "config": cfg.to_dict(),
        "logs": [{k: v for k, v in r.items() if k != "labels"} for r in results],
        "frames": frames,
        "driving_minutes": round(frames / 600.0, 2),
        "ego_collision_frames": sum(r["ego_collision_frames"] for r in results),
        "wall_seconds": round(elapsed, 2),
        "workers": workers,
    }
    write_json(out / MANIFEST, manifest)
    return dict(manifest, logs=results)
