"""The pipeline runner: stages, content-addressed caching, resume, the run directory.

Run directory (`--out RUNDIR`, default runs/default):

    RUNDIR/pipeline.json        provenance and the last call's summary: resolved config, seeds,
                                versions, git commit, per stage: status, cached or run, time, key,
                                output digest, key numbers; the gate result and the exit code
    RUNDIR/config.json          the resolved configuration (preset + --config + flags)
    RUNDIR/logs/<stage>.log     one per stage: its summary, or the traceback of an internal error
    RUNDIR/stages/<stage>/      stage.json (the completion record, written last) and out/ (the
                                artifact): data/out/{logs,dataset}, teacher/out/model,
                                distill/out/{model,report.json}, quantize/out, export/out (the
                                deployable), viz/out/{planner.rrd,styles.png,models.png,viz.json},
                                validate/out/{report.json,report.md,figures/*.png},
                                gate/out/{gates.json,gates.md,junit.xml}
    RUNDIR/host/host.toml       this machine's host profile (`sddt profile calibrate`), measured once
                                before the validate stage first runs and kept; the validate stage's
                                key holds its content hash (or, when [validate] host_profile names
                                a file instead, that file's)
    RUNDIR/deployable           a relative link to stages/export/out
    RUNDIR/reports/             copies of the validate report (and its figures/), the gate outputs
                                and the viz renders (viz/)

Caching: a stage's key is the SHA-256 of its name, its code version, its config (the stage's TOML
table, resolved) and the output digests of the stages it reads. A stage is complete only when its
stage.json exists, names the current key, and its outputs still hash to the digest it recorded; so
a stage reruns when its config or an upstream artifact changed, and a half-written or edited output
is never taken for complete. `--force` reruns everything, `--from STAGE` that stage and those after
it, `--only STAGE` one stage (its inputs must be complete).

Resume: teacher training and distillation write checkpoints into their out/ as they go and continue
from the last one when the stage reruns under the same key (`kill -9` included); out/ of an
older key is removed first. The other stages write their outputs atomically (a temporary directory
renamed into place) and rerun from the start.
"""

from __future__ import annotations

import abc
import hashlib
import json
import logging
import os
import platform
import shutil
import sys
import time
import traceback
from dataclasses import asdict, replace
from pathlib import Path

from toolchain import __version__
from toolchain.atomic import atomic_file, finite, sha256_file, write_json
from toolchain.errors import InputError
from toolchain.gitrev import git_commit
from toolchain.pipeline import config as pc
from toolchain.pipeline.config import STAGE_CLASSES, STAGES, PipelineConfig, key_dict


def ancestors(stage: str) -> set[str]:
    """Every stage whose output `stage` reads, directly or through another stage (`--only` needs
    these complete, and only these: `--only bench` runs on a run directory with just its own inputs)."""
    out, todo = set(), list(STAGE_CLASSES[stage].READS)
    while todo:
        s = todo.pop()
        if s not in out:
            out.add(s)
            todo.extend(STAGE_CLASSES[s].READS)
    return out


class InternalStageError(Exception):
    def __init__(self, stage: str, log: Path, exc: BaseException):
        super().__init__(f"stage {stage} failed: {type(exc).__name__}: {exc} (traceback in {log})")
        self.stage, self.log = stage, log


def digest_tree(paths: list[Path], root: Path) -> str:
    """SHA-256 over (relative path, file SHA-256) of every file under `paths`, sorted."""
    h = hashlib.sha256()
    files = []
    for p in paths:
        if p.is_file():
            files.append(p)
        elif p.is_dir():
            files += [f for f in p.rglob("*") if f.is_file() and not f.name.endswith(".partial")]
        else:
            raise FileNotFoundError(p)
    for f in sorted(files, key=lambda f: f.relative_to(root).as_posix()):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + sha256_file(f).encode() + b"\n")
    return h.hexdigest()


