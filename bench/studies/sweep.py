"""``python -m bench sweep SPEC.toml``: a grid of cases from one spec file.

The spec (TOML)::

    [sweep]
    name = "pinv_z"                      # optional; the default output folder's label
    description = "..."                  # optional
    problems = ["salute", "salute_loaded"]
    problem_files = ["gait.toml"]        # optional: problems from OpenSim files (problems/files/problem_file.py),
                                         # paths relative to this spec; they join `problems` by name
    problem_files_if_present = ["x.toml"]  # the same, but a problem whose files are absent is left out
    modes = ["open_loop"]                # default ["open_loop"]; each method runs the ones it has
    plots = [["gap_p2_pct", "pinv.Z"]]   # optional: metric against parameter, one PNG each

    [[methods]]                          # one table per method
    method = "pinv"
    backends = ["numba"]                 # default: the method's first backend
    modes = ["open_loop", "tracking"]    # optional: overrides [sweep].modes for this method
    problems = ["salute"]                # optional: this method on these of the sweep's problems only
    quick_modes = ["open_loop"]          # optional: read by ``bench all --quick`` only (its spec, all.toml)

    [grid]                               # every combination of these (dotted setting keys)
    "pinv.Z" = [10.0, 1000.0, 1e6]
    "problem.load_kg" = [0.0, 2.0]

    [[points]]                           # and/or explicit combinations, each a table
    "pinv.Z" = 1e9

Keys are any setting (``python -m bench run --set`` takes the same): a method's own section
(``pinv.*``, ``criterion.p``, ``collocation.*``, ``reserve_weight``, ``tracking.*``) and the
problem's (``problem.load_kg``, ``problem.duration_s``, ``problem.noise_deg``, ``problem.noise_seed``,
``problem.lowpass_hz``, ``problem.strength_scale``; see ``problems/arm/variants.py``).  A key applies to the
methods that read it; for the others it is dropped, so a grid over ``pinv.Z`` runs ``qp_bounded``
once per other combination.  Every point is a case with its parameters in its case id and as
``param_<key>`` columns of ``summary.csv``.  The spec files the suite ships are in ``bench/studies/`` and can be
named without their path (``python -m bench sweep z_and_load``).
"""

from __future__ import annotations

import itertools
import sys
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING

from bench.harness.cases import HARNESS_KEYS, Case, validate_case
from problems.errors import UsageError

if TYPE_CHECKING:  # for the hints: the modules import the settings where they use them
    from bench.harness.settings import Settings

STUDIES = Path(__file__).resolve().parent
_TOP = {"sweep", "methods", "grid", "points"}
_SWEEP_KEYS = {"name", "description", "problems", "problem_files", "problem_files_if_present", "modes", "plots"}
_METHOD_KEYS = {"method", "backends", "modes", "problems", "quick_modes"}
#: ``bench all``'s case list (a spec in this format: each entry's ``quick_modes`` are what ``--quick`` runs).
BENCH_ALL = STUDIES / "all.toml"


def spec_path(name_or_path: str) -> Path:
    """A spec file by path, or a shipped study by name."""
    path = Path(name_or_path)
    if path.is_dir():
        raise UsageError(f"sweep spec {path} is a folder; give a .toml spec file (or a shipped study's name)")
    if path.exists():
        return path
    shipped = STUDIES / (name_or_path if name_or_path.endswith(".toml") else f"{name_or_path}.toml")
    if shipped.exists():
        return shipped
    names = ", ".join(sorted(p.stem for p in STUDIES.glob("*.toml")))
    raise UsageError(f"sweep spec '{name_or_path}' not found (a file, or a shipped study: {names})")


