"""Metrics on hand-built cases with known answers; the closed-loop simulator's determinism and
reactive agents; table generation on a tiny run."""

import json

import numpy as np
import pytest
import torch

from toolchain.evaluation.baselines import ConstantVelocityPlanner, IDMPlanner, LogReplayPlanner
from toolchain.evaluation.closed_loop import run_closed_loop
from toolchain.evaluation.evaluate import evaluate, markdown, split_logs
from toolchain.evaluation.metrics import (ComfortBounds, SceneAgents, comfort_ok, drivable_area_compliance, ego_progress,
                                          no_collision, pdms, savgol, score_trajectory, time_to_collision_ok)
from toolchain.evaluation.scenario import make_scenarios

EGO = (4.8, 1.9)


def straight(v=10.0, T=31, y=0.0):
    t = np.arange(T) * 0.1
    return np.stack([v * t, np.full(T, y), np.zeros(T)], 1)


def agents(xy, heading=0.0, length=4.6, width=1.9, cls=0):
    xy = np.asarray(xy, dtype=np.float64)[None]
    T = xy.shape[1]
    return SceneAgents(xy, np.full((1, T), heading), np.array([length]), np.array([width]), np.array([cls]), np.ones((1, T), bool))


def test_head_on_collision_and_static_and_rear_end():
    ego = straight(10.0)
    T = len(ego)
    oncoming = np.stack([40 - 10 * np.arange(T) * 0.1, np.zeros(T)], 1)      # meets the ego at 2 s
    nc, ev = no_collision(ego, EGO, agents(oncoming, heading=np.pi))
    assert nc == 0.0 and ev and ev[0]["at_fault"]
    cone = np.tile([[15.0, 0.0]], (T, 1))
    assert no_collision(ego, EGO, agents(cone, length=0.5, width=0.5, cls=3))[0] == 0.5
    stopped = np.tile([[0.0, 0.0, 0.0]], (T, 1))
    from_behind = np.stack([-20 + 10 * np.arange(T) * 0.1, np.zeros(T)], 1)
    assert no_collision(stopped, EGO, agents(from_behind))[0] == 1.0         # rear-ended while stopped: not at fault
    assert no_collision(ego, EGO, agents(np.tile([[0.0, 10.0]], (T, 1))))[0] == 1.0


def test_ade_fde_is_one_function_on_known_answers():
    from quant import calibrate
    from student import report
    from toolchain.evaluation.metrics import ade_fde, displacement_errors

    expert = straight(10.0, T=11)
    shifted = expert.copy()
    shifted[:, 1] += 3.0
    shifted[-1, 0] += 4.0                              # last point 5 m off (3-4-5), the others 3 m
    assert displacement_errors(shifted, expert) == pytest.approx(((10 * 3.0 + 5.0) / 11, 5.0))
    assert displacement_errors(shifted[:5], expert) == pytest.approx((3.0, 3.0))   # the common horizon
    batch = torch.tensor(np.stack([expert, shifted]), dtype=torch.float32)[None]     # (1, 2, T, 3), torch
    ade, fde = ade_fde(batch, torch.tensor(expert, dtype=torch.float32))
    assert ade.shape == (1, 2) and np.allclose(ade, [[0.0, 35 / 11]]) and np.allclose(fde, [[0.0, 5.0]])
    assert calibrate.ade_fde is ade_fde and report.ade_fde is ade_fde and not hasattr(report, "_ade_fde")


def test_idm_is_one_function_with_known_answers():
    from toolchain.evaluation import baselines, closed_loop
    from toolchain.synth import traffic
    from toolchain.synth.traffic import idm_acceleration

    assert baselines.idm_acceleration is idm_acceleration and closed_loop.idm_acceleration is idm_acceleration
    a, b, T, s0 = 1.5, 2.0, 1.5, 2.0
    assert idm_acceleration(0.0, 10.0, np.inf, 0.0, a, b, T, s0) == pytest.approx(a)           # free road, standing
    assert idm_acceleration(10.0, 10.0, np.inf, 0.0, a, b, T, s0) == pytest.approx(0.0)        # at the desired speed
    # equilibrium behind a leader at the same speed: gap s* = s0 + v T gives a (1 - (v/v0)^4 - 1)
    v, v0 = 5.0, 10.0
    assert idm_acceleration(v, v0, s0 + v * T, v, a, b, T, s0) == pytest.approx(-a * (v / v0) ** 4)
    assert idm_acceleration(10.0, 10.0, 0.0, 0.0, a, b, T, s0) == -8.0                        # contact: hardest braking
    assert idm_acceleration(20.0, 10.0, np.inf, 0.0, a, b, T, s0, free_floor=True) == pytest.approx(-b)
    assert idm_acceleration(0.0, 10.0, np.inf, 0.0, a, b, T, s0, a_hi=1.0) == 1.0
    vec = idm_acceleration(np.array([0.0, 10.0]), 10.0, np.array([np.inf, 0.0]), 0.0, a, b, T, s0)
    assert np.allclose(vec, [a, -8.0])
    # the simulated drivers' variant: floors and limits as named constants
    assert traffic.SYNTH_IDM_GAP_FLOOR == 0.2 and traffic.SYNTH_IDM_MIN_DECEL == -9.0


