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

from toolchain.diffusion.samplers import DDIM_STEPS
from toolchain.planning.planner import CANDIDATES
from toolchain import __version__
from toolchain.provenance import run_provenance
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
    m = synth(cfg, args.out, workers=args.workers, quiet=args.quiet, force=args.force)
    styles = {}
    for r in m["logs"]:
        styles.setdefault(r["style"], []).append(r["mean_speed"])
    lines = [f"wrote {len(m['logs'])} drive logs ({m['driving_minutes']} min, {m['frames']} frames) to {args.out} "
             f"in {m['wall_seconds']} s with {m['workers']} worker(s)"]
    lines += [f"  {s:<12} {len(v):>4} logs, mean ego speed {sum(v) / len(v):.2f} m/s" for s, v in styles.items()]
    lines.append(f"  ego collision frames: {m['ego_collision_frames']}")
    _emit(args, m, "\n".join(lines))
    return EXIT_OK


# ---- data bench ----------------------------------------------------------------------------------
def cmd_data_bench(args) -> int:
    from dataclasses import replace

    from toolchain.evaluation.bank import BANK_PRESETS, build_bank

    cfg = BANK_PRESETS[args.preset]
    over = {k: v for k, v in (("seed", args.seed), ("scenes", args.scenes), ("instants", args.instants),
                              ("closed_loop", args.closed_loop)) if v is not None}
    try:
        cfg = replace(cfg, **over)
    except ValueError as e:
        raise InputError(None, str(e)) from None
    forbidden = (20261214,) + tuple(args.exclude_seed or ())
    doc = build_bank(cfg, args.out, workers=args.workers, quiet=args.quiet, force=args.force, forbidden_seeds=forbidden)
    sm = doc["summary"]
    lines = [f"wrote bank {doc['digest']} to {args.out}: {cfg.scenes} scenes ({sm['logs']} logs), {sm['one_shot']} one-shot rows, "
             f"{sm['closed_loop']} closed-loop windows (seed {cfg.seed})",
             "  one-shot by kind:    " + ", ".join(f"{k} {v}" for k, v in sm["one_shot_by_kind"].items()),
             "  closed loop by kind: " + ", ".join(f"{k} {v}" for k, v in sm["closed_loop_by_kind"].items()),
             "  by style (one-shot): " + ", ".join(f"{k} {v}" for k, v in sm["one_shot_by_style"].items())]
    _emit(args, {"digest": doc["digest"], "path": str(args.out), "config": doc["config"], "summary": sm}, "\n".join(lines))
    return EXIT_OK


# ---- data build ----------------------------------------------------------------------------------
def cmd_data_build(args) -> int:
    from toolchain.dataset.build import BuildConfig, build
    from toolchain.dataset.features import FeatureConfig

    try:
        fcfg = FeatureConfig(stride=args.stride, max_agents=args.max_agents, agent_range=args.agent_range)
        cfg = BuildConfig(features=fcfg, val_fraction=args.val_fraction, test_fraction=args.test_fraction,
                          split_seed=args.split_seed, only_split=args.split)
    except ValueError as e:
        raise InputError(None, str(e)) from None
    m = build(args.logs_dir, args.out, cfg, recover=args.recover, workers=args.workers, quiet=args.quiet, force=args.force)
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
    if args.attention is not None:
        model = dict(model, attention=args.attention)
    s = train(args.data, args.out, model, tcfg, resume=args.resume, device=args.device, quiet=args.quiet)
    if s["resumed_from"] >= s["steps"]:
        _emit(args, s, f"already trained: {s['steps']} steps in {args.out} (loss {s['final_loss']}, val loss {s['val_loss']}); model: {s['model']}")
        return EXIT_OK
    _emit(args, s, f"trained {s['steps']} steps ({s['parameters']} parameters) on {s['device']} x{s['processes']} in "
                   f"{s['wall_s']} s ({s['samples_per_s']} samples/s); loss {s['final_loss']}, val loss {s['val_loss']}; "
                   f"model: {s['model']}")
    return EXIT_OK


# ---- distill -----------------------------------------------------------------------------------------
def cmd_distill(args) -> int:
    from dataclasses import replace

    from student.config import load_distill_preset
    from student.distill import distill
    from student.report import write_report

    sizes, tcfg, dcfg = load_distill_preset(args.preset, args.config)
    if args.steps is not None:
        tcfg = replace(tcfg, steps=args.steps)
    args.data = _recorded_dataset(args.data, None, [args.teacher])   # else the teacher's, verified by its content hash
    s = distill(args.teacher, args.data, args.out, sizes, tcfg, dcfg, resume=args.resume, device=args.device,
                quiet=args.quiet, cache_dir=args.cache)
    if int(os.environ.get("RANK", "0")) != 0:
        return EXIT_OK
    report_path = args.out / "report.json"
    if args.report_scenes >= 0 and not (s["resumed_from"] >= s["steps"] and report_path.exists()):
        rep = write_report(args.teacher, args.out / "model", args.data, report_path, scenes=args.report_scenes,
                           teacher_ddpm=not args.no_ddpm, quiet=args.quiet,
                           extra={"distill": {k: v for k, v in s.items() if k != "init_fresh"}})
        s["report"] = str(report_path)
        r = rep["ratios"]
        fid = rep.get("fidelity", {})
        key = next((k for k in fid if k.startswith("student_ddim") and "_vs_teacher_ddpm" in k),
                   next((k for k in fid if k.startswith("student_ddim") and "_vs_teacher_ddim" in k), None))
        extra = (f"; student DDIM-{len(rep['ddim_timesteps'])} vs teacher {key.rsplit('_', 1)[-1].upper()}: ADE {fid[key]['ade']} m, FDE {fid[key]['fde']} m"
                 if key in fid else "")
        s["summary"] = (f"{r['parameters']}x fewer parameters, {r['denoiser_step_flops']}x fewer FLOPs per denoising step" + extra)
    head = "already distilled" if s["resumed_from"] >= s["steps"] else f"distilled {s['steps']} steps in {s['wall_s']} s"
    _emit(args, s, f"{head} ({s['parameters']} parameters, teacher targets {'reused from' if s['cache']['reused'] else 'cached in'} "
                   f"{s['cache']['dir']}); loss {s['final_loss']}, val loss {s['val_loss']}; model: {s['model']}"
                   + (f"; {s['summary']}; report: {s['report']}" if "summary" in s else ""))
    return EXIT_OK


# ---- quantize / export ---------------------------------------------------------------------------------
def cmd_quantize(args) -> int:
    from quant.artifact import quantize
    from quant.config import load_quant_config

    cfg = load_quant_config(args.config, calib_scenes=args.calib_scenes, combine=args.combine, budget_ade=args.budget,
                            seed=args.seed, report_scenes=args.report_scenes,
                            sensitivity=False if args.no_sensitivity else None)
    s = quantize(args.student, args.data, args.out, cfg, quiet=args.quiet)
    f = s["fidelity"]["emulated_vs_fp32_student"]
    c = s["precision_counts"]
    _emit(args, s, f"quantized in {s['wall_s']} s: {c['int8']} linear layers INT8, {c['int8w']} weight-only INT8, {c['fp16']} FP16"
                   + (f" ({len(s['sensitivity_fp16_fallback'])} moved to FP16 by the sensitivity analysis)" if s["sensitivity_fp16_fallback"] else "")
                   + f"; selected plan vs FP32 student on {s['fidelity']['scenes']} val scenes: median ADE {f['ade']['median']} m, "
                     f"FDE {f['fde']['median']} m; weights {s['size']['ratio']}x smaller; report: {s['report']}")
    return EXIT_OK