def load_spec(path: Path) -> dict:
    try:
        spec = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: not valid TOML ({exc})") from None
    unknown = set(spec) - _TOP
    if unknown:
        raise UsageError(f"{path}: unknown table(s) {', '.join(sorted(unknown))} (valid: {', '.join(sorted(_TOP))})")
    sweep = spec.get("sweep", {})
    if not isinstance(sweep, dict):
        raise UsageError(f"{path}: [sweep] must be a table, got {type(sweep).__name__}")
    if set(sweep) - _SWEEP_KEYS:
        raise UsageError(f"{path}: unknown key(s) in [sweep]: {', '.join(sorted(set(sweep) - _SWEEP_KEYS))}")
    for key in ("problems", "problem_files", "problem_files_if_present", "modes"):
        if key in sweep and not (isinstance(sweep[key], list) and all(isinstance(v, str) for v in sweep[key])):
            raise UsageError(f"{path}: [sweep] '{key}' must be a list of strings, got {sweep[key]!r}")
    methods = spec.get("methods")
    if not methods:
        raise UsageError(f"{path}: no [[methods]] table")
    if not isinstance(methods, list) or not all(isinstance(e, dict) for e in methods):
        raise UsageError(f"{path}: 'methods' must be [[methods]] tables, got {methods!r}")
    for k, entry in enumerate(methods):
        if "method" not in entry or set(entry) - _METHOD_KEYS:
            raise UsageError(f"{path}: [[methods]] entry {k + 1} needs 'method' and takes only "
                             f"{', '.join(sorted(_METHOD_KEYS))}")
        for key in ("backends", "modes", "problems", "quick_modes"):
            if key in entry and not (isinstance(entry[key], list) and all(isinstance(v, str) for v in entry[key])):
                raise UsageError(f"{path}: [[methods]] entry {k + 1}: '{key}' must be a list of strings")
    grid = spec.get("grid", {})
    if not isinstance(grid, dict):
        raise UsageError(f"{path}: [grid] must be a table of setting = [values], got {type(grid).__name__}")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise UsageError(f"{path}: [grid] '{key}' must be a non-empty list")
    points = spec.get("points", [])
    if not isinstance(points, list) or not all(isinstance(p, dict) for p in points):
        raise UsageError(f"{path}: 'points' must be [[points]] tables of setting = value, got {points!r}")
    _check_settings(path, grid, points)
    _check_modes(path, spec)
    plots = sweep.get("plots", [])
    if not isinstance(plots, list) or not all(isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p)
                                              for p in plots):
        raise UsageError(f"{path}: [sweep] plots must be a list of [metric, parameter] pairs, got {plots!r}")
    swept = set(grid) | {k for p in points for k in p}
    for metric, param in plots:
        if param not in swept:
            raise UsageError(f"{path}: plot [{metric!r}, {param!r}]: '{param}' is not a parameter of this sweep "
                             f"(its parameters: {', '.join(sorted(swept)) or 'none'})")
    return spec


def bench_all_table(path: Path = BENCH_ALL) -> list:
    """``bench all``'s case list: the entries of its spec (``bench/studies/all.toml``), then each method a
    plugin registered (``--plugin``, an entry point) that the spec names nowhere: its first backend in every
    mode it has, its first mode in the CI subset (``--quick``)."""
    from bench.harness.cases import Entry
    from solvers.registry import methods, plugin_names

    spec = load_spec(path)
    table = []
    for e in spec["methods"]:
        method = methods().get(e["method"])
        if method is None:
            raise UsageError(f"{path}: unknown method '{e['method']}' (valid: {', '.join(methods())})")
        modes = tuple(e.get("modes", spec.get("sweep", {}).get("modes", ["open_loop"])))
        quick = tuple(e.get("quick_modes", ()))
        if not set(quick) <= set(modes):
            raise UsageError(f"{path}: method '{e['method']}': quick_modes {list(quick)} are not all among its "
                             f"modes {list(modes)}")
        problems = tuple(e["problems"]) if "problems" in e else None
        for backend in e.get("backends") or list(method.backends)[:1]:
            table.append(Entry(e["method"], backend, modes, quick, problems))
    named = {e["method"] for e in spec["methods"]}
    for name in plugin_names():
        method = methods()[name]
        backend = next(iter(method.backends), None)
        if name not in named and backend is not None and method.modes:
            table.append(Entry(name, backend, tuple(method.modes), tuple(method.modes[:1])))
    return table


def _check_settings(path: Path, grid: dict, points: list) -> None:
    """Every grid and point key a setting, every value one it takes (as ``--set`` checks them)."""
    from bench.harness.settings import default_settings

    base = default_settings()
    pairs = [("[grid]", key, value) for key, values in grid.items() for value in values]
    pairs += [(f"[[points]] {i + 1}", key, value) for i, point in enumerate(points) for key, value in point.items()]
    for where, key, value in pairs:
        try:
            base.with_overrides({key: value})
        except UsageError as exc:
            raise UsageError(f"{path}: {where}: {exc}") from None


def _check_modes(path: Path, spec: dict) -> None:
    from solvers.method import MODES

    asked = list(spec.get("sweep", {}).get("modes", [])) + [m for e in spec["methods"] for m in e.get("modes", [])]
    unknown = [m for m in asked if m not in MODES]
    if unknown:
        raise UsageError(f"{path}: unknown mode(s) {', '.join(dict.fromkeys(unknown))} (valid: {', '.join(MODES)})")


