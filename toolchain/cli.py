"""`sddt`: the command line of the toolchain.

Exit codes (the whole CLI): 0 success; 1 a gate failed; 2 bad input or usage (one line naming the
file and the problem, no traceback); 3 an internal error (one line with the path of a log holding
the traceback).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import tempfile
import traceback
from pathlib import Path

from toolchain import __version__
from toolchain.errors import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_OK, InputError

DEFAULT_DATA = Path("data/default")


def _positive(kind):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"{text!r} must be positive")
        return v
    parse.__name__ = kind.__name__
    return parse


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be in [0, 1)")
    return v


def _emit(args, obj: dict, human: str) -> None:
    if getattr(args, "json", False):
        print(json.dumps(obj, indent=2, sort_keys=True, allow_nan=False))
    elif human:
        print(human)


# ---- data synth ----------------------------------------------------------------------------------
def cmd_data_synth(args) -> int:
    from toolchain.synth.config import SynthConfig
    from toolchain.synth.generate import synth

    try:
        cfg = SynthConfig(seed=args.seed, minutes=args.minutes, log_seconds=args.log_seconds,
                          foxglove_topics=not args.no_foxglove, paired_styles=not args.unpaired)
    except ValueError as e:
        raise InputError(None, str(e)) from None
    m = synth(cfg, args.out, workers=args.workers, quiet=args.quiet)
    styles = {}
    for r in m["logs"]:
        styles.setdefault(r["style"], []).append(r["mean_speed"])
    lines = [f"wrote {len(m['logs'])} drive logs ({m['driving_minutes']} min, {m['frames']} frames) to {args.out} "
             f"in {m['wall_seconds']} s with {m['workers']} worker(s)"]
    lines += [f"  {s:<12} {len(v):>4} logs, mean ego speed {sum(v) / len(v):.2f} m/s" for s, v in styles.items()]
    lines.append(f"  ego collision frames: {m['ego_collision_frames']}")
    _emit(args, m, "\n".join(lines))
    return EXIT_OK


# ---- data build ----------------------------------------------------------------------------------
def cmd_data_build(args) -> int:
    from toolchain.dataset.build import BuildConfig, build
    from toolchain.dataset.features import FeatureConfig

    try:
        fcfg = FeatureConfig(stride=args.stride, max_agents=args.max_agents, agent_range=args.agent_range)
        cfg = BuildConfig(features=fcfg, val_fraction=args.val_fraction, test_fraction=args.test_fraction,
                          split_seed=args.split_seed)
    except ValueError as e:
        raise InputError(None, str(e)) from None
    m = build(args.logs_dir, args.out, cfg, recover=args.recover, workers=args.workers, quiet=args.quiet)
    lines = [f"built {args.out} from {len(m['sources'])} logs"]
    for split, info in m["splits"].items():
        per = ", ".join(f"{k} {v}" for k, v in info["per_style"].items())
        lines.append(f"  {split:<5} {info['samples']:>6} samples from {info['logs']:>3} logs ({per})")
    for r in m.get("recovered", []):
        lines.append(f"  recovered {r['file']}: {r['summary']}")
    if m["agents_truncated_samples"]:
        lines.append(f"  {m['agents_truncated_samples']} samples had more tracks than max_agents={cfg.features.max_agents}; the nearest were kept")
    for w in m["warnings"][:10]:
        lines.append(f"  {w}")
    _emit(args, m, "\n".join(lines))
    return EXIT_OK


# ---- data inspect / validate ----------------------------------------------------------------------
def cmd_data_inspect(args) -> int:
    from toolchain.logformat.reader import read_log, summarize, topic_counts

    log = read_log(args.file)
    info = summarize(log)
    info["topics"] = topic_counts(args.file)
    lines = [f"{info['file']}: {info['scene']} scene, map {info['map_id']}",
             f"  duration {info['duration_s']} s, {info['frames']} frames, {info['frame_gaps']} gaps, {info['lanes']} lanes, {info['tracks']} tracks",
             "  style mix: " + ", ".join(f"{k} {v:.0%}" for k, v in info["style_mix"].items()),
             f"  mean ego speed {info['mean_speed_mps']} m/s, route changes {info['route_changes']}, "
             f"low-confidence observations {info['low_confidence_fraction']:.1%}",
             "  topics:"]
    lines += [f"    {t:<22} {d['schema']:<26} {d['messages']:>6} messages" for t, d in info["topics"].items()]
    lines += [f"  {w}" for w in info["warnings"]]
    _emit(args, info, "\n".join(lines))
    return EXIT_OK


def cmd_data_validate(args) -> int:
    from toolchain.logformat.reader import check_log

    log, problems = check_log(args.file)
    errors = [p for p in problems if p.severity == "error"]
    obj = {"file": str(args.file), "ok": not errors, "problems": [p.__dict__ for p in problems]}
    if errors:
        head = f"{args.file}: {len(errors)} problem(s) found"
    else:
        head = f"{args.file}: ok ({log.num_frames} frames, {len(problems)} warning(s))"
    _emit(args, obj, "\n".join([head] + [f"  {p.line()}" for p in problems]))
    return EXIT_BAD_INPUT if errors else EXIT_OK


# ---- train-teacher -----------------------------------------------------------------------------------
def cmd_train_teacher(args) -> int:
    from teacher.train import effective_config, train

    model, tcfg = effective_config(args.preset, args.config, args.steps)
    s = train(args.data, args.out, model, tcfg, resume=args.resume, device=args.device, quiet=args.quiet)
    if s["resumed_from"] >= s["steps"]:
        _emit(args, s, f"already trained: {s['steps']} steps in {args.out} (loss {s['final_loss']}, val loss {s['val_loss']}); model: {s['model']}")
        return EXIT_OK
    _emit(args, s, f"trained {s['steps']} steps ({s['parameters']} parameters) on {s['device']} x{s['processes']} in "
                   f"{s['wall_s']} s ({s['samples_per_s']} samples/s); loss {s['final_loss']}, val loss {s['val_loss']}; "
                   f"model: {s['model']}")
    return EXIT_OK


# ---- plan --------------------------------------------------------------------------------------------
def _planner_from_args(args, model, meta):
    from toolchain.diffusion.samplers import SamplerSpec
    from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig
    from toolchain.planning.guidance import GuidanceConfig
    from toolchain.planning.planner import Planner, PlannerConfig
    from toolchain.planning.selection import SelectionConfig

    try:
        steps = args.steps if args.steps is not None else (1000 if args.sampler == "ddpm" else 15)
        cfg = PlannerConfig(num_candidates=args.candidates, sampler=SamplerSpec(args.sampler, steps),
                            guidance=GuidanceConfig(mode=args.guidance), selection=SelectionConfig(mode=args.selection))
        schedule = NoiseSchedule(ScheduleConfig(**meta["schedule"]))
    except (ValueError, TypeError) as e:
        raise InputError(None, str(e)) from None
    return Planner(model, schedule, cfg)


def cmd_plan(args) -> int:
    from teacher.train import load_model
    from toolchain.planning.plan_log import plan_log

    model, meta = load_model(args.model, device=args.device or "cpu")
    planner = _planner_from_args(args, model, meta)
    s = plan_log(planner, meta["features"], args.log, args.out, args.style, seed=args.seed, every=args.every,
                 quiet=args.quiet, model_info={"model": str(args.model)})
    _emit(args, s, f"planned {s['frames']} frames of {s['log']} ({s['style']}, {s['sampler']}) -> {s['out']}; "
                   f"mean planned speed {s['mean_planned_speed']} m/s, {s['fallbacks']} fallback stops")
    return EXIT_OK


# ---- parser -----------------------------------------------------------------------------------------
def common(q: argparse.ArgumentParser) -> None:
    q.add_argument("--json", action="store_true", help="print one machine-readable JSON object on stdout")
    q.add_argument("--quiet", action="store_true", help="no progress display")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sddt", description="Distil, quantize, validate and gate the SDD diffusion trajectory planner.")
    p.add_argument("--version", action="version", version=f"sddt {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    data = sub.add_parser("data", help="drive logs and datasets", description="Drive logs (MCAP) and training datasets.")
    dsub = data.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)

    s = dsub.add_parser("synth", help="simulate traffic and write style-labelled drive logs",
                        description="Procedural traffic simulation (IDM + MOBIL, bicycle model) writing one MCAP drive log per "
                                    "scene and style. The defaults are the embedded default data set.")
    s.add_argument("--out", type=Path, default=DEFAULT_DATA / "logs", help=f"output directory (default {DEFAULT_DATA / 'logs'})")
    s.add_argument("--seed", type=int, default=20261214, help="random seed (default 20261214, the embedded default)")
    s.add_argument("--minutes", type=_positive(float), default=60.0, help="total driving time to generate (default 60)")
    s.add_argument("--log-seconds", type=_positive(float), default=30.0, help="length of one log in seconds (default 30, at least 10)")
    s.add_argument("--workers", type=_positive(int), default=None, help="processes (default: one per CPU)")
    s.add_argument("--unpaired", action="store_true", help="one random style per scene instead of all three")
    s.add_argument("--no-foxglove", action="store_true", help="omit the /tf, /ego/pose and /viz/* visualisation topics")
    common(s)
    s.set_defaults(func=cmd_data_synth)

    b = dsub.add_parser("build", help="turn drive logs into training samples",
                        description="Cut ego-centric training samples from every log of LOGS_DIR, split by scene into "
                                    "train/val/test, compute normalisation statistics and write safetensors shards.")
    b.add_argument("logs_dir", type=Path, metavar="LOGS_DIR", help="directory of .mcap drive logs")
    b.add_argument("--out", type=Path, required=True, help="output dataset directory")
    b.add_argument("--recover", action="store_true", help="salvage the complete records of damaged logs and report the loss")
    b.add_argument("--stride", type=_positive(int), default=3, help="frames between planning instants (default 3)")
    b.add_argument("--max-agents", type=_positive(int), default=32, help="agents per sample, N <= 100 (default 32)")
    b.add_argument("--agent-range", type=_positive(float), default=60.0, help="m; farther agents are masked (default 60)")
    b.add_argument("--val-fraction", type=_fraction, default=0.1, help="share of scene groups for validation (default 0.1)")
    b.add_argument("--test-fraction", type=_fraction, default=0.1, help="share of scene groups for test (default 0.1)")
    b.add_argument("--split-seed", type=int, default=0, help="seed of the split assignment (default 0)")
    b.add_argument("--workers", type=_positive(int), default=None, help="processes (default: one per CPU)")
    common(b)
    b.set_defaults(func=cmd_data_build)

    i = dsub.add_parser("inspect", help="summarise a drive log", description="Duration, topics, message counts and style mix of a drive log.")
    i.add_argument("file", type=Path, metavar="FILE")
    i.add_argument("--json", action="store_true", help="print JSON on stdout")
    i.set_defaults(func=cmd_data_inspect)

    v = dsub.add_parser("validate", help="check a drive log and list every problem",
                        description="Schema and consistency checks of a drive log; lists every problem found. "
                                    "Exit 0 when there are no errors, 2 otherwise.")
    v.add_argument("file", type=Path, metavar="FILE")
    v.add_argument("--json", action="store_true", help="print JSON on stdout")
    v.set_defaults(func=cmd_data_validate)
    _add_train_teacher(sub)
    _add_plan(sub)
    return p


def _add_plan(sub) -> None:
    pl = sub.add_parser("plan", help="plan frame by frame over a drive log and write the plans to MCAP",
                        description="Run the planner (K candidates, sampler with dynamic guidance, feasibility "
                                    "post-processing, cost-based selection) at every frame of a drive log; writes "
                                    "/plan/selected, /plan/candidates, /plan/guidance and /viz/plan to OUT.")
    pl.add_argument("--model", type=Path, required=True, help="a trained model directory (e.g. RUN/model)")
    pl.add_argument("--log", type=Path, required=True, help="the drive log (.mcap)")
    pl.add_argument("--style", required=True, help="aggressive, normal or conservative")
    pl.add_argument("--out", type=Path, required=True, help="the plan file to write (.mcap)")
    pl.add_argument("--sampler", choices=("ddpm", "ddim"), default="ddim", help="ddim (default) or ddpm (all 1000 steps)")
    pl.add_argument("--steps", type=_positive(int), default=None, help="DDIM steps (default 15)")
    pl.add_argument("--candidates", type=_positive(int), default=16, help="K candidates per call (default 16)")
    pl.add_argument("--guidance", choices=("off", "fixed", "dynamic"), default="dynamic", help="guidance (default dynamic)")
    pl.add_argument("--selection", choices=("cost", "base"), default="cost", help="cost-based selection or the first valid candidate")
    pl.add_argument("--every", type=_positive(int), default=1, help="plan every k-th frame (default 1)")
    pl.add_argument("--seed", type=int, default=0)
    pl.add_argument("--device", default=None, help="cpu or cuda")
    common(pl)
    pl.set_defaults(func=cmd_plan)


def _add_train_teacher(sub) -> None:
    t = sub.add_parser("train-teacher", help="train the SDD Planner teacher (1000-step DDPM)",
                       description="Train the full-precision teacher with the epsilon-prediction loss: AdamW, EMA, "
                                   "warm-up + cosine LR, gradient clipping, validation loss, atomic checkpoints every "
                                   "ckpt_every steps. Launch with torchrun for several processes (gloo on CPU, NCCL on CUDA).")
    t.add_argument("--data", type=Path, required=True, help="dataset directory (sddt data build)")
    t.add_argument("--out", type=Path, required=True, help="run directory; the trained model lands in OUT/model")
    t.add_argument("--preset", choices=("smoke", "default", "paper"), default="default",
                   help="smoke: seconds, for tests; default: the embedded default (<= 20 min on 2 CPU cores); paper: D=128, H=8, B=32, for a GPU")
    t.add_argument("--config", type=Path, default=None, help="a TOML file with [model] and [train] tables instead of a preset")
    t.add_argument("--steps", type=_positive(int), default=None, help="override the number of optimizer steps")
    t.add_argument("--resume", action="store_true", help="continue from the last checkpoint in OUT (bit for bit)")
    t.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    common(t)
    t.set_defaults(func=cmd_train_teacher)


def _internal_error(exc: BaseException) -> int:
    log_dir = Path(os.environ.get("SDDT_LOG_DIR", Path(tempfile.gettempdir()) / "sddt-logs"))
    log_dir.mkdir(parents=True, exist_ok=True)
    path = log_dir / f"error-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    path.write_text("".join(traceback.format_exception(exc)))
    print(f"sddt: internal error: {type(exc).__name__}: {exc} (traceback in {path})", file=sys.stderr)
    return EXIT_INTERNAL


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except InputError as e:
        print(f"sddt: error: {e.line()}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("sddt: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # the one place that turns any other failure into exit 3 with a log
        return _internal_error(e)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
