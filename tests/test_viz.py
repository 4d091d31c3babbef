"""Visualisation: BEV renders (pixels where the plans are), rerun recordings read back with rerun's
own reader, and Foxglove messages checked against Foxglove's official schema definitions."""

from __future__ import annotations

import collections
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from toolchain.viz.bev import Layer, render_bev, write_png
from toolchain.viz.scene import BevScene, scene_from_log, scene_from_sample

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
import foxglove_official  # noqa: E402


def sddt(*args, check=True):
    exe = Path(sys.executable).parent / "sddt"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "toolchain.cli"]
    r = subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, timeout=600)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def read_rrd(path: Path):
    """(rows per entity path, timelines per entity path, number of blueprints) via rerun's reader."""
    import rerun.chunk as ch

    reader = ch.RrdReader(path)
    rows, timelines = collections.Counter(), collections.defaultdict(set)
    for c in reader.stream():
        rows[c.entity_path] += c.num_rows
        timelines[c.entity_path] |= set(c.timeline_names)
    return rows, timelines, len(reader.blueprints())


def _scene():
    x = np.linspace(-20, 80, 30)
    lanes = [np.column_stack([x, np.full_like(x, y)]) for y in (-1.75, 1.75, 5.25)]
    return BevScene(centerlines=[np.column_stack([x, np.zeros_like(x)])], boundaries=lanes,
                    agents=np.array([[25.0, 3.5, 0.0, 4.5, 1.9]]), agents_cls=np.array([0]), ego_hist=np.column_stack([np.linspace(-15, 0, 10), np.zeros(10)]))


def test_bev_draws_every_plan_where_it_is_in_its_colour(tmp_path):
    t = np.linspace(0.1, 5.0, 50)[:, None]
    plans = {"a": np.hstack([12 * t, -6 + 0 * t]), "b": np.hstack([9 * t, 6 + 0.3 * t])}
    colors = {"a": (50, 50, 240), "b": (230, 220, 40)}
    layers = [Layer(n, colors[n], plan=p, candidates=np.stack([p + [0, d] for d in (-1.5, 1.5)])) for n, p in plans.items()]
    r = render_bev(_scene(), layers, title="test")
    assert r.image.shape == (800, 800, 3) and r.image.dtype == np.uint8
    for n, p in plans.items():
        px = r.canvas.px(p[5:-5])                        # the plan's own points, away from the ego and the end dot
        inside = (px[:, 0] >= 0) & (px[:, 0] < 800) & (px[:, 1] >= 0) & (px[:, 1] < 800)
        assert inside.all()
        hits = np.all(r.image[px[:, 1], px[:, 0]] == colors[n], axis=1)
        assert hits.mean() > 0.95, (n, hits.mean())
    bare = render_bev(_scene(), [], canvas=r.canvas).image
    for c in colors.values():                              # without the layers no pixel has a plan colour
        assert not np.all(bare == c, axis=2).any()
    path = write_png(tmp_path / "bev.png", r.image)
    back = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert back.shape == (800, 800, 3) and np.array_equal(back, r.image)      # PNG is lossless
    assert not list(tmp_path.glob(".*partial"))


def test_scenes_from_a_log_and_from_its_sample_agree(one_log, dataset_dir):
    from toolchain.dataset.features import FeatureConfig, SampleExtractor
    from toolchain.logformat.reader import read_log

    log = read_log(one_log)
    f = 60
    sc = scene_from_log(log, f)
    assert len(sc.agents) == log.objects_at(f).stop - log.objects_at(f).start and sc.centerlines
    assert np.allclose(sc.ego_hist[-1], 0, atol=1e-9) and np.allclose(sc.expert[0], 0, atol=1e-9)   # ego frame at t0
    s = SampleExtractor(log, FeatureConfig(), 0).sample(f)
    ss = scene_from_sample(s)
    assert len(ss.agents) == int(s["agents_valid"].sum()) and np.allclose(ss.expert[1:], s["ego_future"][:, :2])
    # every valid agent of the sample is one of the log's objects at the same place
    for a in ss.agents:
        assert np.min(np.hypot(*(sc.agents[:, :2] - a[:2]).T)) < 1e-3


