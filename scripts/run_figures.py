"""The numbers in README.md and docs/ that come from a run, generated from that run's records.

    python scripts/run_figures.py --reference DIR [--warm DIR2]   # DIR: a finished `python -m bench all --out DIR`
                                                                  # on a fresh cache; DIR2: the same again, warm
    python scripts/run_figures.py --write           # the pages' marked spans rewritten from the records
    python scripts/run_figures.py --check           # exit 1, naming each span, where a page disagrees

A page marks each such number as ``<!-- run:NAME -->text<!-- /run -->`` (the comment is invisible on
GitHub); :data:`FIGURES` gives, for each NAME, the function that computes the text from the committed
records of the reference run (``results/reference/``: ``summary.csv``, ``manifest.json`` with the machine,
the date, the command's wall time and the size of what it wrote, and ``uncertified_spans.csv``).
``--reference DIR`` makes DIR the reference run: its records and figures copied into
``results/reference/``, then ``--write``.  ``tests/test_docs.py`` runs the check, so a page cannot say
what the records do not.  A maintainer's tool: not installed with the suite.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "results" / "reference"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SPAN = re.compile(r"<!-- run:([a-z0-9_]+) -->(.*?)<!-- /run -->", re.S)
#: The reference run's files kept in results/reference (the store itself is not: tens of MB).
KEPT = ("summary.csv", "manifest.json", "report.md", "details.md")


def _duration(seconds: float) -> str:
    seconds = float(seconds)
    return f"{seconds:.0f} s" if seconds < 90 else f"{int(seconds // 60)} min {seconds % 60:02.0f} s"


class Records:
    """The reference run's records, read once."""

    def __init__(self, folder: Path = REFERENCE):
        self.folder = folder
        self.summary = pd.read_csv(folder / "summary.csv", keep_default_na=False, na_values=[""])
        self.manifest = json.loads((folder / "manifest.json").read_text())
        warm = folder / "warm_manifest.json"
        self.warm = json.loads(warm.read_text()) if warm.exists() else {}
        spans = folder / "uncertified_spans.csv"
        self.spans = pd.read_csv(spans) if spans.exists() else pd.DataFrame(
            columns=["case_id", "t_start_s", "t_end_s", "frames", "residual_max"])

    def rows(self, solver: str, backend: str | None = None, mode: str | None = None) -> pd.DataFrame:
        s = self.summary
        pick = s["solver"] == solver
        if backend is not None:
            pick &= s["backend"] == backend
        if mode is not None:
            pick &= s["mode"] == mode
        return s[pick & ~s["case_id"].str.contains("?", regex=False)]


def reference_run(r: Records) -> str:
    m = r.manifest
    took = m.get("command_wall_s")
    return (f"{str(m.get('date'))[:10]}, {len(r.summary)} cases in {_duration(took) if took else '(not recorded)'} "
            f"on {m.get('cpu')} ({m.get('cpu_count')} CPUs)")


def bench_all_warm_time(r: Records) -> str:
    """The same command again with the caches it filled (the compiles done): its wall time."""
    m = r.warm
    if "command_wall_s" not in m:
        return "(no warm run recorded)"
    return (f"{_duration(m['command_wall_s'])} ({m['command_wall_s']:.0f} s; estimated before it started: "
            f"{m.get('estimate_s', float('nan')):.0f} s)")


#: The main job's time goals (s): from a fresh cache, and again with warm caches (issue 44).
GOALS_S = {"fresh": 360.0, "warm": 240.0}


def bench_all_goals(r: Records) -> str:
    parts = []
    for kind, m in (("fresh", r.manifest), ("warm", r.warm)):
        took = m.get("command_wall_s")
        if took is None:
            continue
        verdict = "met" if took <= GOALS_S[kind] else "missed"
        parts.append(f"{kind}, {_duration(took)} against {_duration(GOALS_S[kind])}: {verdict}")
    return "; ".join(parts) or "(no run recorded)"


