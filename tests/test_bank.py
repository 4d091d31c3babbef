"""The benchmark bank and the evaluation tiers on it: the bank's identity and its checks, the labels,
the one-shot and closed-loop tiers (determinism, common random numbers, paired intervals), the
2-process torchrun shard equal to one process, the metrics' speed-ups equal to the plain
computation, and the evaluation on maps it did not generate (lateral plans, gapped route lanes)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from toolchain.errors import InputError
from toolchain.evaluation.bank import BANK_PRESETS, KINDS, build_bank, load_bank
from toolchain.evaluation.baselines import ConstantVelocityPlanner, IDMPlanner, LogReplayPlanner, _route_path
from toolchain.evaluation.closed_loop import _track
from toolchain.evaluation.tiers import TierSettings, run_closed_loop_tier, run_one_shot, tier_report

SMOKE = replace(BANK_PRESETS["smoke"], seed=4321)


@pytest.fixture(scope="module")
def bank_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("bank") / "bank"
    build_bank(SMOKE, out, workers=2, quiet=True)
    return out


def _sddt(*args, env=None):
    return subprocess.run([sys.executable, "-m", "toolchain.cli", *map(str, args)], capture_output=True, text=True, timeout=900, env=env)


def test_the_bank_is_labelled_balanced_and_content_addressed(bank_dir):
    bank = load_bank(bank_dir)
    doc = bank.doc
    assert len(doc["logs"]) == SMOKE.logs and len(bank.one_shot) == SMOKE.logs * SMOKE.one_shot_per_log
    assert len(bank.closed_loop) == SMOKE.closed_loop
    for e in bank.one_shot + bank.closed_loop:
        assert e["kind"] == e["tags"][0] and set(e["tags"]) <= set(KINDS)
        assert e["tags"] == [k for k in KINDS if k in e["tags"]]           # priority order
    styles = [e["style"] for e in bank.one_shot]
    assert styles.count("aggressive") == styles.count("normal") == styles.count("conservative")
    # the same config and seed give the same bank (digest), another seed another
    again = build_bank(SMOKE, bank_dir.parent / "again", workers=1, quiet=True)
    assert again["digest"] == bank.digest
    other = build_bank(replace(SMOKE, seed=4322), bank_dir.parent / "other", workers=1, quiet=True)
    assert other["digest"] != bank.digest


def test_a_damaged_bank_is_refused_with_one_line(bank_dir, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(bank_dir, bad)
    doc = json.loads((bad / "bank.json").read_text())
    doc["one_shot"][0]["kind"] = "cyclist" if doc["one_shot"][0]["kind"] != "cyclist" else "queue"
    (bad / "bank.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="does not match its digest"):
        load_bank(bad)
    r = _sddt("evaluate", "--bank", bad, "--planners", "cv", "--quiet")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "bank.json" in r.stderr and "Traceback" not in r.stderr
    shutil.copy(bank_dir / "bank.json", bad / "bank.json")
    log = sorted((bad / "logs").glob("*.mcap"))[0]
    with open(log, "ab") as f:
        f.write(b"\0")
    with pytest.raises(InputError, match="SHA-256"):
        load_bank(bad)
    r = _sddt("data", "bench", "--preset", "smoke", "--seed", "20261214", "--out", tmp_path / "held")
    assert r.returncode == 2 and "held out" in r.stderr and not (tmp_path / "held").exists()


def test_one_shot_tier_is_deterministic_and_paired(bank_dir):
    bank = load_bank(bank_dir)
    from toolchain.dataset.features import FeatureConfig

    fcfg = FeatureConfig()
    planners = {"cv": ConstantVelocityPlanner(), "cv again": ConstantVelocityPlanner(), "replay": LogReplayPlanner()}
    a = run_one_shot(bank, planners, fcfg, TierSettings(chunk=5), quiet=True)
    b = run_one_shot(bank, planners, fcfg, TierSettings(chunk=5), quiet=True)
    assert a["cv"]["rows"] == b["cv"]["rows"]
    assert a["cv"]["plans"].shape == (len(bank.one_shot), fcfg.future, 2)
    rep = tier_report(a, "cv")
    assert rep["scenarios"] == len(bank.one_shot)
    same = rep["deltas"]["cv again"]["pdms"]
    assert same["mean"] == same["ci_low"] == same["ci_high"] == 0.0 and same["n"] == len(bank.one_shot)
    # the logged future never collides and ends where the expert went (ADE 0)
    replay = rep["planners"]["replay"]
    assert replay["collision_rate"]["mean"] == 0.0 and replay["ade"]["mean"] < 1e-3
    for k in ("mean", "ci_low", "ci_high", "half_width", "n"):
        assert k in rep["deltas"]["replay"]["pdms"]
    assert set(rep["deltas"]["replay"]["by_kind"]) == set(rep["composition"]["by_kind"])


class _Killed(Exception):
    pass


class _CountingCV(ConstantVelocityPlanner):
    """Constant velocity that counts its calls and dies (as a killed process would) at call `die_at`."""

    def __init__(self, die_at=None):
        self.calls, self.die_at = 0, die_at

    def plan(self, batch, style=None, seed: int = 0):
        self.calls += 1
        if self.calls == self.die_at:
            raise _Killed
        return super().plan(batch, style, seed)


@pytest.mark.parametrize("tier", ["one_shot", "closed_loop"])
def test_a_killed_tier_resumes_from_its_last_completed_chunk(bank_dir, tmp_path, monkeypatch, tier):
    """Every completed chunk's rows are stored as the chunk ends (`on_chunk`, `store_chunk`): a run
    killed in its third chunk leaves two, the next plans only the chunks after them and ends with
    the rows an uninterrupted run gets; a checkpoint of the prefix removes the chunk files it covers."""
    from toolchain.dataset.features import FeatureConfig
    from toolchain.evaluation.tiers import cache_path, known_rows, load_cached, prefix_result, store_cached, store_chunk

    monkeypatch.setenv("SDDT_CACHE", str(tmp_path / "cache"))
    bank = load_bank(bank_dir)
    fcfg = FeatureConfig()
    chunk = 2 if tier == "one_shot" else 1
    run = run_one_shot if tier == "one_shot" else run_closed_loop_tier
    settings = TierSettings(chunk=chunk)
    n = len(bank.one_shot if tier == "one_shot" else bank.closed_loop)
    per_chunk = 1 if tier == "one_shot" else bank.closed_loop[0]["steps"]     # a closed-loop window: a call per tick
    assert tier == "one_shot" or {e["steps"] for e in bank.closed_loop} == {per_chunk}
    whole = run(bank, {"cv": _CountingCV()}, fcfg, settings, quiet=True)["cv"]["rows"]
    key = f"test-{tier}"

    def on_chunk(name, got):
        if name == "cv":
            store_chunk(key, got)

    with pytest.raises(_Killed):
        run(bank, {"cv": _CountingCV(die_at=2 * per_chunk + 1)}, fcfg, settings, quiet=True, on_chunk=on_chunk)
    known = {"cv": known_rows(load_cached(key))}
    assert sorted(known["cv"]) == list(range(2 * chunk))
    again = _CountingCV()
    res = run(bank, {"cv": again}, fcfg, settings, quiet=True, known=known, on_chunk=on_chunk)
    assert res["cv"]["rows"] == whole and again.calls == (-(-n // chunk) - 2) * per_chunk
    if tier == "one_shot":
        got = known_rows(load_cached(key))
        assert np.array_equal(np.stack([got[i][1] for i in range(n)]), res["cv"]["plans"])
    store_cached(key, prefix_result(known_rows(load_cached(key))))
    assert not list((cache_path(key) / "chunks").glob("*.json")) and len(load_cached(key)["rows"]) == n


def test_closed_loop_tier_scores_every_window(bank_dir):
    from toolchain.dataset.features import FeatureConfig

    bank = load_bank(bank_dir)
    res = run_closed_loop_tier(bank, {"replay": LogReplayPlanner()}, FeatureConfig(), TierSettings(chunk=4), quiet=True)
    assert [r["id"] for r in res["replay"]["rows"]] == [e["id"] for e in bank.closed_loop]
    assert all(r["collision_rate"] == 0.0 and r["ade"] < 1e-6 for r in res["replay"]["rows"])
    assert set(res) == {"replay", "idm"}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.integration
@pytest.mark.slow
def test_two_torchrun_processes_equal_one_bit_for_bit(bank_dir, smoke_run, tmp_path):
    out_dir, _, _ = smoke_run
    common = ["evaluate", "--bank", str(bank_dir), "--model", str(out_dir / "model"), "--planners", "sdd,idm", "--chunk", "4",
              "--steps", "3", "--candidates", "4", "--quiet"]
    r1 = _sddt(*common, "--out", tmp_path / "one")
    assert r1.returncode == 0, r1.stderr[-3000:]
    r2 = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
                         "--master_port", str(_port()), "-m", "toolchain.cli", *common, "--out", str(tmp_path / "two")],
                        capture_output=True, text=True, timeout=900)
    assert r2.returncode == 0, r2.stderr[-3000:]
    a, b = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("one", "two"))
    assert b["world_size"] == 2 and (tmp_path / "two" / "shards" / "one_shot-rank1-of-2.json").exists()
    for tier in ("one_shot", "closed_loop"):
        assert a[tier]["per_scenario"] == b[tier]["per_scenario"]
        assert a[tier]["deltas"] == b[tier]["deltas"] and a[tier]["planners"] == b[tier]["planners"]
    shard = json.loads((tmp_path / "two" / "shards" / "one_shot-rank1-of-2.json").read_text())
    n1 = len(next(iter(shard["rows"].values())))
    assert 0 < n1 < len(a["one_shot"]["per_scenario"]["idm"])


SEQUENTIAL_SCRIPT = """
import json, sys
from toolchain.dataset.features import FeatureConfig
from toolchain.evaluation.bank import load_bank
from toolchain.evaluation.baselines import ConstantVelocityPlanner, LogReplayPlanner
from toolchain.evaluation.sequential import Monitor, Rule, SequentialDesign, look_points
from toolchain.evaluation.tiers import TierSettings, run_one_shot, scene_of, shard_from_env

