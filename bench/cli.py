"""``python -m bench``: run, score and report the benchmark.  See ``--help``."""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from bench import report
from bench.harness import output
from bench.harness.cases import Case, all_cases, validate_case
from bench.harness.metrics import summary_columns
from bench.harness.run import export_tables, run_cases
from bench.harness.settings import default_settings
from bench.harness.store import Store
from bench.studies.sweep import MAX_CASES
from problems.errors import UsageError, one_line

if TYPE_CHECKING:  # for the hints: the modules import the settings where they use them
    from bench.harness.settings import Settings


def _status_text(row) -> str:
    """``ok``, or ``partial (1/73)``: the certified count beside every status that has frames."""
    status = str(row.get("status"))
    frames, solved = row.get("frames"), row.get("frames_solved")
    if status in ("ok", "skipped", "error", "timeout") or pd.isna(frames) or pd.isna(solved):
        return status
    return f"{status} ({int(solved)}/{int(frames)})"


def _notes(df: pd.DataFrame) -> list[str]:
    """One line per row that needs a word: why it was skipped or failed, why a gap is empty."""
    lines = []
    for k, row in enumerate(df.to_dict("records"), start=1):
        why = []
        if row.get("status") != "ok" and isinstance(row.get("message"), str) and row["message"]:
            why.append(row["message"])
        solved = row.get("frames_solved")
        for p in (2, 3):
            gap = row.get(f"gap_p{p}_pct")
            if row.get("status") in ("skipped", "error", "timeout") or not (pd.isna(gap) and solved):
                continue
            without = row.get(f"frames_without_optimum_p{p}")
            if p == 3 and not pd.isna(without) and without == solved:
                why.append("gap_p3_pct empty: the exact p = 3 optimum did not converge on any certified frame")
            else:
                why.append(f"gap_p{p}_pct empty: no exact p = {p} optimum on the certified frames")
        if why:
            lines.append(f"  [{k}] {row.get('solver')}[{row.get('backend')}] {row.get('mode')}: " + "; ".join(why))
    return lines


def _print_summary(df: pd.DataFrame) -> None:
    cols = [c for c in ("problem", "solver", "backend", "mode", "status", "gap_p2_pct", "gap_p3_pct",
                        "rms_error_deg_max", "active_mean", "time_solve_s") if c in df]
    table = pd.DataFrame(index=range(1, len(df) + 1))
    for c in cols:
        values = df[c].tolist()
        if c == "status":
            values = [_status_text(r) for r in df.to_dict("records")]
        elif c not in ("problem", "solver", "backend", "mode"):  # numbers; an empty one stays blank
            values = ["" if v is None or (isinstance(v, float) and np.isnan(v)) else
                      f"{float(v):.4g}" if isinstance(v, (int, float)) else str(v) for v in values]
        table[c] = values
    with pd.option_context("display.width", 200, "display.max_rows", 500):
        print(table.to_string())
    notes = _notes(df)
    if notes:
        print("notes:")
        print("\n".join(notes))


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
    _print_summary(summary)
    print(f"\n{len(df)} cases run in {time.perf_counter() - t0:.1f} s, {time.perf_counter() - started:.1f} s with "
          f"set-up and report; results in {out} ({path.name})")
    bad = _unexpected(summary)
    if len(bad):
        print(f"{len(bad)} case(s) failed unexpectedly:", file=sys.stderr)
        _print_summary(bad)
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
    _print_summary(report.read_summary(out))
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
            print(f"      {b:14s} {desc}")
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

    print(output.machine_line())  # the ratios below depend on the CPU: named beside them
    other = [flag for flag, on in (("--first-call", args.first_call), ("--harness", args.harness),
                                   ("--phases", args.phases), ("--frame-build", args.frame_build)) if on]
    if args.record and other:
        raise UsageError(f"--record keeps the default mode's and --problem-file's measurements, not {other[0]}'s")
    if args.first_call:
        return first_call(repeats=args.repeats)
    if args.harness and args.problem_file:
        from bench.studies.perf import harness_on_files

        return harness_on_files(args.problem_file, args.problem, repeats=args.repeats)
    if args.harness:
        from bench.studies.perf import harness_against_daqp

        return harness_against_daqp(repeats=args.repeats)
    if args.phases:
        from bench.studies.perf import phases

        return phases(repeats=args.repeats)
    if args.frame_build:
        from bench.studies.perf import frame_build

        return frame_build(args.frame_build, args.problem)
    if args.problem_file:
        from bench.studies.perf import exact_on_files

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
    print(output.machine_line())  # the ratios below depend on the CPU: named beside them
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