def bench_all_output(r: Records) -> str:
    sizes = r.manifest.get("output_bytes") or {}
    mb = {k: v / 1e6 for k, v in sizes.items()}
    nan = float("nan")
    return (f"{mb.get('total', nan):.1f} MB in all: the `cases/` store {mb.get('cases', nan):.1f} MB, "
            f"OpenSim's files packed {mb.get('opensim', nan):.1f} MB, plots and tables {mb.get('other', nan):.1f} MB")


def bench_all_time(r: Records) -> str:
    m = r.manifest
    compiled = sum((m.get("compile_s") or {}).values())
    return (f"{_duration(m['command_wall_s'])} ({m['command_wall_s']:.0f} s with the report and plots, "
            f"{m['wall_time_s']:.0f} s of it running the {len(r.summary)} cases, "
            f"{str(m.get('date'))[:10]}, {m.get('cpu')}, {m.get('cpu_count')} CPUs; numba compiles in it: "
            f"{compiled:.0f} s)")


def so_uncertified(r: Records) -> str:
    """Where OpenSim SO's uncertified salute frames lie, and their largest residual."""
    case = "salute/opensim_so[physiology_off]/open_loop"
    row = r.rows("opensim_so", "physiology_off", "open_loop")
    row = row[row["problem"] == "salute"].iloc[0]
    spans = r.spans[r.spans["case_id"] == case]
    where = ", ".join(f"{a:g}–{b:g}" if b > a else f"{a:g}" for a, b in zip(spans["t_start_s"], spans["t_end_s"]))
    failed = int(row["frames"]) - int(row["frames_solved"])
    return (f"{int(row['frames_solved'])} of {int(row['frames'])} salute frames pass; the {failed} that fail lie "
            f"in {len(spans)} spans, t = {where} s, with residuals up to {spans['residual_max'].max():.2g} rad/s²")


def cmc_instants(r: Records) -> str:
    rows = r.rows("opensim_cmc", "degroote_fregly", "tracking")
    passed = (rows["frames_solved"] == rows["frames"]).all()
    return (f"{int(rows['frames'].min())}–{int(rows['frames'].max())} per problem"
            + ("; every frame passes" if passed else f"; {int((rows['frames'] - rows['frames_solved']).sum())} "
               "frames do not pass"))


def moco_nodes(r: Records) -> str:
    rows = r.rows("moco_inverse", "degroote_fregly", "trajectory")
    counts = sorted({f"{int(a)} of {int(b)}" for a, b in zip(rows["frames_solved"], rows["frames"])})
    return f"{' / '.join(counts)} nodes on each salute problem"


def _range(column: str, solver: str, backend: str, mode: str, digits: int = 2, unit: str = " %"):
    """A figure: the range of a summary column over the salute problems' rows of one method and backend."""
    def figure(r: Records) -> str:
        values = r.rows(solver, backend, mode)[column].dropna().to_numpy(dtype=float)
        lo, hi = (f"{v:.{digits}g}" for v in (values.min(), values.max()))
        return f"{lo}{unit}" if lo == hi else f"{lo}–{hi}{unit}"
    return figure


def _salute(column: str, solver: str, backend: str, mode: str, digits: int = 2, unit: str = " %"):
    """A figure: one summary column of one method's row on the salute."""
    def figure(r: Records) -> str:
        rows = r.rows(solver, backend, mode)
        return f"{float(rows.loc[rows['problem'] == 'salute', column].iloc[0]):.{digits}g}{unit}"
    return figure


