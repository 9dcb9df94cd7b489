"""``python -m bench``: run, score and report the benchmark.  See ``--help``."""

from __future__ import annotations

import errno
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

from bench import report
from bench.harness import output, provenance
from bench.harness.cases import Case, all_cases, validate_case
from bench.harness.metrics import summary_columns
from bench.harness.run import export_tables, run_cases
from bench.harness.settings import default_settings
from bench.harness.store import Store
from problems.errors import UsageError, one_line

if TYPE_CHECKING:  # for the hints: the modules import the settings where they use them
    from bench.harness.settings import Settings


def _unexpected(df: pd.DataFrame) -> pd.DataFrame:
    """Cases that crashed or timed out (infeasible frames and honest failures are results)."""
    return df[df["status"].isin(["error", "timeout"])] if len(df) else df


def _harness_settings(args) -> Settings:
    """The default settings with the harness options of the command line (not part of any
    case id: they change how cases run, not their answers)."""
    settings = default_settings()
    if getattr(args, "time_limit", None) is not None:
        settings = settings.with_overrides({"case_time_limit_s": args.time_limit})
    return settings


def _problems(args, default: list[str] | None = None) -> tuple[list[str], dict]:
    """The problems a command line selects (names, and any from OpenSim files) and the
    settings' ``problem_files``; a problem from files is built here (or read from the cache), so
    that a mistake in the files is found before an output folder is made."""
    from bench.options import file_problems
    from problems.registry import build_file_problems, select

    files = file_problems(args)
    names = select(args.problem, default=default, files=files)
    for line in build_file_problems(files):
        print(f"warning: {line}", file=sys.stderr)
    return names, files


def cmd_all(args) -> int:
    started = time.perf_counter()
    problems, files = _problems(args, default=["salute"] if args.quick else None)
    from bench.studies.sweep import bench_all_table

    cases = all_cases(problems, quick=args.quick, table=bench_all_table())
    settings = _harness_settings(args)
    settings = settings.with_overrides({"problem_files": files})
    for c in cases:
        validate_case(c, settings)
    if args.jobs > 1 or args.scheduler:  # the sweep engine; timings then say "contended"
        from bench.harness.engine import DaskEngine

        with DaskEngine(jobs=args.jobs, scheduler=args.scheduler) as engine:
            if args.scheduler:
                engine.start()  # an address where no scheduler answers is refused before a folder is made
            out = output.prepare_out(args.out, args.resume)
            t0 = time.perf_counter()
            df = run_cases(cases, out, settings, args.resume, write_stresses=not args.no_stresses, engine=engine,
                           csv=args.csv)
    else:
        out = output.prepare_out(args.out, args.resume)
        t0 = time.perf_counter()
        df = run_cases(cases, out, settings, args.resume, write_stresses=not args.no_stresses, csv=args.csv,
                       in_process=args.in_process)
    path = report.build(out, with_plots=not args.no_plots)
    summary = report.read_summary(out)
    output.record_command(out, time.perf_counter() - started)
    report.print_summary(summary)
    print(f"\n{len(df)} cases run in {time.perf_counter() - t0:.1f} s, {time.perf_counter() - started:.1f} s with "
          f"set-up and report; results in {out} ({path.name})")
    bad = _unexpected(summary)
    if len(bad):
        print(f"{len(bad)} case(s) failed unexpectedly:", file=sys.stderr)
        report.print_summary(bad)
        return 1
    return 0


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def case_params(args) -> dict:
    """The settings a ``bench run`` command line overrides, as dotted keys (part of the case id)."""
    params = {}
    if args.intervals is not None:
        params["collocation.intervals"] = args.intervals
    if args.no_activation_dynamics:
        params["collocation.activation_dynamics"] = False
    if args.hard_tracking or args.prescribed_motion:
        params["collocation.tracking"] = "prescribed"
    if args.max_iter is not None:
        params["collocation.max_iter"] = args.max_iter
    if args.reserves is not None:
        params["reserve_weight"] = args.reserves
    if args.Z is not None:
        params["pinv.Z"] = args.Z
    if args.xi is not None:
        params["pinv.xi_Ncm2"] = args.xi
    for item in args.set or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise UsageError(f"--set expects KEY=VALUE, got '{item}'")
        params[key] = _parse_value(value)
    return params


