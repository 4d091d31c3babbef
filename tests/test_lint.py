"""The linter `make test` runs first, also run from pytest: an undefined name (the `replace` that
`sddt pipeline --profile` crashed on), an unused import or local fails the suite here too."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _ruff() -> str | None:
    exe = Path(sys.executable).with_name("ruff")
    return str(exe) if exe.exists() else shutil.which("ruff")


def test_ruff_finds_nothing():
    ruff = _ruff()
    if ruff is None:
        pytest.skip("ruff is not installed (it is in the dev extras)")
    r = subprocess.run([ruff, "check", "--no-cache", "--output-format", "concise", str(REPO)], cwd=REPO,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_ruff_config_catches_an_undefined_name(tmp_path):
    ruff = _ruff()
    if ruff is None:
        pytest.skip("ruff is not installed (it is in the dev extras)")
    bad = tmp_path / "bad.py"
    bad.write_text("def f(cfg):\n    return replace(cfg, x=1)\n")
    r = subprocess.run([ruff, "check", "--no-cache", "--config", str(REPO / "pyproject.toml"), str(bad)],
                       cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 1 and "F821" in r.stdout