KNEE = ROOT / "results" / "studies" / "knee_contact" / "summary.csv"
#: The knee_contact study's rows the README's table shows: (problem, solver, criterion.p or None, label).
KNEE_ROWS = [("gc5_ss1", "nlp_p", 1.5, "Σσ^1.5, exact"), ("gc5_ss1", "nlp_p", 2.0, "Σσ², exact"),
             ("gc5_ss1", "nlp_p", 3.0, "Σσ³, exact"),
             ("gc5_ss1", "so_criterion", None, "SO's Σa², exact (`so_criterion`)"),
             ("gc5_ss1", "opensim_so", None, "OpenSim SO (physiology on)"),
             ("gc5_ss1", "moco_inverse", None, "MocoInverse"),
             ("gc5_ss1_floor0", "so_criterion", None, "SO's Σa², exact, activation floor 0")]


def knee_table(r: Records) -> str:
    """The committed knee_contact study's headline rows (GC5 trial ss1 against the implant), a Markdown table."""
    s = pd.read_csv(KNEE)
    lines = ["", "| criterion | knee RMSE (BW) | r | R² | peak error (BW) | EMG r | solve time (s) |",
             "|---|---|---|---|---|---|---|"]
    for problem, solver, p, label in KNEE_ROWS:
        rows = s[(s["problem"] == problem) & (s["solver"] == solver) & s["contact_rmse_BW"].notna()]
        if p is not None:
            rows = rows[rows["param_criterion.p"].astype(float) == p]
        if rows.empty:
            continue
        row = rows.iloc[0]
        emg = f"{row['emg_r_mean']:.2f}" if "emg_r_mean" in row and row["emg_r_mean"] == row["emg_r_mean"] else ""
        lines.append(f"| {label} | {row['contact_rmse_BW']:.3f} | {row['contact_r']:.3f} | {row['contact_r2']:.3f} "
                     f"| {row['contact_peak_error_BW']:+.2f} | {emg} | {row['time_solve_s']:.3g} |")
    return "\n".join(lines) + "\n"


PERF = ROOT / "results" / "perf"


def _perf_value(row: dict) -> str:
    v, unit = row.get("value"), row.get("unit", "s")
    if v is None:
        return "—"
    if unit == "x":
        return f"{v:.3g}×"
    return f"{v * 1e6:.1f} µs" if v < 1e-3 else f"{v * 1e3:.2f} ms" if v < 1 else f"{v:.2f} s"


def _perf_target(row: dict) -> str:
    t = row.get("target")
    if t is None:
        return row.get("note") or "—"
    shown = _perf_value({"value": t, "unit": row.get("unit", "s")})
    return f"{'≥' if row.get('at_least') else '≤'} {shown}" + (" (missed)" if row.get("flag") == "MISSED" else "")


def perf_table(r: Records) -> str:
    """``bench perf``'s measurements, idle and beside a busy process, from the committed records
    (``python -m bench perf --record results/perf/idle.json`` and ``--busy --record results/perf/busy.json``)."""
    idle = json.loads((PERF / "idle.json").read_text())
    busy_path = PERF / "busy.json"
    busy = json.loads(busy_path.read_text()) if busy_path.exists() else {"rows": []}
    beside = {row["what"]: row for row in busy["rows"]}
    m = idle["machine"]
    lines = ["", f"Measured {str(idle['date'])[:10]} on {m['cpu']} ({m['cpu_count']} CPUs; "
                 f"{', '.join(m['vector_extensions']) or 'no vector extensions found'}; numba target "
                 f"{m['numba_target']}), commit {str(idle['git_commit'])[:7]}, medians of {idle['repeats']} timings:",
             "", "| measurement | idle | beside a busy process | target (missed: by the idle run) |",
             "|---|---|---|---|"]
    for row in idle["rows"]:
        if row.get("value") is None and row.get("target") is None:  # nothing measured and no goal (the
            continue                                                 # collocation's C code already compiled)
        other = beside.get(row["what"])
        lines.append(f"| {row['what']} | {_perf_value(row)} | {_perf_value(other) if other else '—'} "
                     f"| {_perf_target(row)} |")
    return "\n".join(lines) + "\n"