def cmd_export(args) -> int:
    from quant.artifact import export

    s = export(args.quantized, args.out, quiet=args.quiet, runtime=not args.no_runtime)
    rt = s.get("runtime")
    _emit(args, s, f"exported the deployable to {s['out']} in {s['export_s']} s: "
                   + ", ".join(f"{n} {b / 1024:.0f} KiB" for n, b in s["files"].items())
                   + f"; programs check against eager: encoder {s['encoder_check_max_abs_diff']:.2g}, "
                     f"denoiser step {s['denoiser_step_check_max_abs_diff']:.2g} (max abs difference)"
                   + (f"; CPU runtime (AOTInductor) compiled in {rt['wall_s']} s, cached as {rt['key']}" if rt else ""))
    return EXIT_OK


# ---- profile / validate / gate ---------------------------------------------------------------------
def cmd_profile_list(args) -> int:
    from toolchain.latency.profiles import HOST, host_profile_path, list_profiles, load_profile

    # the shipped targets, and the host once `sddt profile calibrate` has measured it
    rows = [load_profile(n) for n in list_profiles() + ([HOST] if host_profile_path().is_file() else [])]
    obj = {"profiles": [p.to_dict() for p in rows]}
    lines = [f"{p.name:<22} {p.device}  {p.target}, {p.power_mode}: INT8 {p.get('compute', 'int8_tops_dense'):.4g} TOPS, "
             f"FP16 {p.get('compute', 'fp16_tflops_dense'):.4g} TFLOPS, FP32 {p.get('compute', 'fp32_tflops'):.4g} TFLOPS, "
             f"{p.get('memory', 'bandwidth_gbps'):.4g} GB/s" for p in rows]
    _emit(args, obj, "\n".join(lines))
    return EXIT_OK


def cmd_profile_show(args) -> int:
    from toolchain.latency.profiles import load_profile

    p = load_profile(args.name)
    obj = dict(p.to_dict(), sources=p.sources)
    lines = [f"{p.name}: {p.target}, power mode {p.power_mode} ({p.device}) — {p.path}"]
    for sec, vals in p.values.items():
        for k, v in vals.items():
            lines.append(f"  [{sec}] {k} = {v:g}    ({p.sources[sec][k]})")
    _emit(args, obj, "\n".join(lines))
    return EXIT_OK


def cmd_profile_calibrate(args) -> int:
    from toolchain.latency.host import calibrate_host, write_host_profile
    from toolchain.latency.profiles import host_profile_path

    out = args.out or host_profile_path()          # the user's cache, never the installed package
    if out.is_dir():
        raise InputError(out, "is a directory (--out names the profile file to write, e.g. host.toml)")
    m = calibrate_host(progress=None if args.quiet else (lambda name: print(
        f"compiling the host model's held-out workloads (once per torch and CPU): {name}", file=sys.stderr, flush=True)))
    write_host_profile(out, m)
    _emit(args, dict(m, out=str(out)), f"measured this machine into {out}: FP32 {m['fp32_tflops'] * 1e3:.1f} GFLOPS, FP16 "
                                       f"{m['fp16_tflops'] * 1e3:.1f} GFLOPS, INT8 {m['int8_tops'] * 1e3:.1f} GOPS (at {'x'.join(map(str, m['shape']))}), "
                                       f"{m['bandwidth_gbps']:.1f} GB/s (4 MB copy; DRAM {m['dram_gbps']:.1f}), {m['dispatch_us']:.2f} us per op")
    return EXIT_OK


def cmd_validate(args) -> int:
    from toolchain.validate import validate

    tiers = tuple(t for t, off in (("one_shot", args.no_one_shot), ("closed_loop", args.no_closed_loop)) if not off)
    r = validate(args.artifact, args.teacher, args.data, args.profile, args.out, student_path=args.student, scenes=args.scenes,
                 runs=args.runs, bank=args.bank, tiers=tiers, closed_loop_scenarios=args.scenarios, chunk=args.chunk,
                 quiet=args.quiet, seed=args.seed, host_profile=args.host_profile, gates=args.gates, max_scenes=args.max_scenes)
    if r is None:                  # a torchrun rank other than 0: its shard is in rank 0's report
        return EXIT_OK
    t = r["latency"]["target"]
    ol = r["fidelity"]["open_loop"]
    _emit(args, r, f"validated {args.artifact} in {r['wall_s']} s: ADE to the teacher {ol['ade_m']['median']} m (median of "
                   f"{ol['scenes']} scenes); predicted on {args.profile}: {t['total_ms']:.1f} ms "
                   "(" + ", ".join(f"{k} {v['ms']:.1f}" for k, v in t["stages"].items()) + f"); report: {args.out / 'report.json'}")
    return EXIT_OK


def cmd_gate(args) -> int:
    from toolchain.errors import EXIT_GATE_FAILED
    from toolchain.gate import check_outputs, gates_path, read_report, run_gates

    if args.write_baseline is not None:
        from toolchain.atomic import write_json

        dest = args.write_baseline
        check_outputs([dest], {"report": args.report, "baseline": args.baseline, "gates file": gates_path(args.gates)})
        if dest.exists() and not dest.is_file():
            raise InputError(dest, "exists and is not a regular file (--write-baseline names the baseline file to write)")
        rep = read_report(args.report)
        try:
            write_json(dest, rep)
        except OSError as e:
            raise InputError(dest, f"cannot be written ({e.strerror or e})") from None
        _emit(args, {"baseline": str(args.write_baseline)}, f"wrote baseline {args.write_baseline} from {args.report}")
        return EXIT_OK
    if args.out is None:
        raise InputError(None, "sddt gate needs --out (or --write-baseline FILE)")
    obj = run_gates(args.report, args.out, args.gates, args.baseline)
    results = obj["gates"]
    failed = obj["failed"]
    _emit(args, obj, (f"gates: PASS ({len(results)} of {len(results)})" if not failed else
                      f"gates: FAIL: {', '.join(failed)} ({len(results) - len(failed)} of {len(results)} passed)")
          + f"; {args.out / 'gates.md'}, {args.out / 'junit.xml'}")
    return EXIT_OK if not failed else EXIT_GATE_FAILED


# ---- pipeline ----------------------------------------------------------------------------------------
def cmd_pipeline(args) -> int:
    from dataclasses import replace

    from toolchain.errors import EXIT_GATE_FAILED
    from toolchain.pipeline.config import load_pipeline_config
    from toolchain.pipeline.run import InternalStageError, Pipeline, summary_table

    cfg = load_pipeline_config(args.preset, args.config)
    if args.profile is not None:
        from toolchain.latency.profiles import load_profile

        load_profile(args.profile)
        cfg = replace(cfg, validate=replace(cfg.validate, profile=args.profile))
    out = args.out or Path("runs") / cfg.preset
    quiet = args.quiet or args.json
    pipe = Pipeline(cfg, out, where=str(args.config) if args.config else f"pipeline preset {cfg.preset}",
                    baseline=str(args.baseline) if args.baseline else None)
    try:
        s = pipe.run(only=args.only, start=getattr(args, "from"), force=args.force, quiet=quiet,
                     progress=lambda line: print(line, file=sys.stderr, flush=True), until=args.until)
    except InternalStageError as e:
        print(f"sddt: internal error: {e}", file=sys.stderr)
        return EXIT_INTERNAL
    _emit(args, s, "" if args.quiet else summary_table(s))
    if args.quiet and not args.json:
        g = s.get("gate")
        if g and not g["passed"]:
            print(f"gates: FAIL: {', '.join(g['failed'])}; {out / 'reports' / 'junit.xml'}")
    return EXIT_GATE_FAILED if s["exit_code"] == 1 else EXIT_OK