def _canon(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


# ---- the stages ---------------------------------------------------------------------------------------
class Stage(abc.ABC):
    """One pipeline stage: reads upstream artifacts (paths), writes its own into `out`."""
    config: type = type(None)        # its config class in the stage table (toolchain/pipeline/config.py)
    resumable = False

    @property
    def name(self) -> str:
        return self.config.NAME

    def __init__(self, run: "Pipeline"):
        self.run = run
        self.cfg = run.cfg.stage(self.name)
        self.dir = run.root / "stages" / self.name
        self.out = self.dir / "out"

    def artifact_paths(self) -> list[Path]:
        return [self.out]

    @abc.abstractmethod
    def execute(self, quiet: bool) -> dict:
        """Run the stage into `self.out`; returns its key numbers for the summary."""

    def resolved(self) -> dict:
        """What the key hashes besides the upstream digests: the resolved config."""
        return key_dict(self.cfg)

    def path(self, stage: str, *parts) -> Path:
        return self.run.root / "stages" / stage / "out" / Path(*parts) if parts else self.run.root / "stages" / stage / "out"


class DataStage(Stage):
    config = pc.DataStage

    def artifact_paths(self):
        return [self.out / "dataset"] + sorted((self.out / "logs").glob("*.mcap"))

    def _configs(self):
        from toolchain.dataset.build import BuildConfig
        from toolchain.dataset.features import FeatureConfig
        from toolchain.synth.config import SynthConfig

        c = self.cfg
        try:
            scfg = SynthConfig(seed=c.seed, minutes=c.minutes, log_seconds=c.log_seconds, foxglove_topics=c.foxglove_topics)
            bcfg = BuildConfig(features=FeatureConfig(stride=c.stride, max_agents=c.max_agents), val_fraction=c.val_fraction,
                               test_fraction=c.test_fraction, split_seed=c.split_seed)
        except (TypeError, ValueError) as e:
            raise InputError(self.run.where, f"[data] {e}") from None
        return scfg, bcfg

    def resolved(self):
        self._configs()                      # bad values are bad input before anything is removed
        return key_dict(self.cfg)

    def execute(self, quiet):
        from toolchain.dataset.build import build
        from toolchain.synth.generate import synth

        c = self.cfg
        scfg, bcfg = self._configs()
        # in place (the dataset records where its logs are); out/ was emptied before, and the stage
        # counts as complete only once stage.json is written after both
        s = synth(scfg, self.out / "logs", workers=c.workers, quiet=quiet)
        m = build(self.out / "logs", self.out / "dataset", bcfg, workers=c.workers, quiet=quiet)
        return {"logs": len(s["logs"]), "minutes": s["driving_minutes"],
                **{f"{k}_samples": v["samples"] for k, v in m["splits"].items()}}


def _teacher_cfg(c):
    from teacher.config import ModelConfig
    from teacher.train import TrainConfig, _from, effective_config

    model, tcfg = effective_config(c.preset, None, c.steps)
    model = dict(model, **dict(c.model))
    bad = set(dict(c.model)) - {f for f in ModelConfig.__dataclass_fields__}
    if bad:
        raise InputError(None, f"[teacher.model] unknown keys {sorted(bad)}")
    if c.train:
        tcfg = _from(TrainConfig, dict(asdict(tcfg), **dict(c.train)), "[teacher.train]")
    return model, tcfg


class TeacherStage(Stage):
    config = pc.TeacherStage
    resumable = True

    def artifact_paths(self):
        return [self.out / "model"]

    def resolved(self):
        model, tcfg = _teacher_cfg(self.cfg)
        return {"model": model, "train": asdict(tcfg)}

    def execute(self, quiet):
        from teacher.train import train

        model, tcfg = _teacher_cfg(self.cfg)
        s = train(self.path("data", "dataset"), self.out, model, tcfg, resume=True, device=self.cfg.device, quiet=quiet)
        return {"steps": s["steps"], "resumed_from": s["resumed_from"], "parameters": s.get("parameters"),
                "loss": s.get("final_loss"), "val_loss": s.get("val_loss")}


def _distill_cfg(c):
    from student.config import DistillConfig, load_distill_preset
    from teacher.train import TrainConfig, _from

    sizes, tcfg, dcfg = load_distill_preset(c.preset, None)
    sizes = dict(sizes, **dict(c.student))
    if c.steps is not None:
        tcfg = replace(tcfg, steps=c.steps)
    if c.train:
        tcfg = _from(TrainConfig, dict(asdict(tcfg), **dict(c.train)), "[distill.train]")
    if c.distill:
        dcfg = _from(DistillConfig, dict(asdict(dcfg), **dict(c.distill)), "[distill.distill]")
    return sizes, tcfg, dcfg


class DistillStage(Stage):
    config = pc.DistillStage
    resumable = True

    def artifact_paths(self):
        return [self.out / "model"]

    def resolved(self):
        sizes, tcfg, dcfg = _distill_cfg(self.cfg)
        return {"student": sizes, "train": asdict(tcfg), "distill": asdict(dcfg), "report_scenes": self.cfg.report_scenes,
                "report_ddpm": self.cfg.report_ddpm}

    def execute(self, quiet):
        from student.distill import distill
        from student.report import write_report

        sizes, tcfg, dcfg = _distill_cfg(self.cfg)
        teacher_dir = self.path("teacher", "model")
        s = distill(teacher_dir, self.path("data", "dataset"), self.out, sizes, tcfg, dcfg, resume=True, device=self.cfg.device,
                    quiet=quiet, cache_dir=self.dir / "cache")
        out = {"steps": s["steps"], "resumed_from": s["resumed_from"], "parameters": s.get("parameters"), "val_loss": s.get("val_loss")}
        if self.cfg.report_scenes > 0:
            rep = write_report(teacher_dir, self.out / "model", self.path("data", "dataset"), self.out / "report.json",
                               scenes=self.cfg.report_scenes, teacher_ddpm=self.cfg.report_ddpm, quiet=quiet)
            n = len(rep["ddim_timesteps"])
            fid = rep.get("fidelity", {}).get(f"student_ddim{n}_vs_teacher_ddim{n}", {})
            out.update(ratio_parameters=rep["ratios"]["parameters"], **{f"ade_to_teacher_ddim{n}": fid.get("ade")})
        return out


class QuantizeStage(Stage):
    config = pc.QuantizeStage

    def _qcfg(self):
        from quant.config import QuantConfig

        try:
            return QuantConfig.from_dict(dict(self.cfg.quantize))
        except (TypeError, ValueError) as e:
            raise InputError(self.run.where, f"[quantize.quantize] {e}") from None

    def resolved(self):
        return self._qcfg().to_dict()

    def execute(self, quiet):
        from quant.artifact import quantize

        s = quantize(self.path("distill", "model"), self.path("data", "dataset"), self.out, self._qcfg(), quiet=quiet)
        f = s["fidelity"]["emulated_vs_fp32_student"]
        return {"int8_layers": s["precision_counts"]["int8"], "int8w_layers": s["precision_counts"]["int8w"],
                "fp16_layers": s["precision_counts"]["fp16"],
                "ade_to_student_median_m": f["ade"]["median"], "size_ratio": s["size"]["ratio"]}


class ExportStage(Stage):
    config = pc.ExportStage

    def execute(self, quiet):
        from quant.artifact import export

        s = export(self.path("quantize"), self.out, quiet=quiet)
        m = json.loads((self.out / "manifest.json").read_text())
        return {"weights_bytes": s["files"]["weights.safetensors"], "size_ratio": m["size"]["ratio"], "ddim_steps": len(m["timesteps"]),
                "manifest_sha256": m["manifest_sha256"][:16]}


class VizStage(Stage):
    config = pc.VizStage

    def resolved(self):
        from toolchain.logformat.topics import STYLES

        c = self.cfg
        if c.style not in STYLES:
            raise InputError(None, f"[viz] unknown style {c.style!r} (choose from {', '.join(STYLES)})")
        if c.every < 1:
            raise InputError(None, "[viz] every must be >= 1")
        return key_dict(c)

    def _log(self) -> Path:
        logs = self.path("data", "logs")
        if self.cfg.log:
            p = logs / self.cfg.log
            if not p.is_file():
                raise InputError(self.run.where, f"[viz] log {self.cfg.log!r} is not among the data stage's logs ({logs})")
            return p
        m = json.loads(self.path("data", "dataset", "manifest.json").read_text())
        test = [s["file"] for s in m["sources"] if s["split"] == "test"]
        return logs / (test[0] if test else m["sources"][0]["file"])

    def execute(self, quiet):
        from quant.deployable import Deployable
        from teacher.train import load_model
        from toolchain.atomic import atomic_dir
        from toolchain.planning.planner import Planner
        from toolchain.viz.run import viz

        c = self.cfg
        if not c.enabled:
            self.out.mkdir(parents=True, exist_ok=True)
            return {"enabled": False}
        teacher, tmeta = load_model(self.path("teacher", "model"), kinds=("sdd-teacher",))
        student, _ = load_model(self.path("distill", "model"), kinds=("sdd-student",))
        dep = Deployable.open(self.path("export"), int8_kernel="int", fp16="emulate")
        manifest, schedule, pcfg = dep.manifest, dep.schedule, dep.config    # all three as the deployable plans
        planners = {"teacher": Planner(teacher, schedule, pcfg), "student": Planner(student, schedule, pcfg),
                    "deployable": dep.planner("eager")}
        log = self._log()
        with atomic_dir(self.out) as tmp:
            s = viz(log, tmp, planners, tmeta["features"], style=c.style, every=c.every, seed=c.seed, quiet=quiet,
                    info=f"pipeline run {self.run.root}: teacher, student, deployable (manifest {manifest['manifest_sha256'][:12]})")
        ade = s["recording"]["ade_to_teacher_m"]
        return {"log": log.name, "calls": s["recording"]["calls"], "deployable_ade_to_teacher_m": ade.get("deployable"),
                "styles_mean_speed": {k: v["mean_speed"] for k, v in s["styles"].items()}}


class BenchStage(Stage):
    config = pc.BenchStage

    def _config(self):
        from dataclasses import replace

        from toolchain.evaluation.bank import BANK_PRESETS

        c = self.cfg
        if c.preset not in BANK_PRESETS:
            raise InputError(self.run.where, f"[bench] unknown preset {c.preset!r} (choose from {', '.join(BANK_PRESETS)})")
        over = {"seed": c.seed, **({"scenes": c.scenes} if c.scenes else {}), **({"closed_loop": c.closed_loop} if c.closed_loop >= 0 else {})}
        try:
            cfg = replace(BANK_PRESETS[c.preset], **over)
        except (TypeError, ValueError) as e:
            raise InputError(self.run.where, f"[bench] {e}") from None
        if cfg.seed == self.run.cfg.data.seed:
            raise InputError(self.run.where, f"[bench] seed {cfg.seed} is the [data] seed: the bank must be held out from training")
        return cfg

    def resolved(self):
        return dict(key_dict(self.cfg), bank=self._config().to_dict())

    def execute(self, quiet):
        from toolchain.evaluation.bank import build_bank

        doc = build_bank(self._config(), self.out / "bank", workers=self.cfg.workers, quiet=quiet,
                         forbidden_seeds=(self.run.cfg.data.seed,))
        return {"digest": doc["digest"], "one_shot": len(doc["one_shot"]), "closed_loop": len(doc["closed_loop"])}


def stopping_rules(gates: dict) -> dict:
    """What of a gates file the validate stage's results depend on: the sequential design and the
    fidelity gates the tiers stop on (another bound elsewhere in the file reruns only the gate stage)."""
    from dataclasses import asdict

    from toolchain.evaluation.sequential import rules_for

    design = gates["sequential"]
    return {"design": None if design is None else design.to_dict(),
            "rules": {t: [asdict(r) for r in rules_for(gates, t)] for t in ("one_shot", "closed_loop")} if design else {}}


class ValidateStage(Stage):
    config = pc.ValidateStage

    def host_profile(self) -> Path:
        """The host profile file: [validate] host_profile if set, else this machine calibrated once
        into RUNDIR/host/host.toml and kept (remove it, or rewrite it with `sddt profile calibrate
        --out RUNDIR/host/host.toml`, to recalibrate: its hash is in the key, so validate reruns)."""
        from toolchain.latency.host import calibrate_host, load_host_profile, write_host_profile

        if self.cfg.host_profile:
            return Path(load_host_profile(self.cfg.host_profile).path)
        from toolchain.compile_cache import default_engine

        p = self.run.root / "host" / "host.toml"
        compiled = self.cfg.host_compiled and default_engine() != "eager"
        if not p.is_file() or (compiled and "compiled" not in load_host_profile(p).values):
            write_host_profile(p, calibrate_host(compiled=compiled))     # (again, when the compiled model is wanted and absent)
        return Path(load_host_profile(p).path)

    def resolved(self):
        from toolchain.latency.profiles import load_profile

        from toolchain.gate import load_gates

        load_profile(self.cfg.profile)       # an unknown target is bad input before anything is removed
        gates = load_gates(self.gates())     # so is an unknown gates profile; the tiers stop on its gates
        return dict(key_dict(self.cfg), host_profile_sha256=sha256_file(self.host_profile()), stopping=stopping_rules(gates))

    def gates(self) -> str | None:
        return self.run.cfg.gate.gates or None

    def execute(self, quiet):
        from toolchain.validate import validate

        c = self.cfg
        tiers = tuple(t for t, on in (("one_shot", c.one_shot), ("closed_loop", c.closed_loop)) if on)
        if c.workers > 1 and tiers:
            r = self._sharded(tiers, quiet)
        else:
            r = validate(self.path("export"), self.path("teacher", "model"), self.path("data", "dataset"), c.profile, self.out,
                         student_path=self.path("distill", "model") if c.student else None, scenes=c.scenes, runs=c.runs,
                         bank=self.path("bench", "bank"), tiers=tiers, closed_loop_scenarios=c.closed_loop_scenarios or None,
                         chunk=c.chunk, quiet=quiet, seed=c.seed, host_profile=self.host_profile(), gates=self.gates(),
                         max_scenes=c.max_scenes or None)
        t = r["latency"]["target"] or {}
        out = {"ade_to_teacher_median_m": r["fidelity"]["open_loop"]["ade_m"]["median"],
               f"predicted_total_ms[{c.profile}]": t.get("total_ms")}
        for tier in tiers:
            d = r["fidelity"][tier]["deltas"]["deployable"]["pdms"]
            ci = "" if d.get("ci_low") is None else f" [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]"
            out[f"{tier}_pdms_delta"] = f"{d['mean']:+.2f}{ci} (n {d['n']})"
        return out


    def _sharded(self, tiers: tuple, quiet: bool) -> dict:
        """`sddt validate` under torchrun with [validate] workers processes (gloo; the tiers sharded,
        rank 0 doing the rest and writing the report), its progress on this stderr."""
        import socket
        import subprocess
        import sys

        from toolchain import strict_json

        c = self.cfg
        with socket.socket() as so:
            so.bind(("127.0.0.1", 0))
            port = so.getsockname()[1]
        argv = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(c.workers), "--master_addr", "127.0.0.1",
                "--master_port", str(port), "-m", "toolchain.cli", "validate", "--artifact", str(self.path("export")),
                "--teacher", str(self.path("teacher", "model")), "--data", str(self.path("data", "dataset")), "--profile", c.profile,
                "--out", str(self.out), "--scenes", str(c.scenes), "--runs", str(c.runs), "--bank", str(self.path("bench", "bank")),
                "--chunk", str(c.chunk), "--seed", str(c.seed), "--host-profile", str(self.host_profile())]
        argv += ["--student", str(self.path("distill", "model"))] if c.student else []
        argv += ["--scenarios", str(c.closed_loop_scenarios)] if c.closed_loop_scenarios else []
        argv += ["--max-scenes", str(c.max_scenes)] if c.max_scenes else []
        argv += ["--gates", self.gates()] if self.gates() else []
        argv += [f for t, f in (("one_shot", "--no-one-shot"), ("closed_loop", "--no-closed-loop")) if t not in tiers]
        argv += ["--quiet"] if quiet else []
        # torchrun exits 1 whatever its workers' codes: a rank refusing its input leaves its one line here
        err = self.run.root / "logs" / "validate.input-error"
        err.unlink(missing_ok=True)
        env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"), SDDT_ERROR_FILE=str(err))
        p = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=None if not quiet else subprocess.PIPE, text=True, env=env)
        if err.is_file():
            line = err.read_text().strip().splitlines()[0].removeprefix("sddt: error: ")
            err.unlink()
            path, _, msg = line.partition(": ")
            raise InputError(path or None, msg or line)
        if p.returncode != 0:
            tail = [ln for ln in (p.stderr or "").strip().splitlines() if ln.startswith("sddt: ")][-1:] if quiet else []
            raise RuntimeError(f"sddt validate under torchrun ({c.workers} processes) exited {p.returncode}"
                               + (f": {tail[0]}" if tail else ""))
        return strict_json.load_file(self.out / "report.json")