def cmd_run(args) -> int:

    if not (args.problem or args.osim or args.motion or args.problem_file):
        raise UsageError("run: give --problem NAME, --osim M.osim --motion ik.mot, or --problem-file P.toml")
    mode = args.mode or _default_mode(args.solver)
    params = case_params(args)
    names, files = _problems(args)
    cases = [Case.make(p, args.solver, args.backend or _default_backend(args.solver, files.get(p)), mode, params)
             for p in names]
    settings = _harness_settings(args)
    settings = settings.with_overrides({"problem_files": files})
    for c in cases:
        validate_case(c, settings)  # every mistake is found here, before a folder is made
    out = output.prepare_out(args.out, resume=False)
    df = run_cases(cases, out, settings, resume=False, write_stresses=True, progress=False, csv=args.csv,
                   in_process=args.in_process)
    path = report.build(out, with_plots=not args.no_plots)
    report.print_summary(report.read_summary(out))
    print(f"results in {out} ({path.name})")
    return 1 if len(_unexpected(df)) else 0


def _default_backend(solver: str, source: dict | None) -> str:
    """``bench run`` without ``--backend``: the method's first, unless the method names one for the
    problem's source (``Method.default_backend``: OpenSim SO's physiology_on where the problem has its
    muscles' physiology on, as --physiology asks)."""
    from solvers.registry import backends_for, get_method

    chooser = getattr(get_method(solver), "default_backend", None)
    chosen = chooser(source) if chooser is not None and source is not None else None
    return chosen or backends_for(solver)[0]


def _default_mode(solver: str) -> str:
    """``bench run`` without ``--mode``: open loop where the method has it, else its one mode."""
    from solvers.registry import get_method

    modes = get_method(solver).modes
    if "open_loop" in modes or len(modes) != 1:
        return "open_loop"  # a method with several modes but no open loop is refused by the case check, naming them
    return modes[0]


def cmd_list(args) -> int:
    from problems.registry import get_problem, problem_names
    from solvers.registry import methods

    if args.columns:
        from bench.harness.metrics import glossary
        from problems.arm.model_data import load_model_data

        print("summary.csv columns (per-DOF columns shown for the built-in arm; other models use their "
              "own coordinate names):")
        for col, text in glossary(load_model_data().coordinates).items():
            print(f"  {col:34s} {text}")
        return 0

    print("problems (* runs in `bench all` only when named):")
    default = problem_names(default_only=True)
    for name in problem_names():
        mark = " " if name in default else "*"
        print(f" {mark}{name:22s} {get_problem(name).description}")
    print("solvers (backends) [modes]:")
    for name, method in methods().items():
        print(f"  {name:18s} {method.description} [{', '.join(method.modes)}]")
        for b, desc in method.backends.items():
            why = getattr(method, "unavailable", lambda _backend: None)(b)  # its rows are skipped, saying so
            print(f"      {b:14s} {desc}" + (f"; {why}" if why else ""))
    print("modes: open_loop (desired frames), tracking (forward-dynamic loop with correction), "
          "trajectory (whole motion)")
    return 0


def cmd_report(args) -> int:
    refused = False
    if not Path(args.dir).is_dir():
        raise UsageError(f"{args.dir}: no such folder")
    output.check_run_folder(Path(args.dir))  # entries of the wrong kind: one line, before anything is read
    try:  # a manifest of the wrong shape or with refused settings: refused too (a damaged one: a warning later)
        output.read_manifest(Path(args.dir))
    except output.RefusedSettings:
        raise
    except UsageError:
        pass
    for folder in (Path(args.dir), Path(args.dir) / "cases") if args.rescore else (Path(args.dir),):
        if folder.is_dir():
            output.check_writable(folder, "report writes report.md and summary.csv into the run folder "
                                          "(copy it somewhere writable first)")
    if args.rescore:
        from bench.harness.rescore import rescore

        done = rescore(Path(args.dir), progress=True)
        print(done.describe())
        refused = bool(done.refused)
        man = output.read_manifest(Path(args.dir))
        export_tables(Store(Path(args.dir)), summary_columns(man.get("dofs") or []), man.get("cases"),
                             csv=args.csv or None)  # with --csv, frames.csv and .sto too
    elif args.csv:
        out = Path(args.dir)
        summary = report.read_summary(out)
        export_tables(Store(out), list(summary.columns), list(summary["case_id"]), csv=True)
    path = report.build(Path(args.dir), with_plots=not args.no_plots, all_backends=args.all_backends, progress=True,
                        pdf="all" if args.pdf else "report")
    print(f"wrote {path}")
    return 1 if refused else 0  # a rescore that had to keep an old row says so in its exit code