def perf_backends(r: Records) -> str:
    """Every bounded-QP backend on the salute's frames (``bench perf --backends --record``), a Markdown table."""
    idle = json.loads((PERF / "idle.json").read_text())
    lines = ["", "| backend | warm-started | frames solved | per-frame median | p90 | total | largest relative cost "
                 "difference to the dual Newton |", "|---|---|---|---|---|---|---|"]
    for row in sorted(idle.get("backends") or [], key=lambda x: x["median_us"]):
        diff = row.get("max_rel_cost_diff")
        lines.append(f"| {row['backend']} | {'yes' if row['warm'] else 'no'} | {row['solved']}/{row['frames']} "
                     f"| {row['median_us']:.1f} µs | {row['p90_us']:.1f} µs | {row['total_ms']:.1f} ms "
                     f"| {'—' if diff is None else f'{diff:.1g}'} |")
    return "\n".join(lines) + "\n"


def perf_files_table(r: Records) -> str:
    """``bench perf --problem-file F --record results/perf/<F's stem>.json`` for the shipped problem files."""
    lines = ["", "| problem | frames, muscles, actuators | certified (DAQP / exact p = 2 / p = 3) "
                 "| exact p = 2 / DAQP | exact p = 3 / DAQP's p = 2 | OpenSim SO (1e-4) / exact p = 2 "
                 "| SO (1e-8) / exact p = 2 | measured |",
             "|---|---|---|---|---|---|---|---|"]
    for path in sorted(PERF.glob("files_*.json")):
        rec = json.loads(path.read_text())
        for prob in rec["problems"]:
            c = prob["certified"]
            ratios = {x["what"].split(" /")[0]: x for x in prob["ratios"]}

            def shown(key: str) -> str:
                x = next((v for k, v in ratios.items() if k.startswith(key)), None)
                if x is None or x["ratio"] is None:
                    return "—"
                miss = "" if x["flag"] == "ok" else " (goal missed)"
                return f"{x['ratio']:.2g}×{miss}"
            lines.append(f"| {prob['problem']} | {prob['frames']}, {prob['muscles']}, {prob['actuators']} "
                         f"| {c['daqp']} / {c['exact_p2']} / {c['exact_p3']} | {shown('exact p = 2')} "
                         f"| {shown('exact p = 3')} | {shown('OpenSim SO (tolerance 0.0001')} "
                         f"| {shown('OpenSim SO (tolerance 1e-08')} | {str(rec['date'])[:10]}, "
                         f"{_machine(rec['machine'])} |")
    return "\n".join(lines) + "\n"


def perf_files_brief(r: Records) -> str:
    """One line per shipped problem file's problem: the exact kernels against DAQP, and OpenSim SO against
    the exact p = 2, from ``results/perf/files_*.json``."""
    parts = []
    for path in sorted(PERF.glob("files_*.json")):
        rec = json.loads(path.read_text())
        for prob in rec["problems"]:
            got = {x["what"]: x["ratio"] for x in prob["ratios"]}

            def one(prefix: str) -> str:
                v = next((v for k, v in got.items() if k.startswith(prefix)), None)
                return "—" if v is None else f"{v:.2g}×"
            parts.append(f"{prob['problem']} exact p = 2 {one('exact p = 2')} and p = 3 {one('exact p = 3')} DAQP's "
                         f"p = 2 time, SO {one('OpenSim SO (tolerance 0.0001')} (1e-4) and "
                         f"{one('OpenSim SO (tolerance 1e-08')} (1e-8) the exact p = 2")
        machine = f"{str(rec['date'])[:10]}, {_machine(rec['machine'])}"
    return "; ".join(parts) + (f" ({machine})" if parts else "(no record)")


def dc_own_gap(r: Records) -> str:
    """dc_p2's gap at its own node states over the salute problems' trapezoidal rows (the reference run)."""
    v = r.rows("dc_p2", "trapezoidal", "trajectory")["gap_p2_pct"].to_numpy(dtype=float)
    return f"{v.min():.1g}–{v.max():.1g} %" if f"{v.min():.1g}" != f"{v.max():.1g}" else f"{v.max():.1g} %"


