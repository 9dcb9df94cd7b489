"""``report.md`` and the plots, rebuilt from the CSV files of an output directory."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from bench import plots
from bench.harness.estimate import duration
from bench.harness.metrics import glossary, report_columns, summary_columns
from bench.harness.output import RefusedSettings, read_manifest
from bench.harness.run import emg_table
from bench.harness.store import Store, stresses_long, warn
from problems.errors import UsageError


def _table(df: pd.DataFrame) -> str:
    def fmt(v):
        if isinstance(v, float):
            return "" if pd.isna(v) else f"{v:.4g}"
        return str(v)
    head = "| " + " | ".join(df.columns) + " |"
    rule = "|" + "---|" * len(df.columns)
    rows = ["| " + " | ".join(fmt(v) for v in r) + " |" for r in df.itertuples(index=False)]
    return "\n".join([head, rule, *rows])


def read_summary(out: Path) -> pd.DataFrame:
    """``summary.csv`` of a run, re-derived from its results store when it has one (which
    repairs a cut or damaged ``summary.csv``/``frames.csv``, with a warning naming the file);
    without a store, a damaged file is an error naming it."""
    out = Path(out)
    if not out.is_dir():
        raise UsageError(f"{out}: no such folder")
    path = out / "summary.csv"
    store = Store(out)
    if store.files():
        before = path.read_bytes() if path.exists() else None
        problem = _readable(path)
        man = _manifest(out)
        summary = store.export(summary_columns(man.get("dofs") or _dofs_from(store)), order=man.get("cases"))
        if before is not None and before != path.read_bytes():
            warn(f"{path} did not match the results store ({problem or 'rows differ'}); "
                 f"rewritten from {store.dir}")
        return summary
    if not path.exists():
        raise UsageError(f"{out}: no results here (neither {store.dir.name}/ nor summary.csv)")
    problem = _readable(path)
    if problem is not None:
        raise UsageError(f"{path} is damaged ({problem}) and there is no results store to rebuild it from")
    return pd.read_csv(path, keep_default_na=False, na_values=[""])


def _readable(path: Path) -> str | None:
    """None when ``path`` is absent or a whole summary table; otherwise what is wrong."""
    if not path.exists():
        return None
    try:
        df = pd.read_csv(path, keep_default_na=False, na_values=[""])
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        why = str(exc).strip().splitlines()[-1]
        # a row cut inside a quoted field (a per-joint JSON column): the file ends mid-string
        hint = " (cut short?)" if "EOF inside string" in why or "EOF following" in why else ""
        return f"{type(exc).__name__}: {why}{hint}"
    missing = [c for c in ("case_id", "status") if c not in df.columns]
    if missing:
        return f"no column {', '.join(missing)}"
    import csv

    with open(path, newline="") as fh:
        records = list(csv.reader(fh))
    short = [k for k, r in enumerate(records[1:], start=2) if r and len(r) != len(records[0])]
    if short:
        return f"line {short[0]} has {len(records[short[0] - 1])} fields, the header {len(records[0])} (cut short?)"
    if path.stat().st_size and not path.read_bytes().endswith(b"\n"):
        return "the last line does not end (cut short?)"
    if df["case_id"].isna().any() or df["status"].isna().any():
        return "a row without case_id or status (cut short?)"
    return None


def _manifest(out: Path) -> dict:
    try:
        return read_manifest(out)
    except RefusedSettings:
        raise
    except UsageError as exc:
        warn(f"{exc}; the report goes on without it")
        return {}


def _dofs_from(store: Store) -> list[str]:
    rows = store.rows()
    return sorted({k[len("rms_error_"):-len("_deg")] for r in rows for k in r
                   if k.startswith("rms_error_") and k.endswith("_deg") and k != "rms_error_deg_max"})


def _frames(out: Path, muscles: list[str]):
    """Per-frame tables to plot: from the store, else ``frames.csv`` (a damaged one is named
    in a warning and the plots are left out)."""
    store = Store(out)
    if store.files():
        frames = store.frames()
        return frames, stresses_long(frames, muscles)
    path = out / "frames.csv"
    if not path.exists():
        return None, None
    try:
        frames = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        warn(f"{path} is damaged ({type(exc).__name__}); the report has no plots")
        return None, None
    if not {"problem", "case_id", "t_s"} <= set(frames.columns):
        warn(f"{path} is not a frames table of this suite; the report has no plots")
        return None, None
    return frames, stresses_long(frames.iloc[:0], muscles)


def _say(progress: bool, message: str) -> None:
    if progress:
        print(message, file=sys.stderr, flush=True)


def _header(man: dict, summary: pd.DataFrame) -> list[str]:
    """Where and when the run ran, and what came of it, in a few lines."""
    if not man:
        return []
    counts = summary["status"].value_counts()
    tally = ", ".join(f"{n} {st}" for st, n in counts.items())
    took, ran = man.get("wall_time_s"), man.get("cases_run")
    if isinstance(took, (int, float)):
        took = (f" in {duration(took)}" if ran == len(summary)
                else f"; its last command ran {ran} of them in {duration(took)}")
    else:
        took = ""
    pk = man.get("packages", {})
    commit = str(man.get("git_commit"))[:12]
    return [f"- {len(summary)} cases ({tally}){took}, {man.get('date')}, git commit `{commit}`",
            f"- machine: {man.get('cpu')} ({man.get('cpu_count')} CPUs{_vectors(man)}), Python {man.get('python')}; "
            f"engine: {man.get('engine', 'serial')}",
            "- packages: " + ", ".join(f"{k} {v}" for k, v in pk.items() if v), ""]


def build(out: Path, with_plots: bool = True, all_backends: bool = False, progress: bool = False,
          pdf: str = "report") -> Path:
    """Write ``report.md`` (one short page: per problem the cases that ran, in the columns that mean
    something there, skipped cases one line per reason, the few figures that answer the suite's
    questions) and ``details.md`` (every report column of every case, EMG per channel, every figure),
    with the plots; returns the report path.  ``all_backends``: per-case plots for every backend, not
    only the plotted ones; ``progress``: each stage named on stderr with its time (``bench report``); ``pdf``:
    which figures are drawn as PDF too (report.md's, "all", "none": ``bench.plots.save``)."""
    t0 = time.perf_counter()
    out = Path(out)
    summary = read_summary(out)  # a mistake here is one line: progress starts after it
    man = _manifest(out)
    head = _header(man, summary)
    detail = ["# Benchmark details", "", *head, "The short page: [report.md](report.md).", ""]
    if man:
        detail += [f"- active-muscle threshold: {man.get('settings', {}).get('active_threshold_Ncm2')} N/cm²",
                   f"- tracking: {man.get('settings', {}).get('tracking')}", ""]
    cols = [c for c in report_columns() if c in summary]
    params = [c for c in summary.columns if c.startswith("param_")]  # a sweep's rows differ by these
    cols = cols[:4] + params + cols[4:]
    for prob, g in summary.groupby("problem", sort=False):
        shown = [c for c in cols if not (c.startswith("emg_") and g[c].isna().all())]  # EMG: problems with it
        detail += [f"## {prob}", "", _table(g[shown]), ""]
    emg = emg_table(summary)
    if len(emg):
        keep = ["problem", "solver", "backend", "mode", "channel", "muscles", "r", "r_best", "lag_ms",
                "onoff_agreement", "emg_peak_t_s", "pred_peak_t_s", "silent"]
        detail += ["## Measured activity (EMG), per channel", "",
                   "EMG is normalised per channel: r and on/off compare shape and timing, not magnitude; `lag_ms` is "
                   "the lag (EMG leading) of the best r, `r_best` (also in emg.csv).", "", _table(emg[keep]), ""]
    failed = summary[summary["status"] != "ok"]
    if len(failed):
        detail += ["## Cases not fully solved", "", _table(failed[["problem", "solver", "backend",
                                                                     "mode", "status", "message"]]), ""]
    written: list[str] = []
    if with_plots:
        _say(progress, f"report: reading {len(summary)} cases' per-frame tables ({time.perf_counter() - t0:.0f} s) ...")
    frames, stresses = _frames(out, man.get("muscles") or []) if with_plots else (None, None)
    if frames is not None and len(frames) and {"problem", "case_id", "t_s"} <= set(frames.columns):
        dofs = man.get("dofs") or [c[4:-4] for c in frames.columns if c.startswith("err_")]
        _say(progress, f"report: drawing the plots ({time.perf_counter() - t0:.0f} s) ...")
        written = plots.save_all(out, summary, frames, stresses, dofs, man.get("pcsa_cm2", {}), all_backends,
                                 models=man.get("models"), pdf=pdf)
        _say(progress, f"report: {len(written)} plots drawn ({time.perf_counter() - t0:.0f} s)")
        detail += ["## Plots", ""] + [f"![{w}]({w}.png)" for w in written] + [""]
    elif with_plots:
        detail += ["(no per-frame results to plot)", ""]
    words = glossary(man.get("dofs") or [])
    detail += ["## Columns", "", *[f"- `{c}`: {words[c]}" for c in cols if c in words],
               "- every column of summary.csv: `python -m bench list --columns`", ""]
    (out / "details.md").write_text("\n".join(detail))
    path = out / "report.md"
    page = short_report(summary, man, head, written, words)
    if with_plots and not written:  # said on the short page too: no figure is missing by mistake
        page[page.index("## Columns"):page.index("## Columns")] = ["(no per-frame results to plot)", ""]
    path.write_text("\n".join(page))
    return path


#: report.md's per-problem table: (summary column, heading), each shown where a row of the problem has a value.
SHORT_COLUMNS = [("gap_headline_pct", "gap to optimum (%)"), ("gap_p2_pct", "gap Σσ² (%)"),
                 ("gap_p3_pct", "gap Σσ³ (%)"), ("gap_p2_muscles_only_pct", "muscles only, Σσ² (%)"),
                 ("rms_error_deg_max", "tracking RMS, worst DOF (deg)"), ("active_mean", "active muscles"),
                 ("emg_r_mean", "EMG r"), ("contact_rmse_BW", "contact force RMSE (BW)"), ("contact_r", "contact r"),
                 ("contact_r2", "contact R²"), ("contact_peak_error_BW", "contact peak error (BW)"),
                 ("joint_load_peak_N", "largest joint load (N)"), ("joint_load_peak_BW", "largest joint load (BW)"),
                 ("reserve_share_max", "largest reserve / its joint moment"), ("time_solve_s", "solve time (s)")]
#: The figures of report.md, per problem (the others are in details.md).
SHORT_FIGURES = ("cost_vs_runtime", "contact_force", "pinv_gap")


def short_report(summary: pd.DataFrame, man: dict, head: list[str], written: list[str], words: dict) -> list[str]:
    """report.md's lines: per problem, one row per method and backend that stands for it (the others, which
    solve the same problem, in one line with their statuses), the columns with a value there, skipped cases
    one line per reason, the figures of :data:`SHORT_FIGURES`."""
    lines = ["# Benchmark report", "", *head,
             "Every column of every case, EMG per channel and every figure: [details.md](details.md); "
             "the numbers: `summary.csv` (`python -m bench list --columns` says what each column is).", ""]
    used: set[str] = set()
    for prob, g in summary.groupby("problem", sort=False):
        ran = g[g["status"] != "skipped"]
        models = (man.get("models") or {}).get(prob, {})
        size = ", ".join(f"{len(models[k])} {w}" for k, w in (("muscles", "muscles"), ("dofs", "coordinates"))
                         if models.get(k))
        lines += [f"## {prob}" + (f" ({size})" if size else ""), ""]
        shown = np.array([plots.plotted(s, b) for s, b in zip(ran["solver"], ran["backend"])], dtype=bool)
        for _, idx in ran.groupby(["solver", "mode"], sort=False).indices.items():
            if not shown[idx].any():  # the backend standing for the method did not run here: those that did
                shown[idx] = True
        primary = ran[shown]
        if len(primary):
            cols = []
            for c, h in SHORT_COLUMNS:  # those with a value here, each unless it repeats one already shown
                if c in primary and primary[c].notna().any() and not any(
                        _same(primary[c], primary[k]) for k, _ in cols):
                    cols.append((c, h))
            used.update(c for c, _ in cols)
            params = [c for c in primary.columns if c.startswith("param_") and primary[c].notna().any()]
            table = pd.DataFrame({
                "method": [f"{s} [{b}]" for s, b in zip(primary["solver"], primary["backend"])],
                "mode": primary["mode"].to_numpy(),
                **{c[len("param_"):]: primary[c].to_numpy() for c in params},  # a sweep's rows differ by these
                "status (certified / frames)": [_status(r) for _, r in primary.iterrows()],
                **{h: primary[c].to_numpy() for c, h in cols}})
            lines += [_table(table), ""]
        others = ran[~shown]
        for (solver, mode), o in others.groupby(["solver", "mode"], sort=False):
            statuses = ", ".join(f"{n} {st}" for st, n in o["status"].value_counts().items())
            lines.append(f"- {solver} {mode}: {len(o)} other backend{'s' * (len(o) > 1)} "
                         f"({', '.join(o['backend'])}), {statuses}{_agreement(o, primary, solver, mode)}")
        skipped = g[g["status"] == "skipped"]
        for reason, s in skipped.groupby(_reasons(skipped), sort=False):
            names = ", ".join(f"{solver} {mode}" + (f" ({len(r)} backends)" if len(r) > 1
                                                    else f" [{r['backend'].iloc[0]}]")
                              for (solver, mode), r in s.groupby(["solver", "mode"], sort=False))
            lines.append(f"- not run ({len(s)} case{'s' * (len(s) > 1)}): {names}: {reason}")
        residual_line = _residuals_line(ran)
        if residual_line:
            lines.append(residual_line)
        if len(others) or len(skipped) or residual_line:
            lines.append("")
        for stem in SHORT_FIGURES:
            if f"{stem}_{prob}" in written:
                lines += [f"![{stem} {prob}]({stem}_{prob}.png)", ""]
    lines += ["## Columns", "", *[f"- {h} (`{c}`): {words[c]}" for c, h in SHORT_COLUMNS if c in used and c in words],
              ""]
    return lines


def _residuals_line(ran: pd.DataFrame) -> str:
    """One line on a problem's rows whose residual actuators exceed Hicks et al. (2015)'s limits, or ""."""
    if "residuals_within_limits" not in ran:
        return ""
    over = ran[ran["residuals_within_limits"].map(lambda v: v is False or v == "False" or v == 0)]
    if over.empty or over["residual_force_max_N"].isna().all():
        return ""
    worst = over.loc[over["residual_force_max_N"].astype(float).idxmax()]
    parts = [f"{worst[f'residual_{k}_max_{u}']:.4g} {w} against {worst[f'residual_{k}_limit_{u}']:.4g} {w}"
             for k, u, w in (("force", "N", "N"), ("moment", "Nm", "N m"))
             if f"residual_{k}_max_{u}" in worst and worst[f"residual_{k}_max_{u}"] == worst[f"residual_{k}_max_{u}"]]
    return (f"- residual actuators beyond Hicks et al. (2015)'s limits in {len(over)} of {len(ran)} rows "
            f"(`residuals_within_limits`): up to {' and '.join(parts)} ({worst['solver']} [{worst['backend']}]): "
            "the external loads do not balance the motion (a foot without a force plate?)")


def _vectors(man: dict) -> str:
    feats = man.get("cpu_features")
    if not isinstance(feats, dict) or not isinstance(feats.get("vector_extensions"), list):
        return ""
    return "; " + (", ".join(str(v) for v in feats["vector_extensions"]) or "no vector extensions found")


def _reasons(skipped: pd.DataFrame) -> pd.Series:
    """Each skipped row's reason with its own method's name taken out, so that methods skipped for one
    reason share one line ("needs our CasADi model", "cannot honour lower bounds other than 0")."""
    out = []
    for _, r in skipped.iterrows():
        text = str(r.get("message") or "")
        for name in (f"{r['solver']}[{r['backend']}]", str(r["solver"])):
            text = text.replace(f"{name}: ", "").replace(name, "the method")
        text = text.replace(f" in mode {r['mode']} ", " ")  # (each row's mode is in its name on the line)
        out.append(text)
    return pd.Series(out, index=skipped.index)


def _same(a: pd.Series, b: pd.Series) -> bool:
    """Whether two columns hold the same values on every row (to 1e-9 relative; empty cells alike)."""
    x, y = a.to_numpy(dtype=float), b.to_numpy(dtype=float)
    both = np.isnan(x) & np.isnan(y)
    return bool(np.all(both | (np.abs(x - y) <= 1e-9 * np.maximum(1.0, np.abs(y)))))


def _agreement(others: pd.DataFrame, primary: pd.DataFrame, solver: str, mode: str) -> str:
    """How far the other backends' headline gaps are from the backend standing for the method."""
    if "gap_headline_pct" not in others:
        return ""
    ref = primary[(primary["solver"] == solver) & (primary["mode"] == mode)]
    if ref.empty or not np.isfinite(ref["gap_headline_pct"].iloc[0]):
        return ""
    apart = (others["gap_headline_pct"] - ref["gap_headline_pct"].iloc[0]).abs().max()
    return (f"; their gap within {apart:.2g} percentage points of [{ref['backend'].iloc[0]}]'s"
            if np.isfinite(apart) else "")


def _status(row) -> str:
    solved, frames = row.get("frames_solved"), row.get("frames")
    if frames == frames and frames is not None and solved == solved and solved is not None:
        return f"{row['status']} ({int(solved)}/{int(frames)})"
    return str(row["status"])


def glance_rows() -> list[tuple[str, str, str, str]]:
    """The rows of the README's "Results at a glance": (problem, method, backend, mode), from the report's
    spec (``bench/studies/reports/report.toml``)."""
    glance = plots.report_spec()["glance"]
    return [(prob, *row) for prob in glance["problems"] for row in glance["rows"]]


def glance_table(summary: pd.DataFrame) -> str:
    """The README's results table, computed from a run's summary (``tests/test_docs.py`` checks the
    README's copy against ``results/reference/summary.csv``): no number in it is typed."""
    def g(v) -> str:
        return "" if v is None or (isinstance(v, float) and v != v) else f"{float(v):.3g}"

    lines = ["| problem | method | mode | status (certified frames) | gap p=2 (%) | gap p=3 (%) | frames >1 % above "
             "p=2 optimum | tracking RMS, worst DOF (deg) | active muscles (mean) | worst uncertified residual "
             "(rad/s²) | solve time (s) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for prob, solver, backend, mode in glance_rows():
        hit = summary[(summary["problem"] == prob) & (summary["solver"] == solver) & (summary["backend"] == backend)
                      & (summary["mode"] == mode) & ~summary["case_id"].str.contains("?", regex=False)]
        if hit.empty:
            continue
        r = hit.iloc[0]
        solved = int(r["frames_solved"]) if r["frames_solved"] == r["frames_solved"] else 0
        over = f"{int(r['gap_p2_frames_over_1pct'])} / {solved}" if solved else ""
        lines.append(f"| {prob} | {solver} [{backend}] | {mode} | {r['status']} ({solved}/{int(r['frames'])}) | "
                     f"{g(r['gap_p2_pct'])} | {g(r['gap_p3_pct'])} | {over} | {g(r['rms_error_deg_max'])} | "
                     f"{g(r['active_mean'])} | {g(r['residual_uncertified_max'])} | {g(r['time_solve_s'])} |")
    return "\n".join(lines)


def status_text(row) -> str:
    """``ok``, or ``partial (1/73)``: the certified count beside every status that has frames."""
    status = str(row.get("status"))
    frames, solved = row.get("frames"), row.get("frames_solved")
    if status in ("ok", "skipped", "error", "timeout") or pd.isna(frames) or pd.isna(solved):
        return status
    return f"{status} ({int(solved)}/{int(frames)})"


def terminal_notes(df: pd.DataFrame) -> list[str]:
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


def print_summary(df: pd.DataFrame) -> None:
    """The summary as the terminal shows it after a run: the key columns, then a note per row that needs one."""
    cols = [c for c in ("problem", "solver", "backend", "mode", "status", "gap_p2_pct", "gap_p3_pct",
                        "rms_error_deg_max", "active_mean", "time_solve_s") if c in df]
    table = pd.DataFrame(index=range(1, len(df) + 1))
    for c in cols:
        values = df[c].tolist()
        if c == "status":
            values = [status_text(r) for r in df.to_dict("records")]
        elif c not in ("problem", "solver", "backend", "mode"):  # numbers; an empty one stays blank
            values = ["" if v is None or (isinstance(v, float) and np.isnan(v)) else
                      f"{float(v):.4g}" if isinstance(v, (int, float)) else str(v) for v in values]
        table[c] = values
    with pd.option_context("display.width", 200, "display.max_rows", 500):
        print(table.to_string())
    notes = terminal_notes(df)
    if notes:
        print("notes:")
        print("\n".join(notes))