def cmd_export(args) -> int:
    from problems.files.frame_file import export_frames
    from problems.registry import get_problem

    if not (args.frames or args.model_out):
        raise UsageError("export: give --frames F.npz and/or --model-out M.osim")
    names, files = _problems(args, default=["salute"])
    if len(names) != 1:
        raise UsageError(f"export writes one problem; got {len(names)} ({', '.join(names)})")
    if args.model_out and files:
        raise UsageError("export: --model-out writes the built-in arm; the problem from "
                         f"{args.osim or args.problem_file[0]} has its own model file")
    targets = [Path(x) for x in (args.frames, args.model_out) if x]
    for path, suffix in ((args.frames, ".npz"), (args.model_out, ".osim")):
        if path and Path(path).suffix != suffix:
            raise UsageError(f"export: {path} should end in {suffix}")
    for path in targets:
        if path.is_dir():
            raise UsageError(f"export: {path} is a folder")
        if not path.parent.is_dir():
            raise UsageError(f"export: folder {path.parent} does not exist")
    problem = get_problem(names[0], files=files)
    if args.frames:
        export_frames(problem, Path(args.frames))
        print(f"wrote {args.frames}")
    if args.model_out:
        from problems.arm.osim_export import write_osim

        write_osim(problem.model.data, Path(args.model_out))
        print(f"wrote {args.model_out}")
    return 0


def cmd_regress(args) -> int:
    from bench.studies.perf import busy_loop
    from bench.studies.regress import regress

    if args.busy and args.update:
        raise UsageError("regress: a baseline is written on an idle machine (drop --busy or --update)")
    with busy_loop(args.busy):
        return regress(Path(args.baseline), update=args.update, factor=args.factor, repeats=args.repeats)


def cmd_perf(args) -> int:
    from bench.studies.perf import first_call, perf

    print(provenance.machine_line())  # the ratios below depend on the CPU: named beside them
    other = [flag for flag, on in (("--first-call", args.first_call), ("--harness", args.harness),
                                   ("--phases", args.phases), ("--frame-build", args.frame_build)) if on]
    if args.record and other:
        raise UsageError(f"--record keeps the default mode's and --problem-file's measurements, not {other[0]}'s")
    if args.first_call:
        return first_call(repeats=args.repeats)
    if args.harness and args.problem_file:
        from bench.studies.perf_files import harness_on_files

        return harness_on_files(args.problem_file, args.problem, repeats=args.repeats)
    if args.harness:
        from bench.studies.perf import harness_against_daqp

        return harness_against_daqp(repeats=args.repeats)
    if args.phases:
        from bench.studies.perf_phases import phases

        return phases(repeats=args.repeats)
    if args.frame_build:
        from bench.studies.perf_files import frame_build

        return frame_build(args.frame_build, args.problem)
    if args.problem_file:
        from bench.studies.perf_files import exact_on_files

        return exact_on_files(args.problem_file, args.problem, repeats=args.repeats, backends=args.backends,
                              record=args.record)

    return perf(args.repeats, args.collocation, busy=args.busy, record=args.record, backends=args.backends)


def cmd_paper(args) -> int:
    from bench.studies.paper import COMMITTED, paper

    if args.update_committed and args.out:
        raise UsageError("paper: give --out DIR or --update-committed, not both")
    out = COMMITTED if args.update_committed else output.prepare_out(args.out, resume=False)
    if not args.update_committed:
        output.mark_run_folder(out)
    paper(out)
    print(f"results in {out}")
    return 0


def cmd_studies(args) -> int:
    from bench.studies.study import COMMITTED, STUDIES, studies

    if args.update_committed and args.out:
        raise UsageError("studies: give --out DIR or --update-committed, not both")
    names = tuple(args.only or STUDIES)
    unknown = [n for n in names if n not in STUDIES]
    if unknown:
        raise UsageError(f"unknown stud{'y' if len(unknown) == 1 else 'ies'} {', '.join(unknown)} "
                         f"(valid: {', '.join(STUDIES)})")
    out = COMMITTED if args.update_committed else output.prepare_out(args.out, resume=False)
    if not args.update_committed:
        output.mark_run_folder(out)
    studies(out, names, jobs=args.jobs, scheduler=args.scheduler)
    print(f"results in {out} (README.md lists the readings)")
    return 0


