"""Closed-loop recordings: one MCAP per planner and scenario with every simulated step — the ego
state the bicycle model produced, the other agents as the simulation saw them (replayed or
reactive), the plan of every step — plus Foxglove views of the same. The map lives in the source
log the metadata record names (`sddt.rollout`); open both in Foxglove or a later viewer."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from toolchain.geometry import wrap_angle
from toolchain import __version__
from toolchain.atomic import atomic_file, sha256_file
from toolchain.logformat import foxglove
from toolchain.logformat.topics import OBJECT_CLASSES, ROLLOUT_METADATA, ROLLOUT_TOPICS, schema_text

DT = 0.1


def _f(v: float, nd: int = 4) -> float:
    return round(float(v), nd)


def _wrap(a: float) -> float:
    return float(wrap_angle(a))


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", name).strip("_") or "planner"


def write_rollout(path: str | Path, rollout, planner: str, metrics: dict | None = None, info: dict | None = None,
                  foxglove_topics: bool = True) -> Path:
    """Write one rollout (toolchain.evaluation.closed_loop.Rollout) atomically to `path`."""
    sc = rollout.scenario
    log = sc.log
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ego_size = (float(log.ego_size[0]), float(log.ego_size[1]))
    ag = rollout.agents
    # agent velocities by central differences on the rollout's grid (the simulation holds positions)
    vel = np.gradient(ag.xy, DT, axis=1) if ag.xy.shape[1] > 1 else np.zeros_like(ag.xy)
    with atomic_file(path, "wb") as fh:
        w = Writer(fh, chunk_size=256 * 1024, compression=CompressionType.ZSTD, enable_data_crcs=True)
        w.start(profile="", library="sddt")
        sids, chans = {}, {}
        for tp in ROLLOUT_TOPICS:
            if not tp.required and not foxglove_topics:
                continue
            if tp.schema not in sids:
                sids[tp.schema] = w.register_schema(tp.schema, "jsonschema", schema_text(tp.schema))
            chans[tp.name] = w.register_channel(tp.name, "json", sids[tp.schema])
        meta = {"source_log": str(log.path), "source_sha256": sha256_file(log.path), "scenario": sc.name,
                "start_frame": str(sc.start), "steps": str(sc.steps), "style": sc.style, "planner": planner,
                "ego_length": repr(ego_size[0]), "ego_width": repr(ego_size[1]), "toolchain_version": __version__,
                "metrics": json.dumps(_clean(metrics or {}), sort_keys=True, allow_nan=False)}
        meta.update({k: str(v) for k, v in (info or {}).items()})
        w.add_metadata(ROLLOUT_METADATA, meta)

        def put(topic, t, msg):
            if topic in chans:
                w.add_message(chans[topic], log_time=t, publish_time=t,
                              data=json.dumps(msg, separators=(",", ":"), allow_nan=False).encode())

        for k in range(sc.steps + 1):
            t = int(log.t_ns[sc.start + k])
            e = rollout.ego[k]
            ego = {"timestamp_ns": t, "frame_id": "map",
                   "pose": {"x": _f(e[0]), "y": _f(e[1]), "heading": _f(_wrap(e[2]), 5)},
                   "velocity": {"longitudinal": _f(e[3]), "lateral": _f(e[4])},
                   "acceleration": {"longitudinal": _f(e[5]), "lateral": _f(e[6])},
                   "yaw_rate": _f(e[7], 5), "steering_angle": 0.0}
            objs = []
            for a in np.nonzero(ag.present[:, k])[0][:100]:
                objs.append({"track_id": int(sc.tracks[a].track_id), "class": OBJECT_CLASSES[int(ag.cls[a])],
                             "pose": {"x": _f(ag.xy[a, k, 0]), "y": _f(ag.xy[a, k, 1]), "heading": _f(_wrap(ag.heading[a, k]), 5)},
                             "velocity": {"x": _f(np.clip(vel[a, k, 0], -80, 80)), "y": _f(np.clip(vel[a, k, 1], -80, 80))},
                             "size": {"length": _f(ag.length[a], 3), "width": _f(ag.width[a], 3)}, "confidence": 1.0})
            put("/ego/state", t, ego)
            put("/perception/objects", t, {"timestamp_ns": t, "frame_id": "map", "objects": objs})
            put("/tf", t, foxglove.frame_transform(t, ego["pose"]["x"], ego["pose"]["y"], ego["pose"]["heading"]))
            put("/viz/scene", t, foxglove.scene_update(t, ego, ego_size, objs))
            if k < len(rollout.plans):
                p = rollout.plans[k]
                poses = [[_f(x), _f(y), _f(_wrap(h), 5)] for x, y, h in p]
                put("/sim/plan", t, {"timestamp_ns": t, "frame_id": "map", "planner": planner, "dt": DT, "poses": poses})
                put("/viz/plan", t, {"deletions": [], "entities": [foxglove._entity(
                    t, "plan", lines=[foxglove.line_strip(p[:, :2], (1.0, 0.2, 0.6, 1.0), 0.35)], lifetime_ns=200_000_000,
                    metadata={"planner": planner})]})
        w.finish()
    return path


def _clean(d: dict) -> dict:
    """Plain JSON values; NaN / infinity (an undefined metric) become null."""
    out = {}
    for k, v in d.items():
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not np.isfinite(v):
            v = None
        if isinstance(v, (str, int, float, bool)) or v is None:
            out[k] = v
    return out
