"""The command line's options: its parser (:func:`build_parser`: every subcommand and its options; what each
does is ``bench.cli``'s), the problem options its subcommands share (``--problem NAME [NAME ...]`` and the
options that declare problems from files: ``--problem-file``, ``--osim``/``--motion`` with their window,
filter, loads, actuators, EMG and joint data), and the problems they give (``problems.registry`` makes them;
this module only reads the command line)."""

from __future__ import annotations

import argparse
import os

from problems.errors import UsageError
from problems.registry import PROBLEMS


def file_problems(args) -> dict:
    """``{name: source}`` of the problems a command line gives from files: ``--osim M.osim
    --motion ik.mot [...]`` and/or ``--problem-file P.toml ...`` (:mod:`problems.files.problem_file`);
    empty without either.  The files are checked here, before anything runs."""
    from pathlib import Path

    from problems.files import problem_file

    out: dict = {}
    for path in getattr(args, "problem_file", None) or []:
        for name, source in problem_file.read(path, reserved=tuple(PROBLEMS)).items():
            if name in out:
                raise UsageError(f"{path}: problem name '{name}' is already taken")
            out[name] = source
    if not getattr(args, "osim", None):
        if getattr(args, "motion", None):
            raise UsageError("--motion needs --osim M.osim (the model it moves)")
        return out
    if not args.motion:
        raise UsageError("--osim needs --motion ik.mot (coordinates from inverse kinematics)")
    from problems.opensim.problem import OsimSource

    name = args.name or Path(args.osim).stem
    problem_file.check_name(name, f"--osim {args.osim} (--name)", tuple(PROBLEMS))
    if name in out:
        raise UsageError(f"--osim {args.osim}: problem name '{name}' is already taken (give --name)")
    source = OsimSource.make(args.osim, args.motion, args.lowpass_hz, args.start, args.end, args.min_control,
                             args.external_loads, args.actuators, args.physiology,
                             getattr(args, "frame_step", None))
    out[name] = source.as_dict()
    emg, emg_map = getattr(args, "emg", None), getattr(args, "emg_map", None)
    if (emg is None) != (emg_map is None):
        raise UsageError("--emg FILE.sto and --emg-map MAP.toml go together (the map says which muscles each "
                         "channel stands for)")
    if emg is not None:
        from problems.emg import EmgSource

        out[name]["emg"] = EmgSource.make(emg, emg_map, getattr(args, "emg_c3d_frame_at_t0", None)).as_dict()
    from problems.opensim.contact import add_joint_data

    joints = getattr(args, "joints", None)
    add_joint_data(out[name], f"--osim {args.osim}", joints.split(",") if joints else None,
                   getattr(args, "body_mass", None), getattr(args, "contact_force", None),
                   getattr(args, "contact_joint", None), getattr(args, "contact_column", None),
                   getattr(args, "contact_quantity", None) or "resultant", getattr(args, "contact_time", None) or "s",
                   None, getattr(args, "foot_off", None))
    return out