# ---- plan --------------------------------------------------------------------------------------------
PLANNER_DEFAULTS = {"sampler": "ddim", "candidates": CANDIDATES, "guidance": "dynamic", "selection": "cost", "safety": "on"}   # for --model


def _engine(args, model, meta) -> str:
    """--engine, resolved by the one rule every command uses (toolchain.compile_cache.resolve_engine)."""
    from toolchain.compile_cache import resolve_engine

    return resolve_engine(getattr(args, "engine", None), next(model.parameters()).device.type,
                          deployable=meta.get("kind") == "sdd-deployable")


def _planner_from_args(args, model, meta):
    """A teacher or student checkpoint's planner from --sampler/--steps/--candidates/--guidance/
    --selection (defaults PLANNER_DEFAULTS, or beside an --artifact its manifest's settings; DDIM
    steps: a student's deployment steps, else 15). A deployable plans from its manifest alone
    (_deployable_planner)."""
    from toolchain.diffusion.samplers import SamplerSpec
    from toolchain.diffusion.schedule import NoiseSchedule, ScheduleConfig
    from toolchain.planning.guidance import GuidanceConfig
    from toolchain.planning.planner import Planner, PlannerConfig
    from toolchain.planning.safety import SafetyConfig
    from toolchain.planning.selection import SelectionConfig

    if meta.get("kind") == "sdd-deployable":
        raise RuntimeError("a deployable plans from its manifest (_deployable_planner), not from options")
    defaults = getattr(args, "planner_defaults", None) or PLANNER_DEFAULTS
    opt = {k: (getattr(args, k, None) if getattr(args, k, None) is not None else v) for k, v in defaults.items()
           if k not in ("steps", "timesteps")}
    try:
        dep = meta.get("deploy") if isinstance(meta.get("deploy"), dict) else {}
        # DDIM without --steps: the artifact's stored list beside an --artifact, else a student's own
        # deployment list, else DDIM-15 trailing; --steps N: N steps, trailing
        stored = defaults.get("timesteps") or (dep.get("timesteps") if isinstance(dep.get("timesteps"), list) else None)
        use_stored = opt["sampler"] == "ddim" and args.steps is None and stored
        steps = (len(stored) if use_stored else args.steps if args.steps is not None
                 else 1000 if opt["sampler"] == "ddpm" else DDIM_STEPS)
        cfg = PlannerConfig(num_candidates=opt["candidates"],
                            sampler=SamplerSpec(opt["sampler"], steps, timesteps=tuple(stored) if use_stored else None),
                            guidance=GuidanceConfig(mode=opt["guidance"]),
                            selection=SelectionConfig(mode=opt["selection"],
                                                      safety=SafetyConfig(enabled=opt.get("safety", "on") == "on")))
        schedule = NoiseSchedule(ScheduleConfig(**meta["schedule"]))
    except (ValueError, TypeError) as e:
        raise InputError(None, str(e)) from None
    engine = _engine(args, model, meta)
    if engine == "aoti":
        raise InputError(None, "--engine aoti runs a deployable's compiled runtime; a checkpoint plans eager or with --engine compile")
    return Planner(model, schedule, cfg, engine=engine)


def _artifact_defaults(args, artifacts) -> None:
    """Beside a deployable, a --model plans with the deployable's manifest settings (K, DDIM steps,
    guidance, selection) unless an option says otherwise, so the two are compared like for like."""
    if artifacts:
        from quant.artifact import planner_section, read_manifest

        p = planner_section(read_manifest(artifacts[0]), Path(artifacts[0]) / "manifest.json")
        args.planner_defaults = dict({k: p[k] for k in ("sampler", "steps", "candidates", "guidance", "selection", "timesteps")},
                                     safety="on" if p["safety"].enabled else "off")


def _load_deployable(args, path):
    """The exported deployable, opened (quant.deployable.Deployable). Its manifest's planner section is
    the one source of the sampler (DDIM over its stored timesteps), K (the static shape of its
    programs), guidance and selection: an option that asks for something else is refused (exit 2)
    naming the artifact and the manifest's value; one that repeats the manifest's value is accepted."""
    from quant.deployable import Deployable

    dep = Deployable.open(path, device=args.device or "cpu", int8_kernel=args.int8_kernel, fp16=args.fp16)
    p = dep.planner_section()
    fixed = {"sampler": p["sampler"], "steps": p["steps"], "candidates": p["candidates"], "guidance": p["guidance"],
             "selection": p["selection"], "safety": "on" if p["safety"].enabled else "off"}
    for key, value in fixed.items():
        given = getattr(args, key, None)
        if given is not None and given != value:
            raise InputError(path, f"the deployable's manifest fixes --{key} {value} (planner section: "
                                   + ("its programs are built for it" if key == "candidates" else
                                      f"it samples DDIM over its {p['steps']} stored timesteps" if key in ("sampler", "steps")
                                      else "it was calibrated for it") + "); "
                                   f"drop --{key} {given}")
    return dep


def _deployable_planner(args, dep):
    """The deployable's planner on --engine (the one resolution rule), its runtime compiled once if needed."""
    return dep.planner(getattr(args, "engine", None), quiet=getattr(args, "quiet", False))


def cmd_plan(args) -> int:
    from toolchain.planning.plan_log import plan_log

    if args.artifact is not None:
        dep = _load_deployable(args, args.artifact)
        meta, planner = dep.manifest, _deployable_planner(args, dep)
        info = {"artifact": str(args.artifact), "manifest_sha256": dep.digest}
    else:
        from teacher.train import load_model

        model, meta = load_model(args.model, device=args.device or "cpu")
        planner = _planner_from_args(args, model, meta)
        info = {"model": str(args.model)}
    s = plan_log(planner, meta["features"], args.log, args.out, args.style, seed=args.seed, every=args.every,
                 quiet=args.quiet, model_info=info)
    _emit(args, s, f"planned {s['frames']} frames of {s['log']} ({s['style']}, {s['sampler']}) -> {s['out']}; "
                   f"mean planned speed {s['mean_planned_speed']} m/s, {s['fallbacks']} fallback stops")
    return EXIT_OK


