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


PACKAGES = ("toolchain", "teacher", "student", "quant")


def _import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports anywhere in its body (function-level imports too)."""
    import ast

    mods = {}
    for pkg in PACKAGES:
        for f in (REPO / pkg).rglob("*.py"):
            name = ".".join(f.relative_to(REPO).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = f
    graph = {}
    for name, f in mods.items():
        out = set()
        for n in ast.walk(ast.parse(f.read_text())):
            if isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
                out |= {f"{n.module}.{a.name}" if f"{n.module}.{a.name}" in mods else n.module for a in n.names}
            elif isinstance(n, ast.Import):
                out |= {a.name for a in n.names}
        graph[name] = {d for d in out if d in mods and d != name}
    return graph


def test_no_import_cycles_not_even_through_function_level_imports():
    graph = _import_graph()
    assert "toolchain.geometry" in graph["toolchain.synth.traffic"]          # the graph sees imports
    state: dict[str, int] = {}
    cycles = []

    def visit(m, path):
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append(path[path.index(d):] + [d])
            elif d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_simulator_and_the_dataset_import_nothing_from_evaluation():
    graph = _import_graph()
    low = [m for m in graph if m.startswith(("toolchain.synth", "toolchain.logformat", "toolchain.geometry", "toolchain.dataset"))]
    assert not [(m, d) for m in low for d in graph[m] if d.startswith("toolchain.evaluation")]