def check_plots(path: Path, spec: dict, cases: list[Case], settings) -> None:
    """Every plot's metric a column the sweep's summary will have, before anything runs."""
    from bench.harness.metrics import glossary
    from problems.registry import model_names

    plots = spec.get("sweep", {}).get("plots", [])
    if not plots:
        return
    dofs = [d for p in dict.fromkeys(c.problem for c in cases) for d in model_names(p, settings.problem_files)["dofs"]]
    columns = glossary(dofs)
    for metric, param in plots:
        if metric not in columns:
            raise UsageError(f"{path}: plot [{metric!r}, {param!r}]: '{metric}' is not a summary column "
                             "(python -m bench list --columns names them)")


def spec_problem_files(spec: dict, path: Path, only: list[str] | None = None) -> dict:
    """``{name: source}`` of the problem files a spec names (relative to the spec), each built
    here (or read from the cache) so that a mistake in them is found before anything runs.
    ``only`` (problems named on the command line) keeps those alone.  A problem of a
    ``problem_files_if_present`` file that needs OpenSim is left out, with a warning, where
    OpenSim is not installed (like the file's own absence); one of ``problem_files`` is not."""
    from problems.files import problem_file
    from problems.opensim import tool as opensim_tool
    from problems.registry import build_file_problems, problem_names, source_of

    out: dict = {}
    sweep = spec.get("sweep", {})
    entries = [(e, False) for e in sweep.get("problem_files", [])]
    entries += [(e, True) for e in sweep.get("problem_files_if_present", [])]
    for entry, optional in entries:
        file = Path(path).parent / entry
        for name, source in problem_file.read(file, skip_absent=optional, reserved=problem_names()).items():
            if name in out:
                raise UsageError(f"{path}: problem name '{name}' repeats across its problem files")
            if only is not None and name not in only:
                continue
            if optional and source_of(source).needs_opensim and not opensim_tool.available():
                print(f"note: {file}: problem '{name}' left out: OpenSim is not installed "
                      "(pip install opensim)", file=sys.stderr)
                continue
            out[name] = source
    for line in build_file_problems(out):
        print(f"warning: {line}", file=sys.stderr)
    return out


#: The most cases a sweep may make unless ``--max-cases`` says otherwise: counted before any is made.
MAX_CASES = 100_000


def count_combinations(spec: dict) -> int:
    """How many settings combinations a spec's grid and points make (the grid's product), without
    enumerating them."""
    grid = spec.get("grid", {})
    total = 1
    for values in grid.values():
        total *= len(values)
    return (total if grid else 0) + len(spec.get("points", [])) or 1


def _combinations(spec: dict) -> list[dict]:
    grid = spec.get("grid", {})
    combos = [dict(zip(grid, values)) for values in itertools.product(*grid.values())] if grid else []
    combos += [dict(p) for p in spec.get("points", [])]
    return combos or [{}]


def expand(spec: dict, base_settings: Settings, problems: list[str] | None = None,
           max_cases: int = MAX_CASES) -> list[Case]:
    """The cases of a spec, in order, without repeats; every one validated.  More than ``max_cases``
    (counted before any is made: a grid of 10^8 points had been enumerated until memory ran out) is a
    UsageError with the number."""
    from problems.registry import select
    from solvers.registry import get_method

    sweep = spec.get("sweep", {})
    files = base_settings.problem_files
    named = problems or sweep.get("problems")
    chosen = select(named, default=["salute"], files=files) if named or not files else list(files)
    if problems:  # named on the command line: those alone
        chosen = [p for p in chosen if p in problems]
    variants = 0
    for entry in spec["methods"]:
        method = get_method(entry["method"])
        modes = entry.get("modes") or sweep.get("modes") or ["open_loop"]
        variants += len(entry.get("backends") or [None]) * len([m for m in modes if m in method.modes])
    upper = len(chosen) * variants * count_combinations(spec)
    if upper > max_cases:
        raise UsageError(f"sweep: up to {upper:,} cases ({len(chosen)} problem(s) x {variants} method variant(s) x "
                         f"{count_combinations(spec):,} settings combinations), more than --max-cases {max_cases:,}; "
                         "narrow the grid or raise --max-cases")
    cases, seen, read_by_some = [], set(), set()
    for prob in chosen:
        for entry in spec["methods"]:
            if "problems" in entry and prob not in entry["problems"]:
                continue
            method = get_method(entry["method"])
            backends = entry.get("backends") or [next(iter(method.backends))]
            modes = entry.get("modes") or sweep.get("modes") or ["open_loop"]
            for backend in backends:
                for mode in modes:
                    if mode not in method.modes:
                        continue
                    reads = set(method.parameters(backend, mode, base_settings)) | set(HARNESS_KEYS)
                    read_by_some.update(reads)
                    for combo in _combinations(spec):
                        params = {k: v for k, v in combo.items() if k.split(".")[0] in reads}
                        case = Case.make(prob, entry["method"], backend, mode, params)
                        if case.id in seen:
                            continue
                        seen.add(case.id)
                        validate_case(case, base_settings)
                        cases.append(case)
    if not cases:
        raise UsageError("the sweep has no cases (no method has the modes asked for)")
    for entry in spec["methods"]:  # a method kept to some problems reads its settings on them
        method = get_method(entry["method"])
        for backend in entry.get("backends") or [next(iter(method.backends))]:
            for mode in entry.get("modes") or sweep.get("modes") or ["open_loop"]:
                if mode in method.modes:
                    read_by_some.update(method.parameters(backend, mode, base_settings))
    keys = set(spec.get("grid", {})) | {k for p in spec.get("points", []) for k in p}
    unread = sorted(k for k in keys if k.split(".")[0] not in read_by_some)
    if unread:
        raise UsageError(f"sweep: setting(s) {', '.join(unread)} change nothing any of its methods compute "
                         "(a typo, or a method missing from [[methods]]?)")
    return cases


