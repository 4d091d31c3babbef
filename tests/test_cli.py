"""Integration: the real `sddt` console script, end to end on a tiny data set."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from toolchain import cli

pytestmark = pytest.mark.integration


def sddt_cmd() -> list[str]:
    exe = Path(sys.executable).parent / "sddt"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "toolchain.cli"]


def sddt(*args, check=True):
    r = subprocess.run(sddt_cmd() + [str(a) for a in args], capture_output=True, text=True, timeout=600)
    if check:
        assert r.returncode == 0, r.stderr
    return r


@pytest.mark.parametrize("argv", [[], ["data"], ["data", "synth"], ["data", "build"], ["data", "inspect"], ["data", "validate"],
                                  ["train-teacher"], ["distill"], ["quantize"], ["export"], ["profile"], ["profile", "list"],
                                  ["profile", "show"], ["profile", "calibrate"], ["validate"], ["gate"], ["plan"], ["evaluate"],
                                  ["viz"], ["pipeline"]])
def test_help_everywhere(argv):
    r = sddt(*argv, "--help")
    assert "usage: sddt" in r.stdout


def test_synth_build_inspect_validate(tmp_path):
    logs, ds = tmp_path / "logs", tmp_path / "ds"
    r = sddt("data", "synth", "--out", logs, "--minutes", "0.6", "--log-seconds", "12", "--seed", "5", "--unpaired", "--json", "--quiet")
    synth = json.loads(r.stdout)
    assert len(synth["logs"]) == 3 and synth["frames"] == 360
    files = sorted(logs.glob("*.mcap"))
    assert len(files) == 3 and (logs / "synth_manifest.json").exists()
    r = sddt("data", "build", logs, "--out", ds, "--json", "--quiet", "--val-fraction", "0.3", "--test-fraction", "0.3")
    built = json.loads(r.stdout)
    assert sum(s["samples"] for s in built["splits"].values()) > 0
    assert (ds / "manifest.json").exists() and (ds / "normalization.json").exists()
    r = sddt("data", "inspect", files[0], "--json")
    info = json.loads(r.stdout)
    assert info["frames"] == 120 and info["topics"]["/ego/state"]["messages"] == 120
    r = sddt("data", "validate", files[0], "--json")
    assert json.loads(r.stdout)["ok"] is True
    # human output too
    assert "style mix" in sddt("data", "inspect", files[0]).stdout
    # a second synth into the same directory replaces its own output, never foreign files
    (logs / "notes.txt").write_text("mine")
    r = sddt("data", "synth", "--out", logs, "--minutes", "0.6", "--log-seconds", "12", check=False)
    assert r.returncode == 2 and "not a synth output directory" in r.stderr
    assert (logs / "notes.txt").read_text() == "mine"
    shutil.rmtree(ds)


def test_internal_errors_exit_3_with_a_log(tmp_path, monkeypatch, capsys):
    from toolchain import cli
    from toolchain.cli import data

    monkeypatch.setenv("SDDT_LOG_DIR", str(tmp_path))
    monkeypatch.setattr(data, "cmd_data_validate", lambda args: 1 / 0)  # build_parser binds it at call time
    assert cli.main(["data", "validate", "x.mcap"]) == 3
    err = capsys.readouterr().err
    logs = list(tmp_path.glob("error-*.log"))
    assert len(logs) == 1 and str(logs[0]) in err and "ZeroDivisionError" in logs[0].read_text()
    assert len(err.strip().splitlines()) == 1


def test_plan_writes_plans_the_stock_reader_reads(smoke_run, one_log, tmp_path):
    import jsonschema
    from mcap.reader import make_reader

    out_dir, _, _ = smoke_run
    plans = tmp_path / "plans.mcap"
    r = sddt("plan", "--model", out_dir / "model", "--log", one_log, "--style", "aggressive", "--out", plans,
             "--steps", "3", "--candidates", "4", "--every", "40", "--json", "--quiet")
    s = json.loads(r.stdout)
    assert s["frames"] >= 3 and plans.exists()
    seen = {}
    with open(plans, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for sch, ch, msg in reader.iter_messages():
            obj = json.loads(msg.data)
            jsonschema.Draft202012Validator(json.loads(sch.data)).validate(obj)
            seen[ch.topic] = seen.get(ch.topic, 0) + 1
            if ch.topic == "/plan/selected":
                assert len(obj["poses"]) == 50 and obj["style"] == "aggressive" and obj["sampler"] == "ddim"
            if ch.topic == "/plan/candidates":
                assert len(obj["candidates"]) == 4
            if ch.topic == "/plan/guidance":
                assert len(obj["steps"]) == 3 and obj["mode"] == "dynamic"
    assert seen["/plan/selected"] == seen["/plan/candidates"] == seen["/plan/guidance"] == s["frames"]
    bad = sddt("plan", "--model", out_dir / "model", "--log", one_log, "--style", "sporty", "--out", tmp_path / "x.mcap", check=False)
    assert bad.returncode == 2 and "unknown style" in bad.stderr and not (tmp_path / "x.mcap").exists()
    bad = sddt("plan", "--model", tmp_path, "--log", one_log, "--style", "normal", "--out", tmp_path / "x.mcap", check=False)
    assert bad.returncode == 2 and "not a checkpoint" in bad.stderr


def test_distill_then_evaluate_teacher_and_student_side_by_side(smoke_run, dataset_dir, tmp_path):
    out_dir, _, _ = smoke_run
    run = tmp_path / "student"
    r = sddt("distill", "--teacher", out_dir / "model", "--data", dataset_dir, "--out", run, "--preset", "smoke",
             "--report-scenes", "4", "--no-ddpm", "--json", "--quiet")
    s = json.loads(r.stdout)
    assert s["steps"] == 30 and (run / "model" / "checkpoint.json").exists() and s["cache"]["reused"] is False
    rep = json.loads((run / "report.json").read_text())
    assert rep["ratios"]["denoiser_step_flops"] > 1 and rep["fidelity"]["scenes"] == 4
    again = json.loads(sddt("distill", "--teacher", out_dir / "model", "--data", dataset_dir, "--out", run, "--preset", "smoke",
                            "--resume", "--json", "--quiet").stdout)
    assert again["resumed_from"] == 30 and again["cache"]["reused"] is True
    ev = tmp_path / "eval"
    r = sddt("evaluate", "--model", out_dir / "model", "--model", run / "model", "--data", dataset_dir, "--planners", "sdd,idm",
             "--duration", "3", "--steps", "3", "--candidates", "2", "--out", ev, "--record", tmp_path / "rec", "--json", "--quiet")
    res = json.loads(r.stdout)
    assert set(res["planners"]) == {"teacher DDIM-3", "student DDIM-3", "idm"}
    for p in res["planners"].values():
        assert 0 <= p["overall"]["pdms"] <= 100 and p["overall"]["scenarios"] == res["scenarios"]
    assert (ev / "evaluation.md").read_text().count("| student DDIM-3 |") == 3     # Table I, Table II, style alignment
    assert len(list((tmp_path / "rec").glob("student_DDIM-3/*.mcap"))) == res["scenarios"]
    # the teacher is not a student and a directory is not a checkpoint
    bad = sddt("distill", "--teacher", run / "model", "--data", dataset_dir, "--out", tmp_path / "x", "--preset", "smoke", check=False)
    assert bad.returncode == 2 and "is not an SDD teacher" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    bad = sddt("evaluate", "--model", tmp_path, "--data", dataset_dir, check=False)
    assert bad.returncode == 2 and "not a checkpoint" in bad.stderr
    bad = sddt("evaluate", "--model", out_dir / "model", "--data", dataset_dir, "--style", "sporty", check=False)
    assert bad.returncode == 2 and "unknown style" in bad.stderr


def test_quantize_export_then_plan_and_evaluate_the_deployable(smoke_run, dataset_dir, one_log, tmp_path):
    out_dir, _, _ = smoke_run
    cfg = tmp_path / "q.toml"
    cfg.write_text("[quantize]\ncalib_scenes = 4\ncalib_batch = 4\ncandidates = 4\nsensitivity_scenes = 4\nreport_scenes = 4\n")
    q = tmp_path / "q"
    s = json.loads(sddt("quantize", "--student", out_dir / "model", "--data", dataset_dir, "--out", q, "--config", cfg,
                        "--json", "--quiet").stdout)
    assert s["precision_counts"]["int8"] + s["precision_counts"]["fp16"] > 0 and (q / "report.md").exists()
    art = tmp_path / "art"
    e = json.loads(sddt("export", "--quantized", q, "--out", art, "--json", "--quiet").stdout)
    assert set(e["files"]) == {"weights.safetensors", "encoder.pt2", "denoiser_step.pt2", "quantize_report.json"}
    manifest = json.loads((art / "manifest.json").read_text())
    assert manifest["timesteps"][0] == 999 and len(manifest["timesteps"]) == 15 and manifest["manifest_sha256"]
    r = json.loads(sddt("plan", "--artifact", art, "--log", one_log, "--style", "normal", "--out", tmp_path / "p.mcap",
                        "--every", "40", "--candidates", "4", "--json", "--quiet").stdout)
    assert r["frames"] > 0 and (tmp_path / "p.mcap").exists()
    v = json.loads(sddt("viz", "--log", one_log, "--model", out_dir / "model", "--artifact", art, "--out", tmp_path / "viz",
                        "--every", "80", "--candidates", "4", "--json", "--quiet").stdout)      # teacher and deployable side by side
    assert set(v["models"]) == {"teacher", "deployable"} and (tmp_path / "viz" / "models.png").is_file()
    assert v["recording"]["models"] == ["teacher", "deployable"]
    r = sddt("evaluate", "--artifact", art, "--model", out_dir / "model", "--data", dataset_dir, "--planners", "sdd",
             "--duration", "2", "--candidates", "4", "--json", "--quiet")
    assert {"teacher DDIM-15", "deployable INT8/FP16 DDIM-15"} <= set(json.loads(r.stdout)["planners"])
    # the deployable samples only its stored DDIM timesteps; a damaged artifact is refused with one line
    bad = sddt("plan", "--artifact", art, "--log", one_log, "--style", "normal", "--out", tmp_path / "x.mcap", "--sampler", "ddpm", check=False)
    assert bad.returncode == 2 and "stored timesteps" in bad.stderr
    w = art / "weights.safetensors"
    data = bytearray(w.read_bytes())
    data[len(data) // 2] ^= 0xFF
    w.write_bytes(bytes(data))
    bad = sddt("plan", "--artifact", art, "--log", one_log, "--style", "normal", "--out", tmp_path / "x.mcap", check=False)
    assert bad.returncode == 2 and "weights.safetensors" in bad.stderr and "SHA-256" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.mcap").exists()
    bad = sddt("export", "--quantized", tmp_path, "--out", tmp_path / "y", check=False)
    assert bad.returncode == 2 and "not a quantized model" in bad.stderr
    # validate (no bank: no tiers) and gate: the tier gates fail closed; a latency-only gate file passes
    sddt("export", "--quantized", q, "--out", art, "--quiet")
    val = tmp_path / "val"
    r = json.loads(sddt("validate", "--artifact", art, "--teacher", out_dir / "model", "--data", dataset_dir, "--out", val,
                        "--no-closed-loop", "--scenes", "2", "--runs", "2", "--json", "--quiet").stdout)
    assert set(r["latency"]["target"]["stages"]) == {"input", "encoder", "denoise", "selection"}
    assert {"orin-agx-64gb-maxn", "orin-nano-8gb"} <= set(r["latency"]["targets"]) and (val / "report.md").exists()
    g = sddt("gate", "--report", val / "report.json", "--out", tmp_path / "g1", check=False)
    assert g.returncode == 1 and "fidelity.closed_loop_pdms_delta" in g.stdout
    junit = (tmp_path / "g1" / "junit.xml").read_text()
    assert 'name="fidelity.closed_loop_pdms_delta"' in junit and "<failure" in junit
    lat = tmp_path / "lat.toml"
    lat.write_text('[[gate]]\nname = "latency.total"\nmetric = "latency.target.total_ms"\nmax = 93.0\n'
                   '[[regression]]\nmetric = "latency.target.total_ms"\nbetter = "lower"\ntolerance = 0.1\n')
    sddt("gate", "--report", val / "report.json", "--write-baseline", tmp_path / "base.json")
    g = sddt("gate", "--report", val / "report.json", "--out", tmp_path / "g2", "--gates", lat, "--baseline", tmp_path / "base.json")
    assert "PASS" in g.stdout
    bad = sddt("gate", "--report", tmp_path / "q.toml", "--out", tmp_path / "g3", check=False)
    assert bad.returncode == 2 and "not a JSON report" in bad.stderr


def test_verbose_logs_diagnostics_and_quiet_default_logs_none(capsys, monkeypatch):
    from toolchain.compile_cache import resolve_engine

    monkeypatch.setenv("SDDT_VERBOSE", "")          # restored (unset) after the test, whatever setup_logging sets
    parser = cli.build_parser()
    assert parser.parse_args(["-v", "profile", "list"]).verbose is True
    assert parser.parse_args(["gate", "--report", "r.json", "--out", "o", "--verbose"]).verbose is True
    assert getattr(parser.parse_args(["gate", "--report", "r.json", "--out", "o"]), "verbose", False) is False
    cli.setup_logging(False)
    resolve_engine("auto", "cpu", deployable=True)
    assert "DEBUG" not in capsys.readouterr().err
    cli.setup_logging(True)
    resolve_engine("auto", "cpu", deployable=False)
    assert "sddt DEBUG toolchain.compile_cache: engine: asked auto" in capsys.readouterr().err
    assert os.environ["SDDT_VERBOSE"] == "1"         # the processes a verbose command starts log too
    monkeypatch.setenv("SDDT_VERBOSE", "")
    cli.setup_logging(False)


def test_the_command_line_starts_without_importing_torch():
    """`sddt --help` and the parser stay quick: torch and the models load only in the commands that use them."""
    r = subprocess.run([sys.executable, "-c", "import sys, toolchain.cli as c; c.build_parser(); "
                        "print(sorted(m for m in ('torch', 'cv2', 'rerun') if m in sys.modules))"],
                       capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"


def test_a_device_this_torch_does_not_have_is_a_usage_error(capsys):
    import torch

    parser = cli.build_parser()
    bad = ["gpu"] + ([] if torch.cuda.is_available() else ["cuda"])
    for d in bad:
        with pytest.raises(SystemExit) as e:
            parser.parse_args(["plan", "--artifact", "a", "--log", "l.mcap", "--style", "normal", "--out", "o.mcap", "--device", d])
        assert e.value.code == 2 and "--device" in capsys.readouterr().err
    assert parser.parse_args(["train-teacher", "--data", "d", "--out", "o", "--device", "cpu"]).device == "cpu"