bank = load_bank(sys.argv[1])
shard = shard_from_env()
design = SequentialDesign(looks=3, min_scenes=2)
points = look_points(bank.one_shot, 4, len(bank.one_shot), design, lambda e: scene_of(bank, e))
mon = Monitor([Rule("pdms", "deployable", "pdms", "min", -60.0)], "teacher", points, design)
res = run_one_shot(bank, {"teacher": LogReplayPlanner(), "deployable": ConstantVelocityPlanner()}, FeatureConfig(),
                   TierSettings(chunk=4), shard, quiet=True, monitor=mon)
shard.close()
if shard.main:
    json.dump({"rows": {n: res[n]["rows"] for n in ("teacher", "deployable", "idm")}, "stopped_at": res["stopped_at"],
               "looks": mon.report()["looks"]},
              open(sys.argv[2], "w"))
"""


@pytest.mark.integration
@pytest.mark.slow
def test_two_processes_with_sequential_looks_equal_one(bank_dir, tmp_path):
    """The looks gather every rank's rows and rank 0's decision stops both ranks at the same look:
    the rows, the stopping point and the looks are those of one process."""
    script = tmp_path / "seq.py"
    script.write_text(SEQUENTIAL_SCRIPT)
    r1 = subprocess.run([sys.executable, str(script), str(bank_dir), str(tmp_path / "one.json")], capture_output=True, text=True,
                        timeout=900)
    assert r1.returncode == 0, r1.stderr[-3000:]
    r2 = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
                         "--master_port", str(_port()), str(script), str(bank_dir), str(tmp_path / "two.json")],
                        capture_output=True, text=True, timeout=900)
    assert r2.returncode == 0, r2.stderr[-3000:]
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("one.json", "two.json"))
    assert a == b
    assert a["stopped_at"] < len(load_bank(bank_dir).one_shot)       # log replay vs constant velocity: resolved early


# ---- the metrics' shortcuts are exact -----------------------------------------------------------------
def test_agent_cut_and_vectorised_ttc_equal_the_plain_computation(bank_dir):
    from toolchain.evaluation.metrics import MetricConfig, no_collision, score_trajectory
    from toolchain.evaluation.scenario import agents_on, route_polyline, tracks

    bank = load_bank(bank_dir)
    rng = np.random.default_rng(0)
    cfg = MetricConfig()
    hits = 0
    for e in bank.one_shot:
        log = bank.log(e["log"])
        f = e["frame"]
        frames = np.arange(f, f + 41)
        ag = agents_on(tracks(log), frames)
        exp = log.ego[frames, :3].copy()
        for gain in (1.0, 1.5):
            traj = exp.copy()
            traj[1:, :2] = exp[0, :2] + np.cumsum(np.diff(exp[:, :2], axis=0) * gain, 0)
            traj[:, 1] += rng.normal(0, 0.6) * np.linspace(0, 1, 41)
            m = score_trajectory(traj, log.ego_size, ag, log.map.drivable_area, route_polyline(log, int(log.t_ns[f])), 30.0, e["style"], cfg)
            nc, _ = no_collision(traj, log.ego_size, ag, cfg)
            assert m["nc"] == nc
            for h, key in ((cfg.pdms_ttc_horizon, "ttc"), (cfg.style.ttc_threshold[e["style"]], "ttc_style")):
                assert m[key] == _ttc_plain(traj, log.ego_size, ag, h, cfg)
            hits += m["ttc"] == 0
    assert hits > 0        # the check saw time-to-collision violations, not only clean runs


def _ttc_plain(traj, ego_size, agents, horizon, cfg):
    """The step-by-step time-to-collision check (the definition the vectorised one must equal)."""
    from toolchain.geometry import box_corners, boxes_overlap
    from toolchain.evaluation.metrics import DT, raw_speed

    if not len(agents.length):
        return 1.0
    T = len(traj)
    speed = raw_speed(traj)
    ac = agents.corners()
    for d in range(int(round(horizon / DT)) + 1):
        tf = np.minimum(np.arange(T) + d, T - 1)
        px = traj[:, 0] + np.cos(traj[:, 2]) * speed * d * DT
        py = traj[:, 1] + np.sin(traj[:, 2]) * speed * d * DT
        ov = boxes_overlap(box_corners(px, py, traj[:, 2], *ego_size)[None], ac[:, tf]) & agents.present[:, tf] & (speed > cfg.stopped_speed)[None]
        if ov.any():
            a, tt = np.nonzero(ov)
            h = traj[tt, 2]
            rel = agents.xy[a, tf[tt]] - np.stack([px[tt], py[tt]], -1)
            if ((rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)) > -ego_size[0] / 4).any():
                return 0.0
    return 1.0


def test_savgol_edges_equal_a_polynomial_fit():
    from toolchain.evaluation.metrics import DT, savgol

    x = np.cumsum(np.random.default_rng(1).normal(size=41))
    t = np.arange(9) * DT
    for deriv in (0, 1, 2):
        out = savgol(x, deriv)
        for seg, idx, sl in ((x[:9], np.arange(4), slice(0, 4)), (x[-9:], np.arange(5, 9), slice(37, 41))):
            p = np.polynomial.polynomial.Polynomial.fit(t, seg, 2)
            np.testing.assert_allclose(out[sl], (p.deriv(deriv) if deriv else p)(t[idx]), atol=1e-9)


# ---- maps and plans the evaluation did not generate ---------------------------------------------------
def test_a_plan_whose_first_waypoint_lies_to_the_side_keeps_the_speed():
    """A highway plan at the expert's 20.9 m/s whose waypoints sit 3 m to the side: the tracker used
    to read the lateral jump as progress and fit about -21 m/s^2, locking the car at 0 m/s."""
    ego = np.array([0.0, 0.0, 0.0, 20.9, 0.0, 0.0, 0.0, 0.0])
    t = np.arange(1, 51) * 0.1
    steer = 0.0
    for _ in range(30):
        plan = np.column_stack([ego[0] + 20.9 * t, np.full(50, 3.0), np.zeros(50)])
        ego, steer = _track(ego, plan, 2.9, steer)
        assert abs(ego[5]) < 1.0                    # no braking spike
    assert abs(ego[3] - 20.9) < 0.2 and abs(ego[1] - 3.0) < 0.5


def _lane(points, on_route=True):
    pts = np.asarray(points, dtype=np.float64)
    d = np.diff(pts, axis=0)
    d = np.vstack([d, d[-1:]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lane = np.zeros((len(pts), 8))
    lane[:, :2], lane[:, 2:4] = pts, d
    return lane


def test_idm_chains_route_lanes_across_a_gap():
    """A roundabout entry that starts 5.6 m after the approach ends (the format does not require
    lanes to touch): the IDM path must follow it, not run straight on into the island."""
    P = 20
    approach = _lane(np.column_stack([np.linspace(-10, 20, P), np.zeros(P)]))
    ang = np.linspace(-np.pi / 2, 0.3, P)
    entry = _lane(np.column_stack([25.6 + 15 * np.cos(ang), 15 + 15 * np.sin(ang)]))     # starts at (25.6, 0)
    lanes = np.stack([approach, entry])
    attr = np.zeros((2, 6))
    attr[:, 1] = 1.0
    path = _route_path(lanes, attr, np.array([True, True]))
    assert np.min(np.linalg.norm(path - entry[-1, :2], axis=1)) < 1e-6      # the entry's end is on the path
    # and the IDM plan follows it: after 5 s at 10 m/s it has turned left of the straight line
    F = 50
    s = {"lanes": lanes.astype(np.float32)[None].repeat(1, 0), "lanes_attr": attr[None], "lanes_valid": np.array([[True, True]]),
         "ego_hist": np.zeros((1, 21, 7)), "ego_future": np.zeros((1, F, 3)), "speed_limit": np.array([10.0]),
         "agents": np.zeros((1, 1, 21, 8)), "agents_valid": np.zeros((1, 1), bool), "lights": np.zeros((1, 1, 6)),
         "lights_valid": np.zeros((1, 1), bool)}
    s["ego_hist"][0, -1, 4] = 10.0
    plan = IDMPlanner().plan({k: torch.from_numpy(np.asarray(v)) for k, v in s.items()})[0].numpy()
    assert plan[-1, 1] > 5.0


def test_validate_caches_the_teachers_results_and_a_self_comparison_passes(bank_dir, smoke_run, tmp_path, monkeypatch):
    """Both planners' tier rows are cached by (their digests, the bank, the settings, ...), as the
    prefix a run reached: a run cut short (a smaller budget, or a killed one) is continued by the
    next, which plans only the rest and gets the rows a fresh full run gets; the teacher compared
    with itself has every delta exactly 0, so the PDMS gates pass, not inconclusive."""
    from teacher.train import load_model
    from toolchain.diffusion.samplers import SamplerSpec
    from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig
    from toolchain.evaluation.stats import resolve
    from toolchain.evaluation.tiers import Shard
    from toolchain.gate import load_gates
    from toolchain.planning.planner import Planner, PlannerConfig
    from toolchain.validate import _tiers, tier_budgets

    monkeypatch.setenv("SDDT_CACHE", str(tmp_path / "cache"))
    out_dir, _, _ = smoke_run
    teacher, meta = load_model(out_dir / "model")
    schedule = NoiseSchedule(ScheduleConfig(**meta["schedule"]))
    pcfg = PlannerConfig(sampler=SamplerSpec("ddim", 3), num_candidates=4)
    bank = load_bank(bank_dir)
    manifest = {"features": meta["features"]}
    gates = load_gates("smoke")

    def once(max_scenes=None, gates=gates):
        budgets = tier_budgets(bank, ("one_shot",), None, max_scenes, 8, gates)
        return _tiers(bank, teacher, out_dir / "model", Planner(teacher, schedule, pcfg), "self", None, schedule, pcfg, manifest,
                      ("one_shot",), budgets, 8, None, 0, Shard(), True, tmp_path / "out", [])

    # sequential: every delta is exactly 0, so both gates are resolved at the first look (8 of 16 entries)
    part = once(max_scenes=16)
    assert part["one_shot"]["budget"]["evaluated"] == 8
    seq = part["one_shot"]["sequential"]
    assert seq["stopped"]["reason"] == "every gate resolved" and seq["stopped"]["look"] == 1
    d = part["one_shot"]["deltas"]["deployable"]["pdms"]
    assert d["mean"] == d["ci_low"] == d["ci_high"] == 0.0 and d["interval"] == "repeated"
    assert resolve(d, min=-0.5)["verdict"] == "pass"
    # no sequential design: the whole tier, the first 8 rows of each planner read from the cache
    to_budget = dict(gates, sequential=None)
    full = once(gates=to_budget)
    assert full["one_shot"]["budget"]["evaluated"] == len(bank.one_shot) and "sequential" not in full["one_shot"]
    assert full["one_shot"]["cache"]["teacher"]["rows_cached_before"] == 8
    assert full["one_shot"]["cache"]["deployable"]["rows_cached_before"] == 8
    again = once(gates=to_budget)
    assert again["one_shot"]["cache"]["teacher"]["rows_cached_before"] == len(bank.one_shot)
    assert list((tmp_path / "cache" / "eval").iterdir())
    monkeypatch.setenv("SDDT_CACHE", str(tmp_path / "fresh"))
    fresh = once(gates=to_budget)
    assert fresh["one_shot"]["cache"]["teacher"]["rows_cached_before"] == 0
    assert full["one_shot"]["planners"]["teacher"] == fresh["one_shot"]["planners"]["teacher"] == again["one_shot"]["planners"]["teacher"]
    d = again["one_shot"]["deltas"]["deployable"]["pdms"]
    assert d["mean"] == d["ci_low"] == d["ci_high"] == 0.0
    assert resolve(d, min=-0.5)["verdict"] == "pass"


def test_a_closed_loop_subset_spans_scenes_before_windows(bank_dir):
    from toolchain.evaluation.tiers import closed_loop_entries

    bank = load_bank(bank_dir)
    doc = dict(bank.doc)
    # the built bank has one window per scene; a foreign bank with two windows per log, in bank
    # order: the subset takes each log's first window first
    assert len({e["log"] for e in bank.closed_loop}) == len(bank.closed_loop) == SMOKE.closed_loop
    assert len({bank.doc["logs"][e["log"]]["scene_index"] for e in bank.closed_loop}) == SMOKE.closed_loop
    doc["closed_loop"] = [dict(e, id=f"{e['id']}#{k}") for e in bank.doc["closed_loop"] for k in range(2)]
    bank.doc = doc
    sub = closed_loop_entries(bank, SMOKE.closed_loop)
    assert len({e["log"] for e in sub}) == len(sub) and sub == sorted(sub, key=bank.doc["closed_loop"].index)
    assert closed_loop_entries(bank, None) == bank.doc["closed_loop"]


def test_bad_input_under_a_launcher_leaves_its_line_in_the_error_file(tmp_path):
    """torchrun exits 1 whatever its workers' codes; a worker's one line of bad input also goes to
    $SDDT_ERROR_FILE, where the pipeline's sharded validate reads it back as bad input."""
    import os

    err = tmp_path / "err"
    r = _sddt("evaluate", "--bank", tmp_path / "nowhere", "--planners", "cv", "--quiet", env=dict(os.environ, SDDT_ERROR_FILE=str(err)))
    assert r.returncode == 2 and err.read_text().strip() == r.stderr.strip().removeprefix("sddt: error: ")
