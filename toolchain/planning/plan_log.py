"""`sddt plan`: plan frame by frame over a drive log and write the plans into an MCAP file.

Every frame with 2 s of history is a planning call (the ego state, tracks, map and lights of that
frame, as the dataset cuts them); plans are stored in the map frame with the candidates and the
guidance trace, plus Foxglove well-known messages so the file opens in Foxglove alone: a
SceneUpdate of the selected plan and the candidates (/viz/plan), of the ego and tracked objects the
plan was made among (/viz/scene), of the map (/viz/map, once) and the ego frame on /tf.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch
from mcap.writer import CompressionType, Writer

from toolchain import __version__
from toolchain.atomic import current_umask, sha256_file
from toolchain.dataset.features import FeatureConfig, SampleExtractor, from_ego
from toolchain.errors import InputError
from toolchain.logformat import foxglove
from toolchain.logformat.reader import read_log
from toolchain.logformat.topics import PLAN_METADATA, PLAN_TOPICS, STYLES, schema_text
from toolchain.planning.planner import Planner
from toolchain.planning.safety import FALLBACK_KINDS
from toolchain.progress import Progress


def _to_cpu(out):
    for f in ("plan", "candidates", "valid", "choice", "fallback", "raw", "fallback_kind"):
        setattr(out, f, getattr(out, f).cpu())
    out.cost = {k: v.cpu() for k, v in out.cost.items()}
    out.guidance_log = [{k: (v.cpu() if torch.is_tensor(v) else v) for k, v in s.items()} for s in out.guidance_log]
    return out


def _collate(samples: list[dict]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0]}


def plannable_frames(log, fcfg: FeatureConfig) -> list[int]:
    """Frames with the history a plan needs: tracks and lights present, no gap in the last H frames."""
    return [f for f in range(fcfg.history, log.num_frames) if log.objects_present[f] and log.lights_present[f]
            and not log.frame_gap_before[f - fcfg.history + 1:f + 1].any()]


def plan_log(planner: Planner, features: dict, log_path: str | Path, out_path: str | Path, style: str,
             batch_frames: int = 8, seed: int = 0, every: int = 1, quiet: bool = False, model_info: dict | None = None) -> dict:
    if style not in STYLES:
        raise InputError(None, f"unknown style {style!r} (choose from {', '.join(STYLES)})")
    log = read_log(log_path)
    try:
        fcfg = FeatureConfig(**features)
    except TypeError as e:
        raise InputError(None, f"the model's feature configuration is invalid ({e})") from None
    ex = SampleExtractor(log, fcfg, 0)
    frames = [f for f in plannable_frames(log, fcfg) if (f - fcfg.history) % every == 0]
    if not frames:
        raise InputError(log_path, f"no frame has the {fcfg.history / 10:g} s of history a plan needs")
    out_path = Path(out_path)
    if out_path.resolve() == Path(log_path).resolve():
        raise InputError(out_path, "the output would overwrite the input log")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_path.name}.", suffix=".partial", dir=out_path.parent)
    os.chmod(tmp, 0o666 & ~current_umask())
    spec = planner.cfg.sampler
    style_idx = STYLES.index(style)
    device = next(iter(planner.model.parameters())).device
    n_fallback = 0
    speeds = []
    try:
        with os.fdopen(fd, "wb") as f:
            w = Writer(f, chunk_size=256 * 1024, compression=CompressionType.ZSTD, enable_data_crcs=True)
            w.start(profile="", library="sddt")
            sids = {}
            chans = {}
            for tp in PLAN_TOPICS:
                if tp.schema not in sids:
                    sids[tp.schema] = w.register_schema(tp.schema, "jsonschema", schema_text(tp.schema))
                chans[tp.name] = w.register_channel(tp.name, "json", sids[tp.schema])
            w.add_metadata(PLAN_METADATA, {"source_log": str(log_path), "source_sha256": sha256_file(log_path),
                                           "style": style, "planner": json.dumps(planner.cfg.to_dict()),
                                           "toolchain_version": __version__, **{k: str(v) for k, v in (model_info or {}).items()}})

            def put(topic, t, msg):
                w.add_message(chans[topic], log_time=t, publish_time=t, data=json.dumps(msg, separators=(",", ":"), allow_nan=False).encode())

            t_first = int(log.t_ns[frames[0]])
            put("/viz/map", t_first, foxglove.map_scene_from_data(t_first, log.map))
            with Progress(len(frames), "plan", unit="frame", quiet=quiet) as bar:
                for start in range(0, len(frames), batch_frames):
                    chunk = frames[start:start + batch_frames]
                    batch = {k: v.to(device) for k, v in _collate([ex.sample(fr) for fr in chunk]).items()}
                    st = torch.full((len(chunk),), style_idx, dtype=torch.long, device=device)
                    out = planner.plan(batch, style=st, seed=seed + start)
                    out = _to_cpu(out)
                    for j, fr in enumerate(chunk):
                        t = int(log.t_ns[fr])
                        origin, heading = log.ego[fr, :2], float(log.ego[fr, 2])
                        plan = out.plan[j].numpy().astype(np.float64)
                        pw = from_ego(plan[:, :2], origin, heading)
                        hw = np.arctan2(np.sin(plan[:, 2] + heading), np.cos(plan[:, 2] + heading))
                        poses = np.round(np.column_stack([pw, hw]), 4).tolist()
                        fb = bool(out.fallback[j])
                        n_fallback += fb
                        speeds.append(float(np.linalg.norm(np.diff(np.vstack([[0, 0], plan[:, :2]]), axis=0), axis=1).mean() / 0.1))
                        put("/tf", t, foxglove.frame_transform(t, float(origin[0]), float(origin[1]), heading))
                        put("/viz/scene", t, foxglove.scene_update_from_log(t, log, fr))
                        kind = FALLBACK_KINDS[int(out.fallback_kind[j])] if out.fallback_kind is not None else ("route" if fb else "none")
                        put("/plan/selected", t, {"timestamp_ns": t, "frame_id": "map", "style": style, "sampler": spec.kind,
                                                  "steps": len(planner.make_sampler().timesteps), "fallback": fb,
                                                  "fallback_kind": kind, "dt": 0.1, "poses": poses})
                        cands = []
                        K = planner.cfg.num_candidates
                        for k in range(K):
                            cw = from_ego(out.candidates[j, k, :, :2].numpy().astype(np.float64), origin, heading)
                            ok = bool(out.valid[j, k])
                            cost = float(out.cost["total"][j, k]) if ok and np.isfinite(float(out.cost["total"][j, k])) else None
                            cands.append({"valid": ok, "cost": None if cost is None else round(cost, 5), "points": np.round(cw, 3).tolist()})
                        c = int(out.choice[j])
                        put("/plan/candidates", t, {"timestamp_ns": t, "frame_id": "map", "chosen": c % K if c >= 0 else -1,
                                                    "profile": c // K if c >= 0 else -1, "candidates": cands})
                        steps = [{"t": int(s["t"]), "lambda": round(float(s["lambda"]), 5),
                                  **{k: round(float(s[k][j]), 6) for k in ("w_collision", "w_speed", "E_collision", "E_speed")
                                     if k in s}}          # guidance off measures nothing: t and lambda only
                                 for s in out.guidance_log]
                        put("/plan/guidance", t, {"timestamp_ns": t, "mode": planner.cfg.guidance.mode, "steps": steps})
                        lines = [foxglove.line_strip(pw, (1.0, 0.2, 0.6, 1.0), 0.35)]
                        lines += [foxglove.line_strip(c["points"], (0.3, 0.9, 1.0, 0.35 if c["valid"] else 0.12), 0.08) for c in cands]
                        put("/viz/plan", t, {"deletions": [], "entities": [foxglove._entity(t, "plan", lines=lines, lifetime_ns=200_000_000,
                                                                                           metadata={"style": style, "fallback": fb})]})
                    bar.update(len(chunk))
            w.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out_path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return {"log": str(log_path), "out": str(out_path), "frames": len(frames), "style": style, "sampler": spec.kind,
            "fallbacks": n_fallback, "mean_planned_speed": round(float(np.mean(speeds)), 3)}