def dc_desired_gap(r: Records) -> str:
    """dc_p2 against the desired motion's frames: mean gap and worst node over the trapezoidal rows."""
    rows = r.rows("dc_p2", "trapezoidal", "trajectory")
    mean = rows["gap_desired_p2_pct"].to_numpy(dtype=float)
    worst = rows["gap_desired_p2_worst_pct"].to_numpy(dtype=float)
    when = rows["gap_desired_p2_worst_t_s"].to_numpy(dtype=float)
    return (f"{mean.min():.2g} to {mean.max():.2g} % on average, with the worst node {worst.min():.2g}–"
            f"{worst.max():.2g} % off (at t = {', '.join(sorted({f'{t:g}' for t in when}))} s)")


def tools_times(r: Records) -> str:
    """OpenSim's tools on the salute problems in the reference run: SO per frame, MocoInverse and CMC whole."""
    so = r.rows("opensim_so", "physiology_off", "open_loop")
    per_frame = (so["time_solve_s"] / so["frames"]).to_numpy(dtype=float)
    moco = r.rows("moco_inverse", "degroote_fregly", "trajectory")["time_solve_s"].to_numpy(dtype=float)
    cmc = r.rows("opensim_cmc", "degroote_fregly", "tracking")["time_solve_s"].to_numpy(dtype=float)

    def span(v, scale=1.0, unit=" s", digits=2):
        lo, hi = (f"{x * scale:.{digits}g}" for x in (v.min(), v.max()))
        return f"{lo}{unit}" if lo == hi else f"{lo}–{hi}{unit}"
    return (f"OpenSim SO {span(per_frame, 1e3, ' ms')} a frame (physiology off), MocoInverse {span(moco)}, "
            f"CMC {span(cmc)} for the 3 s salute problems ({r.manifest.get('cpu')}, "
            f"{str(r.manifest.get('date'))[:10]})")


def scale_slopes(r: Records) -> str:
    """The log–log slopes of ``results/scale/slopes.csv``: frames, muscles and DOF, per batched method."""
    s = pd.read_csv(SCALE / "slopes.csv")

    def slope(sweep: str, method: str, backend: str) -> str:
        row = s[(s["sweep"] == sweep) & (s["method"] == method) & (s["backend"] == backend)]
        return f"{float(row['slope'].iloc[0]):.2f}" if len(row) else "—"
    frames = s[s["sweep"] == "frames"]["slope"]
    return (f"with frames F every batched kernel's slope lies in {frames.min():.2f}–{frames.max():.2f}; with muscles "
            f"m the compiled dual Newton {slope('muscles', 'qp_bounded', 'dual_newton')}, pinv "
            f"{slope('muscles', 'pinv', 'numba')}, DAQP called directly "
            f"{slope('muscles', 'daqp_direct', 'C library')}, quadprog "
            f"{slope('muscles', 'qp_bounded', 'quadprog')}; with DOF n the compiled dual Newton "
            f"{slope('dof', 'qp_bounded', 'dual_newton')}, pinv {slope('dof', 'pinv', 'numba')}, DAQP called directly "
            f"{slope('dof', 'daqp_direct', 'C library')}")


PAPER = ROOT / "results" / "paper"
#: The note's own figures (its text), beside ours in docs/paper.md's table.
NOTE = {"rms": "< 0.25°", "open": "about 5° at 3 s", "eliminated": "about m/3", "saturated": "none",
        "runtime": "3.5 h CPU (IRIS 4D/35)"}


