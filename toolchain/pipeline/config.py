"""The pipeline's configuration: one frozen dataclass per stage, read from TOML.

A config is a shipped preset (`toolchain/pipeline/presets/{smoke,default,quality,paper}.toml`) with an
optional user file merged over it table by table (`--config FILE`); every table and key is
checked, and an unknown one is an error naming the file. The stage configs are what the cache keys
hash (`StageConfig.key_dict`), so changing one stage's table reruns that stage and those after it.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path

from toolchain.errors import InputError

PRESETS = ("smoke", "default", "quality", "paper")


def _items(d: dict | None) -> tuple:
    return tuple(sorted((d or {}).items()))


@dataclass(frozen=True)
class DataStage:
    """Synthesise the drive logs (`sddt data synth`) and build the dataset (`sddt data build`)."""
    seed: int = 20261214
    minutes: float = 60.0
    log_seconds: float = 30.0
    foxglove_topics: bool = True
    stride: int = 3
    max_agents: int = 32
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    split_seed: int = 0
    workers: int = 2                  # process count: not part of the cache key (it does not change the data)

    NAME = "data"
    READS = ()        # the stages whose outputs it reads (their digests enter its key)
    VERSION = 1       # bump when the stage's code changes what it writes: old cache entries rerun
    NESTED = ()       # sub-tables merged key by key
    RUNTIME = ("workers",)


@dataclass(frozen=True)
class TeacherStage:
    """Train the teacher (`sddt train-teacher`): a shipped preset plus optional overrides."""
    preset: str = "default"
    steps: int | None = None
    model: tuple = ()                 # [teacher.model] overrides
    train: tuple = ()                 # [teacher.train] overrides
    device: str | None = None

    NAME = "teacher"
    READS = ('data',)
    VERSION = 1
    NESTED = ('model', 'train')
    RUNTIME = ("device",)


@dataclass(frozen=True)
class DistillStage:
    """Distil the student (`sddt distill`) and report its fidelity to the teacher."""
    preset: str = "default"
    steps: int | None = None
    student: tuple = ()
    train: tuple = ()
    distill: tuple = ()
    report_scenes: int = 64
    report_ddpm: bool = False         # the report's DDPM-1000 teacher plans (minutes on a CPU)
    device: str | None = None

    NAME = "distill"
    READS = ('data', 'teacher')
    VERSION = 1
    NESTED = ('student', 'train', 'distill')
    RUNTIME = ("device",)


@dataclass(frozen=True)
class QuantizeStage:
    """Post-training INT8 / FP16 (`sddt quantize`): the keys of quant.config.QuantConfig."""
    quantize: tuple = ()

    NAME = "quantize"
    READS = ('data', 'distill')
    VERSION = 1
    NESTED = ('quantize',)
    RUNTIME = ()


@dataclass(frozen=True)
class ExportStage:
    """Package the DDIM-15 deployable (`sddt export`)."""
    NAME = "export"
    READS = ('quantize',)
    VERSION = 1
    NESTED = ()
    RUNTIME = ()


@dataclass(frozen=True)
class VizStage:
    """`sddt viz` on one test log: the teacher, the student and the deployable side by side (a
    rerun recording, the three styles' BEV render, the models' BEV render)."""
    log: str = ""                     # a log file name in the data stage's logs ("" = the first test-split log)
    style: str = "normal"
    every: int = 10                   # plan every k-th frame (K, steps, guidance: the deployable's manifest)
    seed: int = 0
    enabled: bool = True

    NAME = "viz"
    READS = ('data', 'teacher', 'distill', 'export')
    VERSION = 1
    NESTED = ()
    RUNTIME = ()


@dataclass(frozen=True)
class BenchStage:
    """`sddt data bench`: the held-out benchmark bank validate's fidelity tiers run on (its own seed;
    the data stage's seed is refused)."""
    preset: str = "default"           # the bank preset: smoke, default (1,500 scenes: 4,500 one-shot rows / 300 windows), paper
    seed: int = 20261299
    scenes: int = 0                   # 0: the preset's
    closed_loop: int = -1             # closed-loop windows listed; -1: the preset's
    workers: int = 2

    NAME = "bench"
    READS = ()
    VERSION = 2
    NESTED = ()
    RUNTIME = ("workers",)


@dataclass(frozen=True)
class ValidateStage:
    """`sddt validate`: fidelity against the teacher on the bank's tiers and per-stage latency."""
    profile: str = "orin-agx-64gb-maxn"
    scenes: int = 32
    runs: int = 20
    one_shot: bool = True             # the one-shot tier (every one-shot scene of the bank)
    closed_loop: bool = True          # the closed-loop tier
    closed_loop_scenarios: int = 0    # the first N of the bank's closed-loop windows; 0: all
    max_scenes: int = 0               # the one-shot tier's budget, its first N entries; 0: all (the tiers stop
                                      # earlier once the [gate] profile's fidelity gates are resolved)
    chunk: int = 32                   # scenes per planner batch (part of the results' identity)
    # processes the tiers are sharded over (torchrun, gloo; 1: in this process). A chunk's numbers do not
    # depend on the rank that ran it, but the thread count per process is part of the results' identity,
    # so `workers` is in the key; on this 2-core CPU 2 halves the tiers' Python-bound scoring
    workers: int = 1
    student: bool = True              # also measure and predict the FP32 student on the host
    seed: int = 0
    # the host profile the host latency is priced with: a .toml path or `host` (the user's `sddt
    # profile calibrate`); "" = this machine calibrated once into RUNDIR/host/host.toml. Its content
    # hash is part of the stage's key either way.
    host_profile: str = ""
    # calibrate the compiled-path host model too (when the calibration is this machine's): its
    # held-out workloads cost an ~80 s AOTI build once per torch and CPU (cached in ~/.cache/sddt)
    host_compiled: bool = True

    NAME = "validate"
    READS = ('data', 'teacher', 'distill', 'export', 'bench')
    VERSION = 4
    NESTED = ()
    RUNTIME = ()