class _Parser(argparse.ArgumentParser):
    """Command-line mistakes in one line (the usage stays one ``--help`` away)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _argument(convert, ok, wanted: str):
    """An argparse type: ``convert`` the text, then require ``ok(value)``; the message says
    what was ``wanted``."""
    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {wanted}, got '{text}'") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text}")
        return value
    return parse


_positive_int = _argument(int, lambda v: v >= 1, "an integer >= 1")
_positive_float = _argument(float, lambda v: 0 < v < float("inf"), "a finite number > 0")
_number = _argument(float, lambda v: v == v, "a number, not NaN")


def build_parser() -> argparse.ArgumentParser:
    from bench.harness.cases import MODES
    from bench.options import add_selector
    from bench.studies.regress import DEFAULT_FACTOR

    p = _Parser(prog="python -m bench", description=(
        "Benchmark of muscle-force distribution methods on one 5-DOF, 30-muscle arm: the "
        "pseudoinverse method of Yamaguchi, Moran and Si (1995) beside exact static "
        "optimisation (QP, p = 3)."))
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def plugin_option(parser) -> None:
        parser.add_argument("--plugin", action="append", metavar="MODULE",
                            help="register the methods of your own module (its METHODS list; also loaded in "
                                 "the case workers and Dask workers); installed packages can instead declare "
                                 "the entry-point group redundancy_bench.methods (repeatable)")

    def harness_options(parser) -> None:
        parser.add_argument("--out", help="output directory (default: a new results/<date-time>/)")
        parser.add_argument("--time-limit", type=_positive_float, metavar="S",
                            help="per-case limit on the method's own work, s (default 300; CMC 1200)")
        parser.add_argument("--csv", action="store_true",
                            help="also write frames.csv and OpenSim .sto/.mot files (out/sto/) from the store "
                                 "(later: python -m bench report DIR --csv)")
        parser.add_argument("--in-process", action="store_true",
                            help="run methods in this process (for debuggers; the time limit then "
                                 "needs the main thread)")

    a = sub.add_parser("all", help="every solver on every problem; CSV files, plots, report")
    a.add_argument("--quick", action="store_true", help="the CI subset (salute, a few backends)")
    harness_options(a)
    a.add_argument("--resume", action="store_true",
                   help="skip cases already stored in OUT/cases/ (without --out: the latest run)")
    add_selector(a, help_default="every default problem (--quick: salute)")
    a.add_argument("--no-plots", action="store_true", help="report.md and the tables without the plots")
    a.add_argument("--no-stresses", action="store_true", help="do not store per-muscle stresses")
    a.add_argument("--jobs", type=_positive_int, default=1,
                   help="cases in parallel on a Dask LocalCluster of this many workers (default 1: one at a "
                        "time, so that timings are not contended)")
    a.add_argument("--scheduler", metavar="ADDRESS", help="run the cases on an existing Dask cluster")
    plugin_option(a)
    a.set_defaults(func=cmd_all)
    r = sub.add_parser("run", help="one case")
    add_selector(r, help_default="none: give one, or --osim/--motion")
    r.add_argument("--solver", required=True, help="the method (python -m bench list names them)")
    r.add_argument("--backend", help="the method's backend (default: its first, as python -m bench list shows)")
    r.add_argument("--mode", choices=MODES,
                   help="open_loop (default where the method has it), tracking or trajectory (the default of a "
                        "method with that one mode, e.g. dc_p2)")
    harness_options(r)
    r.add_argument("--no-plots", action="store_true", help="report.md without the plots")
    r.add_argument("--intervals", type=_positive_int, help="collocation mesh intervals (trajectory mode)")
    r.add_argument("--reserves", type=_positive_float, metavar="W",
                   help="QP solvers: acceleration reserves r costing W r^2 (infeasible frames still solve)")
    r.add_argument("--no-activation-dynamics", action="store_true",
                   help="collocation without activation dynamics (trajectory mode)")
    r.add_argument("--prescribed-motion", action="store_true",
                   help="collocation with q, qd, qdd prescribed from the desired motion and the kinematic "
                        "defects dropped, as MocoInverse (--set collocation.tracking=hard pins q alone)")
    r.add_argument("--hard-tracking", action="store_true", help="the same as --prescribed-motion (its old name)")
    r.add_argument("--max-iter", type=_positive_int, help="collocation: IPOPT's iteration limit (default 500)")
    r.add_argument("--Z", type=_number, help="pinv: the column divisor Z > 1 (default 1000)")
    r.add_argument("--xi", type=_number, help="pinv: the elimination threshold xi in [-1, 0] N/cm^2 (default -0.01)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any setting by dotted key, e.g. tracking.omega_rad_s=10 (repeatable)")
    plugin_option(r)
    r.set_defaults(func=cmd_run)
    ls = sub.add_parser("list", help="problems, solvers, backends; --columns: every summary column")
    ls.add_argument("--columns", action="store_true", help="every column of summary.csv with its meaning and unit")
    plugin_option(ls)
    ls.set_defaults(func=cmd_list)
    rep = sub.add_parser("report", help="rebuild report.md and plots from a run's results store")
    rep.add_argument("dir", help="a run folder (holds cases/ and manifest.json)")
    rep.add_argument("--no-plots", action="store_true", help="report.md without the plots")
    rep.add_argument("--csv", action="store_true", help="also write frames.csv and the OpenSim .sto/.mot files")
    rep.add_argument("--rescore", action="store_true",
                     help="recompute every metric from the runs stored in DIR (no method runs again)")
    rep.add_argument("--all-backends", action="store_true",
                     help="per-case plots for every backend (default: each method's primary one, physiology_on, "
                          "hermite_simpson)")
    rep.add_argument("--pdf", action="store_true",
                     help="every figure as PDF too (default: PNG, and PDF for report.md's figures)")
    plugin_option(rep)
    rep.set_defaults(func=cmd_report)
    e = sub.add_parser("export", help="write a problem's frames (.npz) and/or the built-in model (.osim)")
    add_selector(e, help_default="salute")
    e.add_argument("--frames", help="output .npz")
    e.add_argument("--model-out", metavar="M.osim", help="write the built-in arm as an OpenSim 4 model (.osim)")
    e.set_defaults(func=cmd_export)
    g = sub.add_parser("regress", help="time a fixed quick set against results/baseline.json")
    g.add_argument("--baseline", default="results/baseline.json", help="the baseline's .json (default %(default)s)")
    g.add_argument("--update", action="store_true", help="write (or rewrite) the baseline")
    g.add_argument("--factor", type=_positive_float, default=DEFAULT_FACTOR,
                   help=f"fail when slower by more than this (default {DEFAULT_FACTOR:g})")
    g.add_argument("--repeats", type=_positive_int, default=7, help="timings per solver; the median counts (default 7)")
    g.add_argument("--busy", action="store_true", help="measure beside one busy process (robustness check)")
    g.set_defaults(func=cmd_regress)
    pf = sub.add_parser("perf", help="measure the speed targets (pinv, QP, p = 3, tracking, collocation)")
    pf.add_argument("--repeats", type=_positive_int, default=5,
                    help="timings per target; the median counts (default 5)")
    pf.add_argument("--collocation", action="store_true", help="also time dc_p2 at 100 and 600 intervals (slow)")
    pf.add_argument("--backends", action="store_true",
                    help="also every QP backend, warm and cold (with --problem-file: on each problem's frames)")
    pf.add_argument("--busy", action="store_true", help="measure beside one busy single-threaded process")
    pf.add_argument("--first-call", action="store_true",
                    help="one case's solve time run alone (as bench run) and after other cases (as bench all), "
                         "--repeats times each; exit 1 when they differ by more than 1.5x")
    pf.add_argument("--harness", action="store_true",
                    help="qp_bounded, pinv and nlp_p3 on the salute run alone through the harness (as bench run), "
                         "their time_solve_s against DAQP called directly on the same frames and against their own "
                         "kernel, in the same run; exit 1 where a goal is missed (bench.studies.perf.HARNESS_GOALS); "
                         "with --problem-file, the exact kernels on each problem of the file, their time_solve_s "
                         "and per-frame median against the kernel's (bench.studies.perf.HARNESS_KERNEL_FACTOR)")
    pf.add_argument("--phases", action="store_true",
                    help="where the exact kernel's time goes (dual Newton, primal Newton, polish, presolve, interior "
                         "point) at p = 2 and 3 on bench scale's actuator-heavy and gait-shaped frames, against DAQP")
    pf.add_argument("--frame-build", metavar="PROBLEM_FILE",
                    help="frames of each OpenSim problem of a problem file built afresh, against OpenSim SO's time "
                         "per frame on the same files; exit 1 above 0.3x (bench.studies.perf.FRAME_BUILD_GOAL)")
    pf.add_argument("--problem-file", metavar="PROBLEM_FILE",
                    help="the exact kernels (p = 2 and p = 3) on each problem of a problem file against DAQP called "
                         "directly, on the frames both certify, and OpenSim SO per frame at its default tolerance "
                         "and at 1e-8; exit 1 where a goal is missed (bench.studies.perf.EXACT_P2_GOAL, ...)")
    pf.add_argument("--problem", action="append",
                    help="with --frame-build or --problem-file: this problem of the file alone")
    pf.add_argument("--record", metavar="FILE.json",
                    help="also write the measurements, the machine and the date to FILE.json (the default mode "
                         "and --problem-file; results/perf/ holds the records docs/performance.md quotes)")
    pf.set_defaults(func=cmd_perf)
    sw = sub.add_parser("sweep", help="a grid of cases from a spec file, on Dask (see bench/studies/sweep.py)")
    sw.add_argument("spec", help="a .toml spec, or the name of a study in bench/studies/")
    sw.add_argument("--jobs", type=_positive_int, default=max(1, len(os.sched_getaffinity(0))),
                    help="worker processes of the embedded LocalCluster (default: the cores here)")
    sw.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    sw.add_argument("--resume", action="store_true", help="skip cases already stored (without --out: the latest run)")
    sw.add_argument("--max-cases", type=_positive_int, default=MAX_CASES, metavar="N",
                    help=f"refuse a spec that would make more cases than this (default {MAX_CASES:,})")
    sw.add_argument("--stresses", action="store_true", help="also store every muscle's stress per frame")
    harness_options(sw)
    add_selector(sw, help_default="the spec's", with_files=False)
    plugin_option(sw)
    sw.set_defaults(func=cmd_sweep)
    st = sub.add_parser("studies", help="the studies of the note's claims (bench/studies/), run and read")
    st.add_argument("--only", nargs="+", metavar="STUDY", help="some of them (default: all)")
    st.add_argument("--jobs", type=_positive_int, default=max(1, len(os.sched_getaffinity(0))),
                    help="worker processes of the embedded Dask LocalCluster (default: the cores here)")
    st.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    st.add_argument("--out", help="output directory (default: a new results/<date-time>/)")
    st.add_argument("--update-committed", action="store_true", help="write the committed results/studies/")
    plugin_option(st)
    st.set_defaults(func=cmd_studies)
    sc = sub.add_parser("scale", help="how each per-frame method's time grows with m, n and frames")
    sc.add_argument("--quick", action="store_true", help="a tiny grid (a check that it runs)")
    sc.add_argument("--budget", type=_positive_float, metavar="S", help="time budget per point (default 10 s)")
    sc.add_argument("--batched-only", action="store_true", help="only the batched kernels (pinv, dual Newton)")
    sc.add_argument("--out", help="output directory (default: a new results/<date-time>/)")
    sc.add_argument("--update-committed", action="store_true", help="write the committed results/scale/")
    sc.set_defaults(func=cmd_scale)
    pp = sub.add_parser("paper", help="reproduce the note's Figs. 2-4 and table on the salute")
    pp.add_argument("--out", help="output directory (default: a new results/<date-time>/)")
    pp.add_argument("--update-committed", action="store_true",
                    help="refresh the committed results/paper/ instead")
    pp.set_defaults(func=cmd_paper)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from problems.environment import check_environment
        from solvers.registry import load_plugin

        check_environment()  # every variable the suite reads, like an option

        for module in getattr(args, "plugin", None) or []:
            load_plugin(module)
        return int(args.func(args) or 0)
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