# ---- viz ----------------------------------------------------------------------------------------------
def cmd_viz(args) -> int:
    from teacher.train import load_model
    from toolchain.viz.run import viz

    planners, metas, info = {}, [], []
    _artifact_defaults(args, [args.artifact] if args.artifact is not None else [])
    for path in [p for p in (args.model, args.student) if p is not None]:
        model, meta = load_model(path, device=args.device or "cpu")
        name = meta["kind"].replace("sdd-", "")
        if name in planners:
            raise InputError(path, f"two {name} checkpoints given; --model takes the teacher, --student the student")
        planners[name] = _planner_from_args(args, model, meta)
        metas.append(meta)
        info.append(f"{name}: `{path}`")
    if args.artifact is not None:
        dep = _load_deployable(args, args.artifact)
        planners["deployable"] = _deployable_planner(args, dep)
        metas.append(dep.manifest)
        info.append(f"deployable: `{args.artifact}` (manifest {dep.digest[:12]})")
    if not planners:
        raise InputError(None, "give at least one of --model, --student, --artifact")
    if any(m["features"] != metas[0]["features"] for m in metas):
        raise InputError(args.artifact or args.student, "the models were trained on different feature configurations")
    order = {"teacher": 0, "student": 1, "deployable": 2}
    planners = dict(sorted(planners.items(), key=lambda kv: order.get(kv[0], 3)))
    s = viz(args.log, args.out, planners, metas[0]["features"], style=args.style, every=args.every, focus=args.frame,
            seed=args.seed, quiet=args.quiet, info="; ".join(info))
    _emit(args, s, f"wrote {', '.join(str(args.out / f) for f in s['files'].values())} ({s['recording']['calls']} planning "
                   f"calls, focus frame {s['focus_frame']}); open the recording with `rerun {args.out / s['files']['rrd']}`")
    return EXIT_OK


# ---- evaluate ----------------------------------------------------------------------------------------
def cmd_evaluate(args) -> int:
    from toolchain.evaluation.baselines import ConstantVelocityPlanner, IDMPlanner, LogReplayPlanner, SDDPlannerAdapter
    from toolchain.evaluation.evaluate import evaluate, markdown

    if args.out is not None:                     # before the evaluation, not after it
        from toolchain.atomic import out_dir_or_absent

        out_dir_or_absent(args.out, "evaluation.json and evaluation.md")
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    known = {"sdd", "idm", "cv", "replay"}
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise InputError(None, f"unknown planners {bad} (choose from {', '.join(sorted(known))})")
    data = None if args.bank is not None else _recorded_dataset(args.data, args.artifact, args.model)
    _artifact_defaults(args, args.artifact)
    planners = {}
    note = ""
    for n in names:
        if n == "sdd":
            if not args.model and not args.artifact:
                raise InputError(None, "planner 'sdd' needs --model or --artifact")
            from teacher.train import load_model

            notes = []
            for path in (args.model or []) + (args.artifact or []):
                dep = _load_deployable(args, path) if path in (args.artifact or []) else None
                model, meta = (dep.model, dep.manifest) if dep is not None else load_model(path, device=args.device or "cpu")
                if args.kappa is not None or args.gamma is not None:
                    _override_attention(model, args.kappa, args.gamma)
                planner = _deployable_planner(args, dep) if dep is not None else _planner_from_args(args, model, meta)
                spec = f"{planner.cfg.sampler.kind.upper()}-{len(planner.make_sampler().timesteps)}"
                who = meta["kind"].replace("sdd-", "").replace("deployable", "deployable INT8/FP16")
                label = f"{who} {spec}"
                if label in planners:
                    label = f"{who} {spec} ({Path(path).parent.name or Path(path).name})"
                pc = planner.cfg
                notes.append(f"{label}: {Path(path)} (K = {pc.num_candidates}, guidance {pc.guidance.mode}, selection "
                             f"{pc.selection.mode}{', from its manifest' if meta['kind'] == 'sdd-deployable' else ''})")
                planners[label] = SDDPlannerAdapter(planner)
                planners[label].features = meta.get("features")  # evaluate refuses a dataset cut otherwise
            note = ("SDD planners" + ("" if args.kappa is None else f", kappa = {args.kappa}")
                    + ("" if args.gamma is None else f", gamma = {args.gamma}") + ": " + "; ".join(notes))
        elif n == "idm":
            planners["idm"] = IDMPlanner()
        elif n == "cv":
            planners["constant-velocity"] = ConstantVelocityPlanner()
        else:
            planners["log-replay"] = LogReplayPlanner()
    if args.bank is not None:
        return _evaluate_bank(args, planners, note)
    if (args.rrd or args.render) and args.mode != "closed":
        raise InputError(None, "--rrd and --render record closed-loop rollouts: use --mode closed")
    kept: list = []
    sink = None if not (args.rrd or args.render) else (lambda name, roll, rows: kept.extend((name, r) for r in roll))
    res = evaluate(planners, data, args.split, mode=args.mode, style=args.style, duration=args.duration,
                   reactive=args.reactive, seed=args.seed, logs_dir=args.logs, quiet=args.quiet,
                   record_dir=args.record, per_log=args.per_log, rollout_sink=sink)
    res["note"] = note
    if args.rrd:
        from toolchain.viz.recording import record_rollouts

        res["rrd"] = record_rollouts(args.rrd, kept)
    if args.render:
        from toolchain.viz.figures import rollout_png
        from toolchain.evaluation.record import safe_name

        by_sc: dict = {}
        for name, r in kept:
            by_sc.setdefault(r.scenario.name, {})[name] = r
        res["renders"] = [str(rollout_png(args.render / f"{safe_name(n)}.png", rs, title=f"closed loop: {n}")) for n, rs in by_sc.items()]
    from toolchain.atomic import finite

    res = finite(res)
    return _write_evaluation(args, res, markdown(res, note), "evaluation")


def _write_evaluation(args, res: dict, md: str, stem: str) -> int:
    """OUT/<stem>.json and OUT/<stem>.md (with --out), then the Markdown, or the JSON with --json."""
    from toolchain.atomic import atomic_file, write_json

    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        write_json(args.out / f"{stem}.json", res)
        with atomic_file(args.out / f"{stem}.md", "w") as f:
            f.write(md + "\n")
    if args.json:
        print(json.dumps(res, indent=2, sort_keys=True, default=_json_default))
    else:
        print(md)
    return EXIT_OK


def _evaluate_bank(args, planners: dict, note: str) -> int:
    """`sddt evaluate --bank`: both tiers (or one) on a benchmark bank, sharded under torchrun; rank 0
    prints and writes report.json / report.md."""
    from toolchain.atomic import finite
    from toolchain.dataset.features import FeatureConfig
    from toolchain.evaluation.bank import load_bank
    from toolchain.evaluation.bank_eval import evaluate_bank, markdown
    from toolchain.evaluation.evaluate import _features_dict
    from toolchain.evaluation.tiers import TierSettings, shard_from_env

    if args.record or args.rrd or args.render:
        raise InputError(None, "--record, --rrd and --render record split evaluations; not with --bank")
    if args.reference is not None and args.reference not in planners:
        raise InputError(None, f"--reference {args.reference!r} is not one of the planners {list(planners)}")
    feats = {n: _features_dict(p.features) for n, p in planners.items() if getattr(p, "features", None)}
    if len({json.dumps(f, sort_keys=True) for f in feats.values()}) > 1:
        raise InputError(None, f"the models were trained on different feature settings ({sorted(feats)}): evaluate them separately")
    fcfg = FeatureConfig(**next(iter(feats.values()))) if feats else FeatureConfig()
    bank = load_bank(args.bank)
    tiers = ("one_shot", "closed_loop") if args.tier == "both" else (args.tier.replace("-", "_"),)
    settings = TierSettings(seed=args.seed, chunk=args.chunk, reactive=args.reactive, closed_loop_scenarios=args.scenarios)
    shard = shard_from_env()
    rep = evaluate_bank(bank, planners, fcfg, tiers, settings, reference=args.reference, shard=shard, quiet=args.quiet,
                        shard_dir=None if args.out is None else args.out / "shards")
    shard.close()
    if not shard.main:
        return EXIT_OK
    rep["note"] = note
    rep["world_size"] = shard.world
    rep["provenance"] = run_provenance()
    rep = finite(rep)
    return _write_evaluation(args, rep, markdown(rep), "report")