@dataclass(frozen=True)
class GateStage:
    """`sddt gate`: the gates profile (default, release) or file ("" = the default profile; validate's
    tiers stop on its fidelity gates) and a baseline report."""
    gates: str = ""
    baseline: str = ""

    NAME = "gate"
    READS = ('validate',)
    VERSION = 1
    NESTED = ()
    RUNTIME = ()


# The stage table, in run order: each stage's config class carries its name, what it reads, its code
# version and its nested tables; everything else (the names, the dependency graph, the cache keys'
# versions, the runners in toolchain/pipeline/run.py) is read from here.
STAGE_CONFIGS = (DataStage, TeacherStage, DistillStage, QuantizeStage, ExportStage, VizStage, BenchStage, ValidateStage, GateStage)
STAGES = tuple(c.NAME for c in STAGE_CONFIGS)
STAGE_CLASSES = {c.NAME: c for c in STAGE_CONFIGS}
for _c in STAGE_CONFIGS:   # a stage reads only stages before it
    assert all(STAGES.index(u) < STAGES.index(_c.NAME) for u in _c.READS), _c.NAME


def key_dict(cfg) -> dict:
    """The part of a stage config its cache key hashes (runtime-only fields left out)."""
    d = asdict(cfg)
    for k in getattr(cfg, "RUNTIME", ()):
        d.pop(k, None)
    return {k: (dict(v) if isinstance(v, tuple) and all(isinstance(x, tuple) and len(x) == 2 for x in v) else v)
            for k, v in d.items()}


@dataclass(frozen=True)
class PipelineConfig:
    preset: str = "default"
    data: DataStage = field(default_factory=DataStage)
    teacher: TeacherStage = field(default_factory=TeacherStage)
    distill: DistillStage = field(default_factory=DistillStage)
    quantize: QuantizeStage = field(default_factory=QuantizeStage)
    export: ExportStage = field(default_factory=ExportStage)
    viz: VizStage = field(default_factory=VizStage)
    bench: BenchStage = field(default_factory=BenchStage)
    validate: ValidateStage = field(default_factory=ValidateStage)
    gate: GateStage = field(default_factory=GateStage)
    sources: tuple = ()               # where it was read from (preset, files)

    def stage(self, name: str):
        return getattr(self, name)

    def to_dict(self) -> dict:
        return {"preset": self.preset, "sources": list(self.sources),
                **{name: dict(key_dict(self.stage(name)), **{k: getattr(self.stage(name), k) for k in self.stage(name).RUNTIME})
                   for name in STAGES}}


def _read(text: str, where: str) -> dict:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(where, f"is not valid TOML ({e})") from None
    return doc


def _merge(base: dict, over: dict, where: str) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for k, v in over.items():
        if k == "preset":
            continue
        if k not in STAGE_CLASSES:
            raise InputError(where, f"unknown table [{k}] (the stages are {', '.join(STAGES)})")
        if not isinstance(v, dict):
            raise InputError(where, f"[{k}] must be a table")
        cur = out.setdefault(k, {})
        for kk, vv in v.items():
            if kk in STAGE_CLASSES[k].NESTED and isinstance(vv, dict):
                cur[kk] = dict(cur.get(kk, {}), **vv)
            else:
                cur[kk] = vv
    return out


def _build(doc: dict, preset: str, sources: tuple, where: str) -> PipelineConfig:
    stages = {}
    for name, cls in STAGE_CLASSES.items():
        d = dict(doc.get(name, {}))
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise InputError(where, f"[{name}] unknown keys {sorted(unknown)} (known: {', '.join(sorted(names)) or 'none'})")
        for k in cls.NESTED:
            if k in d:
                if not isinstance(d[k], dict):
                    raise InputError(where, f"[{name}.{k}] must be a table")
                d[k] = _items(d[k])
        try:
            stages[name] = cls(**d)
        except TypeError as e:
            raise InputError(where, f"[{name}] {e}") from None
    return PipelineConfig(preset=preset, sources=sources, **stages)


def preset_text(name: str) -> str:
    if name not in PRESETS:
        raise InputError(None, f"unknown pipeline preset {name!r} (choose from {', '.join(PRESETS)})")
    return resources.files("toolchain.pipeline").joinpath(f"presets/{name}.toml").read_text()


def load_pipeline_config(preset: str | None = None, path: str | Path | None = None) -> PipelineConfig:
    """The preset (default: the file's `preset = ...`, else "default") with `path` merged over it."""
    user, where = {}, "pipeline config"
    if path is not None:
        where = str(path)
        try:
            user = _read(Path(path).read_text(), where)
        except OSError as e:
            raise InputError(path, f"cannot read: {e.strerror or e}") from None
        if "preset" in user and not isinstance(user["preset"], str):
            raise InputError(path, "preset must be a string")
    name = preset or user.get("preset") or "default"
    base = _read(preset_text(name), f"pipeline preset {name}")
    base.pop("preset", None)
    merged = _merge(_merge({}, base, f"pipeline preset {name}"), user, where)
    sources = (f"preset {name}",) + ((str(path),) if path is not None else ())
    return _build(merged, name, sources, where)
