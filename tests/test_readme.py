"""Every command of the README's runnable blocks (```sh) works verbatim after `make run`: here on
the smoke pipeline's run directory, laid out as `runs/default` in a scratch working directory
(the smoke preset stands in for the default one: same layout, tiny models)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"


def readme_commands() -> list[str]:
    """The `sddt` lines of the README's ```sh blocks, continuation lines joined."""
    text = README.read_text()
    cmds = []
    for block in re.findall(r"^```sh\n(.*?)^```", text, re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith("sddt "):
                cmds.append(line)
    return cmds


def test_the_readme_has_runnable_commands_and_marks_synopses():
    cmds = readme_commands()
    assert len(cmds) >= 10
    assert not [c for c in cmds if re.search(r"\[--|\bCKPT\b|\bFILE\b|\bDIR\b|\.\.\.", c)], "a synopsis in a ```sh block"
    # every other fenced block holding an `sddt` command is marked as a synopsis (```text)
    for lang, block in re.findall(r"^```(\w*)\n(.*?)^```", README.read_text(), re.S | re.M):
        if re.search(r"^sddt \w", block, re.M) and lang not in ("sh", "text"):
            pytest.fail(f"unmarked block with sddt commands: {block[:80]!r}")


@pytest.fixture(scope="module")
def after_make_run(tmp_path_factory):
    """A scratch repository root whose runs/default is a finished smoke pipeline run."""
    root = tmp_path_factory.mktemp("readme")
    r = subprocess.run([sys.executable, "-m", "toolchain.cli", "pipeline", "--preset", "smoke", "--out", "runs/default", "--quiet"],
                       cwd=root, capture_output=True, text=True, timeout=900)
    assert r.returncode in (0, 1), r.stderr          # 1: the smoke model fails the default gates, by design
    assert (root / "runs/default/deployable/manifest.json").is_file()
    return root


@pytest.mark.integration
@pytest.mark.slow
def test_every_readme_command_runs_verbatim_after_make_run(after_make_run):
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
               XDG_CACHE_HOME=str(after_make_run / ".cache"))
    failed = []
    for cmd in readme_commands():
        r = subprocess.run(["bash", "-c", cmd], cwd=after_make_run, env=env, capture_output=True, text=True, timeout=900)
        ok = r.returncode == 0 or (cmd.startswith("sddt gate ") and "--write-baseline" not in cmd and r.returncode == 1)
        if not ok:
            failed.append(f"{cmd}\n  exit {r.returncode}: {r.stderr.strip()[-400:]}")
    assert not failed, "\n".join(failed)
    run = after_make_run / "runs/default"
    for p in ("plans_normal.mcap", "evaluate/evaluation.json", "validate-quick/report.json", "baseline.json",
              "gates-quick/junit.xml", "viz-again/planner.rrd", "deployable-again/manifest.json"):
        assert (run / p).is_file(), p


@pytest.mark.integration
@pytest.mark.slow
def test_the_smoke_pipeline_in_another_directory_gives_the_same_manifest_digest(after_make_run, tmp_path):
    """The artifact's digest is a function of its inputs, not of where or when it was built: the same
    preset run from scratch in another directory (another absolute path, another clock) exports a
    deployable with the same manifest digest and byte-identical files."""
    import json

    r = subprocess.run([sys.executable, "-m", "toolchain.cli", "pipeline", "--preset", "smoke", "--out", str(tmp_path / "elsewhere"),
                        "--until", "export", "--quiet"], cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "elsewhere/stages/validate").exists()        # --until export stopped there
    a = json.loads((after_make_run / "runs/default/deployable/manifest.json").read_text())
    b = json.loads((tmp_path / "elsewhere/deployable/manifest.json").read_text())
    assert a["manifest_sha256"] == b["manifest_sha256"]
    assert a["files"] == b["files"]