def _recorded_dataset(data, artifacts, models) -> Path:
    """--data, else the dataset the first --artifact (its run record) or --model (its checkpoint)
    records, verified against the recorded content hash."""
    if data is not None:
        return data
    if artifacts:
        from quant.artifact import artifact_dataset, read_manifest

        return artifact_dataset(artifacts[0], read_manifest(artifacts[0]))
    if models:
        from toolchain.checkpoint import read_meta, resolve
        from toolchain.provenance import checkpoint_dataset

        return checkpoint_dataset(None, resolve(models[0]), read_meta(models[0]))
    raise InputError(None, "--data is required when no --model or --artifact records its dataset")


def _json_default(o):
    return None


def _override_attention(model, kappa, gamma) -> None:
    """Inference-time overrides for the kappa / gamma sweeps (a trained model is not retrained)."""
    from teacher.encoder import set_attention

    try:
        set_attention(model.encoder, kappa, gamma)
    except ValueError as e:
        raise InputError(None, f"--{e}") from None


# ---- parser -----------------------------------------------------------------------------------------
def common(q: argparse.ArgumentParser) -> None:
    q.add_argument("--json", action="store_true", help="print one machine-readable JSON object on stdout")
    q.add_argument("--quiet", action="store_true", help="no progress display")
    q.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                   help="diagnostics on stderr (engine choices, cache hits and misses, resolved files), beside the progress")


LOGGERS = ("toolchain", "teacher", "student", "quant")