def test_leaving_the_road():
    road = [np.array([[-10, -2.0], [200, -2.0], [200, 2.0], [-10, 2.0]])]
    assert drivable_area_compliance(straight(), EGO, road)[0] == 1.0
    assert drivable_area_compliance(straight(y=1.8), EGO, road)[0] == 0.0    # the left corners are off
    # 0.15 m over the edge: within nuPlan's 0.3 m tolerance, off without it
    assert drivable_area_compliance(straight(y=1.2), EGO, road)[0] == 1.0
    assert drivable_area_compliance(straight(y=1.2), EGO, road, tolerance=0.0)[0] == 0.0


def test_jerk_spike_and_smooth():
    assert comfort_ok(straight(), ComfortBounds())[0] == 1.0
    t = np.arange(60) * 0.1
    v = np.where(t < 3, 10.0, 2.0)                                           # an 8 m/s drop in one step
    x = np.concatenate([[0], np.cumsum(v[:-1] * 0.1)])
    ok, checks = comfort_ok(np.stack([x, np.zeros(60), np.zeros(60)], 1), ComfortBounds())
    assert ok == 0.0 and not checks["jerk"]


def test_savgol_is_exact_on_quadratics():
    t = np.arange(40) * 0.1
    x = 1.5 * t**2 - t + 3
    np.testing.assert_allclose(savgol(x, 1), 3 * t - 1, atol=1e-9)
    np.testing.assert_allclose(savgol(x, 2), np.full_like(t, 3.0), atol=1e-9)


def test_progress_and_pdms():
    assert ego_progress(0.0, 30.0) == 0.0 and ego_progress(15.0, 30.0) == 0.5
    assert ego_progress(1.0, 4.0) == 1.0                                      # reference under 5 m
    assert ego_progress(30.0, 30.0, scale=1.1) < 1.0                           # aggressive target is higher
    assert pdms(1, 1, 1, 1, 1) == 1.0 and pdms(0, 1, 1, 1, 1) == 0.0 and pdms(1, 1, 0, 1, 1) == pytest.approx(7 / 12)


def test_ttc_and_style_thresholds():
    ego = straight(10.0)
    T = len(ego)
    # a stopped car that the ego reaches 1.1 s after the end of the window's first step
    lead = np.tile([[ego[0, 0] + 4.8 + 11.0, 0.0]], (T, 1))
    a = agents(lead)
    a.present[:] = True
    assert time_to_collision_ok(ego[:1].repeat(2, 0) + [[0, 0, 0], [1.0, 0, 0]], EGO, SceneAgents(a.xy[:, :2], a.heading[:, :2], a.length, a.width, a.cls, a.present[:, :2]), 0.9) == 1.0
    stopped_ahead = agents(np.tile([[8.0, 0.0]], (T, 1)))
    assert time_to_collision_ok(ego, EGO, stopped_ahead, 0.9) == 0.0


def test_style_modulated_score_differs_by_style():
    ego = straight(10.0)
    T = len(ego)
    road = [np.array([[-10, -3.0], [400, -3.0], [400, 3.0], [-10, 3.0]])]
    route = np.array([[0.0, 0.0], [400.0, 0.0]])
    none = SceneAgents(np.zeros((0, T, 2)), np.zeros((0, T)), np.zeros(0), np.zeros(0), np.zeros(0, int), np.zeros((0, T), bool))
    ref = 30.0
    scores = {s: score_trajectory(ego, EGO, none, road, route, ref, s) for s in ("aggressive", "normal", "conservative")}
    assert scores["normal"]["pdms"] == scores["aggressive"]["pdms"] == 1.0
    assert scores["aggressive"]["sm_pdms"] < scores["normal"]["sm_pdms"] == 1.0    # must progress 10 % more


@pytest.fixture(scope="module")
def test_split(dataset_dir):
    logs, fcfg = split_logs(dataset_dir, "test")
    return logs, fcfg


def test_simulator_is_deterministic(test_split):
    logs, fcfg = test_split
    sc = make_scenarios(logs[:2], 3.0, fcfg.history)
    a = run_closed_loop(sc, IDMPlanner(), fcfg, quiet=True)
    b = run_closed_loop(sc, IDMPlanner(), fcfg, quiet=True)
    assert all(np.array_equal(x.ego, y.ego) for x, y in zip(a, b))
    r = run_closed_loop(sc, LogReplayPlanner(), fcfg, quiet=True)
    np.testing.assert_allclose(r[0].trajectory, sc[0].expert)


