"""Rerun recordings (.rrd, written to a file; no viewer needed to make one).

`sddt viz` layout (map frame, metres, z up):

    world/map/{boundaries,centerlines,drivable_area,crosswalks}   static
    world/expert                                                  static, the logged ego path
    world/ego, world/agents            Boxes3D        sim_time (every log frame of the window)
    world/<model>/plan                 LineStrips3D   sim_time (every planning call)
    world/<model>/candidates           LineStrips3D   sim_time (the K candidates, dim = infeasible)
    world/<model>/denoising            LineStrips3D   diffusion_step (the focus call: x0 estimate per step)
    guidance/<model>/{w_collision,w_speed}            diffusion_step (the focus call; the paper's Fig. 4)
    guidance/<model>/{mean_w_collision,mean_w_speed}  sim_time (mean over a call's steps)
    latency/<model>/<stage>            Scalars (ms)   sim_time (wall time of each Table VI stage, this host)
    fidelity/<model>/ade_to_teacher    Scalars (m)    sim_time
    info                               TextDocument   static

Two timelines: `sim_time` (seconds from the log's first frame) plays the scene; `diffusion_step`
(0 .. S-1 over the sampler's steps) shows the focus call's denoising, with a snapshot of the scene
at step 0 so the 3-D views are not empty there. The default blueprint puts one 3-D view per model
side by side (teacher, then the others) above the guidance and latency plots.

Closed-loop rollouts (`sddt evaluate --rrd`) use `rollout/<planner>/<scenario>/...` on sim_time.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch

from toolchain.atomic import current_umask
from toolchain.dataset.features import from_ego
from toolchain.evaluation.record import safe_name
from toolchain.latency.host import stage_timer
from toolchain.logformat.topics import OBJECT_CLASSES, STYLES
from toolchain.planning.planner import STAGES
from toolchain.progress import Progress
from toolchain.viz.bev import AGENT_COLORS, EGO, EXPERT, rgb
from toolchain.viz.figures import color_for

EGO_RGB, EXPERT_RGB = rgb(EGO), rgb(EXPERT)
CLASS_RGB = {c: rgb(AGENT_COLORS[i]) for i, c in enumerate(OBJECT_CLASSES)}     # the BEV renders' colours


def model_rgb(name: str, i: int = 0) -> tuple[int, int, int]:
    return rgb(color_for(name, i))


Z_BOX = 0.8


@contextlib.contextmanager
def rrd_file(path: str | Path, app: str, recording_id: str, blueprint=None):
    """A RecordingStream saving to a temporary file beside `path`, renamed into place on success
    (removed on failure): a half-written recording never takes the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    os.close(fd)
    rec = rr.RecordingStream(app, recording_id=recording_id, send_properties=False)
    rec.set_log_time_enabled(False)
    try:
        rec.save(tmp, default_blueprint=blueprint)
        yield rec
        rec.flush()
        rec.disconnect()
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(Exception):
            rec.disconnect()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _xyz(p2: np.ndarray, z: float = 0.0) -> np.ndarray:
    p2 = np.asarray(p2, np.float64)[..., :2]
    return np.concatenate([p2, np.full(p2.shape[:-1] + (1,), z)], -1)


def log_map(rec, m, base: str = "world/map", expert: np.ndarray | None = None) -> None:
    lanes = list(m.lanes.values())
    rec.log(f"{base}/boundaries", rr.LineStrips3D([_xyz(b) for ln in lanes for b in (ln.left_boundary, ln.right_boundary)],
                                                    colors=(200, 200, 200), radii=0.06), static=True)
    rec.log(f"{base}/centerlines", rr.LineStrips3D([_xyz(ln.centerline) for ln in lanes], colors=(160, 150, 70), radii=0.03),
            static=True)
    if m.drivable_area:
        rec.log(f"{base}/drivable_area", rr.LineStrips3D([_xyz(np.vstack([p, p[:1]]), -0.01) for p in m.drivable_area],
                                                           colors=(110, 110, 110), radii=0.04), static=True)
    if m.crosswalks:
        rec.log(f"{base}/crosswalks", rr.LineStrips3D([_xyz(np.vstack([p, p[:1]])) for p in m.crosswalks],
                                                        colors=(240, 240, 240), radii=0.1), static=True)
    if expert is not None and len(expert) >= 2:
        rec.log("world/expert", rr.LineStrips3D([_xyz(expert, 0.02)], colors=EXPERT_RGB, radii=0.05), static=True)


def boxes(xyh: np.ndarray, lw: np.ndarray, colors, labels=None) -> rr.Boxes3D:
    xyh = np.atleast_2d(np.asarray(xyh, np.float64))
    lw = np.atleast_2d(np.asarray(lw, np.float64))
    return rr.Boxes3D(centers=_xyz(xyh[:, :2], Z_BOX), half_sizes=np.column_stack([lw / 2, np.full(len(lw), Z_BOX)]),
                      rotation_axis_angles=[rr.RotationAxisAngle(axis=(0, 0, 1), radians=float(h)) for h in xyh[:, 2]],
                      colors=colors, labels=labels, fill_mode="solid" if len(xyh) else None)


