"""The dataset: shapes, masking rules, splits by scene, normalisation, verified shards, loader,
and the ego-centric transform."""

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from toolchain.dataset.build import SPLITS, assign_splits, BuildConfig
from toolchain.dataset.features import CONF_MIN, FeatureConfig, from_ego, to_ego, wrap
from toolchain.dataset.loader import DriveDataset, read_manifest, read_normalization
from toolchain.errors import InputError
from toolchain.logformat.topics import STYLES


@pytest.fixture(scope="module")
def manifest(dataset_dir):
    return read_manifest(dataset_dir)


@pytest.fixture(scope="module")
def train(dataset_dir):
    return DriveDataset(dataset_dir, "train")


def test_splits_are_by_scene_and_disjoint(manifest):
    split_of_log = {}
    groups = {}
    for s in manifest["sources"]:
        assert s["file"] not in split_of_log
        split_of_log[s["file"]] = s["split"]
        groups.setdefault(s["group"], set()).add(s["split"])
    assert all(len(v) == 1 for v in groups.values())          # a scene's logs never straddle splits
    assert {s["split"] for s in manifest["sources"]} == set(SPLITS)
    for split in SPLITS:
        info = manifest["splits"][split]
        assert info["samples"] == sum(x["samples"] for x in info["shards"]) == sum(info["per_style"].values())
        assert set(info["per_style"]) == set(STYLES)


def test_split_assignment_is_deterministic_and_seeded():
    groups = {str(i): ["straight", "merge", "curve", "intersection"][i % 4] for i in range(40)}
    a = assign_splits(groups, BuildConfig(split_seed=0))
    assert a == assign_splits(groups, BuildConfig(split_seed=0))
    assert a != assign_splits(groups, BuildConfig(split_seed=1))
    counts = {s: sum(v == s for v in a.values()) for s in SPLITS}
    assert counts["test"] >= 3 and counts["val"] >= 3 and counts["train"] >= 28
    tiny = assign_splits({"a": "x", "b": "x", "c": "x"}, BuildConfig())
    assert set(tiny.values()) == set(SPLITS)


def test_shapes_and_dtypes(train):
    cfg = FeatureConfig()
    item = train[0]
    H1, F, N, L, P = cfg.history + 1, cfg.future, cfg.max_agents, cfg.max_lanes, cfg.lane_points
    expect = {"ego_hist": (H1, 7), "ego_future": (F, 3), "agents": (N, H1, 8), "agents_mask": (N, H1),
              "agents_valid": (N,), "lanes": (L, P, 8), "lanes_attr": (L, 6), "lights": (cfg.max_lights, 6),
              "agents_future": (N, F, 2), "style": ()}
    for k, shape in expect.items():
        assert tuple(item[k].shape) == shape, k
    assert item["agents_valid"].dtype == torch.bool and item["style"].dtype == torch.int64
    for k, v in train.arrays.items():
        if v.dtype.kind == "f":
            assert np.isfinite(v).all(), k


def test_ego_frame_at_t0(train):
    a = train.arrays
    np.testing.assert_allclose(a["ego_hist"][:, -1, :4], np.tile([0, 0, 1, 0], (len(train), 1)), atol=1e-5)
    assert a["ego_hist_mask"].all()
    # the first future waypoint is within one step of the origin, mostly ahead
    d0 = np.hypot(a["ego_future"][:, 0, 0], a["ego_future"][:, 0, 1])
    assert np.all(d0 < 3.5)
    assert np.mean(a["ego_future"][:, -1, 0]) > 10


def test_masking_rules(train):
    a = train.arrays
    cls, valid, conf = a["agents_class"], a["agents_valid"], a["agents_conf"]
    pad = cls < 0
    assert not valid[pad].any()                                   # padding is invalid
    assert not a["agents_mask"][pad].any() and np.all(a["agents"][pad] == 0)
    assert not valid[(conf < CONF_MIN) & ~pad].any()              # low confidence is invalid
    dist = np.hypot(a["agents"][:, :, -1, 0], a["agents"][:, :, -1, 1])
    assert not valid[(dist > FeatureConfig().agent_range + 1e-3) & ~pad].any()   # out of range is invalid
    assert valid.sum() > 0 and ((conf < CONF_MIN) & ~pad).sum() > 0
    assert a["agents_mask"][~pad][:, -1].all()                   # selected agents are seen at t0
    # agents are sorted by distance
    d = np.where(pad, 1e9, dist)
    assert np.all(np.diff(d, axis=1)[~pad[:, 1:]] >= -1e-4)
    # lanes: valid ones first; lights one-hot
    assert np.all(a["lanes_valid"][:, :-1] >= a["lanes_valid"][:, 1:])
    lv = a["lights_valid"]
    np.testing.assert_allclose(a["lights"][lv][:, 2:].sum(axis=1), 1.0)
    assert a["lanes_attr"][a["lanes_valid"]][:, 1].max() == 1.0   # route lanes are marked