def test_rollout_recording_reads_back(test_split, tmp_path):
    from mcap.reader import make_reader

    from toolchain.evaluation.record import write_rollout
    from toolchain.logformat.topics import ROLLOUT_METADATA, ROLLOUT_TOPICS, validator

    logs, fcfg = test_split
    sc = make_scenarios(logs[:1], 3.0, fcfg.history)[:1]
    r = run_closed_loop(sc, IDMPlanner(), fcfg, quiet=True, record_plans=True)[0]
    assert len(r.plans) == sc[0].steps
    path = write_rollout(tmp_path / "idm" / "a.mcap", r, "idm", {"pdms": 0.5, "headway": float("nan")})
    counts, first = {}, {}
    schema_of = {t.name: t.schema for t in ROLLOUT_TOPICS}
    with open(path, "rb") as f:
        rd = make_reader(f, validate_crcs=True)
        meta = {m.name: m.metadata for m in rd.iter_metadata()}[ROLLOUT_METADATA]
        for _, ch, msg in rd.iter_messages():
            obj = json.loads(msg.data)
            assert not validator(schema_of[ch.topic]).errors(obj)
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            first.setdefault(ch.topic, obj)
    assert counts["/ego/state"] == sc[0].steps + 1 and counts["/sim/plan"] == sc[0].steps
    assert json.loads(meta["metrics"]) == {"pdms": 0.5, "headway": None} and meta["start_frame"] == str(sc[0].start)
    np.testing.assert_allclose([first["/ego/state"]["pose"]["x"], first["/ego/state"]["pose"]["y"]], r.ego[0, :2], atol=1e-4)
    assert not list(tmp_path.glob("idm/.*partial"))


class StopPlanner:
    name = "stop"

    def plan(self, batch, style=None, seed=0):
        B, F = batch["ego_hist"].shape[0], batch["ego_future"].shape[1]
        return torch.zeros(B, F, 3, dtype=torch.float64)


def _follower_scenario(logs, fcfg):
    """A scenario with a vehicle driving behind the ego in its lane at the start."""
    for sc in make_scenarios(logs, 8.0, fcfg.history, max_per_log=2):
        e = sc.log.ego[sc.start]
        for a, tr in enumerate(sc.tracks):
            if tr.cls != 0 or sc.start not in tr.frames or sc.start + 60 not in tr.frames:
                continue                      # a vehicle seen from the start for at least 6 s
            st = tr.state[list(tr.frames).index(sc.start)]
            rel = st[:2] - e[:2]
            lon = rel[0] * np.cos(e[2]) + rel[1] * np.sin(e[2])
            lat = -rel[0] * np.sin(e[2]) + rel[1] * np.cos(e[2])
            if -40 < lon < -8 and abs(lat) < 1.0 and np.hypot(st[3], st[4]) > 3:
                return sc, a
    return None, None


def test_reactive_agent_brakes_for_a_stopped_ego(dataset_dir):
    logs, fcfg = split_logs(dataset_dir, "train")
    sc, a = _follower_scenario(logs, fcfg)
    if sc is None:
        pytest.fail("no scenario with a follower in the synthetic train logs")
    react = run_closed_loop([sc], StopPlanner(), fcfg, reactive=True, quiet=True)[0]
    d = np.linalg.norm(react.agents.xy[a] - react.trajectory[:, :2], axis=1)   # gap to the ego at the same time
    pres = react.agents.present[a]
    assert pres.sum() >= 60
    assert d[pres].min() > 4.0                           # it stopped behind the ego instead of driving into it
    assert no_collision(react.trajectory, sc.log.ego_size, react.agents)[0] == 1.0
    replay = run_closed_loop([sc], StopPlanner(), fcfg, reactive=False, quiet=True)[0]
    d2 = np.linalg.norm(replay.agents.xy[a] - replay.trajectory[:, :2], axis=1)
    assert d2[replay.agents.present[a]].min() < d[pres].min()   # the log replay drives on


def test_tables_on_a_tiny_run(dataset_dir):
    planners = {"idm": IDMPlanner(), "cv": ConstantVelocityPlanner(), "replay": LogReplayPlanner()}
    for mode in ("closed", "open"):
        res = evaluate(planners, dataset_dir, "test", mode=mode, duration=6.0, quiet=True, open_every=20)
        json.dumps(res, allow_nan=True)
        md = markdown(res)
        assert "| NC | DAC | TTC | Comf. | EP | SM-PDMS |" in md and "| PDMS | Collisions | TTC | Drivable | Comfort | Progress |" in md
        rep = res["planners"]["replay"]["overall"]
        # the expert never collides; its footprint can leave the drivable area where the synthetic
        # expert merges (the fixture's merge scenes)
        assert rep["nc"] == 100.0 and rep["dac"] > 0
        assert rep["pdms"] >= res["planners"]["cv"]["overall"]["pdms"]
        for name in planners:
            assert 0 <= res["planners"][name]["overall"]["pdms"] <= 100