def log_frame(rec, log, fr: int) -> None:
    e = log.ego[fr]
    rec.log("world/ego", boxes(e[None, :3], np.array([log.ego_size]), EGO_RGB, ["ego"]))
    sl = log.objects_at(fr)
    st = log.obj_state[sl]
    cls = [OBJECT_CLASSES[int(k)] for k in log.obj_class[sl]]
    rec.log("world/agents", boxes(st[:, :3], st[:, 5:7], [CLASS_RGB[c] for c in cls], cls))


def _dim(rgb, f):
    return tuple(int(c * f) for c in rgb)


def blueprint(models: list[str]) -> rrb.Blueprint:
    scene = ["+ world/map/**", "+ world/expert/**", "+ world/ego/**", "+ world/agents/**"]
    views = [rrb.Spatial3DView(name=m, origin="world", contents=scene + [f"+ world/{m}/**"]) for m in models]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*views),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="guidance weights (diffusion_step: per step, Fig. 4; sim_time: per-call mean)", origin="guidance"),
                rrb.TimeSeriesView(name="per-stage latency, ms (this host, wall)", origin="latency"),
                rrb.TimeSeriesView(name="ADE to the teacher, m", origin="fidelity"),
            ),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim_time", state="expanded"),
        collapse_panels=False,
    )


def record_planning(path: str | Path, log, features, planners: dict, style: str, frames: list[int], focus: int,
                    seed: int = 0, quiet: bool = False, info: str = "") -> dict:
    """Plan `frames` of `log` with every planner ({name: Planner}, the teacher first) in `style`
    and write the recording. The same noise seed per frame for every model (seed + frame)."""
    from toolchain.dataset.features import SampleExtractor

    ex = SampleExtractor(log, features, 0)
    names = list(planners)
    F = features.future
    t0 = int(log.t_ns[0])
    sim = lambda fr: (int(log.t_ns[fr]) - t0) / 1e9   # noqa: E731
    style_t = torch.tensor([STYLES.index(style)])
    lat = {n: {s: [] for s in STAGES} for n in names}
    ade = {n: [] for n in names[1:]}
    counts = {"frames": 0, "calls": 0, "denoising_steps": 0}
    rid = f"sddt-viz-{Path(log.path).stem}-{style}-{seed}"
    with rrd_file(path, "sddt", rid, blueprint(names)) as rec:
        log_map(rec, log.map, expert=log.ego[:, :2])
        lo, hi = frames[0], min(log.num_frames - 1, frames[-1] + F)
        for fr in range(lo, hi + 1):
            rec.set_time("sim_time", duration=sim(fr))
            log_frame(rec, log, fr)
            counts["frames"] += 1
        with Progress(len(frames) * len(names), "viz plan", unit="call", quiet=quiet) as bar:
            for fr in frames:
                batch = {k: torch.from_numpy(np.asarray(v)[None]) for k, v in ex.sample(fr).items()}
                origin, heading = log.ego[fr, :2], float(log.ego[fr, 2])
                rec.set_time("sim_time", duration=sim(fr))
                plans = {}
                for mi, (n, planner) in enumerate(planners.items()):
                    dev = next(iter(planner.model.parameters())).device
                    b = {k: v.to(dev) for k, v in batch.items()}
                    secs: dict = {}
                    out = planner.plan(b, style=style_t.to(dev), seed=seed + fr, record_trace=fr == focus,
                                       stage=stage_timer(dev.type == "cuda", secs))
                    acc = {s: sum(v) * 1e3 for s, v in secs.items()}
                    color = model_rgb(n, mi)
                    plan = out.plan[0].detach().cpu().double().numpy()
                    K = out.raw.shape[1]                 # the sampled paths under their own profiles
                    cands = out.candidates[0, :K].detach().cpu().double().numpy()
                    valid = out.valid[0, :K].cpu().numpy()
                    pw = from_ego(plan[:, :2], origin, heading)
                    plans[n] = pw
                    rec.log(f"world/{n}/plan", rr.LineStrips3D([_xyz(np.vstack([origin, pw]), 0.15)], colors=color,
                                                               radii=0.18, labels=[n]))
                    rec.log(f"world/{n}/candidates", rr.LineStrips3D(
                        [_xyz(from_ego(c[:, :2], origin, heading), 0.1) for c in cands],
                        colors=[_dim(color, 0.7 if ok else 0.3) for ok in valid], radii=0.05))
                    for s in STAGES:
                        rec.log(f"latency/{n}/{s}", rr.Scalars([acc.get(s, 0.0)]))
                        lat[n][s].append(acc.get(s, 0.0))
                    gl = out.guidance_log
                    for key in ("w_collision", "w_speed"):
                        vals = [float(g[key][0]) for g in gl if key in g]     # none with guidance off
                        if vals:
                            rec.log(f"guidance/{n}/mean_{key}", rr.Scalars([float(np.mean(vals))]))
                    if n != names[0]:
                        d = float(np.linalg.norm(pw - plans[names[0]], axis=1).mean())
                        rec.log(f"fidelity/{n}/ade_to_teacher", rr.Scalars([d]))
                        ade[n].append(d)
                    if fr == focus:
                        _log_denoising(rec, log, fr, n, color, out, origin, heading, counts, snapshot=n == names[0])
                        rec.set_time("sim_time", duration=sim(fr))
                    counts["calls"] += 1
                    bar.update(1)
        summary = {n: {s: round(float(np.median(v)), 3) for s, v in lat[n].items()} for n in names}
        text = [f"# sddt viz: {Path(log.path).name}", "", info, "",
                f"Style **{style}**, planning calls at frames {frames[0]} .. {frames[-1]} (every "
                f"{frames[1] - frames[0] if len(frames) > 1 else 0}), focus call (diffusion_step timeline) at frame {focus}.", "",
                "| model | " + " | ".join(STAGES) + " | ADE to teacher (mean, m) |", "|---|" + "---|" * (len(STAGES) + 1)]
        for n in names:
            a = f"{np.mean(ade[n]):.3f}" if ade.get(n) else "-"
            text.append(f"| {n} | " + " | ".join(f"{summary[n][s]:.1f} ms" for s in STAGES) + f" | {a} |")
        text += ["", "Latency: wall time per Table VI stage of each call (batch of one scene, K candidates) on the machine "
                 "that wrote the recording; medians above."]
        rec.log("info", rr.TextDocument("\n".join(text), media_type=rr.MediaType.MARKDOWN), static=True)
    return {"rrd": str(path), "models": names, "frames": counts["frames"], "calls": counts["calls"],
            "planning_frames": list(map(int, frames)), "focus": int(focus), "denoising_steps": counts["denoising_steps"],
            "latency_ms_median": summary, "ade_to_teacher_m": {n: round(float(np.mean(v)), 4) for n, v in ade.items() if v}}


