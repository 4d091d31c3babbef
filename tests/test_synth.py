"""The simulator: deterministic for a seed, styles that really differ, kinematically feasible,
collision-free experts, realistic perception."""

import hashlib
import json

import numpy as np
import pytest

from toolchain.logformat.reader import read_log
from toolchain.logformat.topics import STYLES
from toolchain.synth.config import EGO_STYLES, SynthConfig, plan_logs
from toolchain.synth.generate import synth
from toolchain.synth.traffic import MAX_STEER, rects_overlap


def _digest(d):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.glob("*.mcap"))}


def test_determinism_and_worker_independence(tmp_path):
    cfg = SynthConfig(seed=99, minutes=0.6, log_seconds=12)
    synth(cfg, tmp_path / "a", workers=1, quiet=True)
    synth(cfg, tmp_path / "b", workers=2, quiet=True)
    synth(SynthConfig(seed=100, minutes=0.6, log_seconds=12), tmp_path / "c", workers=1, quiet=True)
    a, b, c = _digest(tmp_path / "a"), _digest(tmp_path / "b"), _digest(tmp_path / "c")
    assert a == b and len(a) == 3
    assert a != c


def test_plan_covers_styles_and_scenes():
    specs = plan_logs(SynthConfig(minutes=60))
    assert len(specs) == 120
    assert {s.style for s in specs} == set(STYLES)
    assert {s.kind for s in specs} == {"straight", "curve", "merge", "intersection"}
    # paired: every scene is driven in all three styles
    by_scene = {}
    for s in specs:
        by_scene.setdefault(s.scene_index, set()).add(s.style)
    assert all(v == set(STYLES) for v in by_scene.values())


def _headways(log):
    out = []
    for f in range(log.num_frames):
        v = log.ego[f, 3]
        sl = log.objects_at(f)
        if v < 3 or sl.stop == sl.start:
            continue
        st = log.obj_state[sl]
        x, y, h = log.ego[f, :3]
        c, s = np.cos(h), np.sin(h)
        dx, dy = st[:, 0] - x, st[:, 1] - y
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        m = (lx > 0) & (np.abs(ly) < 1.5) & (log.obj_class[sl] == 0) & (log.obj_conf[sl] >= 0.6)
        if m.any():
            g = (lx[m] - st[m, 5] / 2 - log.ego_size[0] / 2).min()
            if g < 60:
                out.append(g / v)
    return out


@pytest.fixture(scope="module")
def logs(synth_dir):
    return [read_log(p) for p in sorted(synth_dir.glob("*.mcap"))]


def test_styles_differ_in_speed_and_headway(logs):
    speed = {s: [] for s in STYLES}
    headway = {s: [] for s in STYLES}
    for log in logs:
        style = log.main_style
        speed[style].append(log.ego[:, 3].mean())
        headway[style] += _headways(log)
    v = [np.mean(speed[s]) for s in STYLES]
    h = [np.median(headway[s]) for s in STYLES]
    assert v[0] > v[1] > v[2], v           # aggressive > normal > conservative
    assert h[0] < h[1] < h[2], h           # and the reverse for time headway
    assert all(len(headway[s]) > 50 for s in STYLES)


def test_expert_never_collides(synth_manifest):
    assert synth_manifest["ego_collision_frames"] == 0
    assert synth_manifest["frames"] == 45 * 200


def test_ego_motion_is_kinematically_feasible(logs):
    wb = 2.9
    kmax = np.tan(MAX_STEER) / wb
    for log in logs:
        e = log.ego
        v = e[:, 3]
        assert np.all(v >= -1e-6) and np.all(v < 30)
        assert np.all(np.abs(e[:, 7]) <= v * kmax + 1e-3)       # yaw rate within the steering limit
        assert np.all(e[:, 5] <= 3.0) and np.all(e[:, 5] >= -9.01)  # accelerations within IDM's bounds
        # positions agree with the reported speeds (finite differences)
        step = np.linalg.norm(np.diff(e[:, :2], axis=0), axis=1) / 0.1
        assert np.allclose(step, 0.5 * (v[1:] + v[:-1]), atol=0.35)


def test_perception_is_realistic(logs):
    conf = np.concatenate([log.obj_conf for log in logs])
    assert 0.02 < np.mean(conf < 0.6) < 0.5           # some tracks below the planner's 0.6 cut
    classes = np.concatenate([log.obj_class for log in logs])
    assert set(np.unique(classes)) >= {0, 1}           # vehicles and pedestrians at least
    gaps = 0
    for log in logs:
        for tid in np.unique(log.obj_track):
            f = log.obj_frame[log.obj_track == tid]
            gaps += int(np.sum(np.diff(f) > 1))
    assert gaps > 10                                   # dropouts
    for log in logs:
        for f in range(0, log.num_frames, 25):
            sl = log.objects_at(f)
            d = np.hypot(log.obj_state[sl, 0] - log.ego[f, 0], log.obj_state[sl, 1] - log.ego[f, 1])
            assert np.all(d < 80.0 + 2.0)              # range-limited


def test_background_traffic_does_not_overlap_the_ego(logs):
    """Ground truth is not in the log, but perception boxes of confident tracks must not sit on the ego."""
    for log in logs:
        for f in range(0, log.num_frames, 5):
            sl = log.objects_at(f)
            ego = (log.ego[f, 0], log.ego[f, 1], log.ego[f, 2], log.ego_size[0] - 0.6, log.ego_size[1] - 0.4)
            for st, c in zip(log.obj_state[sl], log.obj_conf[sl]):
                if c > 0.6 and np.hypot(st[0] - ego[0], st[1] - ego[1]) < 6:
                    assert not rects_overlap(ego, (st[0], st[1], st[2], st[5] - 0.6, st[6] - 0.4)), (log.path, f)


def test_one_oriented_box_overlap_test():
    from toolchain import geometry
    from toolchain.synth import traffic

    assert traffic.boxes_overlap is geometry.boxes_overlap      # the simulator has no SAT of its own
    car = (0.0, 0.0, 0.0, 4.0, 2.0)
    assert rects_overlap(car, (3.9, 0.0, 0.0, 4.0, 2.0)) and not rects_overlap(car, (4.1, 0.0, 0.0, 4.0, 2.0))
    # rotated 45 degrees near the corner: the axis-aligned bounds overlap, the boxes do not
    assert not rects_overlap(car, (3.0, 2.0, np.pi / 4, 2.0, 1.0))
    assert rects_overlap(car, (2.2, 1.2, np.pi / 4, 2.0, 1.0))
    assert rects_overlap(car, (0.0, 0.0, np.pi / 2, 4.0, 2.0))   # a cross


def test_style_constants_documented():
    from toolchain.synth import config

    for style, p in EGO_STYLES.items():
        assert f"{p.speed_factor:.2f}" in config.__doc__
    assert EGO_STYLES["aggressive"].speed_factor == 1.1   # the paper's example (section IV-C4)


def test_manifest_lists_every_log(synth_dir, synth_manifest):
    files = sorted(p.name for p in synth_dir.glob("*.mcap"))
    assert sorted(r["file"] for r in synth_manifest["logs"]) == files
    assert json.loads(json.dumps(synth_manifest))["config"]["seed"] == 1234
