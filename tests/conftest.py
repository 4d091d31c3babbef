"""Shared fixtures: one small synthetic drive-log set and the dataset built from it (session-scoped,
so the suite synthesises once), plus helpers to craft drive logs byte by byte for bad-input tests."""

from __future__ import annotations

import os

# One torch thread per test process and per CLI subprocess (they inherit it), unless the caller set
# one: the suite's tiny models gain nothing from a second thread (measured: the README's `sddt
# evaluate` 36.5 s wall on 1 thread and on 2, 34 vs 61 s of CPU), so `make test` runs one pytest
# process per core instead (pytest-xdist). Set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import json  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from toolchain.dataset.build import BuildConfig, build  # noqa: E402
from toolchain.synth.config import SynthConfig  # noqa: E402
from toolchain.synth.generate import synth  # noqa: E402

@pytest.fixture(scope="session", autouse=True)
def _sddt_cache(tmp_path_factory):
    """SDDT_ENGINE=eager, and one compile cache for the suite (the compiled planners, Inductor's caches), not the user's
    ~/.cache/sddt: subprocess CLI calls inherit it, so an artifact's runtime is compiled once."""
    import torch

    torch.set_num_threads(max(1, int(os.environ["OMP_NUM_THREADS"])))   # whatever torch read at import
    os.environ["SDDT_CACHE"] = str(tmp_path_factory.mktemp("sddt-cache"))
    os.environ.pop("TORCHINDUCTOR_CACHE_DIR", None)
    # the CLI tests plan eagerly (every artifact would otherwise compile its runtime, 1-2 min each):
    # tests/test_compiled.py tests the compiled engines, tests/test_install.py the CLI with its default
    os.environ["SDDT_ENGINE"] = "eager"
    yield


# 45 logs of 20 s: 15 scenes, each driven in the three styles (enough for the style statistics).
TEST_SYNTH = SynthConfig(seed=1234, minutes=15.0, log_seconds=20.0)


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "logs"
    synth(TEST_SYNTH, out, workers=2, quiet=True)
    return out


@pytest.fixture(scope="session")
def synth_manifest(synth_dir) -> dict:
    return json.loads((synth_dir / "synth_manifest.json").read_text())


@pytest.fixture(scope="session")
def dataset_dir(synth_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dataset") / "ds"
    build(synth_dir, out, BuildConfig(), workers=2, quiet=True)
    return out


@pytest.fixture(scope="session")
def one_log(synth_dir) -> Path:
    return sorted(synth_dir.glob("*.mcap"))[0]


@pytest.fixture(scope="session")
def smoke_run(dataset_dir, tmp_path_factory):
    """A teacher trained with the smoke preset (seconds): (run dir, summary, (model overrides, train config))."""
    from teacher.train import load_preset, train

    m, t = load_preset("smoke")
    out = tmp_path_factory.mktemp("smoke") / "run"
    summary = train(dataset_dir, out, m, t, quiet=True)
    return out, summary, (m, t)
