"""The figures people sign artifacts off with: one scene planned in the three styles (the paper's
Fig. 5), the teacher, student and INT8 deployable on the same scene, and a closed-loop rollout.
Every figure plans with the same noise seed for each of its layers, so differences are the
models' (or the style's), not the sampler's."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from toolchain.dataset.features import to_ego
from toolchain.logformat.topics import STYLES
from toolchain.viz.bev import MODEL_COLORS, STYLE_COLORS, Layer, Render, render_bev
from toolchain.viz.scene import BevScene

MODEL_LABELS = {"teacher": "teacher FP32", "student": "student FP32", "deployable": "deployable INT8/FP16"}
PALETTE = [(230, 60, 230), (230, 220, 40), (0, 150, 255), (50, 50, 240), (40, 210, 250), (255, 255, 255)]   # BGR


def color_for(name: str, i: int):
    """The model's own colour, else by position (evaluation planners carry longer names)."""
    for key, c in MODEL_COLORS.items():
        if name == key or name.startswith(key + " "):
            return c
    return PALETTE[i % len(PALETTE)]


def plan_layer(planner, batch: dict, style: int, seed: int, label: str, color) -> tuple[Layer, object]:
    """One planning call (batch of one scene) -> its layer (selected plan and K candidates) and the
    planner's output."""
    out = planner.plan(batch, style=torch.tensor([style], device=batch["ego_hist"].device), seed=seed)
    plan = out.plan[0].detach().cpu().numpy().astype(np.float64)
    K = out.raw.shape[1]                         # the sampled paths under their own speed profiles
    cand = out.candidates[0, :K].detach().cpu().numpy().astype(np.float64)
    valid = out.valid[0, :K].detach().cpu().numpy()
    return Layer(label, color, plan=plan, candidates=cand, valid=valid), out


def styles_figure(planner, batch: dict, scene: BevScene, seed: int = 0, title: str = "") -> tuple[Render, dict]:
    """The paper's Fig. 5: one scene, the three styles' selected plans (and candidates) overlaid."""
    layers, stats = [], {}
    for i, s in enumerate(STYLES):
        ly, out = plan_layer(planner, batch, i, seed, s, STYLE_COLORS[s])
        ly.thickness = max(2, 6 - 2 * i)          # wider first, so overlapping plans all show
        d = np.diff(np.vstack([[0, 0], ly.plan[:, :2]]), axis=0)
        stats[s] = {"mean_speed": round(float(np.linalg.norm(d, axis=1).mean() / 0.1), 3), "fallback": bool(out.fallback[0])}
        layers.append(ly)
    foot = "  ".join(f"{s}: {v['mean_speed']:.1f} m/s" for s, v in stats.items())
    return render_bev(scene, layers, title=title or "three driving styles, one scene (cf. the paper's Fig. 5)", footer=foot), stats


def models_figure(planners: dict, batch: dict, scene: BevScene, style: int, seed: int = 0, title: str = "") -> tuple[Render, dict]:
    """Teacher / student / deployable on the same scene, same style and noise: selected plans over
    each one's candidates; the stats give each plan's ADE / FDE to the first (the teacher)."""
    layers = []
    for i, (name, planner) in enumerate(planners.items()):
        ly, _ = plan_layer(planner, batch, style, seed, MODEL_LABELS.get(name, name), color_for(name, i))
        ly.thickness = max(2, 6 - 2 * i)
        layers.append(ly)
    ref = layers[0].plan[:, :2]
    stats = {}
    for name, ly in zip(planners, layers):
        d = np.linalg.norm(ly.plan[:, :2] - ref, axis=1)
        stats[name] = {"ade_to_first_m": round(float(d.mean()), 3), "fde_to_first_m": round(float(d[-1]), 3)}
    foot = "  ".join(f"{n}: ADE {v['ade_to_first_m']:.2f} m" for n, v in list(stats.items())[1:])
    return render_bev(scene, layers, title=title or f"same scene, style {STYLES[style]}, same noise", footer=foot), stats


def plans_figure(scene: BevScene, plans: dict, title: str = "", footer: str = "") -> Render:
    """Selected plans only ({name: (F, 2)}), e.g. the validation's worst fidelity cases."""
    layers = [Layer(MODEL_LABELS.get(n, n), color_for(n, i), plan=np.asarray(p, np.float64), thickness=max(2, 5 - 2 * i))
              for i, (n, p) in enumerate(plans.items())]
    return render_bev(scene, layers, title=title, footer=footer)


def rollout_figure(rollouts: dict, scene: BevScene, origin: np.ndarray, heading: float, title: str = "",
                   footer: str = "") -> Render:
    """Closed-loop rollouts of one scenario ({name: Rollout}) in the ego frame of its first frame:
    each planner's driven path with its ego outline every second, the logged path as dots, the
    agents at the start and their paths over the scenario as thin lines."""
    layers = []
    for i, (name, r) in enumerate(rollouts.items()):
        path = to_ego(r.ego[:, :2], origin, heading)
        h = np.arctan2(np.sin(r.ego[:, 2] - heading), np.cos(r.ego[:, 2] - heading))
        boxes = [(float(path[k, 0]), float(path[k, 1]), float(h[k])) for k in range(10, len(path), 10)]
        layers.append(Layer(MODEL_LABELS.get(name, name), color_for(name, i), plan=path, thickness=max(2, 4 - i), boxes=boxes))
    ag = next(iter(rollouts.values())).agents
    trails = [to_ego(ag.xy[a, ag.present[a]], origin, heading) for a in range(ag.xy.shape[0]) if ag.present[a].sum() >= 2]
    sc = dataclasses.replace(scene, trails=trails)
    return render_bev(sc, layers, title=title, footer=footer)


def rollout_png(path, rollouts: dict, title: str = "", footer: str = ""):
    """`rollout_figure` of one scenario's rollouts ({planner: Rollout}) written to `path`."""
    from toolchain.viz.bev import write_png
    from toolchain.viz.scene import scene_from_log

    sc = next(iter(rollouts.values())).scenario
    origin, heading = sc.log.ego[sc.start, :2], float(sc.log.ego[sc.start, 2])
    scene = scene_from_log(sc.log, sc.start, future=sc.steps)
    return write_png(path, rollout_figure(rollouts, scene, origin, heading, title=title or sc.name, footer=footer).image)