def paper_table(r: Records) -> str:
    """``bench paper``'s table (``results/paper/table.csv``) beside the note's figures, a Markdown table."""
    t = pd.read_csv(PAPER / "table.csv")
    dofs = [c[len("rms_"):-len("_deg")] for c in t.columns if c.startswith("rms_") and c.endswith("_deg")]

    def row(mode: str, correction: bool) -> pd.Series:
        pick = t[(t["accelerations"] == mode) & (t["correction"].astype(str) == str(correction))]
        return pick.iloc[0]

    def rms(x: pd.Series, with_max: bool) -> str:
        values = {d: float(x[f"rms_{d}_deg"]) for d in dofs}
        worst = max(values, key=values.get)
        peak = max(float(x[f"max_{d}_deg"]) for d in dofs)
        return (f"{min(values.values()):.2g}–{max(values.values()):.2g}° ({worst} worst"
                + (f"; max {peak:.2g}°)" if with_max else ")"))

    def open_loop(x: pd.Series) -> str:
        return f"RMS over the motion {rms(x, False)}; at 3 s {float(x['final_rms_error_deg']):.2g}° RMS over the DOF"

    def eliminated(x: pd.Series) -> str:
        f = float(x["eliminated_fraction_mean"])
        return f"{f:.2f}·m ({f * 30:.0f} of 30)"

    def saturated(x: pd.Series) -> str:
        return "none with correction" if int(x["saturated_max"]) == 0 else f"up to {int(x['saturated_max'])}"

    ic, ii = row("interval", True), row("instantaneous", True)
    io, iio = row("interval", False), row("instantaneous", False)
    lines = ["", "| | the note | ours, interval accelerations (the note's way) | ours, instantaneous |",
             "|---|---|---|---|",
             f"| RMS error per DOF with on-line correction | {NOTE['rms']} | {rms(ic, True)} | {rms(ii, True)} |",
             f"| error without correction | {NOTE['open']} | {open_loop(io)} | {open_loop(iio)} |",
             f"| muscles eliminated per frame | {NOTE['eliminated']} | {eliminated(ic)} | {eliminated(ii)} |",
             f"| saturated muscles | {NOTE['saturated']} | {saturated(ic)} | {saturated(ii)} |",
             f"| runtime (one run, set-up included) | {NOTE['runtime']} | {float(ic['runtime_s']):.2g} s "
             f"| {float(ii['runtime_s']):.2g} s |"]
    man_path = PAPER / "record.json"
    if man_path.exists():
        man = json.loads(man_path.read_text())
        lines += ["", f"(`results/paper/`, {str(man['date'])[:10]}, {_machine(man['machine'])})"]
    return "\n".join(lines) + "\n"


def z_sweep_facts(r: Records) -> str:
    """From ``results/paper/z_sweep.csv``: how close Z = 1000 comes to hard removal, and what hard removal does."""
    z = pd.read_csv(PAPER / "z_sweep.csv")
    z["Z"] = z["Z"].astype(float)
    at = z[z["Z"] == 1000.0].iloc[0]
    hard = z[np.isinf(z["Z"])].iloc[0]
    frames = int(z["frames_claimed"].max())
    return (f"max difference to hard removal {float(at['max_diff_to_hard_removal_Ncm2']):.1g} N/cm² at Z = 1000) "
            f"while hard removal itself (Z = ∞) makes A Aᵀ singular on {int(hard['frames_rank_deficient'])} of "
            f"{frames} frames")


SCALE = ROOT / "results" / "scale"


def _machine(m: dict) -> str:
    return f"{m.get('cpu')}, {m.get('cpu_count')} CPUs"