def setup_logging(verbose: bool) -> None:
    """Diagnostics through `logging` (each module's logger, under the four packages), on stderr:
    warnings always, debug records with --verbose (or SDDT_VERBOSE=1, which torchrun workers inherit)."""
    import logging

    verbose = verbose or os.environ.get("SDDT_VERBOSE", "") not in ("", "0")
    if verbose:
        os.environ["SDDT_VERBOSE"] = "1"          # the processes a command starts (torchrun workers) log too
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("sddt %(levelname)s %(name)s: %(message)s"))
    for name in LOGGERS:
        log = logging.getLogger(name)
        log.handlers[:] = [handler]
        log.propagate = False
        log.setLevel(logging.DEBUG if verbose else logging.WARNING)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sddt", description="Distil, quantize, validate and gate the SDD diffusion trajectory planner.")
    p.add_argument("--version", action="version", version=f"sddt {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="diagnostics on stderr (also after the command)")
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
    s.add_argument("--force", action="store_true",
                   help="write into an --out directory that holds files an earlier synth did not write (those are left alone, "
                        "except files named like a new log, which are overwritten)")
    common(s)
    s.set_defaults(func=cmd_data_synth)

    bb = dsub.add_parser("bench", help="build a held-out benchmark bank (one-shot scenes and closed-loop scenarios)",
                         description="Simulate drive logs from the bank's own seed (never a training seed), label every "
                                     "one-shot instant and closed-loop window by kind (free road, curve, slow leader, queue, "
                                     "merge, signalized intersection, pedestrian crossing, parked car, cyclist) and style, "
                                     "and write OUT/bank.json (content-addressed: its digest names the bank in every report) "
                                     "beside OUT/logs/. `sddt evaluate --bank OUT` and validate read it.")
    bb.add_argument("--out", type=Path, required=True, help="the bank directory")
    bb.add_argument("--preset", choices=("smoke", "default", "paper"), default="default",
                    help="size: smoke (6 scenes), default (1,500 independent scenes: 4,500 one-shot rows, 300 closed-loop "
                         "windows, each in a scene of its own), paper (6,000 scenes: 18,000 rows, 1,200 windows)")
    bb.add_argument("--seed", type=int, default=None, help="the bank's seed (default 20261299; a training data seed is refused)")
    bb.add_argument("--scenes", type=_positive(int), default=None, help="independent scenes, each driven in the three styles (default: the preset's)")
    bb.add_argument("--instants", type=_positive(int), default=None, help="one-shot planning instants per log (default: the preset's)")
    bb.add_argument("--closed-loop", type=int, default=None, help="closed-loop windows, one per scene (default: the preset's)")
    bb.add_argument("--exclude-seed", type=int, action="append", default=None,
                    help="another training data seed the bank must not use (repeatable; 20261214, the default data's, always is)")
    bb.add_argument("--workers", type=_positive(int), default=None, help="processes (default: one per CPU)")
    bb.add_argument("--force", action="store_true", help="write into an --out directory that holds other files")
    common(bb)
    bb.set_defaults(func=cmd_data_bench)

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
    b.add_argument("--split", choices=("test", "val"), default=None,
                   help="put every log in this one split: an evaluation-only dataset (no train split, no normalization.json; "
                        "models evaluated on it use their own normalisation)")
    b.add_argument("--workers", type=_positive(int), default=None, help="processes (default: one per CPU)")
    b.add_argument("--force", action="store_true",
                   help="write into an --out directory that holds other files (only the dataset's own files are replaced)")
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
    _add_distill(sub)
    _add_quantize(sub)
    _add_validate(sub)
    _add_plan(sub)
    _add_viz(sub)
    _add_evaluate(sub)
    return p


def _add_evaluate(sub) -> None:
    e = sub.add_parser("evaluate", help="closed- or open-loop planning metrics: the paper's Tables I and II",
                       description="Score planners on a dataset split's logs: closed loop (re-plan at 10 Hz, a bicycle "
                                   "model tracks the plan, agents replay the log or react with IDM) or open loop (each "
                                   "plan scored against the log). Prints Table I (NC, DAC, TTC, Comf., EP, SM-PDMS, "
                                   "overall and per style) and the Val14 columns of Table II; Markdown, or JSON with --json.")
    e.add_argument("--model", type=Path, action="append", default=None,
                   help="a trained model directory, teacher or student (planner 'sdd'); repeat to compare models side by side")
    e.add_argument("--artifact", type=Path, action="append", default=None,
                   help="a deployable artifact directory (sddt export), planner 'sdd'; repeatable, beside --model")
    e.add_argument("--data", type=Path, default=None,
                   help="the dataset directory (its manifest names the logs; default: the one the first --artifact or "
                        "--model records, verified by its content hash)")
    e.add_argument("--logs", type=Path, default=None, help="the logs directory, if not where the dataset was built from")
    e.add_argument("--bank", type=Path, default=None,
                   help="evaluate on a benchmark bank (sddt data bench) instead of a dataset split: the one-shot and closed-loop "
                        "tiers with paired 95 %% intervals, report.json / report.md in --out; under torchrun the scenarios are "
                        "sharded across the ranks and merged in bank order")
    e.add_argument("--tier", choices=("both", "one-shot", "closed-loop"), default="both", help="--bank: which tiers (default both)")
    e.add_argument("--scenarios", type=_positive(int), default=None, help="--bank: the first N closed-loop scenarios (default all)")
    e.add_argument("--chunk", type=_positive(int), default=32,
                   help="--bank: scenes per planner batch and per unit of sharded work (default 32; part of the result's identity)")
    e.add_argument("--reference", default=None, help="--bank: the planner the deltas are taken against (default the first)")
    e.add_argument("--split", default="test", choices=("train", "val", "test"))
    e.add_argument("--mode", choices=("closed", "open"), default="closed")
    e.add_argument("--reactive", action="store_true", help="closed loop: agents follow their paths under IDM instead of replaying")
    e.add_argument("--style", default="all", help="all (each scenario in its log's style) or one style (only its logs)")
    e.add_argument("--planners", default="sdd,idm,cv,replay", help="comma-separated: sdd, idm, cv, replay")
    e.add_argument("--duration", type=_positive(float), default=15.0, help="closed-loop scenario length, s (default 15)")
    e.add_argument("--per-log", type=_positive(int), default=2,
                   help="scenarios per log: the first and last window that fit, more spaced evenly between (default 2)")
    _planner_args(e, "; DDPM-1000 is too slow for closed loop on a CPU", " (ablation, Table V)", " (ablation, Table IV)")
    _deploy_args(e)
    e.add_argument("--kappa", type=float, default=None, help="ablation: set kappa at inference (Table III sweep)")
    e.add_argument("--gamma", type=float, default=None, help="ablation: set gamma at inference (Table III sweep)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--device", default=None)
    e.add_argument("--out", type=Path, default=None, help="also write evaluation.json and evaluation.md here")
    e.add_argument("--record", type=Path, default=None,
                   help="closed loop: write every rollout (ego, agents, each step's plan, Foxglove views) to RECORD/<planner>/<scenario>.mcap")
    e.add_argument("--rrd", type=Path, default=None,
                   help="closed loop: record every rollout into one rerun recording (rollout/<planner>/<scenario>/...)")
    e.add_argument("--render", type=Path, default=None,
                   help="closed loop: one BEV PNG per scenario with every planner's rollout, in RENDER/<scenario>.png")
    common(e)
    e.set_defaults(func=cmd_evaluate)


def _planner_args(p, sampler_note: str = "", guidance_note: str = "", selection_note: str = "") -> None:
    """The planner options `plan` and `evaluate` share (read by _planner_from_args)."""
    # Defaults None: "not given" must be told apart, a deployable takes these from its manifest's
    # planner section and refuses a differing value; a model gets PLANNER_DEFAULTS.
    art = "; a deployable: its manifest's (a different value is refused)"
    p.add_argument("--sampler", choices=("ddpm", "ddim"), default=None,
                   help="ddim (default) or ddpm (all 1000 steps)" + sampler_note + art)
    p.add_argument("--steps", type=_positive(int), default=None, help="DDIM steps (default: a student's deployment steps, else 15)" + art)
    p.add_argument("--candidates", type=_positive(int), default=None, help="K candidates per call (default 16)" + art)
    p.add_argument("--guidance", choices=("off", "fixed", "dynamic"), default=None, help="guidance (default dynamic)" + guidance_note + art)
    p.add_argument("--selection", choices=("cost", "base"), default=None,
                   help="cost-based selection (default) or the first valid candidate" + selection_note + art)
    p.add_argument("--safety", choices=("on", "off"), default=None,
                   help="safety-first selection (default on): every path also under braking / holding speed profiles, "
                        "candidates predicted to collide, fail time-to-collision, leave the lanes or run a red line "
                        "removed; off: only the kinematic feasibility (the ablation)" + art)
    p.add_argument("--engine", choices=("auto", "eager", "compile", "aoti"), default="auto",
                   help="how the planning call runs: auto (default: a deployable on the CPU its compiled AOTInductor runtime, "
                        "built once per artifact and host and cached; a checkpoint eager), eager (the reference), compile "
                        "(torch.compile, Inductor), aoti (the deployable's runtime)")


def _add_quantize(sub) -> None:
    q = sub.add_parser("quantize", help="post-training INT8 (FP16 for sensitive layers), calibrated on the DDIM-15 loop",
                       description="Static PTQ of a student: INT8 weights per output channel and INT8 activations per tensor "
                                   "for the denoiser's transformer layers, FP16 for the encoder, embeddings, input/output "
                                   "projections and attention matmuls. Calibration plans train-split scenes with DDIM-15, "
                                   "guidance and K candidates and observes every step; a one-layer-at-a-time sensitivity "
                                   "analysis moves the most sensitive layers to FP16 until the fidelity budget is met. "
                                   "Writes OUT/quant.json, OUT/quantized.safetensors and OUT/report.{json,md}.")
    q.add_argument("--student", type=Path, required=True, help="the student's model directory (distill's OUT/model)")
    q.add_argument("--data", type=Path, default=None,
                   help="the dataset the student was trained on (default: the one its checkpoint records, verified by its content hash)")
    q.add_argument("--out", type=Path, required=True, help="output directory")
    q.add_argument("--config", type=Path, default=None, help="a TOML file with a [quantize] table (keys of QuantConfig)")
    q.add_argument("--calib-scenes", type=_positive(int), default=None, help="train scenes to calibrate on (default 128)")
    q.add_argument("--combine", choices=("max", "mean", "pooled", "per-step"), default=None,
                   help="how the per-step ranges become scales (default from the config)")
    q.add_argument("--budget", type=_positive(float), default=None, help="median ADE budget in m vs the FP32 student (default 0.05)")
    q.add_argument("--report-scenes", type=_positive(int), default=None, help="val scenes of the fidelity report (default 64)")
    q.add_argument("--no-sensitivity", action="store_true", help="skip the sensitivity analysis (keep the default policy)")
    q.add_argument("--seed", type=int, default=None, help="scene choice and sampler noise (default 0)")
    common(q)
    q.set_defaults(func=cmd_quantize)
    x = sub.add_parser("export", help="package a quantized model as the deployable artifact (manifest, safetensors, .pt2)",
                       description="Write the deployable: manifest.json (hashes of every file and of the sources, configs, "
                                   "precision map, calibration, DDIM timesteps, normalisation, versions, git commit), "
                                   "weights.safetensors (INT8 + scales, FP16) and torch.export programs of the encoder and "
                                   "of one denoiser step. `sddt plan/evaluate --artifact OUT` run it.")
    x.add_argument("--quantized", type=Path, required=True, help="the directory `sddt quantize` wrote")
    x.add_argument("--out", type=Path, required=True, help="the artifact directory")
    x.add_argument("--no-runtime", action="store_true",
                   help="skip compiling the CPU planning runtime (AOTInductor, ~1-3 min on 2 cores; cached by the artifact's "
                        "digest: a later --artifact command on the CPU builds it once if it is missing)")
    common(x)
    x.set_defaults(func=cmd_export)


def _add_validate(sub) -> None:
    pr = sub.add_parser("profile", help="hardware profiles: list, show, calibrate the host",
                        description="Hardware profiles (profiles/*.toml, every number with its source) read by the latency model.")
    psub = pr.add_subparsers(dest="profile_command", metavar="SUBCOMMAND", required=True)
    pl = psub.add_parser("list", help="list the profiles", description="List the hardware profiles.")
    pl.add_argument("--json", action="store_true", help="print JSON on stdout")
    pl.set_defaults(func=cmd_profile_list)
    ps = psub.add_parser("show", help="one profile with every number's source", description="Show one profile and its sources.")
    ps.add_argument("name", help="a profile name (e.g. orin-agx-64gb-maxn, host) or a .toml path")
    ps.add_argument("--json", action="store_true", help="print JSON on stdout")
    ps.set_defaults(func=cmd_profile_show)
    pc = psub.add_parser("calibrate", help="measure this machine into the host profile",
                         description="Measure matmul throughput per dtype (FP32, FP16, INT8), memory bandwidth, per-op "
                                     "dispatch cost and the compiled-path model's constants (fitted on held-out "
                                     "AOTI-compiled workloads, built once per torch and CPU into ~/.cache/sddt) into the "
                                     "host profile: $XDG_CACHE_HOME/sddt/host.toml (default "
                                     "~/.cache/sddt/host.toml; the profile named `host`), or --out FILE.")
    pc.add_argument("--out", type=Path, default=None,
                    help="the profile file to write (default $XDG_CACHE_HOME/sddt/host.toml, i.e. ~/.cache/sddt/host.toml)")
    common(pc)
    pc.set_defaults(func=cmd_profile_calibrate)

    v = sub.add_parser("validate", help="fidelity against the teacher and per-stage latency (host measured, targets predicted)",
                       description="Validate a deployable: open- and closed-loop fidelity against the teacher (same noise), "
                                   "per-stage latency measured on this host and predicted by the latency model on the host and on "
                                   "every target profile. Writes OUT/report.json and OUT/report.md for `sddt gate`.")
    v.add_argument("--artifact", type=Path, required=True, help="the deployable (sddt export)")
    v.add_argument("--teacher", type=Path, required=True, help="the teacher's model directory")
    v.add_argument("--data", type=Path, default=None,
                   help="the dataset (default: the one the artifact's run.json records, verified by its content hash)")
    v.add_argument("--profile", default="orin-agx-64gb-maxn", help="the target profile the gates read (default orin-agx-64gb-maxn)")
    v.add_argument("--student", type=Path, default=None, help="also measure and predict the FP32 student on the host")
    v.add_argument("--host-profile", default=None, metavar="FILE",
                   help="the host profile to price the host with (a .toml, or `host`: the one `sddt profile calibrate` "
                        "wrote); default: calibrate this machine into OUT/host.toml")
    v.add_argument("--out", type=Path, required=True, help="output directory")
    v.add_argument("--scenes", type=_positive(int), default=32, help="val scenes for the open-loop fidelity (default 32)")
    v.add_argument("--runs", type=_positive(int), default=20, help="timed planning calls per model on the host (default 20)")
    v.add_argument("--bank", type=Path, default=None,
                   help="the held-out benchmark bank (sddt data bench) the fidelity tiers run on: one-shot and closed loop, the "
                        "deployable against the teacher with paired 95 %% intervals (the teacher's results cached by its digest, "
                        "the bank's and the settings); without it the tiers do not run and their gates fail closed")
    v.add_argument("--no-one-shot", action="store_true", help="skip the one-shot tier (its gates then fail closed)")
    v.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop tier (its gates then fail closed)")
    v.add_argument("--scenarios", type=_positive(int), default=None, help="the first N of the bank's closed-loop windows (default all)")
    v.add_argument("--max-scenes", type=_positive(int), default=None,
                   help="the one-shot tier's budget: its first N entries in bank order (default all)")
    v.add_argument("--gates", default=None, metavar="PROFILE|FILE",
                   help="the gates profile (default, release, smoke) or TOML file whose fidelity gates the tiers stop on: each tier is "
                        "looked at after blocks of chunks and stops once its gates are resolved (group-sequential, [sequential] "
                        "in the file); default: the default profile")
    v.add_argument("--chunk", type=_positive(int), default=32, help="scenes per planner batch and per unit of sharded work (default 32)")
    v.add_argument("--seed", type=int, default=0)
    common(v)
    v.set_defaults(func=cmd_validate)

    pp = sub.add_parser("pipeline", help="the whole chain: data, teacher, distil, quantize, export, viz, bench, validate, gate (cached)",
                        description="Run data -> teacher -> distil -> quantize -> DDIM-15 export -> validate -> gate into one "
                                    "run directory. Each stage reruns only when its config or an upstream artifact changed; a "
                                    "killed run resumes from the last checkpoint. Exit 0 all gates pass, 1 a gate failed, 2 bad "
                                    "input or usage, 3 an internal error (with the log's path).")
    pp.add_argument("--config", type=Path, default=None, help="a pipeline TOML merged over the preset (unknown keys are errors)")
    from toolchain.pipeline.config import PRESETS as PIPELINE_PRESETS
    pp.add_argument("--preset", choices=PIPELINE_PRESETS, default=None,
                    help="the shipped preset (default: the config's `preset`, else default)")
    pp.add_argument("--profile", default=None, help="the target profile of the latency gates (default orin-agx-64gb-maxn)")
    pp.add_argument("--baseline", type=Path, default=None, help="a stored baseline report for the regression gates")
    pp.add_argument("--out", type=Path, default=None, help="the run directory (default runs/PRESET)")
    pp.add_argument("--from", dest="from", default=None, metavar="STAGE", help="rerun STAGE and every stage after it")
    pp.add_argument("--only", default=None, metavar="STAGE", help="run only STAGE (its inputs must be complete)")
    pp.add_argument("--until", default=None, metavar="STAGE", help="stop after STAGE (e.g. export: the deployable, no validation)")
    pp.add_argument("--force", action="store_true", help="rerun every stage, cached or not")
    common(pp)
    pp.set_defaults(func=cmd_pipeline)

    g = sub.add_parser("gate", help="release gates over a validate report: exit 0 pass, 1 a gate failed, 2 bad input",
                       description="Check a `sddt validate` report against the gates data file (default: the paper's Table VI "
                                   "budgets on AGX Orin MAXN, fidelity bounds, artifact size) and, with --baseline, against a stored "
                                   "report. Writes OUT/gates.json, OUT/gates.md and OUT/junit.xml. A missing or NaN metric fails.")
    g.add_argument("--report", type=Path, required=True, help="report.json from sddt validate")
    g.add_argument("--out", type=Path, default=None, help="output directory for gates.json, gates.md, junit.xml")
    g.add_argument("--baseline", type=Path, default=None, help="a stored baseline report: no metric worse than its tolerance")
    g.add_argument("--gates", default=None, metavar="PROFILE|FILE",
                   help="a gates profile (default, release, smoke: toolchain/gates/) or a gates TOML file (default: the default profile)")
    g.add_argument("--write-baseline", type=Path, default=None, metavar="FILE", help="write REPORT as a new baseline FILE and exit")
    common(g)
    g.set_defaults(func=cmd_gate)


def _deploy_args(p) -> None:
    p.add_argument("--int8-kernel", choices=("int", "emulate"), default=None,
                   help="deployable only: real integer kernels (default on CPU) or their bit-exact emulation")
    p.add_argument("--fp16", choices=("emulate", "fp32", "native"), default="emulate",
                   help="deployable only: FP16 layers emulated (default), FP32 on FP16 weights, or native FP16 (CUDA)")


def _add_plan(sub) -> None:
    pl = sub.add_parser("plan", help="plan frame by frame over a drive log and write the plans to MCAP",
                        description="Run the planner (K candidates, sampler with dynamic guidance, feasibility "
                                    "post-processing, cost-based selection) at every frame of a drive log; writes "
                                    "/plan/selected, /plan/candidates, /plan/guidance, and for Foxglove /viz/plan, /viz/scene, "
                                    "/viz/map and /tf (well-known schemas) to OUT.")
    src = pl.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", type=Path, help="a trained model directory (e.g. RUN/model)")
    src.add_argument("--artifact", type=Path, help="a deployable artifact directory (sddt export): INT8/FP16, DDIM-15")
    pl.add_argument("--log", type=Path, required=True, help="the drive log (.mcap)")
    pl.add_argument("--style", required=True, help="aggressive, normal or conservative")
    pl.add_argument("--out", type=Path, required=True, help="the plan file to write (.mcap)")
    _planner_args(pl)
    _deploy_args(pl)
    pl.add_argument("--every", type=_positive(int), default=1, help="plan every k-th frame (default 1)")
    pl.add_argument("--seed", type=int, default=0)
    pl.add_argument("--device", default=None, help="cpu or cuda")
    common(pl)
    pl.set_defaults(func=cmd_plan)


def _add_viz(sub) -> None:
    v = sub.add_parser("viz", help="a rerun recording and BEV renders of the planner on one drive log",
                       description="Plan a drive log every --every frames with the teacher, the student and/or the deployable "
                                   "(same noise for each) and write OUT/planner.rrd (map, agents, ego, the K candidates and "
                                   "the selected plan per model side by side, the focus call's denoising on a diffusion_step "
                                   "timeline with the guidance weights per step, per-stage latency), OUT/styles.png (the three "
                                   "styles on the focus frame, Fig. 5), OUT/models.png (the models on the focus frame) and "
                                   "OUT/viz.json. Open the recording with `rerun OUT/planner.rrd`.")
    v.add_argument("--log", type=Path, required=True, help="the drive log (.mcap)")
    v.add_argument("--model", type=Path, default=None, help="the teacher's model directory")
    v.add_argument("--student", type=Path, default=None, help="the student's model directory")
    v.add_argument("--artifact", type=Path, default=None, help="the deployable artifact directory (sddt export)")
    v.add_argument("--out", type=Path, required=True, help="output directory")
    v.add_argument("--style", default="normal", help="aggressive, normal (default) or conservative")
    v.add_argument("--every", type=_positive(int), default=10, help="plan every k-th frame (default 10: 1 Hz)")
    v.add_argument("--frame", type=int, default=None, help="the focus frame (denoising timeline, renders); default the planning call with the highest logged ego speed")
    _planner_args(v)
    _deploy_args(v)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--device", default=None, help="cpu or cuda")
    common(v)
    v.set_defaults(func=cmd_viz)


def _run_args(p, lands: str, presets_help: str, tables: str, data_required: bool = True) -> None:
    """The options train-teacher and distill share."""
    p.add_argument("--data", type=Path, required=data_required, default=None,
                   help="dataset directory (sddt data build)" + ("" if data_required else
                                                                 "; default: the one the teacher's checkpoint records"))
    p.add_argument("--out", type=Path, required=True, help=f"run directory; {lands} lands in OUT/model")
    p.add_argument("--preset", choices=("smoke", "default", "paper"), default="default", help=presets_help)
    p.add_argument("--config", type=Path, default=None, help=f"a TOML file with {tables} tables merged over --preset's, key by key "
                   "(a key the file leaves out keeps the preset's value)")
    p.add_argument("--steps", type=_positive(int), default=None, help="override the number of optimizer steps")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in OUT (bit for bit)")


def _add_train_teacher(sub) -> None:
    t = sub.add_parser("train-teacher", help="train the SDD Planner teacher (1000-step DDPM)",
                       description="Train the full-precision teacher with the epsilon-prediction loss: AdamW, EMA, "
                                   "warm-up + cosine LR, gradient clipping, validation loss, atomic checkpoints every "
                                   "ckpt_every steps. Launch with torchrun for several processes (gloo on CPU, NCCL on CUDA).")
    _run_args(t, "the trained model", "smoke: seconds, for tests; default: the embedded default (<= 20 min on 2 CPU cores); "
                                      "paper: D=128, H=8, B=32, for a GPU", "[model] and [train]")
    t.add_argument("--attention", choices=("uniform", "static", "learnable"), default=None,
                   help="ablation (Table IV): the distance-aware attention variant (default: the preset's, learnable)")
    t.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    common(t)
    t.set_defaults(func=cmd_train_teacher)


def _add_distill(sub) -> None:
    d = sub.add_parser("distill", help="distil a compact student from the teacher (aware of DDIM-15)",
                       description="Train a narrower, shallower SDD Planner from the teacher: epsilon matching to the "
                                   "teacher, the ground-truth epsilon loss, feature distillation (z_style and denoiser "
                                   "blocks through learned projections), timesteps weighted toward the 15 DDIM steps, and "
                                   "trajectory matching of the student's DDIM-15 to the teacher's deterministic plans (its DDIM-15 in the default preset); optionally "
                                   "on-policy rounds ([distill] on_policy_rounds: the student drives closed loop on the "
                                   "train logs and the teacher labels the states it visits). Teacher "
                                   "targets are cached by content. Same machinery as train-teacher: resume, torchrun, "
                                   "checkpoints. Writes OUT/model and OUT/report.json (parameters, FLOPs, fidelity).")
    d.add_argument("--teacher", type=Path, required=True, help="the teacher's model directory (train-teacher's OUT/model)")
    _run_args(d, "the student", "smoke: seconds, for tests; default: for the default teacher on 2 CPU cores; "
                                "paper: for the paper-size teacher", "[student], [train] and [distill]", data_required=False)
    d.add_argument("--cache", type=Path, default=None, help="directory of cached teacher targets (default OUT/cache)")
    d.add_argument("--report-scenes", type=int, default=64, help="val scenes for the fidelity report (-1: no report)")
    d.add_argument("--no-ddpm", action="store_true", help="fidelity against the teacher's DDIM-15 only (skip DDPM-1000)")
    d.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    common(d)
    d.set_defaults(func=cmd_distill)


def _internal_error(exc: BaseException) -> int:
    log_dir = Path(os.environ.get("SDDT_LOG_DIR", Path(tempfile.gettempdir()) / "sddt-logs"))
    log_dir.mkdir(parents=True, exist_ok=True)
    path = log_dir / f"error-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    path.write_text("".join(traceback.format_exception(exc)))
    print(f"sddt: internal error: {type(exc).__name__}: {exc} (traceback in {path})", file=sys.stderr)
    return EXIT_INTERNAL


def _error_file(line: str) -> None:
    """Under a launcher that hides exit codes (torchrun exits 1 for any failed worker), the one line
    of bad input also goes to $SDDT_ERROR_FILE, where the parent (the pipeline) reads it."""
    path = os.environ.get("SDDT_ERROR_FILE")
    if path:
        try:
            with open(path, "a") as f:
                f.write(line + "\n")
        except OSError:
            pass


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(bool(getattr(args, "verbose", False)))
    try:
        return int(args.func(args))
    except InputError as e:
        print(f"sddt: error: {e.line()}", file=sys.stderr)
        _error_file(e.line())
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("sddt: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # the one place that turns any other failure into exit 3 with a log
        return _internal_error(e)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