def add_selector(parser, required: bool = False, help_default: str = "every problem", with_files: bool = True) -> None:
    """``--problem NAME [NAME ...]`` (``--problems`` is the same option) on a subcommand."""
    parser.add_argument("--problem", "--problems", dest="problem", nargs="+", metavar="NAME",
                        required=required,
                        help=f"problem(s) by name (see `python -m bench list`; default: {help_default})")
    if not with_files:
        return
    g = parser.add_argument_group("problems from OpenSim files (need OpenSim)")
    g.add_argument("--problem-file", nargs="+", metavar="P.toml",
                   help="problems declared in TOML files (schema: problems/files/problem_file.py, README)")
    g.add_argument("--osim", metavar="M.osim", help="an OpenSim model (with --motion)")
    g.add_argument("--motion", metavar="IK.mot", help="its coordinates over time (.mot/.sto, e.g. from IK)")
    g.add_argument("--lowpass-hz", type=float, metavar="F",
                   help="low-pass the coordinates at F Hz as OpenSim's tools do (default: no filter)")
    g.add_argument("--start", type=float, metavar="S", help="first time of the window, s (default: the motion's)")
    g.add_argument("--end", type=float, metavar="E", help="last time of the window, s (default: the motion's)")
    g.add_argument("--external-loads", metavar="GRF.xml",
                   help="an OpenSim ExternalLoads file (e.g. ground reactions; its data file as OpenSim finds it)")
    g.add_argument("--actuators", metavar="RESERVES.xml",
                   help="an OpenSim ForceSet of Coordinate/Point/TorqueActuators (a pipeline's reserves)")
    g.add_argument("--physiology", action="store_true",
                   help="muscle physiology on: bounds from the muscles' force-length-velocity curves (rigid tendon)")
    g.add_argument("--min-control", type=float, metavar="A",
                   help="every muscle's minimum activation (default: the model's; 0 lets pinv run)")
    g.add_argument("--frame-step", type=int, metavar="K",
                   help="frames at every K-th sample of the window (SO's step_interval; default 1: every sample)")
    g.add_argument("--name", help="the problem's name in results (default: the model file's stem)")
    g.add_argument("--emg", metavar="EMG.sto",
                   help="measured muscle activity (envelopes, one column per channel): every method scored against "
                        "it (with --emg-map)")
    g.add_argument("--emg-map", metavar="MAP.toml", help="which muscles each EMG channel stands for "
                                                       "(channel = [\"muscle\", ...])")
    g.add_argument("--emg-c3d-frame-at-t0", type=int, metavar="FRAME",
                   help="raw EMG in a .c3d (--emg trial.c3d): the c3d frame at the motion's t = 0")
    g.add_argument("--joints", metavar="J1,J2", help="the joints whose reaction loads every row reports "
                                                     "(default: every joint of the model)")
    g.add_argument("--body-mass", type=float, metavar="KG", help="the body mass BW is of (default: the model's total)")
    g.add_argument("--contact-force", metavar="FORCE.csv",
                   help="a measured joint contact force (.csv with a header row, or .sto): every row scored "
                        "against it (with --contact-joint and --contact-column)")
    g.add_argument("--contact-joint", metavar="JOINT", help="the joint whose reaction on its child it is")
    g.add_argument("--contact-column", metavar="COLUMN", help="the file's column of that force (N)")
    g.add_argument("--contact-quantity", choices=("resultant", "fx", "fy", "fz"),
                   help="resultant (default) or one component in the child's frame")
    g.add_argument("--contact-time", choices=("s", "percent"),
                   help="the file's first column: s on the motion's clock (default) or percent of the motion's "
                        "time range")
    g.add_argument("--foot-off", type=float, metavar="S", help="the stance foot's foot-off time, s (figures)")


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
    from bench.studies.regress import DEFAULT_FACTOR
    from bench.studies.sweep import MAX_CASES
    from solvers.method import MODES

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
    ls = sub.add_parser("list", help="problems, solvers, backends; --columns: every summary column")
    ls.add_argument("--columns", action="store_true", help="every column of summary.csv with its meaning and unit")
    plugin_option(ls)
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
    e = sub.add_parser("export", help="write a problem's frames (.npz) and/or the built-in model (.osim)")
    add_selector(e, help_default="salute")
    e.add_argument("--frames", help="output .npz")
    e.add_argument("--model-out", metavar="M.osim", help="write the built-in arm as an OpenSim 4 model (.osim)")
    g = sub.add_parser("regress", help="time a fixed quick set against results/baseline.json")
    g.add_argument("--baseline", default="results/baseline.json", help="the baseline's .json (default %(default)s)")
    g.add_argument("--update", action="store_true", help="write (or rewrite) the baseline")
    g.add_argument("--factor", type=_positive_float, default=DEFAULT_FACTOR,
                   help=f"fail when slower by more than this (default {DEFAULT_FACTOR:g})")
    g.add_argument("--repeats", type=_positive_int, default=7, help="timings per solver; the median counts (default 7)")
    g.add_argument("--busy", action="store_true", help="measure beside one busy process (robustness check)")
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
                         "and per-frame median against the kernel's (bench.studies.perf_files.HARNESS_KERNEL_FACTOR)")
    pf.add_argument("--phases", action="store_true",
                    help="where the exact kernel's time goes (dual Newton, primal Newton, polish, presolve, interior "
                         "point) at p = 2 and 3 on bench scale's actuator-heavy and gait-shaped frames, and pinv's "
                         "passes on the salute, against DAQP")
    pf.add_argument("--frame-build", metavar="PROBLEM_FILE",
                    help="frames of each OpenSim problem of a problem file built afresh, against OpenSim SO's time "
                         "per frame on the same files; exit 1 above 0.3x (bench.studies.perf_files.FRAME_BUILD_GOAL)")
    pf.add_argument("--problem-file", metavar="PROBLEM_FILE",
                    help="the exact kernels (p = 2 and p = 3) on each problem of a problem file against DAQP called "
                         "directly, on the frames both certify, and OpenSim SO per frame at its default tolerance "
                         "and at 1e-8; exit 1 where a goal is missed (bench.studies.perf_files.EXACT_P2_GOAL, ...)")
    pf.add_argument("--problem", action="append",
                    help="with --frame-build or --problem-file: this problem of the file alone")
    pf.add_argument("--record", metavar="FILE.json",
                    help="also write the measurements, the machine and the date to FILE.json (the default mode "
                         "and --problem-file; results/perf/ holds the records docs/performance.md quotes)")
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
    st = sub.add_parser("studies", help="the studies of the note's claims (bench/studies/), run and read")
    st.add_argument("--only", nargs="+", metavar="STUDY", help="some of them (default: all)")
    st.add_argument("--jobs", type=_positive_int, default=max(1, len(os.sched_getaffinity(0))),
                    help="worker processes of the embedded Dask LocalCluster (default: the cores here)")
    st.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    st.add_argument("--out", help="output directory (default: a new results/<date-time>/)")
    st.add_argument("--update-committed", action="store_true", help="write the committed results/studies/")
    plugin_option(st)
    sc = sub.add_parser("scale", help="how each per-frame method's time grows with m, n and frames")
    sc.add_argument("--quick", action="store_true", help="a tiny grid (a check that it runs)")
    sc.add_argument("--budget", type=_positive_float, metavar="S", help="time budget per point (default 10 s)")
    sc.add_argument("--batched-only", action="store_true", help="only the batched kernels (pinv, dual Newton)")
    sc.add_argument("--out", help="output directory (default: a new results/<date-time>/)")
    sc.add_argument("--update-committed", action="store_true", help="write the committed results/scale/")
    pp = sub.add_parser("paper", help="reproduce the note's Figs. 2-4 and table on the salute")
    pp.add_argument("--out", help="output directory (default: a new results/<date-time>/)")
    pp.add_argument("--update-committed", action="store_true",
                    help="refresh the committed results/paper/ instead")
    return p