def scale_million(r: Records) -> str:
    """The frames sweep's largest batch (``results/scale/scale.csv``), with the machine it ran on."""
    s = pd.read_csv(SCALE / "scale.csv")
    big = s[(s["sweep"] == "frames") & (s["F"] == s.loc[s["sweep"] == "frames", "F"].max()) & (s["status"] == "ok")]

    def took(method: str, backend: str) -> str:
        row = big[(big["method"] == method) & (big["backend"] == backend)]
        return f"{float(row['time_s'].iloc[0]):.3g} s" if len(row) else "(not run)"

    man_path = SCALE / "record.json"
    man = json.loads(man_path.read_text()) if man_path.exists() else {}
    where = (f"{str(man.get('date'))[:10]}, {_machine(man['machine'])}" if "machine" in man
             else "machine not recorded")
    return (f"{int(big['F'].iloc[0]):,} frames of 5 × 30 in {took('qp_bounded', 'dual_newton')} "
            f"(`qp_bounded`, compiled dual Newton; DAQP called directly {took('daqp_direct', 'C library')}, "
            f"the note's `pinv` {took('pinv', 'numba')}; {where})")


#: Each marked span's name and the function that computes its text from the records.
FIGURES = {"reference_run": reference_run, "bench_all_time": bench_all_time, "bench_all_output": bench_all_output,
           "bench_all_warm_time": bench_all_warm_time, "bench_all_goals": bench_all_goals,
           "so_uncertified": so_uncertified, "cmc_instants": cmc_instants, "moco_nodes": moco_nodes,
           "so_gap_p2": _salute("gap_p2_pct", "opensim_so", "physiology_off", "open_loop"),
           "so_on_gap_p2": _salute("gap_p2_pct", "opensim_so", "physiology_on", "open_loop"),
           "so_on_active": _salute("active_mean", "opensim_so", "physiology_on", "open_loop", unit=""),
           "qp_active": _salute("active_mean", "qp_bounded", "dual_newton", "open_loop", digits=3, unit=""),
           "p3_active": _salute("active_mean", "nlp_p3", "dual_newton", "open_loop", digits=3, unit=""),
           "pinv_gap": _salute("gap_p2_pct", "pinv", "numba", "open_loop"),
           "p3_gap_p2": _salute("gap_p2_pct", "nlp_p3", "dual_newton", "open_loop"),
           "p2_gap_p3": _salute("gap_p3_pct", "qp_bounded", "dual_newton", "open_loop"),
           "pinv_time": _salute("time_solve_s", "pinv", "numba", "open_loop", unit=" s"),
           "qp_time": _salute("time_solve_s", "qp_bounded", "dual_newton", "open_loop", unit=" s"),
           "moco_gap_p2": _range("gap_p2_pct", "moco_inverse", "degroote_fregly", "trajectory"),
           "moco_gap_activation": _range("gap_activation_p2_pct", "moco_inverse", "degroote_fregly", "trajectory"),
           "moco_share": _range("muscle_share_mean", "moco_inverse", "degroote_fregly", "trajectory", unit=""),
           "cmc_gap_p2": _range("gap_p2_pct", "opensim_cmc", "degroote_fregly", "tracking", digits=3),
           "cmc_share": _range("muscle_share_mean", "opensim_cmc", "degroote_fregly", "tracking", unit=""),
           "knee_table": knee_table, "perf_table": perf_table, "scale_million": scale_million,
           "perf_backends": perf_backends, "perf_files_table": perf_files_table, "tools_times": tools_times,
           "perf_files_brief": perf_files_brief, "dc_own_gap": dc_own_gap, "dc_desired_gap": dc_desired_gap,
           "scale_slopes": scale_slopes, "paper_table": paper_table, "z_sweep_facts": z_sweep_facts}


def spans(text: str) -> list[tuple[str, str]]:
    return SPAN.findall(text)


def rewrite(text: str, records: Records) -> str:
    def one(match):
        name = match.group(1)
        if name not in FIGURES:
            raise KeyError(f"run:{name}: no such figure (scripts/run_figures.py FIGURES)")
        return f"<!-- run:{name} -->{FIGURES[name](records)}<!-- /run -->"

    return SPAN.sub(one, text)


def disagreements(records: Records | None = None) -> list[str]:
    """Each marked span whose text is not what the records give, as 'page: run:NAME says X, records Y'."""
    records = records or Records()
    out = []
    for page in PAGES:
        for name, text in spans(page.read_text()):
            want = FIGURES[name](records) if name in FIGURES else "(no such figure)"
            if text != want:
                out.append(f"{page.relative_to(ROOT)}: run:{name} says {text!r}; the records give {want!r}")
    return out