def _log_denoising(rec, log, fr, n, color, out, origin, heading, counts, snapshot: bool) -> None:
    rec.reset_time()
    for i, (x0, g) in enumerate(zip(out.trace, out.guidance_log)):
        rec.set_time("diffusion_step", sequence=i)
        if i == 0 and snapshot:     # the scene at the focus frame, so the views show it on this timeline
            log_frame(rec, log, fr)
        pts = x0[0].detach().cpu().double().numpy()
        rec.log(f"world/{n}/denoising", rr.LineStrips3D([_xyz(from_ego(p, origin, heading), 0.12) for p in pts],
                                                        colors=color, radii=0.07))
        for key in ("w_collision", "w_speed"):
            if key in g:                                # guidance off logs no weights
                rec.log(f"guidance/{n}/{key}", rr.Scalars([float(g[key][0])]))
        counts["denoising_steps"] += 1
    rec.reset_time()


def record_rollouts(path: str | Path, results: list[tuple[str, object]], recording_id: str = "sddt-closed-loop") -> dict:
    """Closed-loop rollouts ([(planner name, Rollout)]) into one recording: per planner and scenario
    the ego box and its plan at every step, the agents, and the map of the scenario's log."""
    rows = 0
    with rrd_file(path, "sddt", recording_id, None) as rec:
        order = list(dict.fromkeys(name for name, _ in results))
        for name, r in results:
            sc = r.scenario
            base = f"rollout/{safe_name(name)}/{safe_name(sc.name)}"
            rec.reset_time()
            log_map(rec, sc.log.map, f"{base}/map")
            ag = r.agents
            for k in range(len(r.ego)):
                rec.set_time("sim_time", duration=k * 0.1)
                e = r.ego[k]
                rec.log(f"{base}/ego", boxes(e[None, :3], np.array([sc.log.ego_size]), EGO_RGB))
                m = ag.present[:, k]
                if m.any():
                    xyh = np.column_stack([ag.xy[m, k], ag.heading[m, k]])
                    rec.log(f"{base}/agents", boxes(xyh, np.column_stack([ag.length[m], ag.width[m]]),
                                                    [CLASS_RGB[OBJECT_CLASSES[int(c)]] for c in ag.cls[m]]))
                else:
                    rec.log(f"{base}/agents", rr.Clear(recursive=False))
                if k < len(r.plans):
                    rec.log(f"{base}/plan", rr.LineStrips3D([_xyz(r.plans[k][:, :2], 0.15)], colors=model_rgb(name, order.index(name)),
                                                            radii=0.15))
                rows += 1
            rec.reset_time()
            rec.log(f"{base}/driven", rr.LineStrips3D([_xyz(r.ego[:, :2], 0.05)], colors=EGO_RGB, radii=0.08), static=True)
    return {"rrd": str(path), "rollouts": len(results), "steps": rows}