def test_normalization_from_train(dataset_dir, train, manifest):
    norm = read_normalization(dataset_dir, manifest)
    assert set(norm) == {"ego_hist", "ego_future", "agents", "lanes", "lanes_attr", "lights", "ego_future_pca"}
    fut = train.arrays["ego_future"].reshape(-1, 3)
    np.testing.assert_allclose(norm["ego_future"]["mean"], fut.mean(axis=0), rtol=1e-3, atol=1e-3)
    assert all(len(v["mean"]) == len(v["std"]) for v in norm.values())
    # the trajectory whitening basis is orthonormal and whitens the train trajectories
    pca = norm["ego_future_pca"]
    U = np.asarray(pca["components"])
    np.testing.assert_allclose(U.T @ U, np.eye(U.shape[0]), atol=1e-5)
    z = ((train.arrays["ego_future"][..., :2].reshape(len(train), -1) - np.asarray(pca["mean"])) @ U) / np.asarray(pca["std"])
    big = np.asarray(pca["std"]) > 0.01
    np.testing.assert_allclose(z[:, big].std(axis=0), 1.0, rtol=0.02)


def test_loader_batches_are_deterministic(train):
    b1 = [b["frame"] for b in train.batches(64, shuffle=True, seed=3)]
    b2 = [b["frame"] for b in train.batches(64, shuffle=True, seed=3)]
    b3 = [b["frame"] for b in train.batches(64, shuffle=True, seed=4)]
    assert all(torch.equal(x, y) for x, y in zip(b1, b2))
    assert not all(torch.equal(x, y) for x, y in zip(b1, b3))
    assert sum(len(b) for b in b1) == len(train)
    assert all(b["style"].shape[0] == 64 for b in train.batches(64, drop_last=True))


def test_tampered_shard_is_refused(dataset_dir, tmp_path, manifest):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(dataset_dir, copy)
    shard = copy / manifest["splits"]["val"]["shards"][0]["file"]
    raw = bytearray(shard.read_bytes())
    raw[-10] ^= 0x01
    shard.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="SHA-256"):
        DriveDataset(copy, "val")
    (copy / "manifest.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        DriveDataset(copy, "val")
    with pytest.raises(InputError, match="unknown split"):
        DriveDataset(dataset_dir, "holdout")


def test_manifest_records_sources(manifest, synth_dir):
    assert len(manifest["sources"]) == len(list(synth_dir.glob("*.mcap")))
    assert all(len(s["sha256"]) == 64 for s in manifest["sources"])
    assert manifest["config"]["features"]["max_agents"] == FeatureConfig().max_agents
    json.dumps(manifest, allow_nan=False)


finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(finite, finite), min_size=1, max_size=20), finite, finite, st.floats(-10, 10))
def test_ego_transform_round_trip(points, ox, oy, heading):
    p = np.asarray(points, dtype=np.float64)
    origin = np.array([ox, oy])
    back = from_ego(to_ego(p, origin, heading), origin, heading)
    np.testing.assert_allclose(back, p, atol=1e-6 * (1 + np.abs(p).max() + abs(ox) + abs(oy)))
    # distances are preserved, and the origin maps to (0, 0)
    q = to_ego(p, origin, heading)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), np.linalg.norm(p - origin, axis=1), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(to_ego(origin[None], origin, heading), [[0.0, 0.0]], atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.floats(-50, 50))
def test_wrap_range(a):
    w = wrap(a)
    assert -np.pi <= w < np.pi and np.isclose(np.cos(w), np.cos(a)) and np.isclose(np.sin(w), np.sin(a), atol=1e-9)