#: Units of setting names by their ending (a setting's unit is in its name, as every name's here).
_UNIT_SUFFIXES = (("_Ncm2", "N/cm²"), ("_kg", "kg"), ("_s", "s"), ("_deg", "deg"), ("_hz", "Hz"), ("_rad_s", "rad/s"),
                  ("_Nm", "N m"))


def axis_label(key: str) -> str:
    """A setting's axis label: its key, with the unit its name carries (``pinv.xi_Ncm2`` ->
    ``pinv.xi (N/cm²)``); a dimensionless one as it is."""
    for suffix, unit in sorted(_UNIT_SUFFIXES, key=lambda su: -len(su[0])):
        if key.endswith(suffix):
            return f"{key[: -len(suffix)]} ({unit})"
    return key


def metric_label(metric: str, words: dict) -> str:
    """A metric's axis label from the glossary: its name and the unit the glossary gives."""
    import re

    text = words.get(metric, "")
    unit = re.search(r"\(([^()]*)\)\s*$", text)
    return f"{metric} ({unit.group(1)})" if unit else metric


def plot_metric(ax, summary, metric: str, param: str, words: dict | None = None) -> None:
    """One metric of a sweep against one parameter (``param_<key>`` column): per problem and
    method[backend] the median over the other parameters as a line, their range as a band (named
    in the legend); axes labelled with units (the glossary's, the setting name's); cases not
    ``ok`` left out."""
    from matplotlib.patches import Patch

    col = f"param_{param}"
    if col not in summary or metric not in summary:
        raise UsageError(f"plot: no column '{metric}' or '{col}' in the sweep's summary")
    ok = summary[(summary["status"] == "ok") & summary[col].notna()].copy()
    ok[col] = ok[col].astype(float)
    ok[metric] = ok[metric].astype(float)
    banded = False
    for (prob, method, backend), g in ok.groupby(["problem", "solver", "backend"], sort=False):
        # over the sweep's other parameters: the median, and their range as a band
        stats = g.groupby(col)[metric].agg(["median", "min", "max"]).sort_index()
        line, = ax.plot(stats.index, stats["median"], marker="o", ms=3, lw=1, label=f"{prob}: {method}[{backend}]")
        if (stats["max"] > stats["min"]).any():
            ax.fill_between(stats.index, stats["min"], stats["max"], color=line.get_color(), alpha=0.15, lw=0)
            banded = True
    ax.set_xlabel(axis_label(param))
    ax.set_ylabel(metric_label(metric, words or {}))
    ax.set_title(f"{metric} against {param} (median over the other parameters)")
    values = ok[col].astype(float)
    if len(values) and values.min() > 0 and values.max() / values.min() > 50:
        ax.set_xscale("log")
    ax.grid(True, lw=0.3, alpha=0.5)
    handles, labels = ax.get_legend_handles_labels()
    if banded:
        handles.append(Patch(color="0.5", alpha=0.3, lw=0))
        labels.append("band: range over the other parameters")
    if handles:
        ax.legend(handles, labels)


def write_plots(out: Path, summary, plots: list) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.harness.metrics import glossary
    from bench.plots import PAPER_STYLE, SINGLE_COLUMN_IN

    words = glossary([])
    written = []
    for metric, param in plots:
        with plt.rc_context(PAPER_STYLE):
            fig, ax = plt.subplots(figsize=(SINGLE_COLUMN_IN * 1.5, 3.2))
            plot_metric(ax, summary, metric, param, words)
        fig.tight_layout()
        path = out / f"sweep_{metric}_vs_{param.replace('.', '_')}.png"
        fig.savefig(path, dpi=130)
        plt.close(fig)
        written.append(path)
    return written
