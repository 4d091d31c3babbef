"""Two gloo processes (torchrun) give the single-process result for the same global batch."""

import socket
import subprocess
import sys

import pytest

from toolchain.checkpoint import load_tensors

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(argv, env=None):
    r = subprocess.run(argv, capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    return r


def test_two_gloo_processes_match_one(dataset_dir, tmp_path):
    common = ["train-teacher", "--data", str(dataset_dir), "--preset", "smoke", "--steps", "6", "--quiet", "--device", "cpu"]
    _run([sys.executable, "-m", "toolchain.cli", *common, "--out", str(tmp_path / "one")])
    _run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
          "--master_port", str(_port()), "-m", "toolchain.cli", *common, "--out", str(tmp_path / "two")])
    a = load_tensors(tmp_path / "one" / "model", "model")
    b = load_tensors(tmp_path / "two" / "model", "model")
    assert a.keys() == b.keys()
    worst = max(float((a[k].float() - b[k].float()).abs().max()) for k in a)
    assert worst < 1e-4, worst
