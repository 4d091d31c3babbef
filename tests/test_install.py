"""A non-editable install (`pip install .` into a fresh venv) run from another directory: the
shipped hardware profiles are found (package data), and nothing is ever written inside the
installed package (the host calibration goes under the run directory or the user's cache).

The venv is made from the base interpreter without pip; a .pth file puts the development venv's
site-packages (torch, numpy, pip, setuptools, ...) on its path so nothing is downloaded. A .pth
line only adds a directory: the development venv's own .pth files, among them the editable
install's finder, are not processed, so `import toolchain` can only find the installed copy (the
tests assert it)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("toolchain", "teacher", "student", "quant")
# what a source tree must not carry into the build (caches, environments, generated data)
IGNORE = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache", ".hypothesis",
                                ".ruff_cache", "runs", "data", "checkpoints", ".sddt", "tests", "bench", "docs")


def _site_packages(venv: Path) -> Path:
    return Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv, site-packages, env, a working directory outside the repository)."""
    root = tmp_path_factory.mktemp("install")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=IGNORE)
    (src / "profiles" / "host.toml").write_text("# a stale calibration left by an older version: never shipped\n")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    site = _site_packages(venv)
    deps = sorted({sysconfig.get_path("purelib"), sysconfig.get_path("platlib")})
    (site / "_dev_venv_dependencies.pth").write_text("".join(d + "\n" for d in deps))
    # a new user's environment, but with the suite's SDDT_ENGINE=eager: compiling the deployable's CPU
    # runtime at export is tests/test_compiled.py's (here it cost 95 of the pipeline's 132 s); what is
    # particular to an installed copy, keying that runtime from the installed sources, is checked below
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["SDDT_ENGINE"] = "eager"
    env.update(XDG_CACHE_HOME=str(root / "cache"), HOME=str(root / "home"), PYTHONDONTWRITEBYTECODE="1")
    py = venv / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index", "--ignore-installed",
                        "--disable-pip-version-check", "--quiet", str(src)], capture_output=True, text=True, env=env, cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr
    work = root / "elsewhere"
    work.mkdir()
    return venv, site, env, work


def _snapshot(site: Path) -> dict:
    return {str(p.relative_to(site)): p.stat().st_mtime_ns for pkg in PACKAGES for p in (site / pkg).rglob("*")}


def _sddt(installed, *args):
    venv, _, env, work = installed
    return subprocess.run([str(venv / "bin" / "sddt"), *map(str, args)], capture_output=True, text=True, env=env, cwd=work)


@pytest.mark.integration
def test_installed_copy_finds_its_shipped_profiles(installed):
    venv, site, env, work = installed
    r = subprocess.run([str(venv / "bin" / "python"), "-c", "import toolchain, sys; print(toolchain.__file__)"],
                       capture_output=True, text=True, env=env, cwd=work, check=True)
    assert Path(r.stdout.strip()).is_relative_to(site)            # the installed copy, not the checkout
    assert sorted(p.name for p in (site / "toolchain" / "profiles").glob("*.toml")) == sorted(
        p.name for p in (REPO / "profiles").glob("*.toml") if p.name != "host.toml")          # host.toml is never shipped
    before = _snapshot(site)
    r = _sddt(installed, "profile", "list", "--json")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["profiles"]
    assert {"orin-nx-16gb", "orin-agx-64gb-maxn", "orin-nano-8gb"} <= {p["name"] for p in rows} and len(rows) == 7
    assert all(Path(p["path"]).is_relative_to(site / "toolchain" / "profiles") for p in rows)
    # the compiled runtime's cache key is computed from the installed copy's sources, the checkout's bytes
    from toolchain.compile_cache import code_digest
    r = subprocess.run([str(venv / "bin" / "python"), "-c", "from toolchain.compile_cache import code_digest; print(code_digest())"],
                       capture_output=True, text=True, env=env, cwd=work)
    assert r.returncode == 0 and r.stdout.strip() == code_digest(), r.stderr
    r = _sddt(installed, "profile", "show", "orin-nx-16gb")
    assert r.returncode == 0 and "Orin NX" in r.stdout, r.stderr
    r = _sddt(installed, "profile", "show", "host")                # not calibrated: one line naming the user's cache
    assert r.returncode == 2 and "calibrate" in r.stderr and str(Path(env["XDG_CACHE_HOME"]) / "sddt" / "host.toml") in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert _snapshot(site) == before


PIPELINE = """preset = "smoke"
[teacher.train]
steps = 40
val_every = 20
[distill]
report_scenes = 0
[quantize.quantize]
calib_scenes = 4
sensitivity = false
report_scenes = 2
[validate]
one_shot = false
closed_loop = false
student = false
scenes = 2
runs = 2
"""


@pytest.mark.integration
@pytest.mark.slow
def test_installed_pipeline_with_a_profile_runs_from_another_directory(installed):
    """`sddt pipeline --preset smoke --profile orin-nx-16gb --out DIR` from outside the repository
    (the smoke sizes cut further): every stage runs, validate prices the chosen board, the host
    calibration lands in the run directory, and the installed package is left untouched."""
    venv, site, env, work = installed
    cfg = work / "pipe.toml"
    cfg.write_text(PIPELINE)
    before = _snapshot(site)
    run = work / "run"
    r = _sddt(installed, "pipeline", "--preset", "smoke", "--config", cfg, "--profile", "orin-nx-16gb", "--out", run, "--json",
              "--quiet")
    assert r.returncode in (0, 1), r.stderr                      # 1: the fidelity tiers' gates fail closed (skipped here)
    s = json.loads(r.stdout)
    assert all(row["status"] == "run" for row in s["stages"]) and len(s["stages"]) == 9
    report = json.loads((run / "reports" / "report.json").read_text())
    assert report["profile"] == "orin-nx-16gb" and report["latency"]["target"]["name"] == "orin-nx-16gb"
    assert report["latency"]["host_profile"] == str(run / "host" / "host.toml") and (run / "host" / "host.toml").is_file()
    assert _snapshot(site) == before
    assert not Path(env["XDG_CACHE_HOME"]).exists()             # nor in the user's cache: the run directory holds it
    assert sorted(p.name for p in work.iterdir()) == ["pipe.toml", "run"]