def cmd_scale(args) -> int:
    from bench.studies.scale import COMMITTED, QUICK, Plan, scale

    if args.update_committed and args.out:
        raise UsageError("scale: give --out DIR or --update-committed, not both")
    print(provenance.machine_line())  # the ratios below depend on the CPU: named beside them
    out = COMMITTED if args.update_committed else output.prepare_out(args.out, resume=False)
    plan = QUICK if args.quick else Plan()
    if args.budget is not None:
        import dataclasses

        plan = dataclasses.replace(plan, budget_s=args.budget)
    if not args.update_committed:
        output.mark_run_folder(out)
    df = scale(out, plan, include_slow=not args.batched_only)
    print(f"results in {out}")
    from bench.studies.scale import verdict

    missed = 0
    for met, line in verdict(df):
        missed += not met
        print(line, file=sys.stdout if met else sys.stderr)
    return 1 if missed else 0


def cmd_sweep(args) -> int:
    from bench.harness.engine import DaskEngine
    from bench.studies.sweep import check_plots, expand, load_spec, spec_path, spec_problem_files, write_plots

    path = spec_path(args.spec)
    spec = load_spec(path)
    settings = _harness_settings(args)
    settings = settings.with_overrides({"problem_files": spec_problem_files(spec, path, args.problem)})
    cases = expand(spec, settings, args.problem, max_cases=args.max_cases)
    check_plots(path, spec, cases, settings)
    if args.scheduler is None and args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    with DaskEngine(jobs=args.jobs, scheduler=args.scheduler) as engine:
        if args.scheduler:
            engine.start()  # an address where no scheduler answers is refused before a folder is made
        out = output.prepare_out(args.out, args.resume)
        t0 = time.perf_counter()
        ran = run_cases(cases, out, settings, args.resume, write_stresses=args.stresses, engine=engine,
                        csv=args.csv)
        workers = engine.workers()
    wall = time.perf_counter() - t0
    summary = report.read_summary(out)
    written = write_plots(out, summary, spec.get("sweep", {}).get("plots", []))
    report.build(out, with_plots=False)
    counts = summary["status"].value_counts().to_dict()
    print(f"{len(ran)} of {len(cases)} cases run on {workers} worker(s) in {wall:.1f} s "
          f"({len(ran) / wall:.2f} cases/s); statuses {counts}; results in {out}")
    for w in written:
        print(f"wrote {w}")
    return 1 if len(_unexpected(summary)) else 0


#: The subcommands (``bench.options.build_parser`` names them): name -> its function.
COMMANDS = {"all": cmd_all,
            "run": cmd_run,
            "list": cmd_list,
            "report": cmd_report,
            "export": cmd_export,
            "regress": cmd_regress,
            "perf": cmd_perf,
            "sweep": cmd_sweep,
            "studies": cmd_studies,
            "scale": cmd_scale,
            "paper": cmd_paper}


def main(argv: list[str] | None = None) -> int:
    from bench.options import build_parser

    args = build_parser().parse_args(argv)
    try:
        from problems.environment import check_environment
        from solvers.registry import load_plugin

        check_environment()  # every variable the suite reads, like an option

        for module in getattr(args, "plugin", None) or []:
            load_plugin(module)
        return int(COMMANDS[args.command](args) or 0)
    except UsageError as exc:  # the user's mistake, named where it was found; bugs keep their traceback
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    except PermissionError as exc:  # e.g. a read-only run folder: what could not be written, in one line
        print(f"error: {exc.filename or ''}: {exc.strerror or exc} (a read-only folder? copy it somewhere "
              "writable first)", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `python -m bench list | head -3`
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:  # Ctrl-C: a normal way to stop; every case stored so far is whole
        words = list(sys.argv[1:] if argv is None else argv)
        if words and words[0] in ("all", "sweep"):
            print(f"\ninterrupted: every case finished so far is kept in its run folder; "
                  f"{_again(words)} goes on from there", file=sys.stderr)
        else:
            print("\ninterrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        print(f"error: no space left on the device writing {exc.filename or 'the run folder'}: every case "
              f"finished before is kept; free some space, then {_again(argv)} goes on", file=sys.stderr)
        return 1


def _again(argv: list[str] | None) -> str:
    """The command as it was given, with --resume for ``all`` and ``sweep``: what goes on after an
    interruption (``run`` starts afresh: the same command)."""
    import shlex

    words = list(sys.argv[1:] if argv is None else argv)
    if not (words and words[0] in ("all", "sweep")):
        return "the same command"
    return f"`python -m bench {shlex.join(words if '--resume' in words else [*words, '--resume'])}`"


if __name__ == "__main__":
    sys.exit(main())
