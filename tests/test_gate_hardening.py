"""`sddt gate` fails closed and never crashes on bad input: every bad gates
file, report, baseline or output path is exit 2 with one line naming the file, a gate that fails
is exit 1, and nothing the command reads is touched. Also the other inputs of that fault that
crashed (exit 3): `--data` a regular file, a dataset manifest or checkpoint.json without the keys
the loaders read, an empty val split in `validate`, and outputs / inputs checked before the work."""

from __future__ import annotations

import copy
import json
import os
import shutil
from pathlib import Path

import pytest

from toolchain.cli import main
from toolchain.errors import InputError
from toolchain.gate import physical_range

def _iv(mean: float, half: float, n: int = 2000) -> dict:
    """An interval metric as the evaluation reports it."""
    return {"mean": mean, "ci_low": mean - half, "ci_high": mean + half, "half_width": half, "n": n}


REPORT = {
    "kind": "sdd-validate-report",
    "artifact": {"ddim_steps": 15, "weights_bytes": 500_000, "size_ratio": 3.4},
    "latency": {"target": {"total_ms": 20.0, "stages": {s: {"ms": 2.0} for s in ("input", "encoder", "denoise", "selection")}},
                "host": {"deployable": {"total": {"p50": 12.0}}, "deployable_compiled": {"total_scaled": {"p50": 14.0}}}},
    "fidelity": {"open_loop": {"ade_m": {"median": 0.5}, "fde_m": {"median": 1.2}, "ade_to_student_m": {"median": 0.05}},
                 "one_shot": {"deltas": {"deployable": {"pdms": _iv(-0.1, 0.3), "collision_rate": _iv(0.0, 0.4)}},
                              "planners": {"deployable": {"pdms": _iv(80.0, 1.0)}}},
                 "closed_loop": {"deltas": {"deployable": {"pdms": _iv(0.2, 0.6), "collision_rate": _iv(0.0, 0.5)}},
                                 "planners": {"deployable": {"pdms": _iv(50.0, 2.0)}}},
                 "style_ordering_holds": True},
}
ONE_GATE = '[[gate]]\nname = "latency.total"\nmetric = "latency.target.total_ms"\nmax = 93.0\n'


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def snapshot(root: Path) -> dict:
    return {p: (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def report_with(**edits) -> dict:
    """REPORT with dotted-path edits (`a__b__c=v` sets a.b.c)."""
    r = copy.deepcopy(REPORT)
    for dotted, v in edits.items():
        *head, leaf = dotted.split("__")
        cur = r
        for k in head:
            cur = cur[k]
        cur[leaf] = v
    return r


def put(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return path


def assert_one_line(code, err, expect_code, path, words):
    assert code == expect_code, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sddt: error: ") and "Traceback" not in err, err
    assert str(path) in lines[0], err
    assert words.lower() in lines[0].lower(), err


# ---- the report (and baseline) ---------------------------------------------------------------------
def _minus_one():
    r = copy.deepcopy(REPORT)
    r["latency"]["target"]["total_ms"] = -1
    for s in r["latency"]["target"]["stages"].values():
        s["ms"] = -1
    r["fidelity"]["open_loop"]["ade_m"]["median"] = -1
    r["fidelity"]["open_loop"]["fde_m"]["median"] = -1
    r["fidelity"]["open_loop"]["ade_to_student_m"]["median"] = -1
    r["artifact"]["weights_bytes"] = -1
    return r


def _dup_key():
    bad = report_with(latency__target__total_ms=500.0)        # the first, failing value; the second would pass
    text = json.dumps(bad)[:-1] + ', "latency": ' + json.dumps(REPORT["latency"]) + "}"
    return text


REPORT_CASES = {
    "all-minus-one": (lambda: _minus_one(), "physical range"),
    "latency-minus-one": (lambda: report_with(latency__target__total_ms=-1.0), "physical range"),
    "ade-minus-one": (lambda: report_with(fidelity__open_loop__ade_to_student_m__median=-1), "physical range"),
    "bytes-minus-one": (lambda: report_with(artifact__weights_bytes=-1), "physical range"),
    "pdms-delta-150": (lambda: report_with(fidelity__one_shot__deltas__deployable__pdms=_iv(150.0, 1.0)), "physical range"),
    "collision-delta-200": (lambda: report_with(fidelity__closed_loop__deltas__deployable__collision_rate=_iv(200.0, 1.0)), "physical range"),
    "style-ordering-1": (lambda: report_with(fidelity__style_ordering_holds=1), "not true or false"),
    "bool-for-number": (lambda: report_with(artifact__ddim_steps=True), "boolean"),
    "string-metric": (lambda: report_with(latency__target__total_ms="20"), "not a number"),
    "duplicate-key": (_dup_key, "appears twice"),
    "401-digits": (lambda: report_with(artifact__weights_bytes=int("9" * 401)), "int64"),
    "nested-100000": (lambda: '{"kind": "sdd-validate-report", "x": ' + "[" * 100_000 + "]" * 100_000 + "}", "nested"),
    "nan": (lambda: report_with(fidelity__open_loop__ade_to_student_m__median=float("nan")), "not a finite number"),
    "not-a-report": (lambda: {"kind": "something-else"}, "not a `sddt validate` report"),
}


@pytest.mark.parametrize("case", sorted(REPORT_CASES))
def test_bad_report_is_exit_2_naming_it(tmp_path, capsys, case):
    make, words = REPORT_CASES[case]
    rep = put(tmp_path / "report.json", make())
    before = snapshot(tmp_path)
    code, _, err = run(capsys, "gate", "--report", rep, "--out", tmp_path / "g")
    assert_one_line(code, err, 2, rep, words)
    assert snapshot(tmp_path) == before                   # nothing written, the report untouched


@pytest.mark.parametrize("case", ["latency-minus-one", "duplicate-key", "nan", "401-digits"])
def test_bad_baseline_is_exit_2_naming_it(tmp_path, capsys, case):
    make, words = REPORT_CASES[case]
    rep = put(tmp_path / "report.json", REPORT)
    base = put(tmp_path / "base.json", make())
    before = snapshot(tmp_path)
    code, _, err = run(capsys, "gate", "--report", rep, "--baseline", base, "--out", tmp_path / "g")
    assert_one_line(code, err, 2, base, words)
    assert snapshot(tmp_path) == before


def test_write_baseline_from_a_nan_report_is_exit_2(tmp_path, capsys):
    rep = put(tmp_path / "report.json", report_with(fidelity__open_loop__ade_m__median=float("nan")))
    before = snapshot(tmp_path)
    code, _, err = run(capsys, "gate", "--report", rep, "--write-baseline", tmp_path / "base.json")
    assert_one_line(code, err, 2, rep, "not a finite number")
    assert snapshot(tmp_path) == before


# ---- the gates file --------------------------------------------------------------------------------
GATES_CASES = {
    "empty-file": ("", "nothing to check"),
    "gate-empty-list": ("gate = []\n", "nothing to check"),
    "gate-as-table": ('[gate]\nname = "a"\nmetric = "latency.target.total_ms"\nmax = 93.0\n', "array of tables"),
    "gate-list-of-ints": ("gate = [1, 2]\n", "not a table"),
    "max-string": (ONE_GATE.replace("max = 93.0", 'max = "93"'), "finite number"),
    "max-table": (ONE_GATE.replace("max = 93.0", "max = {a = 1}"), "finite number"),
    "max-nan": (ONE_GATE.replace("max = 93.0", "max = nan"), "finite number"),
    "max-inf": (ONE_GATE.replace("max = 93.0", "max = inf"), "finite number"),
    "max-bool": (ONE_GATE.replace("max = 93.0", "max = true"), "finite number"),
    "equals-number": ('[[gate]]\nname = "s"\nmetric = "fidelity.style_ordering_holds"\nequals = 1\n', "true or false"),
    "equals-string": ('[[gate]]\nname = "s"\nmetric = "fidelity.style_ordering_holds"\nequals = "true"\n', "true or false"),
    "tolerance-lots": (ONE_GATE + '[[regression]]\nmetric = "latency.target.total_ms"\nbetter = "lower"\ntolerance = "lots"\n',
                       "tolerance"),
    "tolerance-negative": (ONE_GATE + '[[regression]]\nmetric = "latency.target.total_ms"\nbetter = "lower"\ntolerance = -0.1\n',
                           "tolerance"),
    "absolute-nan": (ONE_GATE + '[[regression]]\nmetric = "latency.target.total_ms"\nbetter = "lower"\nabsolute = nan\n',
                     "absolute"),
    "range-one-number": (ONE_GATE + "range = [1]\n", "range"),
    "range-reversed": (ONE_GATE + "range = [10, 0]\n", "range"),
    "duplicate-toml-key": (ONE_GATE + "max = 90.0\n", "cannot read"),
    "duplicate-gate-name": (ONE_GATE + ONE_GATE, "defined twice"),
    "only-regressions-no-baseline": ('[[regression]]\nmetric = "latency.target.total_ms"\nbetter = "lower"\ntolerance = 0.1\n',
                                     "no --baseline"),
    "unknown-key": (ONE_GATE + "maximum = 3\n", "exactly one of"),
}


@pytest.mark.parametrize("case", sorted(GATES_CASES))
def test_bad_gates_file_is_exit_2_naming_it(tmp_path, capsys, case):
    text, words = GATES_CASES[case]
    rep = put(tmp_path / "report.json", REPORT)
    gates = put(tmp_path / "gates.toml", text)
    before = snapshot(tmp_path)
    code, _, err = run(capsys, "gate", "--report", rep, "--gates", gates, "--out", tmp_path / "g")
    assert_one_line(code, err, 2, gates, words)
    assert snapshot(tmp_path) == before


def test_an_explicit_range_in_the_gates_file_applies(tmp_path, capsys):
    rep = put(tmp_path / "report.json", report_with(latency__target__total_ms=20.0))
    gates = put(tmp_path / "gates.toml", ONE_GATE + "range = [30.0, 200.0]\n")
    code, _, err = run(capsys, "gate", "--report", rep, "--gates", gates, "--out", tmp_path / "g")
    assert_one_line(code, err, 2, rep, "physical range [30, 200]")


# ---- outputs never replace inputs ----------------------------------------------------------------
def _report_in_out(tmp):
    out = tmp / "o"
    return ["--report", put(out / "gates.json", REPORT), "--out", out], out / "gates.json", "replace"


def _gates_in_out(tmp):
    out = tmp / "o"
    return (["--report", put(tmp / "r.json", REPORT), "--gates", put(out / "gates.md", ONE_GATE), "--out", out],
            out / "gates.md", "replace")


def _baseline_in_out(tmp):
    out = tmp / "o"
    return (["--report", put(tmp / "r.json", REPORT), "--baseline", put(out / "junit.xml", REPORT), "--out", out],
            out / "junit.xml", "replace")


def _baseline_onto_report(tmp):
    r = put(tmp / "r.json", REPORT)
    return ["--report", r, "--write-baseline", r], r, "replace"


def _baseline_onto_hard_link(tmp):
    r = put(tmp / "r.json", REPORT)
    os.link(r, tmp / "link.json")
    return ["--report", r, "--write-baseline", tmp / "link.json"], tmp / "link.json", "replace"


def _baseline_onto_gates(tmp):
    g = put(tmp / "g.toml", ONE_GATE)
    return ["--report", put(tmp / "r.json", REPORT), "--gates", g, "--write-baseline", g], g, "replace"


def _baseline_onto_dir(tmp):
    (tmp / "d").mkdir()
    return ["--report", put(tmp / "r.json", REPORT), "--write-baseline", tmp / "d"], tmp / "d", "not a regular file"


def _out_is_a_file(tmp):
    f = put(tmp / "out.txt", "keep me\n")
    return ["--report", put(tmp / "r.json", REPORT), "--out", f], f, "not a directory"


def _out_under_a_file(tmp):
    f = put(tmp / "out.txt", "keep me\n")
    return ["--report", put(tmp / "r.json", REPORT), "--out", f / "sub"], f / "sub", "cannot create"


OUTPUT_CASES = {"report-in-out": _report_in_out, "gates-in-out": _gates_in_out, "baseline-in-out": _baseline_in_out,
                "write-baseline-onto-report": _baseline_onto_report, "write-baseline-onto-hard-link": _baseline_onto_hard_link,
                "write-baseline-onto-gates": _baseline_onto_gates, "write-baseline-onto-dir": _baseline_onto_dir,
                "out-is-a-file": _out_is_a_file, "out-under-a-file": _out_under_a_file}


@pytest.mark.parametrize("case", sorted(OUTPUT_CASES))
def test_outputs_that_would_replace_inputs_are_refused(tmp_path, capsys, case):
    argv, path, words = OUTPUT_CASES[case](tmp_path)
    before = snapshot(tmp_path)
    code, _, err = run(capsys, "gate", *argv)
    assert_one_line(code, err, 2, path, words)
    assert snapshot(tmp_path) == before


# ---- what still passes and fails --------------------------------------------------------------------
def test_a_good_report_passes_the_default_gates_and_a_real_failure_is_exit_1(tmp_path, capsys):
    rep = put(tmp_path / "r.json", REPORT)
    code, out, err = run(capsys, "gate", "--report", rep, "--out", tmp_path / "g")
    assert code == 0 and "PASS (15 of 15)" in out, (out, err)
    code, _, _ = run(capsys, "gate", "--report", rep, "--write-baseline", tmp_path / "base.json")
    assert code == 0 and json.loads((tmp_path / "base.json").read_text()) == REPORT
    slow = put(tmp_path / "slow.json", report_with(latency__target__total_ms=100.0, fidelity__style_ordering_holds=False))
    before = {p: p.read_bytes() for p in (rep, slow, tmp_path / "base.json")}
    code, out, err = run(capsys, "gate", "--report", slow, "--baseline", tmp_path / "base.json", "--out", tmp_path / "g2")
    assert code == 1, err
    assert "latency.total" in out and "fidelity.style_ordering" in out and "regression.latency.target.total_ms" in out
    assert {p: p.read_bytes() for p in before} == before
    assert {p.name for p in (tmp_path / "g2").iterdir()} == {"gates.json", "gates.md", "junit.xml"}


def test_missing_metrics_still_fail_closed(tmp_path, capsys):
    r = copy.deepcopy(REPORT)
    del r["fidelity"]["closed_loop"]
    rep = put(tmp_path / "r.json", r)
    code, out, _ = run(capsys, "gate", "--report", rep, "--out", tmp_path / "g")
    assert code == 1 and "fidelity.closed_loop_pdms_delta" in out and "fidelity.collision_rate_delta" in out


@pytest.mark.parametrize("metric,expected", [
    ("latency.target.total_ms", (0, float("inf"))), ("latency.target.stages.denoise.ms", (0, float("inf"))),
    ("latency.host.deployable.total.p50", (0, float("inf"))), ("fidelity.open_loop.ade_m.median", (0, float("inf"))),
    ("artifact.weights_bytes", (0, float("inf"))), ("artifact.ddim_steps", (0, float("inf"))),
    ("fidelity.closed_loop.deployable.pdms", (0, 100)), ("fidelity.closed_loop.delta.pdms", (-100, 100)),
    ("fidelity.closed_loop.deployable.collision_rate", (0, 1)), ("fidelity.closed_loop.delta.collision_rate", (-1, 1)),
    ("latency.host.deployable.relative_error.total", None), ("fidelity.style_ordering_holds", None),
])
def test_physical_ranges_from_metric_names(metric, expected):
    assert physical_range(metric) == (None if expected is None else tuple(float(x) for x in expected))


# ---- the other inputs of fault 9 -----------------------------------------------------------------
def _manifest_dir(tmp: Path, dataset_dir: Path, edit) -> Path:
    m = json.loads((dataset_dir / "manifest.json").read_text())
    edit(m)
    d = tmp / "ds"
    put(d / "manifest.json", m)
    return d


def test_data_given_a_regular_file_is_exit_2(tmp_path, capsys):
    f = put(tmp_path / "data.txt", "not a dataset\n")
    code, _, err = run(capsys, "evaluate", "--planners", "idm", "--data", f, "--duration", "2", "--per-log", "1", "--quiet")
    assert_one_line(code, err, 2, f, "not a dataset directory")


@pytest.mark.parametrize("key", ["splits", "config", "sources"])
def test_dataset_manifest_without_keys_is_exit_2(tmp_path, capsys, dataset_dir, key):
    d = _manifest_dir(tmp_path, dataset_dir, lambda m: m.pop(key))
    before = snapshot(tmp_path)
    code, _, err = run(capsys, "evaluate", "--planners", "idm", "--data", d, "--duration", "2", "--per-log", "1", "--quiet")
    assert_one_line(code, err, 2, d / "manifest.json", f"`{key}`")
    assert snapshot(tmp_path) == before


def test_dataset_manifest_schema_is_checked_where_it_is_read(tmp_path, dataset_dir):
    from toolchain.dataset.loader import read_manifest

    for edit, words in [(lambda m: m["splits"].pop("val"), "splits.val"),
                        (lambda m: m["splits"]["train"].__setitem__("shards", [1]), "shard"),
                        (lambda m: m["splits"]["train"]["shards"][0].__setitem__("file", "../../etc/passwd"), "shard"),
                        (lambda m: m["splits"]["val"].__setitem__("samples", "many"), "count")]:
        d = _manifest_dir(tmp_path, dataset_dir, edit)
        with pytest.raises(InputError, match=words):
            read_manifest(d)
        shutil.rmtree(d)


@pytest.fixture()
def teacher_copy(smoke_run, tmp_path):
    out, _, _ = smoke_run
    d = tmp_path / "model"
    shutil.copytree(out / "model", d)
    return d


def _edit_ckpt(d: Path, edit) -> Path:
    meta = json.loads((d / "checkpoint.json").read_text())
    edit(meta)
    (d / "checkpoint.json").write_text(json.dumps(meta))
    return d


@pytest.mark.parametrize("case", ["no-schedule", "files-list", "files-entry-int", "schedule-bogus", "file-outside"])
def test_checkpoint_json_schema_is_exit_2(tmp_path, capsys, teacher_copy, one_log, case):
    edits = {"no-schedule": lambda m: m.pop("schedule"),
             "files-list": lambda m: m.__setitem__("files", [1]),
             "files-entry-int": lambda m: m["files"].__setitem__("model", 1),
             "schedule-bogus": lambda m: m.__setitem__("schedule", {"steps": "many"}),
             "file-outside": lambda m: m["files"]["model"].__setitem__("file", "../model.safetensors")}
    d = _edit_ckpt(teacher_copy, edits[case])
    before = snapshot(tmp_path)
    code, _, err = run(capsys, "plan", "--model", d, "--log", one_log, "--style", "normal", "--out", tmp_path / "p.mcap",
                       "--every", "50", "--candidates", "2", "--quiet")
    assert_one_line(code, err, 2, d / "checkpoint.json", "")
    assert snapshot(tmp_path) == before


def test_validate_checks_its_inputs_before_the_work(tmp_path, capsys, dataset_dir):
    nowhere = tmp_path / "nowhere"                       # the artifact and teacher are never reached
    common = ["validate", "--artifact", nowhere, "--teacher", nowhere, "--scenes", "1", "--runs", "1", "--no-closed-loop"]
    # an empty val split
    d = _manifest_dir(tmp_path, dataset_dir, lambda m: m["splits"].__setitem__("val", dict(m["splits"]["val"], samples=0, shards=[])))
    code, _, err = run(capsys, *common, "--data", d, "--out", tmp_path / "v")
    assert_one_line(code, err, 2, d, "val split is empty")
    # a bad --student
    bad_student = tmp_path / "student"
    bad_student.mkdir()
    code, _, err = run(capsys, *common, "--data", dataset_dir, "--student", bad_student, "--out", tmp_path / "v")
    assert_one_line(code, err, 2, bad_student, "not a checkpoint")
    # --out an existing file
    f = put(tmp_path / "v.txt", "keep me\n")
    code, _, err = run(capsys, *common, "--data", dataset_dir, "--out", f)
    assert_one_line(code, err, 2, f, "not a directory")
    assert f.read_text() == "keep me\n" and not (tmp_path / "v").exists()


def test_validate_refuses_a_bank_budget_or_gates_profile_it_cannot_use_before_the_work(tmp_path, capsys, dataset_dir):
    """The sequential gates need scenes: a bank with fewer than the gates profile's minimum, a
    one-shot budget below one chunk and a gates profile that does not exist are one line, exit 2,
    before any model is read (the artifact and teacher are never reached)."""
    from dataclasses import replace

    from toolchain.evaluation.bank import BANK_PRESETS, build_bank

    bank = tmp_path / "bank"
    build_bank(replace(BANK_PRESETS["smoke"], seed=97, scenes=3, closed_loop=0), bank, workers=1, quiet=True)
    nowhere = tmp_path / "nowhere"
    common = ["validate", "--artifact", nowhere, "--teacher", nowhere, "--data", dataset_dir, "--bank", bank, "--no-closed-loop",
              "--out", tmp_path / "v"]
    code, _, err = run(capsys, *common)
    assert_one_line(code, err, 2, bank, "fewer than the 20 the sequential gates")
    code, _, err = run(capsys, *common, "--gates", "smoke", "--max-scenes", "4")
    assert_one_line(code, err, 2, "--max-scenes 4", "below one chunk")
    code, _, err = run(capsys, *common, "--gates", "nosuch")
    assert_one_line(code, err, 2, "nosuch", "neither a gates profile")
    assert not (tmp_path / "v").exists()


def test_evaluate_out_on_an_existing_file_is_refused_before_the_evaluation(tmp_path, capsys, dataset_dir, monkeypatch):
    import toolchain.evaluation.evaluate as ev

    def no_work(*a, **k):
        raise AssertionError("the evaluation ran before --out was checked")
    monkeypatch.setattr(ev, "evaluate", no_work)
    f = put(tmp_path / "eval.txt", "keep me\n")
    code, _, err = run(capsys, "evaluate", "--planners", "idm", "--data", dataset_dir, "--out", f, "--quiet")
    assert_one_line(code, err, 2, f, "not a directory")
    assert f.read_text() == "keep me\n"
