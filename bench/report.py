"""``report.md`` and the plots, rebuilt from the CSV files of an output directory."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from bench import plots
from bench.store import Store, stresses_long

SUMMARY_COLUMNS = ["problem", "solver", "backend", "mode", "status", "frames_solved", "cost_p2",
                   "cost_p3", "gap_p2_pct", "gap_p3_pct", "residual_max",
                   "bound_violation_max_Ncm2", "rms_error_deg_max", "active_mean",
                   "eliminated_mean", "saturated_mean", "time_solve_s", "time_frame_median_s"]


def _table(df: pd.DataFrame) -> str:
    def fmt(v):
        if isinstance(v, float):
            return "" if pd.isna(v) else f"{v:.4g}"
        return str(v)
    head = "| " + " | ".join(df.columns) + " |"
    rule = "|" + "---|" * len(df.columns)
    rows = ["| " + " | ".join(fmt(v) for v in r) + " |" for r in df.itertuples(index=False)]
    return "\n".join([head, rule, *rows])


def build(out: Path, with_plots: bool = True) -> Path:
    """Write ``report.md`` (and plots) for the run in ``out``; returns the report path."""
    out = Path(out)
    summary = pd.read_csv(out / "summary.csv", keep_default_na=False, na_values=[""])
    man = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").exists() else {}
    lines = ["# Benchmark report", ""]
    if man:
        pk = man.get("packages", {})
        lines += [f"- date: {man.get('date')}; git commit: `{man.get('git_commit')}`",
                  f"- machine: {man.get('cpu')} ({man.get('cpu_count')} CPUs), Python {man.get('python')}",
                  "- packages: " + ", ".join(f"{k} {v}" for k, v in pk.items() if v),
                  f"- active-muscle threshold: {man.get('settings', {}).get('active_threshold_Ncm2')} N/cm²",
                  f"- tracking: {man.get('settings', {}).get('tracking')}", ""]
    cols = [c for c in SUMMARY_COLUMNS if c in summary]
    for prob, g in summary.groupby("problem", sort=False):
        lines += [f"## {prob}", "", _table(g[cols]), ""]
    failed = summary[summary["status"] != "ok"]
    if len(failed):
        lines += ["## Cases not fully solved", "", _table(failed[["problem", "solver", "backend",
                                                                    "mode", "status", "message"]]), ""]
    store = Store(out)
    if with_plots and (store.dir.exists() or (out / "frames.csv").exists()):
        muscles = man.get("muscles") or []
        if store.dir.exists():
            frames = store.frames()
            stresses = stresses_long(frames, muscles)
        else:
            frames = pd.read_csv(out / "frames.csv")
            stresses = stresses_long(frames.iloc[:0], muscles)
        dofs = man.get("dofs") or [c[4:-4] for c in frames.columns if c.startswith("err_")]
        written = plots.save_all(out, summary, frames, stresses, dofs, man.get("pcsa_cm2", {}))
        lines += ["## Plots", ""] + [f"![{w}]({w}.png)" for w in written] + [""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