class GateStage(Stage):
    config = pc.GateStage

    def _files(self):
        g = self.cfg.gates or None
        b = self.run.baseline or self.cfg.baseline or None
        return (Path(g) if g else None), (Path(b) if b else None)

    def resolved(self):
        from toolchain.gate import load_gates

        g, b = self._files()
        gates = load_gates(g)
        if b is not None and not b.is_file():
            raise InputError(b, "no such baseline report")
        return {"gates_sha256": sha256_file(gates["path"]), "baseline_sha256": sha256_file(b) if b else None}

    def execute(self, quiet):
        from toolchain.atomic import atomic_dir
        from toolchain.gate import run_gates

        g, b = self._files()
        with atomic_dir(self.out) as tmp:
            obj = run_gates(self.path("validate", "report.json"), tmp, g, b)
        return {"passed": obj["passed"], "failed": obj["failed"], "gates": len(obj["gates"])}


STAGE_IMPL = {c.config.NAME: c for c in Stage.__subclasses__()}
assert set(STAGE_IMPL) == set(STAGES), "every stage of the table has one runner"


# ---- the runner -----------------------------------------------------------------------------------------
class Pipeline:
    def __init__(self, cfg: PipelineConfig, root: str | Path, where: str = "pipeline config", baseline: str | None = None):
        self.cfg, self.root, self.where = cfg, Path(root), where
        self.baseline = baseline
        self.stages = {n: STAGE_IMPL[n](self) for n in STAGES}

    def record(self, name: str) -> dict | None:
        p = self.stages[name].dir / "stage.json"
        try:
            return json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def key(self, name: str, digests: dict) -> str:
        st = self.stages[name]
        try:
            resolved = st.resolved()
        except InputError as e:      # a config problem: name the config file it came from
            if e.path is None or e.path.startswith("["):
                raise InputError(self.where, f"{e.path + ' ' if e.path else ''}{e.message}") from None
            raise
        body = {"stage": name, "version": STAGE_CLASSES[name].VERSION, "toolchain": __version__, "config": resolved,
                "inputs": {u: digests[u] for u in STAGE_CLASSES[name].READS}}
        return hashlib.sha256(_canon(body).encode()).hexdigest()

    def complete(self, name: str, key: str) -> dict | None:
        """The stage's record if it is complete under `key` and its outputs still hash as recorded."""
        rec = self.record(name)
        log = logging.getLogger(__name__)
        if not rec or rec.get("key") != key or rec.get("status") != "done":
            log.debug("stage %s: not complete under key %s (%s)", name, key[:12],
                      "no record" if not rec else f"recorded key {str(rec.get('key'))[:12]}, status {rec.get('status')}")
            return None
        try:
            if digest_tree(self.stages[name].artifact_paths(), self.stages[name].out) != rec.get("digest"):
                log.debug("stage %s: its outputs no longer hash to the recorded digest: rerun", name)
                return None
        except FileNotFoundError as e:
            log.debug("stage %s: an output is missing (%s): rerun", name, e.filename)
            return None
        return rec

    def run(self, only: str | None = None, start: str | None = None, force: bool = False, quiet: bool = False,
            progress=print, until: str | None = None) -> dict:
        """`until`: stop after that stage (the ones after it are neither run nor checked)."""
        for s in (only, start, until):
            if s is not None and s not in STAGES:
                raise InputError(None, f"unknown stage {s!r} (the stages are {', '.join(STAGES)})")
        if only is not None:         # refuse before anything is written into the run directory
            for u in sorted(ancestors(only), key=STAGES.index):
                if not (self.stages[u].dir / "stage.json").is_file():
                    raise InputError(self.root, f"--only {only}: the upstream stage {u} is not complete (run the pipeline first)")
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "logs").mkdir(exist_ok=True)
        t_all = time.perf_counter()
        write_json(self.root / "config.json", self.cfg.to_dict())
        digests: dict[str, str] = {}
        rows = []
        first_forced = STAGES.index(start) if start else (0 if force else len(STAGES))
        for i, name in enumerate(STAGES):
            if until is not None and i > STAGES.index(until):
                break
            st = self.stages[name]
            missing = [u for u in STAGE_CLASSES[name].READS if u not in digests]
            key = self.key(name, digests) if not missing else None
            rec = self.complete(name, key) if key else None
            skip = only is not None and name != only
            if skip:
                if rec is None and name in ancestors(only):       # what `only` reads, directly or not
                    raise InputError(self.root, f"--only {only}: the upstream stage {name} is not complete (run the pipeline first)")
                if rec is not None:
                    digests[name] = rec["digest"]
                if STAGES.index(name) > STAGES.index(only):
                    break
                continue
            tag = f"[{i + 1}/{len(STAGES)}] {name}"
            if rec is not None and i < first_forced:
                digests[name] = rec["digest"]
                rows.append(dict(stage=name, status="cached", seconds=rec["seconds"], numbers=rec["numbers"], key=key))
                if not quiet:
                    progress(f"{tag}: cached ({rec['seconds']:.0f} s when it ran; key {key[:12]})")
                continue
            if not quiet:
                progress(f"{tag}: running")
            rec = self._execute(st, key, quiet, fresh=rec is not None)     # forced: not resumed
            digests[name] = rec["digest"]
            rows.append(dict(stage=name, status="resumed" if rec["numbers"].get("resumed_from") else "run",
                             seconds=rec["seconds"], numbers=rec["numbers"], key=key))
            if not quiet:
                progress(f"{tag}: done in {rec['seconds']:.1f} s")
        self._links()
        gate = next((r for r in rows if r["stage"] == "gate"), None)
        gate_failed = bool(gate and not gate["numbers"]["passed"])
        summary = {"kind": "sdd-pipeline-run", "run_dir": str(self.root), "preset": self.cfg.preset,
                   "config_sources": list(self.cfg.sources), "stages": rows, "wall_s": round(time.perf_counter() - t_all, 1),
                   "gate": gate["numbers"] if gate else None, "exit_code": 1 if gate_failed else 0,
                   "deployable": str(self.root / "deployable") if (self.root / "deployable").exists() else None,
                   "provenance": self.provenance()}
        write_json(self.root / "pipeline.json", summary)
        return summary

    def _execute(self, st: Stage, key: str, quiet: bool, fresh: bool = False) -> dict:
        log = self.root / "logs" / f"{st.name}.log"
        started = st.dir / "started.json"
        st.dir.mkdir(parents=True, exist_ok=True)
        prev = None
        try:
            prev = json.loads(started.read_text()).get("key")
        except (OSError, json.JSONDecodeError):
            pass
        (st.dir / "stage.json").unlink(missing_ok=True)      # no longer complete, whatever happens next
        if fresh or prev != key or not st.resumable:
            shutil.rmtree(st.out, ignore_errors=True)        # never resume from another config's checkpoints
        write_json(started, {"key": key, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        t0 = time.perf_counter()
        try:
            numbers = finite(st.execute(quiet))
        except InputError:
            raise
        except Exception as e:
            with atomic_file(log, "w") as f:
                f.write("".join(traceback.format_exception(e)))
            raise InternalStageError(st.name, log, e) from e
        seconds = round(time.perf_counter() - t0, 1)
        rec = {"stage": st.name, "status": "done", "key": key, "digest": digest_tree(st.artifact_paths(), st.out),
               "seconds": seconds, "numbers": numbers, "config": st.resolved(),
               "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        write_json(st.dir / "stage.json", rec)
        with atomic_file(log, "w") as f:
            f.write(json.dumps(rec, indent=2, sort_keys=True, default=str) + "\n")
        return rec

    def _links(self):
        export = self.root / "stages" / "export" / "out"
        link = self.root / "deployable"
        if export.is_dir() and not link.exists():
            tmp = self.root / ".deployable.partial"
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(Path("stages") / "export" / "out")
            os.replace(tmp, link)
        reports = self.root / "reports"
        st = self.root / "stages"
        copies = [(st / "validate" / "out" / n, n) for n in ("report.json", "report.md")]
        copies += [(p, f"figures/{p.name}") for p in sorted((st / "validate" / "out" / "figures").glob("*.png"))]
        copies += [(st / "gate" / "out" / n, n) for n in ("gates.json", "gates.md", "junit.xml")]
        copies += [(st / "viz" / "out" / n, f"viz/{n}") for n in ("styles.png", "models.png", "viz.json")]
        for src, name in copies:
            if src.is_file():
                (reports / name).parent.mkdir(parents=True, exist_ok=True)
                with atomic_file(reports / name, "wb") as f:
                    f.write(src.read_bytes())

    def provenance(self) -> dict:
        import numpy
        import torch

        seeds = {"data": self.cfg.data.seed, "split": self.cfg.data.split_seed, "validate": self.cfg.validate.seed}
        for name, fn in (("teacher", _teacher_cfg), ("distill", _distill_cfg)):
            try:
                seeds[name] = fn(self.cfg.stage(name))[1].seed
            except (InputError, AttributeError):
                pass
        try:
            from quant.config import QuantConfig

            seeds["quantize"] = QuantConfig.from_dict(dict(self.cfg.quantize.quantize)).seed
        except (TypeError, ValueError):
            pass
        return {"git_commit": git_commit(), "toolchain": __version__, "python": sys.version.split()[0], "torch": torch.__version__,
                "numpy": numpy.__version__, "platform": platform.platform(), "seeds": seeds,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def summary_table(s: dict) -> str:
    lines = [f"pipeline {s['preset']} in {s['run_dir']}: {s['wall_s']} s", "",
             f"{'stage':<10} {'status':<8} {'seconds':>8}  key numbers"]
    for r in s["stages"]:
        nums = ", ".join(f"{k} {v}" for k, v in r["numbers"].items() if v is not None and k != "failed")
        lines.append(f"{r['stage']:<10} {r['status']:<8} {r['seconds']:>8.1f}  {nums}")
    g = s.get("gate")
    if g:
        lines += ["", "gates: PASS" if g["passed"] else f"gates: FAIL: {', '.join(g['failed'])}"]
    if s.get("deployable"):
        lines.append(f"deployable: {s['deployable']}; reports: {Path(s['run_dir']) / 'reports'}")
    return "\n".join(lines)