@pytest.mark.integration
def test_viz_writes_a_recording_rerun_reads_and_renders(smoke_run, one_log, tmp_path):
    out_dir, _, _ = smoke_run
    out = tmp_path / "viz"
    s = json.loads(sddt("viz", "--log", one_log, "--model", out_dir / "model", "--out", out, "--every", "40", "--steps", "3",
                        "--candidates", "4", "--style", "aggressive", "--json", "--quiet").stdout)
    rec = s["recording"]
    calls = len(rec["planning_frames"])
    assert rec["calls"] == calls and calls >= 3 and rec["focus"] in rec["planning_frames"]
    rerun_cli = Path(sys.executable).parent / "rerun"
    if rerun_cli.exists():                                            # the viewer's own loader accepts the file
        v = subprocess.run([str(rerun_cli), "rrd", "verify", str(out / "planner.rrd")], capture_output=True, text=True, timeout=120)
        assert v.returncode == 0, v.stderr
    rows, timelines, blueprints = read_rrd(out / "planner.rrd")
    assert blueprints == 1                                            # the default blueprint travels with it
    for e in ("world/map/boundaries", "world/map/centerlines", "world/expert", "info"):
        assert rows[f"/{e}"] == 1
    assert rows["/world/ego"] == rows["/world/agents"] == rec["frames"] + 1     # every frame + the diffusion-step snapshot
    assert rows["/world/teacher/plan"] == rows["/world/teacher/candidates"] == calls
    assert rows["/world/teacher/denoising"] == rows["/guidance/teacher/w_collision"] == rows["/guidance/teacher/w_speed"] == 3
    assert timelines["/world/teacher/denoising"] == {"diffusion_step"} and timelines["/world/teacher/plan"] == {"sim_time"}
    for stage in ("input", "encoder", "denoise", "selection"):
        assert rows[f"/latency/teacher/{stage}"] == calls
    # the three styles drawn, each in its colour
    img = cv2.imread(str(out / "styles.png"))
    assert img.shape == (800, 800, 3)
    from toolchain.viz.bev import STYLE_COLORS
    for c in STYLE_COLORS.values():
        assert np.all(img == c, axis=2).sum() > 50
    assert set(s["styles"]) == {"aggressive", "normal", "conservative"} and not (out / "models.png").exists()
    # bad input: one line, exit 2, nothing written
    for args, msg in ((("--style", "sporty"), "unknown style"), (("--frame", "3"), "cannot be planned")):
        bad = sddt("viz", "--log", one_log, "--model", out_dir / "model", "--out", tmp_path / "bad", *args, check=False)
        assert bad.returncode == 2 and msg in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    bad = sddt("viz", "--log", one_log, "--out", tmp_path / "bad", check=False)
    assert bad.returncode == 2 and "at least one" in bad.stderr
    bad = sddt("viz", "--log", tmp_path / "none.mcap", "--model", out_dir / "model", "--out", tmp_path / "bad", check=False)
    assert bad.returncode == 2 and "none.mcap" in bad.stderr
    assert not (tmp_path / "bad").exists()


def test_our_foxglove_schemas_name_the_official_fields():
    from toolchain.logformat.topics import schema_text

    for name in ("foxglove.SceneUpdate", "foxglove.FrameTransform", "foxglove.PoseInFrame"):
        errs = foxglove_official.schema_matches(json.loads(schema_text(name)), foxglove_official.descriptor(name))
        assert not errs, errs


def test_official_check_catches_broken_messages():
    d = foxglove_official.descriptor("foxglove.SceneUpdate")
    good = {"deletions": [], "entities": [{"timestamp": {"sec": 1, "nsec": 5}, "frame_id": "map", "id": "x",
                                           "lines": [{"type": 0, "thickness": 0.1, "points": [{"x": 1.0, "y": 2, "z": 0}]}]}]}
    assert foxglove_official.check(good, d) == []
    for broken in ({"entities": [{"timestamp": "2020-01-01T00:00:00Z"}]}, {"entities": [{"lines": [{"type": 7}]}]},
                   {"entities": [{"frame_locked": 1}]}, {"entities": [{"colour": {}}]}, {"entities": {"id": "x"}}):
        assert foxglove_official.check(broken, d), broken


@pytest.mark.integration
def test_plan_files_open_in_foxglove(smoke_run, one_log, tmp_path):
    """Every Foxglove channel of a plan file carries official-schema messages, and the scene is there."""
    from mcap.reader import make_reader

    out_dir, _, _ = smoke_run
    plans = tmp_path / "plans.mcap"
    s = json.loads(sddt("plan", "--model", out_dir / "model", "--log", one_log, "--style", "normal", "--out", plans,
                        "--steps", "3", "--candidates", "4", "--every", "50", "--json", "--quiet").stdout)
    seen = collections.Counter()
    with open(plans, "rb") as f:
        for sch, ch, msg in make_reader(f).iter_messages():
            if sch.name.startswith("foxglove."):
                obj = json.loads(msg.data)
                errs = foxglove_official.check(obj, foxglove_official.descriptor(sch.name))
                assert not errs, (ch.topic, errs[:3])
                seen[ch.topic] += 1
                if ch.topic == "/viz/scene":
                    assert any(e["id"] == "ego" for e in obj["entities"])
                if ch.topic == "/viz/map":
                    assert any(e["id"].startswith("lane/") for e in obj["entities"])
    assert seen["/viz/plan"] == seen["/viz/scene"] == seen["/tf"] == s["frames"] and seen["/viz/map"] == 1


@pytest.mark.integration
def test_closed_loop_rollouts_to_rrd_and_png(smoke_run, dataset_dir, tmp_path):
    out_dir, _, _ = smoke_run
    r = json.loads(sddt("evaluate", "--model", out_dir / "model", "--data", dataset_dir, "--planners", "sdd,idm", "--duration", "2",
                        "--steps", "3", "--candidates", "2", "--per-log", "1", "--rrd", tmp_path / "cl.rrd", "--render", tmp_path / "png",
                        "--json", "--quiet").stdout)
    n = r["scenarios"]
    rows, timelines, _ = read_rrd(tmp_path / "cl.rrd")
    egos = [e for e in rows if e.endswith("/ego")]
    assert len(egos) == 2 * n and all(rows[e] == 21 for e in egos)          # 2 s at 10 Hz + the start
    plans = [e for e in rows if e.startswith("/rollout/teacher") and e.endswith("/plan")]
    assert len(plans) == n and all(rows[e] == 20 for e in plans)
    pngs = sorted((tmp_path / "png").glob("*.png"))
    assert len(pngs) == n == len(r["renders"])
    assert cv2.imread(str(pngs[0])).shape == (800, 800, 3)
    bad = sddt("evaluate", "--model", out_dir / "model", "--data", dataset_dir, "--mode", "open", "--rrd", tmp_path / "x.rrd", check=False)
    assert bad.returncode == 2 and "--mode closed" in bad.stderr