def uncertified_spans(out: Path) -> pd.DataFrame:
    """For every case of the run in ``out``, its uncertified frames as spans of consecutive frames."""
    sys.path.insert(0, str(ROOT))
    from bench.harness.store import Store

    store = Store(out)
    rows = []
    summary = pd.read_csv(out / "summary.csv")
    for case_id in summary.loc[summary["status"] == "partial", "case_id"]:
        frames = store.case_frames(case_id)
        bad = frames[frames["status"] != "solved"].sort_values("frame")
        if bad.empty:
            continue
        breaks = np.flatnonzero(np.diff(bad["frame"].to_numpy()) > 1)
        for part in np.split(np.arange(len(bad)), breaks + 1):
            b = bad.iloc[part]
            rows.append({"case_id": case_id, "t_start_s": round(float(b["t_s"].iloc[0]), 6),
                         "t_end_s": round(float(b["t_s"].iloc[-1]), 6), "frames": len(b),
                         "residual_max": float(b["residual_any"].max())})
    return pd.DataFrame(rows, columns=["case_id", "t_start_s", "t_end_s", "frames", "residual_max"])


def take_reference(out: Path, warm: Path | None = None) -> None:
    """Make the finished run in ``out`` the reference: its records and figures into results/reference/;
    ``warm``: the same command run again after it (caches warm), whose manifest is kept beside."""
    out = Path(out)
    missing = [n for n in KEPT if not (out / n).exists()]
    if missing:
        raise SystemExit(f"{out}: no {', '.join(missing)} (a finished `python -m bench all --out {out}`?)")
    man = json.loads((out / "manifest.json").read_text())
    if "command_wall_s" not in man or "output_bytes" not in man:
        raise SystemExit(f"{out}/manifest.json has no command_wall_s/output_bytes: made by an older version")
    for old in REFERENCE.glob("*"):
        if old.is_file():
            old.unlink()
    REFERENCE.mkdir(parents=True, exist_ok=True)
    for name in KEPT:
        shutil.copy2(out / name, REFERENCE / name)
    for png in out.glob("*.png"):
        shutil.copy2(png, REFERENCE / png.name)
    uncertified_spans(out).to_csv(REFERENCE / "uncertified_spans.csv", index=False)
    if warm is not None:
        shutil.copy2(Path(warm) / "manifest.json", REFERENCE / "warm_manifest.json")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    what = ap.add_mutually_exclusive_group(required=True)
    what.add_argument("--reference", metavar="DIR", help="make this finished run the reference, then --write")
    what.add_argument("--write", action="store_true", help="rewrite the pages' marked spans from the records")
    ap.add_argument("--warm", metavar="DIR2", help="with --reference: the same run again, caches warm")
    what.add_argument("--check", action="store_true", help="exit 1 where a page disagrees with the records")
    args = ap.parse_args(argv)
    if args.warm and not args.reference:
        ap.error("--warm goes with --reference")
    if args.reference:
        take_reference(Path(args.reference), Path(args.warm) if args.warm else None)
    if args.check:
        bad = disagreements()
        print("\n".join(bad) or "every run figure in the pages is what the records give")
        return 1 if bad else 0
    records = Records()
    for page in PAGES:
        text = page.read_text()
        new = rewrite(text, records)
        if new != text:
            page.write_text(new)
            print(f"rewrote {page.relative_to(ROOT)}")
    sys.path.insert(0, str(ROOT))
    from bench.report import glance_table

    readme = (ROOT / "README.md").read_text()
    start = readme.index("| problem | method | mode | status")
    end = readme.index("\n\n", start)
    (ROOT / "README.md").write_text(readme[:start] + glance_table(records.summary) + readme[end:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
