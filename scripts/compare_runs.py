"""Compare two result folders of ``python -m bench all`` (e.g. before and after a refactor).

    python scripts/compare_runs.py BEFORE AFTER [--rtol 1e-9]

Every column of ``summary.csv`` but the timing ones (:data:`TIMING`: they measure the machine,
not the answer) and every per-frame stress of every case file must agree: numbers to ``rtol``
relative (``|a - b| <= rtol * max(1, |a|)``; NaN equals NaN), text exactly once each folder's own
path is replaced by ``OUT``.  Prints each difference and exits 1 if there is one, else 0.
A maintainer's tool: not installed with the suite.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

#: Columns that measure time or where a case ran, not what it answered.
TIMING = ("time_setup_s", "time_solve_s", "time_frame_median_s", "time_frame_p90_s", "wall_s", "timing",
          "worker", "compile_s", "rigid_time_s", "dc_same_time_ratio", "ipopt_own_share")


def _close(a: np.ndarray, b: np.ndarray, rtol: float) -> np.ndarray:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    both_nan = np.isnan(a) & np.isnan(b)
    with np.errstate(invalid="ignore"):
        same = (a == b) | (np.abs(a - b) <= rtol * np.maximum(1.0, np.abs(a)))
    return both_nan | same


def _numeric(s: pd.Series) -> bool:
    return pd.api.types.is_numeric_dtype(s) or pd.api.types.is_bool_dtype(s)


def compare_summaries(before: Path, after: Path, rtol: float) -> list[str]:
    a = pd.read_csv(before / "summary.csv").set_index("case_id")
    b = pd.read_csv(after / "summary.csv").set_index("case_id")
    out = []
    if set(a.index) != set(b.index):
        out.append(f"cases differ: only before {sorted(set(a.index) - set(b.index))}, "
                   f"only after {sorted(set(b.index) - set(a.index))}")
    common = [c for c in a.index if c in b.index]
    for col in sorted(set(a.columns) | set(b.columns)):
        if col in TIMING:
            continue
        if col not in a.columns or col not in b.columns:
            out.append(f"column {col} only {'after' if col in b.columns else 'before'}")
            continue
        x, y = a.loc[common, col], b.loc[common, col]
        if _numeric(x) and _numeric(y):
            bad = ~_close(x.to_numpy(), y.to_numpy(), rtol)
        else:
            xs = x.fillna("").astype(str).str.replace(str(before), "OUT")
            ys = y.fillna("").astype(str).str.replace(str(after), "OUT")
            bad = (xs != ys).to_numpy()
        for cid in np.asarray(common)[bad]:
            out.append(f"{cid}: {col} {a.loc[cid, col]!r} -> {b.loc[cid, col]!r}")
    return out


def _stresses(folder: Path) -> dict[str, pd.DataFrame]:
    tables = {}
    for path in sorted((folder / "cases").glob("*.parquet")):
        t = pq.read_table(path)
        cols = [c for c in t.column_names if c.startswith("stress_") and c.endswith("_Ncm2")]
        if "case_id" in t.column_names and cols:
            df = t.select(["case_id", *cols]).to_pandas()
            tables[str(df["case_id"].iloc[0])] = df[cols]
    return tables


def compare_stresses(before: Path, after: Path, rtol: float) -> tuple[list[str], int]:
    a, b = _stresses(before), _stresses(after)
    out = []
    for cid in sorted(set(a) | set(b)):
        if cid not in a or cid not in b:
            out.append(f"{cid}: stresses stored only {'after' if cid in b else 'before'}")
            continue
        x, y = a[cid], b[cid]
        if list(x.columns) != list(y.columns) or x.shape != y.shape:
            out.append(f"{cid}: stress columns or frames differ ({x.shape} -> {y.shape})")
            continue
        bad = ~_close(x.to_numpy(), y.to_numpy(), rtol)
        if bad.any():
            f, j = np.argwhere(bad)[0]
            out.append(f"{cid}: {int(bad.sum())} stresses differ, first frame {f} {x.columns[j]} "
                       f"{x.iat[f, j]!r} -> {y.iat[f, j]!r}")
    return out, len(set(a) & set(b))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path, help="a folder written by `python -m bench all`")
    ap.add_argument("after", type=Path, help="another, to compare with the first")
    ap.add_argument("--rtol", type=float, default=1e-9, help="relative tolerance on numbers (default 1e-9)")
    args = ap.parse_args(argv)
    diffs = compare_summaries(args.before, args.after, args.rtol)
    stress_diffs, n = compare_stresses(args.before, args.after, args.rtol)
    diffs += stress_diffs
    for d in diffs:
        print(d)
    print(f"{len(diffs)} difference(s); summary columns compared but {', '.join(TIMING)}; "
          f"per-frame stresses of {n} case(s) compared (rtol {args.rtol:g})")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
