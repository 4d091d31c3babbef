"""`sddt viz`: one drive log, the teacher and/or the deployable (and the student), into a rerun
recording and BEV renders.

OUT/planner.rrd    the recording (see toolchain.viz.recording for its entities and timelines)
OUT/styles.png     the focus frame planned in the three styles by the first model (Fig. 5)
OUT/models.png     the focus frame, teacher vs student vs deployable, same style and noise (2+ models)
OUT/viz.json       what was written (file names relative to OUT) and the numbers shown
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from toolchain.atomic import write_json
from toolchain.dataset.features import FeatureConfig, SampleExtractor
from toolchain.errors import InputError
from toolchain.logformat.reader import read_log
from toolchain.logformat.topics import STYLES
from toolchain.planning.plan_log import plannable_frames
from toolchain.viz.bev import write_png
from toolchain.viz.figures import models_figure, styles_figure
from toolchain.viz.recording import record_planning
from toolchain.viz.scene import scene_from_log


def viz(log_path: Path, out: Path, planners: dict, features: dict, style: str = "normal", every: int = 10,
        focus: int | None = None, seed: int = 0, quiet: bool = False, info: str = "") -> dict:
    """`planners`: {name: Planner}, the reference (teacher) first; they must share the features."""
    if style not in STYLES:
        raise InputError(None, f"unknown style {style!r} (choose from {', '.join(STYLES)})")
    if not planners:
        raise InputError(None, "give at least one of --model, --artifact")
    log = read_log(log_path)
    try:
        fcfg = FeatureConfig(**features)
    except TypeError as e:
        raise InputError(None, f"the model's feature configuration is invalid ({e})") from None
    frames = plannable_frames(log, fcfg)
    if not frames:
        raise InputError(log_path, f"no frame has the {fcfg.history / 10:g} s of history a plan needs")
    calls = frames[::every]
    if focus is None:   # the call where the logged ego drives fastest: styles differ most on an open road
        focus = max(calls, key=lambda f: (float(log.ego[f, 3]), -f))
    elif focus not in frames:
        raise InputError(log_path, f"frame {focus} cannot be planned (plannable: {frames[0]} .. {frames[-1]})")
    if focus not in calls:
        calls = sorted(set(calls) | {focus})
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rec = record_planning(out / "planner.rrd", log, fcfg, planners, style, calls, focus, seed=seed, quiet=quiet, info=info)
    ex = SampleExtractor(log, fcfg, 0)
    scene = scene_from_log(log, focus, future=fcfg.future)
    first = next(iter(planners.values()))
    dev = next(iter(first.model.parameters())).device
    batch = {k: torch.from_numpy(np.asarray(v)[None]).to(dev) for k, v in ex.sample(focus).items()}
    t = (int(log.t_ns[focus]) - int(log.t_ns[0])) / 1e9
    where = f"{Path(log_path).name}, t = {t:.1f} s"
    r, style_stats = styles_figure(first, batch, scene, seed=seed + focus,
                                   title=f"{next(iter(planners))}: three styles, {where} (cf. Fig. 5)")
    write_png(out / "styles.png", r.image)
    files = {"rrd": "planner.rrd", "styles_png": "styles.png"}
    model_stats = None
    if len(planners) > 1:
        r2, model_stats = models_figure(planners, batch, scene, STYLES.index(style), seed=seed + focus,
                                        title=f"{' vs '.join(planners)}: {style}, {where}")
        write_png(out / "models.png", r2.image)
        files["models_png"] = "models.png"
    rec["rrd"] = "planner.rrd"
    summary = {"kind": "sdd-viz", "log": str(log_path), "style": style, "focus_frame": int(focus), "files": files,
               "recording": rec, "styles": style_stats, "models": model_stats}
    write_json(out / "viz.json", summary)
    return summary
